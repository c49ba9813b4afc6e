"""flightctl on a PX4-protocol simulator that is not ours (tests/standin_simulator.py): TCP, system
id 255, a home in Sydney, a vehicle on 5.5 cm legs, Gazebo's iris motor model, HIL_SENSOR and
HIL_GPS only in Gazebo's order, no HEARTBEAT before the first command, freewheeling until it.
flightctl, on its own estimate (--est ekf) and the iris profile (params/iris.params), aligns at
rest, arms, takes off to 2.5 m and holds: the simulator's truth RMSE after the take-off <= 0.3 m."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ports import free_port

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parent.parent


def test_flightctl_flies_a_foreign_px4_protocol_simulator_on_its_own_estimate(tmp_path):
    port = free_port()
    mission = tmp_path / "takeoff_and_hold.csv"
    mission.write_text("t,x,y,z\n0,0,0,0\n8,0,0,2.5\n20,0,0,2.5\n")
    sim = subprocess.Popen([sys.executable, str(ROOT / "tests" / "standin_simulator.py"), "--port", str(port),
                            "--seconds", "45", "--score-after", "25"], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    time.sleep(0.5)
    summary = tmp_path / "fc.json"
    try:
        fc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--tcp", f"127.0.0.1:{port}", "--est", "ekf",
                             "--lockstep", "--params", str(ROOT / "params" / "iris.params"), "--mission", str(mission),
                             "--gcs", "0", "--quiet", "--summary-json", str(summary)],
                            cwd=ROOT, capture_output=True, text=True, timeout=300)
        out, err = sim.communicate(timeout=60)
    finally:
        if sim.poll() is None:
            sim.kill()
    report = json.loads(out.strip().splitlines()[-1])
    s = json.loads(summary.read_text())
    print(f"\nforeign simulator: truth RMSE {report['rmse_position']:.3f} m over {report['scored_steps']} steps, "
          f"peak {report['peak_height_m']:.3f} m; flightctl: {s['mode_history']}")
    assert s["state_source"] == "ekf" and s["estimator"]["aligned"] and s["estimator"]["healthy"], (fc.stderr, s)
    modes = [new for _, new, _ in s["mode_history"]]
    assert modes[:4] == ["ground", "takeoff", "mission", "hold"], (modes, fc.stderr)
    assert s["end"] == "link_closed"  # the simulator ended the run: flightctl was still holding
    assert report["scored_steps"] > 4000 and report["rmse_position"] <= 0.3
    assert 2.4 <= report["peak_height_m"] <= 2.55 + 0.3
    sends = s["simulator_sends"]  # said in the log: what the simulator sends, and at what rates
    assert "HIL_SENSOR" in sends and "HIL_GPS" in sends and "ODOMETRY" not in sends and "250 Hz" in sends


def _fly_standin(tmp_path, standin_args, name):
    """The take-off-and-hold flight on the stand-in simulator with ``standin_args``: (its JSON
    report, flightctl's summary, flightctl's stderr)."""
    port = free_port()
    mission = tmp_path / "takeoff_and_hold.csv"
    mission.write_text("t,x,y,z\n0,0,0,0\n8,0,0,2.5\n20,0,0,2.5\n")
    sim = subprocess.Popen([sys.executable, str(ROOT / "tests" / "standin_simulator.py"), "--port", str(port),
                            "--seconds", "45", "--score-after", "25", *standin_args], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.5)
    summary = tmp_path / f"{name}.json"
    try:
        fc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--tcp", f"127.0.0.1:{port}", "--est", "ekf",
                             "--lockstep", "--params", str(ROOT / "params" / "iris.params"), "--mission", str(mission),
                             "--gcs", "0", "--summary-json", str(summary)],
                            cwd=ROOT, capture_output=True, text=True, timeout=300)
        out, _ = sim.communicate(timeout=60)
    finally:
        if sim.poll() is None:
            sim.kill()
    assert "Traceback" not in fc.stderr, fc.stderr[-3000:]
    return json.loads(out.strip().splitlines()[-1]), json.loads(summary.read_text()), fc.stderr


def test_a_clock_of_unix_time_and_a_home_on_the_antimeridian_fly_as_any_other(tmp_path):
    """time_usec of Unix time (above uint32's milliseconds: POSITION_TARGET_LOCAL_NED's
    time_boot_ms wraps, as PX4's does) and a home 1 m west of the antimeridian, the GPS noise
    crossing it (positions are differences the short way round, frames.geodetic_to_ned)."""
    report, s, err = _fly_standin(tmp_path, ["--t0-us", "1700000000000000", "--home", "0.5,179.99999,10"], "epoch")
    modes = [new for _, new, _ in s["mode_history"]]
    assert modes == ["ground", "takeoff", "mission", "hold"], (modes, err[-2000:])
    # the flight of the first test without these (0.1264 m on its seed) within a few percent
    assert report["zero_in_air"] == 0 and 0.12 <= report["rmse_position"] <= 0.133, report


@pytest.mark.parametrize("fault", ["nan_accel", "gyro_spike"])
def test_bad_imu_samples_are_answered_not_flown_and_the_flight_goes_on(tmp_path, fault):
    """A HIL_SENSOR whose accelerometer is NaN, or whose gyro reads 100 rad/s (beyond FS_GYRO_MAX,
    any gyro's range), in lockstep: each is answered (the simulator waits for it) with the last
    command, never reaches the estimator, and is counted; the hold goes on, no failsafe, no cut.
    (Before 2026-12-24 a NaN sample went unanswered: lockstep stalled into FS_STATE_T's failsafe,
    and a longer run of them into FS_LOST_T's motor cut at 0.9 m; a gyro at 100 rad/s reached the
    estimator and threw the vehicle 200 m off.)"""
    seconds = 0.1
    report, s, err = _fly_standin(tmp_path, ["--fault", fault, "--fault-at", "15", "--fault-for", str(seconds)], fault)
    modes = [new for _, new, _ in s["mode_history"]]
    assert modes == ["ground", "takeoff", "mission", "hold"], (modes, err[-2000:])
    samples = int(round(seconds * 250))
    reason = "non_finite" if fault == "nan_accel" else "imu_gyro_range"
    assert s["rejected_samples"][reason] == samples and s["refused_answered"] == samples, s["rejected_samples"]
    assert report["zero_in_air"] == 0 and report["scored_steps"] == 5000
    # 0.1264 m without the fault; measured 0.1273 m (NaN) and 0.1281 m (gyro), 0.1 s of each
    assert report["rmse_position"] <= 0.135, report


def test_a_simulator_whose_clock_goes_back_gets_answers_and_a_failsafe_not_a_cut(tmp_path):
    """At 15 s the simulator's clock starts again from zero (a restart), the vehicle in the air:
    its samples are answered but never flown again (said once: its clock no longer says how old
    the estimate is), the state-loss failsafe descends on them; the vehicle is not 'lost' while it
    streams, and no answer cuts the motors in the air.  (Before 2026-12-24: unanswered, "vehicle
    lost", motors to zero at 1.4 m.)"""
    report, s, err = _fly_standin(tmp_path, ["--fault", "clock_back", "--fault-at", "15"], "back")
    modes = [new for _, new, _ in s["mode_history"]]
    assert modes == ["ground", "takeoff", "mission", "failsafe"], (modes, err[-2000:])
    assert s["end"] == "link_closed" and report["zero_in_air"] == 0, (s["end"], report, s["events"])
    assert "the simulator's clock went back from 15.0" in err
    assert s["rejected_samples"]["clock_back"] > 7000  # every sample of the last 30 s


def test_a_gps_that_goes_away_in_flight_ends_in_the_failsafe_descent_not_a_dead_reckoned_flight(tmp_path):
    """HIL_GPS stops at 15 s, the vehicle holding at 2.5 m: after EKF2_NOAID_TOUT (5 s) of dead
    reckoning the estimate's position is not valid (PX4: local position lost), so there is no state
    to fly on: the failsafe descends (its thrust from the accelerometer) and disarms at rest on the
    ground, said with the reason.  Before 2026-12-24 the vehicle flew on on a drifting estimate."""
    report, s, err = _fly_standin(tmp_path, ["--fault", "no_gps", "--fault-at", "15", "--fault-for", "100"], "nogps")
    modes = [new for _, new, _ in s["mode_history"]]
    assert modes == ["ground", "takeoff", "mission", "failsafe", "disarmed"], (modes, err[-2000:])
    assert "fused no GPS for EKF2_NOAID_TOUT" in err and "at rest" in s["mode_history"][-1][2]
    assert s["end"] == "failsafe" and report["zero_in_air"] == 0
