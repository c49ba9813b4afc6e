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
