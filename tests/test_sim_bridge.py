"""sim_bridge behind MAVLink, end to end: the program is started as a subprocess on a free port and
flown by a small fake controller built on flightctl.link (system 1, component 1).

Every process is started here and stopped by its PID (its process group) in a finally.  Waits are
upper bounds, never performance limits.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time

import pytest

from flightctl.frames import body_frd_to_ned, vec_nwu_to_ned
from flightctl.link import LinkClosedError, MavLink, mavlink
from flightctl.trajectory import PaperTrajectory
from ports import free_port

pytestmark = pytest.mark.e2e

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WAIT_S = 20.0  # startup imports scipy: allow for a slow machine
HOVER = math.sqrt(0.58 * 9.81 / 4 / 4.0)  # sim defaults: SIM_MASS 0.58 kg, SIM_T_MAX 4 N
RATE_HZ = 250
PERIOD_US = 1_000_000 // RATE_HZ




class SimProcess:
    """sim_bridge as a subprocess in its own process group; stdout/stderr go to files."""

    def __init__(self, tmp_path, *args):
        self.json_path = tmp_path / "summary.json"
        self._out = open(tmp_path / "stdout.txt", "w+")
        self._err = open(tmp_path / "stderr.txt", "w+")
        env = dict(os.environ, PYTHONPATH=ROOT)
        self.proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", *args,
                                      "--summary-json", str(self.json_path)],
                                     cwd=ROOT, env=env, stdout=self._out, stderr=self._err,
                                     start_new_session=True)

    def wait(self, timeout=WAIT_S) -> int:
        return self.proc.wait(timeout)

    def output(self) -> tuple[str, str]:
        for f in (self._out, self._err):
            f.flush()
            f.seek(0)
        return self._out.read(), self._err.read()

    def summary(self) -> dict:
        return json.loads(self.json_path.read_text())

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
        self._out.close()
        self._err.close()


@contextlib.contextmanager
def sim_bridge(tmp_path, *args):
    sim = SimProcess(tmp_path, *args)
    try:
        yield sim
    finally:
        sim.stop()


class FakeController:
    """Sends HEARTBEATs until the sim answers, then answers each new sample (on its HIL_SENSOR,
    which closes a sample) with one HIL_ACTUATOR_CONTROLS, optionally after a
    POSITION_TARGET_LOCAL_NED (``target(sample_msgs) -> NED position``)."""

    def __init__(self, link: MavLink):
        self.link = link
        self.msgs: list = []
        self.latest: dict = {}
        self.answered: list[int] = []

    def heartbeat(self):
        self.link.send(self.link.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR,
                                                      mavlink.MAV_AUTOPILOT_GENERIC, 0, 0,
                                                      mavlink.MAV_STATE_ACTIVE))

    def connect(self, timeout=WAIT_S):
        deadline = time.monotonic() + timeout
        while not self.msgs:
            assert time.monotonic() < deadline, "sim_bridge never answered"
            self.heartbeat()
            self.pump(0.1)

    def pump(self, timeout=0.05, answer=None, target=None, before_answer=None, target_after=False,
             after_answer=None) -> None:
        """Read what arrived; answer the newest sample not yet answered (also one read by an
        earlier pump) if ``answer(sensor_msg) -> (controls, mode)`` is given; the target before
        the command, or after it (``target_after``, as flightctl sends it); ``after_answer(t_us,
        latest)`` runs once the answer is out."""
        for msg, _ in self.link.poll(timeout):
            self.msgs.append(msg)
            self.latest[msg.get_type()] = msg
        sensor = self.latest.get("HIL_SENSOR")
        if answer is None or sensor is None or (self.answered and sensor.time_usec <= self.answered[-1]):
            return  # nothing new (a re-sent sample is acted on once)
        t_us = sensor.time_usec
        if before_answer is not None:
            before_answer(len(self.answered))
        if target is not None and not target_after:
            self.send_target(t_us // 1000, target(self.latest))
        controls, mode = answer(sensor)
        self.link.mav.hil_actuator_controls_send(t_us, list(controls) + [0.0] * (16 - len(controls)),
                                                 mode, 1)
        self.answered.append(t_us)
        if target is not None and target_after:
            self.send_target(t_us // 1000, target(self.latest))
        if after_answer is not None:
            after_answer(t_us, self.latest)

    def send_target(self, time_boot_ms, position_ned):
        x, y, z = position_ned
        self.link.mav.position_target_local_ned_send(time_boot_ms, mavlink.MAV_FRAME_LOCAL_NED,
                                                     0, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0)

    def fly(self, sim: SimProcess, answer, timeout=WAIT_S, **kw):
        """Answer until the sim exits, then read what is left (over TCP the sim's close ends it)."""
        deadline = time.monotonic() + timeout
        with contextlib.suppress(LinkClosedError):
            while sim.proc.poll() is None:
                assert time.monotonic() < deadline, "sim_bridge did not finish"
                self.pump(0.05, answer, **kw)
            self.pump(0.05)

    def of_type(self, name):
        return [m for m in self.msgs if m.get_type() == name]


def hover(_msg):
    return [HOVER] * 4, 129


def udp_controller(port):
    return FakeController(MavLink.udp_client("127.0.0.1", port, expected_sysid=1,
                                             source_system=1, source_component=1))


# ---- command line ----------------------------------------------------------------------------

def test_help_exits_zero_and_says_what_it_does():
    out = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "--help"], cwd=ROOT,
                         capture_output=True, text=True, timeout=WAIT_S)
    assert out.returncode == 0
    assert "emulator" in out.stdout and "--lockstep" in out.stdout and "--tcp" in out.stdout


def test_bad_parameter_file_and_bad_rate_exit_2(tmp_path):
    bad = tmp_path / "bad.params"
    bad.write_text("1\t200\tSIM_MASS\t-3\t9\n")
    for args, text in ((["--params", str(bad)], "bad.params:1"), (["--rate", "300"], "divide")):
        out = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "--udp", str(free_port()), *args],
                             cwd=ROOT, capture_output=True, text=True, timeout=WAIT_S)
        assert out.returncode == 2 and text in out.stderr, out.stderr


@pytest.mark.parametrize("kind", ["udp", "tcp"])
def test_port_taken_fails_at_once_with_a_clear_message(tmp_path, kind):
    sock_type = socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM
    with socket.socket(socket.AF_INET, sock_type) as taken:
        taken.bind(("127.0.0.1", 0))
        if kind == "tcp":
            taken.listen(1)
        port = taken.getsockname()[1]
        with sim_bridge(tmp_path, f"--{kind}", str(port), "--lockstep") as sim:
            assert sim.wait() == 2  # a bad option: the port is not free
            _, err = sim.output()
    assert "already in use" in err and str(port) in err


# ---- handshake and frames --------------------------------------------------------------------

def test_handshake_and_frames_end_to_end_then_controller_lost(tmp_path):
    """The first sample (time_usec one period, never 0) is the paper's reference at t = 0 in NED,
    held there while sim_bridge freewheels with time advancing; unanswered, the timeout reports
    the controller lost."""
    port = free_port()
    with sim_bridge(tmp_path, "--udp", str(port), "--lockstep", "--start", "air", "--timeout", "1",
                    "--quiet") as sim:
        ctl = udp_controller(port)
        ctl.connect()
        t_end = time.monotonic() + WAIT_S
        while sim.proc.poll() is None and time.monotonic() < t_end:
            ctl.pump(0.05)
        assert sim.wait() != 0
        _, err = sim.output()
        assert "controller lost" in err
        summary = sim.summary()
    assert summary["end"] == "controller_lost" and summary["commanded_steps"] == 0
    assert summary["freewheel_samples"] == summary["steps"] > 5

    hb = ctl.of_type("HEARTBEAT")[0]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 200)
    sensors = ctl.of_type("HIL_SENSOR")
    times = [m.time_usec for m in sensors]
    assert len(sensors) >= 5 and times == [PERIOD_US * (k + 1) for k in range(len(times))]  # never re-sent

    ref = PaperTrajectory().sample(0.0)
    odo = ctl.of_type("ODOMETRY")[0]
    assert (odo.frame_id, odo.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
    assert (odo.x, odo.y, odo.z) == pytest.approx((math.sqrt(2.0), 0.0, -8.0), abs=1e-6)
    assert math.isnan(odo.pose_covariance[0]) and math.isnan(odo.velocity_covariance[0])
    assert math.fsum(c * c for c in odo.q) == pytest.approx(1.0, abs=1e-6)
    v_ned = body_frd_to_ned(tuple(odo.q), (odo.vx, odo.vy, odo.vz))
    assert v_ned == pytest.approx(vec_nwu_to_ned(ref.velocity), abs=1e-5)
    assert v_ned == pytest.approx((0.444, 0.628, 0.0), abs=1e-3)

    hsq = ctl.of_type("HIL_STATE_QUATERNION")[0]
    assert tuple(hsq.attitude_quaternion) == pytest.approx(tuple(odo.q), abs=1e-6)
    assert (hsq.vx, hsq.vy, hsq.vz) == (44, 63, 0)  # cm/s NED
    assert hsq.alt == 496000  # mm AMSL: PX4 SITL home 488 m + 8 m
    # kinematic acceleration NED in m/s^2 x 1000 (as PX4 reads it): held on the reference, about 0.3 m/s^2
    assert abs(hsq.zacc) < 500 and abs(hsq.xacc) < 500

    sensor = sensors[0]
    assert sensor.zacc == pytest.approx(-9.81, abs=0.05)  # specific force up (FLU) = -z in FRD
    assert abs(sensor.xacc) < 0.3 and abs(sensor.yacc) < 0.3
    assert (sensor.xgyro, sensor.ygyro, sensor.zgyro) == pytest.approx((odo.rollspeed, odo.pitchspeed,
                                                                        odo.yawspeed), abs=1e-6)
    assert sensor.pressure_alt == pytest.approx(496.0, abs=0.01) and 900 < sensor.abs_pressure < 1013
    assert sensor.zmag > 0.3  # the field points down in the northern hemisphere
    assert sensor.fields_updated & 0x1FF == 0x1FF
    ctl.link.close()


def test_tcp_handshake_and_flight(tmp_path):
    port = free_port(socket.SOCK_STREAM)
    log_dir = tmp_path / "logs"
    with sim_bridge(tmp_path, "--tcp", str(port), "--lockstep", "--duration", "0.1", "--quiet",
                    "--log", str(log_dir)) as sim:
        link = MavLink.tcp_client("127.0.0.1", port, timeout=WAIT_S, expected_sysid=1,
                                  source_system=1, source_component=1)
        ctl = FakeController(link)
        ctl.heartbeat()
        ctl.fly(sim, hover)
        assert sim.wait() == 0
        summary = sim.summary()
        link.close()
    assert summary["commanded_steps"] == 25 and summary["commands"]["received"] == 25
    assert summary["freewheel_samples"] == 1 and summary["autopilot"] == {"sysid": 1, "compid": 1}
    assert ctl.of_type("HEARTBEAT")[0].get_srcComponent() == 200
    [tlog] = log_dir.glob("*.tlog")  # the link, both ways, readable by pymavlink
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(tlog))
    types = []
    while (m := log.recv_match()) is not None:
        types.append(m.get_type())
    log.close()
    assert types.count("HIL_SENSOR") == 26 and types.count("HIL_ACTUATOR_CONTROLS") == 25


# ---- lockstep ----------------------------------------------------------------------------------

def test_lockstep_one_sample_per_command_and_truth_scoring(tmp_path):
    """N answered samples give exactly N + 1 distinct increasing sample times, one per command;
    a target equal to the sample's own position scores an RMSE of (float32) zero."""
    n = 100
    port = free_port()
    with sim_bridge(tmp_path, "--udp", str(port), "--lockstep", "--duration", str(n / RATE_HZ)) as sim:
        ctl = udp_controller(port)
        ctl.connect()
        odo_position = lambda latest: (latest["ODOMETRY"].x, latest["ODOMETRY"].y, latest["ODOMETRY"].z)
        ctl.fly(sim, hover, target=odo_position)
        assert sim.wait() == 0
        out, _ = sim.output()
        s = sim.summary()
        ctl.link.close()
    times = [m.time_usec for m in ctl.of_type("HIL_SENSOR")]
    assert times == [k * PERIOD_US for k in range(1, n + 2)]  # lockstep from the first sample, never re-sent
    assert [m.time_usec for m in ctl.of_type("ODOMETRY")] == times
    assert ctl.answered == times  # the final sample (t = duration) too, unused
    gps = [m.time_usec for m in ctl.of_type("HIL_GPS")]  # UTC: the run's start on the wall clock + sim time
    assert len(gps) == 5 and [b - a for a, b in zip(gps, gps[1:])] == [100_000] * 4
    assert abs(gps[0] - PERIOD_US - (time.time() * 1e6 - s["wall_s"] * 1e6)) < 5e6
    assert s["steps"] == n + 1 and s["commanded_steps"] == n and s["physics_steps"] == 4 * (n + 1)
    assert s["commands"] == {"received": n, "stale": 0, "duplicate": 0, "future": 0, "invalid": 0, "not_finite_dropped": 0,
                             "clock_back": 0}
    assert s["scored_steps"] == n and s["rmse_position"] < 1e-5
    assert s["missed_deadlines"] is None and s["end"] == "completed"
    for key in ("rmse_position", "steps", "duration_s", "touchdown", "saturation_fraction",
                "missed_deadlines", "commands", "dropped_packets"):
        assert key in s
    assert "position RMSE" in out and "dropped packets" in out


def test_each_target_is_scored_once_against_the_sample_it_names_in_either_order(tmp_path):
    """flightctl sends the command first and the target after it: each target is scored against
    the true position of the sample of its time_boot_ms, once; a repeated target and one that
    names no sample score nothing.  The vehicle falls (a quarter of hover thrust), so a target
    scored against another sample's position would show (against the latest one: 0.9 mm RMSE).
    The target-first order is test_lockstep_one_sample_per_command_and_truth_scoring's."""
    n = 100
    port = free_port()
    falling = lambda _msg: ([0.5 * HOVER] * 4, 129)  # noqa: E731
    odo_position = lambda latest: (latest["ODOMETRY"].x, latest["ODOMETRY"].y, latest["ODOMETRY"].z)  # noqa: E731

    def repeat_and_stray(t_us, latest):
        ctl.send_target(t_us // 1000, odo_position(latest))                 # again: not scored twice
        x, y, z = odo_position(latest)
        ctl.send_target(t_us // 1000 + 1, (x + 100.0, y, z))                # names no sample: not scored

    with sim_bridge(tmp_path, "--udp", str(port), "--lockstep", "--duration", str(n / RATE_HZ)) as sim:
        ctl = udp_controller(port)
        ctl.connect()
        ctl.fly(sim, falling, target=odo_position, target_after=True, after_answer=repeat_and_stray)
        assert sim.wait() == 0
        s = sim.summary()
        ctl.link.close()
    odometry = ctl.of_type("ODOMETRY")
    assert odometry[-1].z - odometry[0].z > 0.3  # it fell 30 cm or more (NED: z down)
    # the answer to the last simulated sample races the end of the run: its targets may not be read
    assert 3 * (n - 1) <= s["targets_received"] <= 3 * (n + 1)
    assert n - 1 <= s["scored_steps"] <= n + 1  # once each, not twice, the stray not at all
    assert s["rmse_position"] < 1e-5  # each against its own sample


def test_ground_start_disarmed_or_zero_stays_on_the_ground(tmp_path):
    port = free_port()
    with sim_bridge(tmp_path, "--udp", str(port), "--lockstep", "--start", "ground",
                    "--duration", "1.2", "--quiet") as sim:
        ctl = udp_controller(port)
        ctl.connect()
        # disarmed with full commands first (motors must stay off), then armed with zeros
        ctl.fly(sim, lambda m: ([1.0] * 4, 1) if m.time_usec < 600_000 else ([0.0] * 4, 129))
        assert sim.wait() == 0
        s = sim.summary()
        ctl.link.close()
    odo = ctl.of_type("ODOMETRY")[-1]
    assert odo.time_usec == 1_204_000  # one freewheeling sample, then 300 commanded
    assert (odo.x, odo.y, odo.z) == pytest.approx((math.sqrt(2.0), 0.0, 0.0), abs=1e-6)  # float32
    assert odo.z == 0.0
    assert ctl.of_type("HIL_SENSOR")[-1].zacc == pytest.approx(-9.81, abs=1e-4)
    assert s["touchdown"] is None and s["commanded_steps"] == 300


def test_lockstep_is_deterministic_for_a_seed(tmp_path):
    finals = []
    for run in range(2):
        port = free_port()
        run_dir = tmp_path / f"run{run}"
        run_dir.mkdir()
        with sim_bridge(run_dir, "--udp", str(port), "--lockstep", "--noise", "--seed", "7",
                        "--wind", "dryden", "--duration", "0.3", "--quiet") as sim:
            ctl = udp_controller(port)
            ctl.connect()
            ctl.fly(sim, hover)
            assert sim.wait() == 0
            ctl.link.close()
        finals.append(sorted({(m.time_usec, m.x, m.y, m.z, tuple(m.q)) for m in ctl.of_type("ODOMETRY")}))
    assert finals[0] == finals[1] and len(finals[0]) == 76  # a re-sent sample 0 is an equal copy


def test_bad_input_is_counted_and_the_run_goes_on(tmp_path):
    """Garbage, a truncated frame, a bad CRC, an unknown id and another system's message, sent from
    the controller's own address (a stranger's datagram counts as wrong_peer), mid-flight."""
    n = 60
    port = free_port()
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = enc.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 0).pack(enc)
    bad_crc = bytearray(hb)
    bad_crc[-1] ^= 0xFF
    payload = b"\x01\x02\x03\x04"
    header = struct.pack("<BBBBBBBHB", mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0, 0, 1, 1,
                         60000 & 0xFFFF, 60000 >> 16)
    unknown = header + payload + struct.pack("<H", mavlink.x25crc(header[1:] + payload + b"\x00").crc)
    other = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    from_other_system = other.hil_actuator_controls_encode(0, [1.0] * 16, 129, 1).pack(other)
    bad_frames = {10: b"\x00\x01 not mavlink \x02", 20: hb[:-5], 30: bytes(bad_crc), 40: unknown,
                  50: from_other_system}

    with sim_bridge(tmp_path, "--udp", str(port), "--lockstep", "--duration", str(n / RATE_HZ),
                    "--quiet") as sim, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        ctl = udp_controller(port)
        ctl.connect()

        def inject(k):
            if k in bad_frames:  # pymavlink's writer of the link: raw bytes, one datagram, our address
                ctl.link.mav.file.write(bad_frames[k])
            if k == 55:
                stranger.sendto(hb, ("127.0.0.1", port))
        ctl.fly(sim, hover, before_answer=inject)
        assert sim.wait() == 0
        s = sim.summary()
        ctl.link.close()
    dropped = s["dropped_packets"]
    for reason in ("garbage", "truncated", "bad_crc", "unknown_msgid", "wrong_sysid", "wrong_peer"):
        assert dropped[reason] == 1, (reason, dropped)
    assert s["commanded_steps"] == n and s["commands"]["received"] == n


def test_invalid_controls_are_clipped_and_counted(tmp_path):
    port = free_port()
    bad = [[math.nan, HOVER, HOVER, HOVER], [1.5, HOVER, HOVER, HOVER], [-0.2, HOVER, HOVER, HOVER]]
    with sim_bridge(tmp_path, "--udp", str(port), "--lockstep", "--duration", "0.2", "--quiet") as sim:
        ctl = udp_controller(port)
        ctl.connect()
        ctl.fly(sim, lambda m: (bad[(m.time_usec // PERIOD_US - 1) % 3], 129) if m.time_usec < 4 * PERIOD_US
                else ([HOVER] * 4, 129))
        assert sim.wait() == 0
        s = sim.summary()
        ctl.link.close()
    # the NaN one is dropped (the last valid command applies: none yet, so motors off, disarmed:
    # no saturation), the other two clipped (saturated)
    assert s["commands"]["invalid"] == 3 and s["commands"]["not_finite_dropped"] == 1 and s["commanded_steps"] == 50
    assert s["saturation_fraction"] == pytest.approx(2 / 50)
    assert all(math.isfinite(c) for m in ctl.of_type("ODOMETRY") for c in (m.x, m.y, m.z))


# ---- real time -------------------------------------------------------------------------------

def test_real_time_freewheels_until_the_first_command_then_keeps_the_schedule(tmp_path):
    port = free_port()
    with sim_bridge(tmp_path, "--udp", str(port), "--rate", str(RATE_HZ), "--duration", "0.6",
                    "--quiet") as sim:
        ctl = udp_controller(port)
        ctl.connect()
        t0 = time.monotonic()
        t_end = t0 + 0.4
        while time.monotonic() < t_end:  # no command yet: freewheeling, time advancing in real time
            ctl.pump(0.02)
        held = ctl.of_type("HIL_SENSOR")
        assert [m.time_usec for m in held] == [PERIOD_US * (k + 1) for k in range(len(held))]
        assert 0.4 * RATE_HZ * 0.5 < len(held) <= 0.4 * RATE_HZ * 1.1 + 5  # paced at the sample rate
        odo = [(m.x, m.y, m.z) for m in ctl.of_type("ODOMETRY")]
        assert len(set(odo)) == 1  # an airborne start is held at its initial state
        t0 = time.monotonic()
        ctl.fly(sim, hover)
        wall = time.monotonic() - t0
        assert sim.wait() == 0
        s = sim.summary()
        ctl.link.close()
    times = [m.time_usec for m in ctl.of_type("HIL_SENSOR")]
    assert times == [k * PERIOD_US for k in range(1, len(times) + 1)]
    assert s["commanded_steps"] == 150 and s["mode"] == "realtime"
    assert isinstance(s["missed_deadlines"], int) and s["missed_deadlines"] <= s["steps"]
    assert wall > 0.5  # paced by the wall clock, not as fast as possible


def test_sigterm_finishes_cleanly_with_a_summary(tmp_path):
    port = free_port()
    with sim_bridge(tmp_path, "--udp", str(port), "--lockstep", "--duration", "1000", "--quiet") as sim:
        ctl = udp_controller(port)
        ctl.connect()
        while len(ctl.answered) < 50:
            ctl.pump(0.05, hover)
        os.kill(sim.proc.pid, signal.SIGTERM)
        ctl.fly(sim, hover)
        assert sim.wait() == 0
        out, _ = sim.output()
        s = sim.summary()
        ctl.link.close()
    # the 50th answer may still be in flight when the signal lands: it may or may not be stepped
    assert s["end"] == "interrupted" and s["steps"] >= 49
    assert "sim_bridge summary" in out


# ---- the simulator's own parameter port ------------------------------------------------------

def test_parameter_port_lists_reads_and_sets_the_simulators_parameters_live(tmp_path):
    """sim_bridge --gcs PORT: the MAVLink parameter protocol for SIM_ parameters, as system 1
    component 200.  A set value takes effect at the next step (half the mass: the same hover
    commands give twice the specific force); a restart-only parameter is refused, unchanged."""
    from sim_bridge.param_decls import default_sim_params
    declared = default_sim_params()
    port, gcs_port = free_port(), free_port()
    with sim_bridge(tmp_path, "--udp", str(port), "--lockstep", "--duration", "1000", "--quiet",
                    "--gcs", str(gcs_port)) as sim:
        ctl = udp_controller(port)
        ctl.connect()
        gcs = MavLink.udp_client("127.0.0.1", gcs_port, source_system=255, source_component=190)
        inbox = []

        def pump_until(predicate, timeout=WAIT_S):
            deadline = time.monotonic() + timeout
            while not predicate():
                assert time.monotonic() < deadline and sim.proc.poll() is None
                ctl.pump(0.01, hover)
                inbox.extend(m for m, _ in gcs.poll(0.0))

        def params():
            return [m for m in inbox if m.get_type() == "PARAM_VALUE"]

        gcs.send(gcs.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4))
        gcs.send(gcs.mav.param_request_list_encode(1, 200))
        pump_until(lambda: len(params()) >= len(declared))
        listed = params()
        assert sorted(m.param_id for m in listed) == sorted(declared.names())
        assert {m.param_count for m in listed} == {len(declared)}
        hb = next(m for m in inbox if m.get_type() == "HEARTBEAT")
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 200)
        inbox.clear()
        gcs.send(gcs.mav.param_set_encode(1, 200, b"SIM_RATE_HZ", 500.0, mavlink.MAV_PARAM_TYPE_REAL32))
        pump_until(lambda: params() and any(m.get_type() == "STATUSTEXT" for m in inbox))
        assert params()[0].param_value == 1000.0  # refused: unchanged
        inbox.clear()
        gcs.send(gcs.mav.param_set_encode(1, 200, b"SIM_MASS", 0.29, mavlink.MAV_PARAM_TYPE_REAL32))
        pump_until(lambda: params())
        assert params()[0].param_value == pytest.approx(0.29)
        set_at = len(ctl.of_type("HIL_SENSOR"))
        pump_until(lambda: len(ctl.of_type("HIL_SENSOR")) > set_at + 10)
        before = [m.zacc for m in ctl.of_type("HIL_SENSOR")[set_at - 10:set_at - 2]]
        after = [m.zacc for m in ctl.of_type("HIL_SENSOR")[set_at + 3:]]
        assert all(z == pytest.approx(-9.81, abs=0.3) for z in before)
        assert all(z == pytest.approx(-19.62, abs=0.6) for z in after)
        inbox.clear()  # a command to the simulator's component: acknowledged, as every component does
        gcs.send(gcs.mav.command_long_encode(1, 200, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        pump_until(lambda: any(m.get_type() == "COMMAND_ACK" for m in inbox))
        ack = next(m for m in inbox if m.get_type() == "COMMAND_ACK")
        assert ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and ack.result == mavlink.MAV_RESULT_UNSUPPORTED
        gcs.close()
        ctl.link.close()


def test_a_missing_lockstep_answer_costs_a_bounded_wait_and_a_counted_step(tmp_path):
    """The controller leaves sample 10 unanswered (as if its answer were lost): sim_bridge waits
    SIM_LOCKSTEP_T, steps on with the last command (counted), and never sends a timestamp twice."""
    n = 20
    port = free_port()
    params = tmp_path / "short.params"
    params.write_text("1\t200\tSIM_LOCKSTEP_T\t0.2\t9\n")
    with sim_bridge(tmp_path, "--udp", str(port), "--lockstep", "--duration", str(n / RATE_HZ), "--quiet",
                    "--params", str(params)) as sim:
        ctl = udp_controller(port)
        ctl.connect()
        deadline = time.monotonic() + WAIT_S
        seen_10 = None
        with contextlib.suppress(LinkClosedError):
            while sim.proc.poll() is None:
                assert time.monotonic() < deadline
                ctl.pump(0.01)  # read only
                if ctl.latest.get("HIL_SENSOR") is not None and ctl.latest["HIL_SENSOR"].time_usec == 11 * PERIOD_US:
                    seen_10 = seen_10 or time.monotonic()
                    continue  # sample 10 (time 11 periods: one freewheeling sample first) goes unanswered
                ctl.pump(0.0, hover)
        assert sim.wait() == 0
        s = sim.summary()
        ctl.link.close()
    times = [m.time_usec for m in ctl.of_type("HIL_SENSOR")]
    assert times == [k * PERIOD_US for k in range(1, n + 2)]  # never re-sent, nothing skipped
    assert s["end"] == "completed" and s["commanded_steps"] == n and s["lockstep_timeouts"] == 1
    assert s["commands"]["received"] == n - 1
