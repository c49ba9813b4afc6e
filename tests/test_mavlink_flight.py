"""End to end over MAVLink: flightctl flies sim_bridge (both real processes on free loopback ports).

Each test starts ``flightctl --with-sim`` (which starts and stops sim_bridge itself) and kills the
whole process group if anything is left running.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from flightctl.missions import Truncated
from flightctl.param_decls import default_params
from flightctl.trajectory import PaperTrajectory
from sim_bridge.param_decls import default_sim_params
from sim_bridge.harness.runner import run_flight
from ports import free_port

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "params" / "paper.params"
SIM_PAPER = ROOT / "params" / "sim_paper.params"




def run_flightctl(args, timeout=120.0):
    proc = subprocess.Popen([sys.executable, "-m", "flightctl.cli", "--est", "odometry", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, out, err


@pytest.fixture(scope="module")
def lockstep_flight(tmp_path_factory):
    """The paper's first 4 s in lockstep at 250 Hz, then its landing and disarm (--duration 4),
    with logs, shared by several tests."""
    tmp = tmp_path_factory.mktemp("lockstep")
    summary = tmp / "fc.json"
    sim_summary = tmp / "sim.json"
    code, out, err = run_flightctl(["--udp", str(free_port()), "--with-sim", "--lockstep", "--duration", "4",
                                    "--params", str(PAPER), "--sim-params", str(SIM_PAPER),
                                    "--gcs", "0", "--quiet", "--log", str(tmp / "log"),
                                    "--summary-json", str(summary), "--", "--summary-json", str(sim_summary)])
    assert code == 0, err
    return json.loads(summary.read_text()), json.loads(sim_summary.read_text()), tmp / "log", out


def test_lockstep_flight_matches_the_in_process_runner(lockstep_flight):
    fc, sim, _, out = lockstep_flight
    ctrl, sim_params = default_params(), default_sim_params()
    ctrl.load(PAPER)
    sim_params.load(SIM_PAPER)
    reference = run_flight(ctrl.as_dict(), sim_params.as_dict(), Truncated(PaperTrajectory(), 4.0), control_rate_hz=250)
    assert fc["mode_history"] == reference.mode_history == [
        ["disarmed", "mission", "airborne start: armed in flight by design"],
        ["mission", "land", "mission complete (duration limit): landing"], ["land", "disarmed", "landed"]]
    assert fc["scored_steps"] == reference.steps == 1000  # the mission's; the landing is not scored
    assert fc["steps"] == reference.loop_summary["steps"] and fc["end"] == reference.end == "completed"
    assert fc["state_source"] == "odometry"
    assert fc["rmse_position"] == reference.loop_summary["rmse_position"]  # the same flight, bit for bit
    assert sim["rmse_position"] == pytest.approx(reference.rmse_position, rel=1e-6)
    assert fc["loop"]["missed_deadlines"] is None  # lockstep
    assert all(v == 0 for v in fc["dropped_packets"].values())
    assert "position RMSE" in out


def test_lockstep_is_one_command_per_sample(lockstep_flight):
    fc, sim, _, _ = lockstep_flight
    assert sim["commands"]["received"] == sim["commanded_steps"] == fc["steps"]
    assert sim["commands"]["stale"] == 0 and sim["commands"].get("duplicate", 0) == 0
    assert fc["stale_samples"] == 0 and fc["loop"]["skipped_samples"] == 0


def test_log_is_readable(lockstep_flight):
    from pymavlink import mavutil
    fc, _, log, _ = lockstep_flight
    tlog = mavutil.mavlink_connection(str(log / "vehicle.tlog"))
    counts = {}
    while (msg := tlog.recv_match()) is not None:
        counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    assert counts["HIL_ACTUATOR_CONTROLS"] == fc["steps"]
    assert counts["ODOMETRY"] >= fc["steps"]
    rows = (log / "controller.csv").read_text().splitlines()
    assert len(rows) == fc["steps"] + 1  # header + one row per control step


def test_tcp_and_x_frame_fly_too(tmp_path):
    summary = tmp_path / "fc.json"
    code, _, err = run_flightctl(["--tcp", f"127.0.0.1:{free_port(socket.SOCK_STREAM)}", "--with-sim", "--lockstep",
                                  "--frame", "x", "--duration", "3", "--gcs", "0", "--quiet",
                                  "--params", str(PAPER), "--sim-params", str(SIM_PAPER),
                                  "--summary-json", str(summary)])
    assert code == 0, err
    fc = json.loads(summary.read_text())
    assert fc["scored_steps"] == 750 and fc["end"] == "completed"
    assert fc["rmse_position"] < 0.08 and fc["saturation_fraction"] < 0.01


def test_ground_start_arms_and_takes_off(tmp_path):
    summary = tmp_path / "fc.json"
    code, _, err = run_flightctl(["--udp", str(free_port()), "--with-sim", "--lockstep", "--mission", "hover",
                                  "--duration", "6", "--gcs", "0", "--summary-json", str(summary),
                                  "--", "--start", "ground"])
    assert code == 0, err
    assert "taking off" in err
    fc = json.loads(summary.read_text())
    assert fc["rmse_position"] < 0.5  # following the takeoff climb to 1 m


def test_bad_parameter_file_fails_before_flying(tmp_path):
    bad = tmp_path / "bad.params"
    bad.write_text("1\t1\tNDO_K1_Z\tnan\t9\n1\t1\tNO_SUCH_PARAM\t1\t9\n")
    code, _, err = run_flightctl(["--udp", str(free_port()), "--params", str(bad), "--gcs", "0"], timeout=20)
    assert code == 2
    assert f"{bad}:1:" in err and f"{bad}:2:" in err
