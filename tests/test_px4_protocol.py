"""PX4's side of the simulator protocol, played by a fake PX4 with no PX4 present
(src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp): PX4 is the TCP client, sends
SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION and a HEARTBEAT (system 1 + instance, autopilot 12),
sends nothing else until its sensor pipeline has run on advancing time, then answers with
HIL_ACTUATOR_CONTROLS (flags 1).  sim_bridge must freewheel until then and start lockstep at
the first command."""
from __future__ import annotations

import contextlib
import socket
import time

import pytest

from flightctl.link import LinkClosedError, MavLink, mavlink
from ports import free_port
from test_sim_bridge import WAIT_S, sim_bridge

pytestmark = pytest.mark.e2e

PERIOD_US = 4000


def fake_px4(port: int, sysid: int):
    link = MavLink.tcp_client("127.0.0.1", port, timeout=WAIT_S, source_system=sysid, source_component=1)
    link.send(link.mav.command_long_encode(0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 5000, 0, 0, 0, 0, 0))
    link.send(link.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0))
    return link


def collect(link, seconds: float, out: list) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        out.extend(m for m, _ in link.poll(0.01))


def test_freewheeling_start_then_lockstep_at_the_first_command_as_px4_expects(tmp_path):
    port = free_port(socket.SOCK_STREAM)
    params = tmp_path / "short.params"
    params.write_text("1\t200\tSIM_LOCKSTEP_T\t0.3\t9\n")
    with sim_bridge(tmp_path, "--tcp", str(port), "--vehicle", "iris", "--sensors", "raw", "--lockstep",
                    "--params", str(params), "--quiet") as sim:
        link = fake_px4(port, sysid=3)  # instance 2: any autopilot system id is accepted
        msgs: list = []
        t0 = time.monotonic()
        collect(link, 0.8, msgs)  # PX4 boots: no command yet
        wall = time.monotonic() - t0
        sensors = [m for m in msgs if m.get_type() == "HIL_SENSOR"]
        times = [m.time_usec for m in sensors]
        # time advances from one period, never 0, never twice, in real time at the sample rate
        assert times[0] == PERIOD_US and times == [PERIOD_US * (k + 1) for k in range(len(times))]
        assert 0.4 * wall * 250 < len(times) <= wall * 250 + 5
        acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
        assert [(a.command, a.result) for a in acks] == [(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED)]
        hsq = [m.time_usec for m in msgs if m.get_type() == "HIL_STATE_QUATERNION"]
        assert 0.75 * len(times) <= len(hsq) <= 0.85 * len(times) + 2  # every 5000 us of 4000 us samples
        assert not [m for m in msgs if m.get_type() == "ODOMETRY"]  # raw sensors: PX4 would fuse it as vision
        # the first command (lockstep flag) answers the newest sample: lockstep starts there
        current = times[-1]
        link.send(link.mav.hil_actuator_controls_encode(current, [0.0] * 16, 1, 1))
        later: list = []
        collect(link, 0.15, later)
        after = [m.time_usec for m in later if m.get_type() == "HIL_SENSOR"]
        assert after == [current + PERIOD_US]  # one step, then it waits for the next command
        # a missing answer: a bounded wait (SIM_LOCKSTEP_T 0.3 s), a counted step, no timestamp twice
        collect(link, 0.5, later)
        after = [m.time_usec for m in later if m.get_type() == "HIL_SENSOR"]
        assert after[:2] == [current + PERIOD_US, current + 2 * PERIOD_US] and len(set(after)) == len(after)
        for _ in range(20):  # answered samples step at once
            last = [m for m in later if m.get_type() == "HIL_SENSOR"][-1]
            link.send(link.mav.hil_actuator_controls_encode(last.time_usec, [0.0] * 16, 1, 1))
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                new = [m for m, _ in link.poll(0.01)]
                later.extend(new)
                if any(m.get_type() == "HIL_SENSOR" for m in new):
                    break
        all_times = times + [m.time_usec for m in later if m.get_type() == "HIL_SENSOR"]
        assert all_times == [PERIOD_US * (k + 1) for k in range(len(all_times))]
        link.close()  # PX4 never reconnects: the run ends (link closed) with its summary
        assert sim.wait() == 1
        s = sim.summary()
    assert s["end"] == "link_closed" and s["autopilot"] == {"sysid": 3, "compid": 1}
    assert s["lockstep_timeouts"] >= 1 and s["message_interval_requests"] == 1


def test_a_command_older_than_the_current_sample_is_stale_in_lockstep(tmp_path):
    port = free_port(socket.SOCK_STREAM)
    with sim_bridge(tmp_path, "--tcp", str(port), "--vehicle", "iris", "--lockstep", "--quiet",
                    "--timeout", "3") as sim:
        link = fake_px4(port, sysid=1)
        msgs: list = []
        collect(link, 0.5, msgs)
        times = [m.time_usec for m in msgs if m.get_type() == "HIL_SENSOR"]
        link.send(link.mav.hil_actuator_controls_encode(times[-1] - 5 * PERIOD_US, [0.0] * 16, 1, 1))
        collect(link, 0.2, msgs)
        link.send(link.mav.hil_actuator_controls_encode(10**12, [0.0] * 16, 1, 1))  # ahead: taken (at or after)
        collect(link, 0.2, msgs)
        sensor_times = [m.time_usec for m in msgs if m.get_type() == "HIL_SENSOR"]
        assert len(set(sensor_times)) == len(sensor_times)
        sim.proc.send_signal(2)  # before the link closes: a close first would race it (exit 1 or -2)
        assert sim.wait() == 0
        with contextlib.suppress(LinkClosedError):
            link.close()
        s = sim.summary()
    assert s["commands"]["stale"] == 1 and s["commands"]["future"] == 1 and s["commanded_steps"] >= 1


def _fly_answering(link, samples: int, odd) -> list:
    """Answer each HIL_SENSOR with armed hover-ish commands for ``samples`` samples; ``odd(k, t)``
    may send something else at sample k instead (returns True when it answered itself)."""
    msgs: list = []
    k = 0
    end = time.monotonic() + 20.0
    while k < samples and time.monotonic() < end:
        for m, _ in link.poll(0.01):
            msgs.append(m)
            if m.get_type() != "HIL_SENSOR":
                continue
            k += 1
            if not odd(k, m.time_usec):
                link.send(link.mav.hil_actuator_controls_encode(m.time_usec, [0.6] * 4 + [0.0] * 12, 129, 1))
    return msgs


def test_odd_autopilot_messages_are_refused_or_dropped_never_a_crash(tmp_path):
    """What an autopilot that is not ours may send (issue audits, 2026-12-24): SET_MESSAGE_INTERVAL
    with a NaN message id (it crashed sim_bridge) or an interval of -5 (it silenced the truth):
    DENIED; an armed command with a NaN rotor: dropped, the last valid one applies (it was applied
    with that rotor at zero); a NaN target: not scored (the RMSE became NaN, the summary invalid
    JSON); a GPS_GLOBAL_ORIGIN at latitude 214 deg: ignored."""
    import json
    port = free_port(socket.SOCK_STREAM)
    nan = float("nan")

    def odd(k, t):
        if k == 20:
            link.send(link.mav.command_long_encode(1, 200, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, nan, 5000, 0, 0, 0, 0, 0))
        elif k == 30:
            link.send(link.mav.command_long_encode(1, 200, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, -5, 0, 0, 0, 0, 0))
        elif 40 <= k < 45:
            link.send(link.mav.hil_actuator_controls_encode(t, [nan] + [0.6] * 3 + [0.0] * 12, 129, 1))
            return True
        elif k == 50:
            link.send(link.mav.position_target_local_ned_encode(t // 1000, mavlink.MAV_FRAME_LOCAL_NED, 3072,
                                                                nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        elif k == 60:
            link.send(link.mav.gps_global_origin_encode(2**31 - 1, 2**31 - 1, 0))
        return False
    with sim_bridge(tmp_path, "--tcp", str(port), "--vehicle", "iris", "--lockstep", "--quiet", "--timeout", "3") as sim:
        link = fake_px4(port, sysid=1)
        msgs = _fly_answering(link, 100, odd)
        sim.proc.send_signal(2)
        assert sim.wait() == 0
        with contextlib.suppress(LinkClosedError):
            link.close()
        s = sim.summary()
    acks = [(m.command, m.result) for m in msgs if m.get_type() == "COMMAND_ACK"]
    denied = [r for c, r in acks if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and r == mavlink.MAV_RESULT_DENIED]
    assert len(denied) == 2, acks
    assert s["commands"]["not_finite_dropped"] == 5 and s["bad_targets"] == 1 and s["bad_origins"] == 1, s
    json.loads((tmp_path / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the summary JSON"))


def test_one_command_stamped_in_the_future_does_not_lock_out_the_rest_in_real_time(tmp_path):
    """Real time: one HIL_ACTUATOR_CONTROLS stamped 10^6 s ahead, then rightly stamped ones: every
    later command still applies (before 2026-12-24 all were 'stale' from then on, the motors were
    cut and the vehicle fell)."""
    port = free_port(socket.SOCK_STREAM)

    def odd(k, t):
        if k == 20:
            link.send(link.mav.hil_actuator_controls_encode(t + 10**12, [0.6] * 4 + [0.0] * 12, 129, 0))
            return True
        link.send(link.mav.hil_actuator_controls_encode(t, [0.6] * 4 + [0.0] * 12, 129, 0))
        return True
    with sim_bridge(tmp_path, "--tcp", str(port), "--vehicle", "iris", "--quiet", "--timeout", "3") as sim:
        link = fake_px4(port, sysid=1)
        _fly_answering(link, 250, odd)
        sim.proc.send_signal(2)
        assert sim.wait() == 0
        with contextlib.suppress(LinkClosedError):
            link.close()
        s = sim.summary()
    assert s["commands"]["stale"] <= 2 and s["command_loss"]["events"] == [], s
