"""The README's first command on its own estimate, over MAVLink (issue 16): the bundled sim_bridge
on raw sensors with the vehicle on the ground, flightctl aligns, arms, takes off, holds and lands
on its EKF; GPS_GLOBAL_ORIGIN tells sim_bridge the frame of flightctl's targets, so both sides
score the same flight; the figures are deterministic (lockstep, seeded sensors)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from ports import free_port

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parent.parent


def test_the_default_flight_on_the_estimator_aligns_flies_lands_and_both_sides_agree(tmp_path):
    fc_json, sim_json = tmp_path / "fc.json", tmp_path / "sim.json"
    r = subprocess.run([sys.executable, "-m", "flightctl.cli", "--udp", str(free_port()), "--with-sim", "--lockstep",
                        "--mission", "hover", "--duration", "10", "--gcs", "0", "--quiet",
                        "--summary-json", str(fc_json), "--", "--summary-json", str(sim_json)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    fc, sim = json.loads(fc_json.read_text()), json.loads(sim_json.read_text())
    assert fc["state_source"] == "ekf" and fc["estimator"]["aligned"] and fc["estimator"]["healthy"]
    assert [new for _, new, _ in fc["mode_history"]] == ["ground", "takeoff", "mission", "land", "disarmed"]
    assert fc["end"] == "completed"
    # the targets are about flightctl's origin (its first good fix): sim_bridge was told, and its
    # truth score is flightctl's (float32 targets against float64: within 0.5 %)
    assert sim["target_origin_nwu_m"] is not None
    assert sim["rmse_position"] == pytest.approx(fc["rmse_position"], rel=0.005)
    e = fc["estimation_error"]
    print(f"\nestimated hover: true RMSE {fc['rmse_position']:.5f} m, p95 {e['horizontal_p95_m']:.4f} m h, "
          f"{e['vertical_p95_m']:.4f} m v, {e['tilt_p95_deg']:.3f} deg tilt, {e['heading_p95_deg']:.3f} deg heading, "
          f"saturated {fc['saturation_fraction']:.4f}")
    assert fc["rmse_position"] == pytest.approx(PINNED["rmse"], rel=0.03)
    assert e["horizontal_p95_m"] == pytest.approx(PINNED["h"], rel=0.05)
    assert e["vertical_p95_m"] == pytest.approx(PINNED["v"], rel=0.05)
    assert e["tilt_p95_deg"] == pytest.approx(PINNED["tilt"], rel=0.05)
    assert fc["saturation_fraction"] <= 0.01


PINNED = {"rmse": 0.08293, "h": 0.0506, "v": 0.1018, "tilt": 0.825}  # measured 2026-12-18, defaults, seed 0


def test_an_airborne_simulator_is_said_to_be_not_at_rest_and_flightctl_stays_disarmed(tmp_path):
    """sim_bridge's default (the paper's vehicle in the air) against flightctl's default estimator:
    the estimator cannot align, flightctl says so once and never arms (the vehicle falls, as with
    PX4); it is stopped by PID once it said so."""
    import signal
    import time
    port = free_port()
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "--udp", str(port), "--lockstep", "--quiet",
                            "--sensors", "raw", "--timeout", "30"], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    fc = subprocess.Popen([sys.executable, "-m", "flightctl.cli", "--udp", str(port), "--lockstep", "--gcs", "0"],
                          cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = fc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if "not at rest" in line:
                break
    finally:
        fc.send_signal(signal.SIGINT)
        try:
            fc.wait(20)
        finally:
            if fc.poll() is None:
                fc.kill()
            sim.kill()
            sim.wait(10)
    text = "".join(lines)
    assert "not at rest" in text and "--start ground" in text, text[-2000:]
    assert "-> ground" not in text and "armed on the ground" not in text, text[-2000:]  # never armed


def test_a_waypoint_mission_away_from_home_is_flown_where_it_is_on_the_estimate(tmp_path):
    """A CSV whose first point is 20 m north of the simulator's home: sim_bridge starts the vehicle
    on the ground below it, and the estimator's origin is its first GPS fix there, not the home.
    The mission's coordinates are about the home (as on --est truth and odometry): flightctl moves
    it by the home's place in the estimator's frame before arming, so the vehicle climbs where it
    stands and ends at x = 20 m (before 2026-12-24 it flew 20 m north first and ended at 40 m)."""
    mission, truth = tmp_path / "off20.csv", tmp_path / "truth.csv"
    mission.write_text("t,x,y,z\n0,20,0,3\n10,20,0,3\n")
    r = subprocess.run([sys.executable, "-m", "flightctl.cli", "--udp", str(free_port()), "--with-sim", "--lockstep",
                        "--mission", str(mission), "--then", "land", "--gcs", "0", "--quiet",
                        "--", "--truth-log", str(truth)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    import csv
    rows = list(csv.DictReader(truth.open()))
    xs = [float(row["x"]) for row in rows]
    print(f"\nmission 20 m from home: x from {min(xs):.3f} to {max(xs):.3f} m, ends at {xs[-1]:.3f} m")
    assert max(abs(x - 20.0) for x in xs) < 0.1 and abs(xs[-1] - 20.0) < 0.05


def test_a_plan_far_from_the_vehicle_is_refused_against_a_simulator_we_did_not_start(tmp_path):
    """Against a simulator flightctl did not start, a .plan is placed by its plannedHomePosition
    (a CSV by the first fix): one made for a home 4,000 km away has its first point beyond
    MIS_DIST_1WP (PX4's 900 m), so it is refused at once, before arming (exit 5), not flown there
    (before 2026-12-24 it was flown about wherever the vehicle stood)."""
    import json as _json
    import signal
    import time
    plan = tmp_path / "far.plan"
    items = [{"type": "SimpleItem", "command": 22, "frame": 3, "params": [0, 0, 0, 0, None, None, 3]},
             {"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, 0, 10.00005, 10.0, 3]}]
    plan.write_text(_json.dumps({"fileType": "Plan", "mission": {"plannedHomePosition": [10.0, 10.0, 0.0], "items": items}}))
    port = free_port()
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "--udp", str(port), "--lockstep", "--quiet",
                            "--vehicle", "iris", "--sensors", "raw", "--duration", "0"], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    try:
        summary = tmp_path / "fc.json"
        r = subprocess.run([sys.executable, "-m", "flightctl.cli", "--udp", str(port), "--lockstep", "--gcs", "0",
                            "--quiet", "--params", str(ROOT / "params" / "iris.params"), "--mission", str(plan),
                            "--summary-json", str(summary)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    finally:
        sim.send_signal(signal.SIGTERM)
        sim.wait(10)
    s = json.loads(summary.read_text())
    assert r.returncode == 5 and s["end"] == "arming_refused", r.stderr[-2000:]
    assert "beyond MIS_DIST_1WP 900 m" in s["end_message"] and "10.000000, 10.000000" in s["end_message"]
    assert [new for _, new, _ in s["mode_history"]] == []  # never armed
