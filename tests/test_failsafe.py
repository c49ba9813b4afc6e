"""Failsafes and shutdown, end to end: flightctl and sim_bridge as real processes on free loopback
ports, stopped by PID in a finally.

A fake vehicle (a UDP server here, streaming ODOMETRY of a vehicle hovering level at 8 m, in real
time at 250 Hz) lets the test stop the state stream at a known instant and time flightctl's
reaction from outside; the other tests fly the bundled sim_bridge.  Time bounds are loose: a
reaction bound is the specified one plus a scheduling allowance, and the figure is printed.
"""
from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightctl.link import MavLink, mavlink
from flightctl.modes import Mode, px4_mode
from flightctl.param_decls import default_params
from ports import free_port

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parent.parent
PAPER, SIM_PAPER = ROOT / "params" / "paper.params", ROOT / "params" / "sim_paper.params"
RATE_HZ = 250
PERIOD_S = 1.0 / RATE_HZ
SLACK_S = 0.25          # scheduling allowance on a busy 2-core machine (the figures are printed)
HOVER_U = math.sqrt(0.58 * 9.81 / 4 / 4.0)




def params_file(tmp_path, name="fs.params", **values) -> Path:
    ps = default_params()
    ps.load(PAPER)
    ps.update(values)
    path = tmp_path / name
    ps.save_qgc(path)
    return path


@contextlib.contextmanager
def process(args, tmp_path, name):
    out, err = open(tmp_path / f"{name}.out", "w+"), open(tmp_path / f"{name}.err", "w+")
    proc = subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, stdout=out, stderr=err, start_new_session=True)
    proc.stderr_text = lambda: (err.flush(), err.seek(0), err.read())[2]
    try:
        yield proc
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        out.close()
        err.close()


class FakeVehicle:
    """A vehicle that is where it is: level at ``z_up`` m, still; streams ODOMETRY in real time."""

    def __init__(self, z_up: float = 8.0):
        self.link = MavLink.udp_server(0, expected_sysid=1, source_system=1, source_component=200)
        self.port = self.link.local_address[1]
        self.z_ned = -z_up
        self.k = 0
        self.commands: list[tuple[float, object]] = []   # (receipt monotonic s, HIL_ACTUATOR_CONTROLS)
        self.sent: list[tuple[float, int]] = []             # (sent monotonic s, time_usec)
        self.last_sent_s = 0.0

    def close(self):
        self.link.close()

    def pump(self, timeout=0.0):
        for msg, t_ns in self.link.poll(timeout):
            if msg.get_type() == "HIL_ACTUATOR_CONTROLS":
                self.commands.append((t_ns * 1e-9, msg))

    def connect(self, timeout=20.0):
        deadline = time.monotonic() + timeout
        while self.link.peer is None:
            assert time.monotonic() < deadline, "flightctl never knocked"
            self.pump(0.05)

    def stream(self, seconds: float):
        """Send samples at 250 Hz on an absolute schedule for ``seconds``, reading commands."""
        mav = self.link.mav
        t0 = time.monotonic()
        n = int(round(seconds * RATE_HZ))
        for i in range(n):
            while (now := time.monotonic()) < t0 + i * PERIOD_S:
                self.pump(min(t0 + i * PERIOD_S - now, 0.002))
            t_us = self.k * 4000
            if self.k % RATE_HZ == 0:
                self.link.send(mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4))
            self.link.send(mav.odometry_encode(t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                                               0.0, 0.0, self.z_ned, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0,
                                               0.0, 0.0, 0.0, [math.nan] + [0.0] * 20, [math.nan] + [0.0] * 20,
                                               0, mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100))
            self.last_sent_s = time.monotonic()
            self.sent.append((self.last_sent_s, t_us))
            self.k += 1

    def listen(self, seconds: float):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pump(0.01)

    def failsafe_commands(self, lost_at: float):
        """Commands after the stream stopped at ``lost_at``, past the last sample's answer: they
        carry the last sample's time_usec again."""
        last_us = max(t_us for sent_s, t_us in self.sent if sent_s <= lost_at)
        return [(t, m) for t, m in self.commands if t > lost_at + 0.1 and m.time_usec == last_us]


class Gcs:
    """A ground station (255/190) that sends heartbeats and keeps every STATUSTEXT and HEARTBEAT."""

    def __init__(self, port: int):
        self.link = MavLink.udp_client("127.0.0.1", port, source_system=255, source_component=190)
        self.texts: list[str] = []
        self.heartbeats: list = []
        self._next = 0.0

    def pump(self, beat=True):
        now = time.monotonic()
        if beat and now >= self._next:
            self._next = now + 0.25
            self.link.send(self.link.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4))
        for msg, _ in self.link.poll(0.0):
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            elif msg.get_type() == "HEARTBEAT":
                self.heartbeats.append(msg)


def flightctl_args(vehicle_port, *extra):
    return ["flightctl.cli", "--est", "odometry", "--udp", str(vehicle_port), "--rate", str(RATE_HZ), "--quiet", *extra]


# --- state loss ---------------------------------------------------------------------------------

def test_state_loss_in_the_air_hover_then_descend_then_land_when_it_returns(tmp_path):
    """Stream 1 s, pause 0.7 s (> FS_STATE_T 0.3), stream 1 s, stop: the failsafe starts within
    FS_STATE_T + 2 control steps, holds equal hover commands for FS_HOLD_T, then descends at
    FS_DESC_THR; the state's return lands; the final loss ends with exit status 3 and zero motors."""
    fs = params_file(tmp_path, FS_STATE_T=0.3, FS_HOLD_T=0.2, FS_DESC_THR=0.8, FS_LOST_T=1.5)
    vehicle, gcs_port = FakeVehicle(), free_port()
    summary = tmp_path / "fc.json"
    try:
        with process(flightctl_args(vehicle.port, "--mission", "hover", "--params", str(fs), "--gcs", str(gcs_port),
                                    "--summary-json", str(summary)), tmp_path, "fc") as fc:
            gcs = Gcs(gcs_port)
            vehicle.connect()
            vehicle.stream(1.0)
            for _ in range(20):
                gcs.pump()
            lost_at = vehicle.last_sent_s
            end = time.monotonic() + 0.7
            while time.monotonic() < end:
                vehicle.pump(0.005)
                gcs.pump()
            vehicle.stream(1.0)
            lost_again = vehicle.last_sent_s
            deadline = time.monotonic() + 20
            while fc.poll() is None:
                assert time.monotonic() < deadline, "flightctl did not exit"
                vehicle.pump(0.01)
                gcs.pump()
            status, err = fc.returncode, fc.stderr_text()
    finally:
        vehicle.close()
    assert status == 3, err
    first_pause = [(t, m) for t, m in vehicle.failsafe_commands(lost_at) if t < lost_at + 0.7]
    reaction = first_pause[0][0] - lost_at
    print(f"\nstate-loss reaction {1000 * reaction:.1f} ms (FS_STATE_T 300 ms + 2 steps = 308 ms)")
    assert 0.3 - 0.01 <= reaction <= 0.3 + 2 * PERIOD_S + SLACK_S
    s = json.loads(summary.read_text())
    assert 0.3 <= s["failsafe"]["reaction_s"] <= 0.3 + 2 * PERIOD_S + SLACK_S  # as flightctl measured it
    hover = [m for t, m in first_pause if t < lost_at + 0.3 + 0.15]
    descend = [m for t, m in first_pause if t > lost_at + 0.3 + 0.2 + 0.1]
    assert hover and descend
    for m in hover:
        assert list(m.controls[:4]) == pytest.approx([HOVER_U] * 4, abs=1e-6) and m.mode & 128
    for m in descend:
        assert list(m.controls[:4]) == pytest.approx([HOVER_U * math.sqrt(0.8)] * 4, abs=1e-6)
    assert len(first_pause) > 0.3 * RATE_HZ  # at the control rate
    in_failsafe = [hb for hb in gcs.heartbeats if hb.system_status == mavlink.MAV_STATE_CRITICAL]  # 1 Hz: the last loss
    assert in_failsafe and all(hb.custom_mode == px4_mode(Mode.FAILSAFE) for hb in in_failsafe)  # AUTO.LAND
    assert any("-> failsafe" in text for text in gcs.texts) and any("failsafe -> land" in text for text in gcs.texts)
    texts = [e["text"] for e in s["events"]]
    assert any(t.startswith("mode mission -> failsafe") for t in texts)
    assert any(t.startswith("mode failsafe -> land: state back") for t in texts)
    assert any(t.startswith("mode land -> failsafe") for t in texts)
    assert s["end"] == "vehicle_lost" and s["mode"] == "disarmed"
    last_t, last = vehicle.commands[-1]
    assert list(last.controls[:4]) == [0.0] * 4 and not last.mode & 128  # motors to zero on exit
    assert last_t - lost_again < 1.5 + SLACK_S + 0.5


def test_state_loss_on_the_ground_disarms(tmp_path):
    """Armed on the ground (the spool-up, motors idle), the state stops: disarmed within
    FS_STATE_T, the armed flag off on the next command; then FS_LOST_T ends the flight (3)."""
    fs = params_file(tmp_path, FS_STATE_T=0.3, FS_LOST_T=1.0)
    vehicle, summary = FakeVehicle(z_up=0.0), tmp_path / "fc.json"
    try:
        with process(flightctl_args(vehicle.port, "--mission", "hover", "--params", str(fs), "--gcs", "0",
                                    "--summary-json", str(summary)), tmp_path, "fc") as fc:
            vehicle.connect()
            vehicle.stream(0.5)
            lost_at = vehicle.last_sent_s
            vehicle.listen(0.3 + SLACK_S + 0.2)
            assert fc.wait(20) == 3, fc.stderr_text()
    finally:
        vehicle.close()
    texts = [e["text"] for e in json.loads(summary.read_text())["events"]]
    assert texts[0] == "mode disarmed -> ground: armed on the ground"
    assert "mode ground -> disarmed: state lost on the ground: disarmed" in texts
    armed_before = [m for t, m in vehicle.commands if t <= lost_at]
    assert armed_before and all(m.mode & 128 for m in armed_before), ([m.mode for m in armed_before], texts)
    assert all(list(m.controls[:4]) == [0.0] * 4 for m in armed_before)  # idle: the spool-up
    cut = [(t, m) for t, m in vehicle.commands if t > lost_at + 0.1]  # past the last sample's answer
    assert cut, "no command after the loss"
    t_cut, first = cut[0]
    assert list(first.controls[:4]) == [0.0] * 4 and not first.mode & 128
    print(f"\nground disarm {1000 * (t_cut - lost_at):.1f} ms after the last sample")
    assert t_cut - lost_at <= 0.3 + 2 * PERIOD_S + SLACK_S


# --- the other process dies ------------------------------------------------------------------------

def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(p) for p in f.read().split()]


def test_sim_bridge_zeroes_the_motors_when_flightctl_is_killed(tmp_path):
    """Real time: SIGKILL flightctl mid-flight; sim_bridge cuts the motors within SIM_CMD_LOSS_T
    (its own report, and the vehicle in free fall in its tlog) and reports the controller lost."""
    from sim_bridge.param_decls import default_sim_params
    sp = default_sim_params()
    sp.load(SIM_PAPER)
    sp.set("SIM_CMD_LOSS_T", 0.3)
    sim_params = tmp_path / "sim.params"
    sp.save_qgc(sim_params, compid=200)
    port, gcs_port = free_port(), free_port()
    log = tmp_path / "simlog"
    with process(["sim_bridge.cli", "--udp", str(port), "--rate", str(RATE_HZ), "--params", str(sim_params),
                  "--timeout", "1.5", "--quiet", "--log", str(log), "--summary-json", str(tmp_path / "sim.json")],
                 tmp_path, "sim") as sim, \
            process(flightctl_args(port, "--params", str(PAPER), "--gcs", str(gcs_port)), tmp_path, "fc") as fc:
        gcs = Gcs(gcs_port)
        deadline = time.monotonic() + 30
        while not any(hb.base_mode & 128 for hb in gcs.heartbeats):
            assert time.monotonic() < deadline and fc.poll() is None, fc.stderr_text()
            gcs.pump()
            time.sleep(0.02)
        time.sleep(1.0)  # flying
        os.kill(fc.pid, signal.SIGKILL)
        killed_at = time.time()
        assert sim.wait(20) == 1, sim.stderr_text()
        err = sim.stderr_text()
        gcs.link.close()
    s = json.loads((tmp_path / "sim.json").read_text())
    assert s["end"] == "controller_lost" and "motors to zero" in err
    [loss] = s["command_loss"]["events"]
    print(f"\nmotor cut {1000 * loss['after_s']:.1f} ms after the last command (SIM_CMD_LOSS_T 300 ms)")
    assert 0.3 <= loss["after_s"] <= 0.3 + 2 * PERIOD_S + SLACK_S
    from pymavlink import mavutil
    [tlog] = log.glob("*.tlog")
    reader = mavutil.mavlink_connection(str(tlog))
    last_command = None
    sensors = []
    while (m := reader.recv_match()) is not None:
        if m.get_type() == "HIL_ACTUATOR_CONTROLS":
            last_command = m._timestamp
        elif m.get_type() == "HIL_SENSOR":
            sensors.append((m._timestamp, m.zacc))
    reader.close()
    assert last_command is not None and last_command <= killed_at + 0.01
    before = [z for t, z in sensors if last_command - 0.5 < t < last_command]
    falling = [z for t, z in sensors if t > last_command + 0.3 + 2 * PERIOD_S + SLACK_S]
    assert before and min(before) < -5.0          # flying: the rotors carry the weight
    assert falling and max(map(abs, falling)) < 2.0  # motors at zero: free fall (real time steps on)


def test_flightctl_reports_a_crashed_bundled_simulator_and_exits_4(tmp_path):
    summary = tmp_path / "fc.json"
    with process(["flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim", "--lockstep", "--gcs", "0", "--quiet",
                  "--params", str(PAPER), "--sim-params", str(SIM_PAPER), "--summary-json", str(summary),
                  # a hover long enough to be in the air when the emulator dies (the paper's flight
                  # ends in under 3 s of lockstep on a fast machine)
                  "--mission", "hover", "--duration", "600"],
                 tmp_path, "fc") as fc:
        deadline = time.monotonic() + 30
        while not _children(fc.pid) or not (tmp_path / "fc.err").exists():
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(1.5)  # flying
        [sim_pid] = _children(fc.pid)
        os.kill(sim_pid, signal.SIGKILL)
        killed = time.monotonic()
        status = fc.wait(20)
        took = time.monotonic() - killed
        err = fc.stderr_text()
    assert status == 4, err  # the bundled sim_bridge failed, in its own words
    assert "sim_bridge was killed by SIGKILL" in err and took < 1.0 + 2 * SLACK_S
    s = json.loads(summary.read_text())
    assert s["end"] == "vehicle_lost" and s["steps"] > 0


# --- signals --------------------------------------------------------------------------------------

def wait_until_logged(fc, log: Path, size: int, timeout: float = 30.0) -> None:
    """Until flightctl's controller CSV in ``log`` holds ``size`` bytes of steps (it is flying)."""
    deadline = time.monotonic() + timeout
    csv = log / "controller.csv"
    while not csv.exists() or csv.stat().st_size < size:
        assert time.monotonic() < deadline and fc.poll() is None, fc.stderr_text()
        time.sleep(0.05)


def test_sigterm_mid_flight_lands_logs_every_step_then_disarms(tmp_path):
    """SIGTERM in the air (FS_TERM_ACT 0): the vehicle lands where it is, is disarmed once
    landed, and flightctl exits 128 + SIGTERM; every step is in the log, no command in the air
    is zero, the last one (on the ground, disarmed) is."""
    log, summary = tmp_path / "log", tmp_path / "fc.json"
    with process(["flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim", "--lockstep", "--gcs", "0", "--quiet",
                  "--log", str(log),
                  "--summary-json", str(summary)], tmp_path, "fc") as fc:
        wait_until_logged(fc, log, 300_000)
        os.kill(fc.pid, signal.SIGTERM)
        status = fc.wait(60)
        err = fc.stderr_text()
    assert status == 128 + signal.SIGTERM, err
    s = json.loads(summary.read_text())
    assert s["end"] == "signal" and s["mode"] == "disarmed"
    texts = [e["text"] for e in s["events"]]
    assert any(t.startswith("mode mission -> land: SIGTERM: landing before exit") for t in texts), texts
    assert texts[-1] == "mode land -> disarmed: landed"
    rows = (log / "controller.csv").read_text().splitlines()
    assert len(rows) == s["steps"] + 1
    header = rows[0].split(",")
    times = [int(r.split(",")[1]) for r in rows[1:]]
    assert times == [4000 * (k + 1) for k in range(len(times))]  # every step, none missing, to the last
    from pymavlink import mavutil
    reader = mavutil.mavlink_connection(str(log / "vehicle.tlog"))
    commands = []
    while (m := reader.recv_match()) is not None:  # reads to the end without an error
        if m.get_type() == "HIL_ACTUATOR_CONTROLS":
            commands.append(m)
    reader.close()
    assert len(commands) == s["steps"]  # one per step
    armed = [m for m in commands if m.mode & 128]
    assert armed and commands[-1] is not armed[-1] and not commands[-1].mode & 128
    assert list(commands[-1].controls[:4]) == [0.0] * 4  # disarmed on the ground
    # from the signal on
    z, t_col = header.index("z"), header.index("t")
    signalled = next(e["t"] for e in s["events"] if "SIGTERM: landing before exit" in e["text"])
    in_air = [r.split(",") for r in rows[1:] if float(r.split(",")[z]) > 0.3 and float(r.split(",")[t_col]) >= signalled]
    assert in_air and all(max(float(r[header.index(f"u{i}")]) for i in range(1, 5)) > 0.0 for r in in_air)


def test_sigterm_with_fs_term_act_hold_holds_and_a_second_one_lands(tmp_path):
    """FS_TERM_ACT 1: the first SIGTERM holds where the vehicle is, the second lands, and the
    flight ends disarmed on the ground (128 + SIGTERM)."""
    fs = params_file(tmp_path, FS_TERM_ACT=1)
    log, summary = tmp_path / "log", tmp_path / "fc.json"
    with process(["flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim", "--lockstep", "--gcs", "0", "--quiet",
                  "--mission", "hover", "--duration", "60", "--params", str(fs), "--sim-params", str(SIM_PAPER),
                  "--log", str(log), "--summary-json", str(summary)], tmp_path, "fc") as fc:
        wait_until_logged(fc, log, 100_000)  # flying, however slow the start
        os.kill(fc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 30
        while "hold" not in (log / "events.txt").read_text():
            assert time.monotonic() < deadline and fc.poll() is None, fc.stderr_text()
            time.sleep(0.05)
        time.sleep(0.5)  # holding
        assert fc.poll() is None
        os.kill(fc.pid, signal.SIGTERM)
        status = fc.wait(60)
        err = fc.stderr_text()
    assert status == 128 + signal.SIGTERM, err
    s = json.loads(summary.read_text())
    texts = [e["text"] for e in s["events"]]
    assert any(t.startswith("mode mission -> hold: SIGTERM: holding (FS_TERM_ACT 1)") for t in texts), texts
    assert any(t.startswith("mode hold -> land: SIGTERM") for t in texts), texts
    assert texts[-1] == "mode land -> disarmed: landed" and s["end"] == "signal"
    land_t = next(e["t"] for e in s["events"] if e["text"].startswith("mode hold -> land"))
    landed_t = s["events"][-1]["t"]
    with open(log / "controller.csv", newline="") as f:
        height = next(float(r["z"]) for r in csv.DictReader(f) if float(r["t"]) >= land_t)
    assert height > 0.5 and landed_t - land_t > height / 0.7  # no faster than MPC_LAND_SPEED 0.7 m/s


# --- ground-station loss --------------------------------------------------------------------------

def test_ground_station_loss_lands(tmp_path):
    fs = params_file(tmp_path, FS_GCS_T=0.5, FS_GCS_ACT=2)
    gcs_port, summary = free_port(), tmp_path / "fc.json"
    with process(["flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim", "--lockstep", "--quiet",
                  "--mission", "hover", "--duration", "60", "--gcs", str(gcs_port), "--params", str(fs),
                  "--sim-params", str(SIM_PAPER), "--summary-json", str(summary)], tmp_path, "fc") as fc:
        gcs = Gcs(gcs_port)
        deadline = time.monotonic() + 30
        while not any(hb.base_mode & 128 for hb in gcs.heartbeats):
            assert time.monotonic() < deadline and fc.poll() is None, fc.stderr_text()
            gcs.pump()
            time.sleep(0.02)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            gcs.pump()
            time.sleep(0.02)
        status = fc.wait(60)  # the ground station is silent from here
        err = fc.stderr_text()
        gcs.link.close()
    assert status == 5, err  # ended by a failsafe
    s = json.loads(summary.read_text())
    texts = [e["text"] for e in s["events"]]
    assert any(t.startswith("ground station lost") for t in texts)
    assert "mode mission -> land: ground station lost: landing" in texts and texts[-1] == "mode land -> disarmed: landed"
    assert s["end"] == "failsafe"


def test_a_vehicle_flown_on_the_wrong_parameters_comes_down_and_disarms(tmp_path):
    """The iris tuning (1.5 kg) on the paper's vehicle (0.58 kg on its own parameters): it tips at
    the takeoff and the state is lost.  The failsafe's hover thrust is learned from the
    accelerometer (VEH_MASS's would climb: the vehicle is lighter), and once the state was lost
    again in the landing after the first loss it is not handed to the controller again: the descent goes on to the ground,
    where the accelerometer (1 g at rest, the thrust wound down) or the land detector ends it.  Before 2026-12-24: 70 failsafe/land cycles, 628 m up, 8 km
    away, down at up to 100 m/s, up again after a landing."""
    summary, truth = tmp_path / "fc.json", tmp_path / "truth.csv"
    r = subprocess.run([sys.executable, "-m", "flightctl.cli", "--udp", str(free_port()), "--with-sim", "--lockstep",
                        "--mission", "hover", "--then", "land", "--params", str(ROOT / "params" / "iris.params"),
                        "--gcs", "0", "--quiet", "--summary-json", str(summary), "--", "--truth-log", str(truth)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    s = json.loads(summary.read_text())
    rows = list(csv.DictReader(truth.open()))
    height = [-float(row["z"]) for row in rows]
    away = max(math.hypot(float(row["x"]), float(row["y"])) for row in rows)
    events = [e["text"] for e in s["events"]]
    print(f"\nwrong parameters: up to {max(height):.2f} m, {away:.1f} m away, {len(events)} events, {s['mode_history'][-1]}")
    assert r.returncode == 5 and s["end"] == "failsafe", r.stderr[-2000:]
    assert s["mode_history"][-1][1] == "disarmed" and "landed in the failsafe" in s["mode_history"][-1][2]
    assert any("lost again in the landing after a loss" in e for e in events)
    assert height[-1] < 0.1 and max(height) < 8.0 and away < 100.0  # measured 5.26 m and 68 m


def test_sighup_with_its_terminal_gone_still_lands_and_writes_the_summary(tmp_path):
    """A terminal closed under a flying flightctl: SIGHUP, and every later write to stderr fails.
    It lands like SIGTERM (FS_TERM_ACT) and exits 128 + SIGHUP with its summary written (before
    2026-12-24 SIGHUP killed it in the air: no landing, no summary)."""
    log, summary = tmp_path / "log", tmp_path / "fc.json"
    fc = subprocess.Popen([sys.executable, "-m", "flightctl.cli", "--est", "odometry", "--udp", str(free_port()),
                           "--with-sim", "--lockstep", "--gcs", "0", "--log", str(log), "--summary-json", str(summary)],
                          cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30
        csv_path = log / "controller.csv"
        while not csv_path.exists() or csv_path.stat().st_size < 300_000:
            assert time.monotonic() < deadline and fc.poll() is None
            time.sleep(0.05)
        fc.stderr.close()  # the terminal is gone: writes to stderr fail (EPIPE here, EIO on a tty)
        os.kill(fc.pid, signal.SIGHUP)
        status = fc.wait(60)
    finally:
        if fc.poll() is None:
            fc.kill()
    s = json.loads(summary.read_text())
    assert status == 128 + signal.SIGHUP and s["end"] == "signal" and s["mode"] == "disarmed", s["events"][-3:]
    assert any("SIGHUP: landing before exit" in e["text"] for e in s["events"])
