"""How a flight ends (README "How a flight ends"): a mission that ends in the air holds at its
last point (--then hold, PX4's way) or lands (--then land); a --duration limit lands; the vehicle
is disarmed only once the land detector says landed.  No rotor command is zero while the
vehicle is in the air, on any of these paths.  Flown in process (the flight loop flightctl
flies, on sim_bridge's simulation) and, for the command line, over MAVLink lockstep."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from flightctl.missions import Truncated
from flightctl.param_decls import default_params
from flightctl.trajectory import Hover, PaperTrajectory, Step, load_qgc_plan, load_waypoint_csv
from sim_bridge.harness.runner import run_flight
from sim_bridge.param_decls import default_sim_params, sensor_preset_params

from ports import free_port

pytestmark = pytest.mark.closed_loop

ROOT = Path(__file__).resolve().parent.parent
RATE_HZ = 250.0
IN_AIR_M = 0.05  # true height above the ground beyond which the vehicle is flying

TAKEOFF_AND_HOLD_CSV = "t,x,y,z\n0,0,0,0\n8,0,0,2.5\n40,0,0,2.5\n"  # audit: flew to 10 m before
PLAN_WITHOUT_LAND = {
    "fileType": "Plan", "version": 1,
    "mission": {"plannedHomePosition": [47.397742, 8.545594, 488.0], "items": [
        {"type": "SimpleItem", "command": 22, "frame": 3, "params": [0, 0, 0, None, None, None, 2.0]},
        {"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, None, 47.397760, 8.545594, 2.0]},
    ]},
}


class InAir:
    """Step observer: the steps flown in the air with every rotor command zero (the declared
    default sensors are perfect: the measured height is the true one), the peak and last height."""

    def __init__(self):
        self.zero_in_air = []
        self.peak_z = self.last_z = 0.0

    def write_step(self, t, sample, out, controller, commands, latency_us, mode):
        z = self.last_z = sample.measurement.position[2]
        self.peak_z = max(self.peak_z, z)
        if z > IN_AIR_M and max(commands) <= 0.0:
            self.zero_in_air.append((t, str(mode), z))


def fly(mission, start, then, duration=None):
    watch = InAir()
    result = run_flight(default_params().as_dict(), default_sim_params().as_dict(), mission,
                        control_rate_hz=RATE_HZ, start=start, then=then, duration=duration, observers=[watch])
    return result, watch


def missions(tmp_path):
    csv = tmp_path / "takeoff_and_hold.csv"
    csv.write_text(TAKEOFF_AND_HOLD_CSV)
    plan = tmp_path / "no_land.plan"
    plan.write_text(json.dumps(PLAN_WITHOUT_LAND))
    return {"hover": (Hover((0.0, 0.0, 2.0), 6.0), "air"),
            "step": (Step((0.0, 0.0, 2.0), (1.0, 0.0, 2.0), 1.0, 6.0), "air"),
            "csv": (load_waypoint_csv(csv), "ground"),
            "plan": (load_qgc_plan(plan), "ground"),
            "duration 5": (Truncated(PaperTrajectory(), 5.0), "air")}


@pytest.mark.parametrize("kind", ["hover", "step", "csv", "plan", "duration 5"])
@pytest.mark.parametrize("then", ["hold", "land"])
def test_a_mission_ends_in_hold_or_landed_then_disarmed_never_with_zero_commands_in_the_air(tmp_path, kind, then):
    mission, start = missions(tmp_path)[kind]
    lands = then == "land" or kind == "duration 5"  # a --duration limit always lands
    # a hold never ends by itself: fly 5 s of it; a landing flies until the vehicle is disarmed
    result, watch = fly(mission, start, then, duration=None if lands else mission.duration + 17.0)
    modes = [new for _, new, _ in result.mode_history]
    assert watch.zero_in_air == [], watch.zero_in_air[:3]
    assert result.loop_summary["limit_problems"] == [] and result.saturation_fraction < 0.01
    if lands:
        assert modes[-2:] == ["land", "disarmed"] and result.mode_history[-1][2] == "landed"
        assert result.end == "completed" and watch.last_z <= IN_AIR_M
    else:
        assert modes[-1] == "hold" and "mission complete: holding at its last point" in result.mode_history[-1][2]
        assert watch.last_z > 1.0  # still up there, holding
        last = mission.sample(mission.duration).position
        assert abs(watch.last_z - last[2]) < 0.05


def test_the_takeoff_and_hold_csv_peaks_at_its_2_5_m(tmp_path):
    """The audit's CSV (take off to 2.5 m in 8 s, hold until 40 s) from the ground: the
    reference never leaves [0, 2.5] m and the vehicle peaks at 2.5 m (+5 cm at most)."""
    csv = tmp_path / "takeoff_and_hold.csv"
    csv.write_text(TAKEOFF_AND_HOLD_CSV)
    mission = load_waypoint_csv(csv)
    references = [mission.sample(k * 0.01).position[2] for k in range(4001)]
    assert min(references) >= 0.0 and max(references) == pytest.approx(2.5, abs=1e-9)
    result, watch = fly(mission, "ground", "land")
    assert 2.5 <= watch.peak_z <= 2.55, watch.peak_z
    assert [new for _, new, _ in result.mode_history] == ["ground", "takeoff", "mission", "land", "disarmed"]
    # deterministic (declared defaults); 0.0027 before adaptation waited for the liftoff in a mission that climbs
    # itself too: the vehicle hops a few cm above the slow first leg on ground effect, and is held there unlearned
    assert result.rmse_position == pytest.approx(0.009925, rel=0.02)


@pytest.mark.e2e
def test_the_command_line_lands_a_duration_flight_and_a_then_land_csv(tmp_path):
    """Over MAVLink lockstep: --duration 5 of the paper's flight and the takeoff-and-hold CSV
    with --then land both end landed and disarmed, exit status 0."""
    csv = tmp_path / "takeoff_and_hold.csv"
    csv.write_text(TAKEOFF_AND_HOLD_CSV)
    for args in (["--duration", "5"], ["--mission", str(csv), "--then", "land"]):
        out = tmp_path / "fc.json"
        proc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim",
                               "--lockstep", "--quiet", "--gcs", "0", *args, "--summary-json", str(out)],
                              cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        s = json.loads(out.read_text())
        assert [m[1] for m in s["mode_history"]][-2:] == ["land", "disarmed"] and s["end"] == "completed"


def test_a_mission_that_climbs_from_the_ground_adapts_nothing_to_the_ground_before_liftoff(tmp_path):
    """A CSV from 0 m flown from a ground start on the raw sensors (flightctl's own estimate):
    the mission climbs itself (no takeoff phase), its slow first leg starting on the ground, up from
    home.  Until the vehicle has climbed LIFTOFF_CLIMB_M nothing adapts, as in a takeoff, so the
    ground's reaction is never learned as a disturbance: no rotor saturates (before, the first
    1.7 s saturated 1.9 % of this seed's steps, and 6.1 % over MAVLink, where the flight ended
    out_of_limits)."""
    csv = tmp_path / "climb_from_zero.csv"
    csv.write_text("t,x,y,z\n0,0,0,0\n8,0,0,2.5\n20,1,0,2.5\n")
    sim = default_sim_params()
    sim.update(sensor_preset_params("raw"))
    sim.update({"SIM_SEED": 1})
    result = run_flight(default_params().as_dict(), sim.as_dict(), load_waypoint_csv(csv), control_rate_hz=RATE_HZ,
                        start="ground", then="land")
    assert result.end == "completed" and result.loop_summary["state_source"] == "ekf"
    assert [new for _, new, _ in result.mode_history] == ["ground", "takeoff", "mission", "land", "disarmed"]
    assert result.saturation_fraction == 0.0
    assert result.rmse_position == pytest.approx(0.0612, rel=0.02)  # deterministic (seed 1)


def test_a_mission_flies_up_from_home_where_the_estimators_origin_is_not_the_ground():
    """On today's Gazebo sensors (raw-gz) the estimate of a vehicle resting on the ground reads
    0.14 m by the time it arms: the local origin is EKF2's, set at the first good GPS fix with
    the height the filter had reached (initReference).  The mission's heights are up from home,
    the height where it armed (PX4's home), so a mission that ends at 0 m ends on that ground.
    Before, it ended 0.14 m below it: the vehicle touched down 0.7 s early and the rotors
    saturated on 1.2 % of the steps of this seed's flight (at 0.06 % now)."""
    sim = default_sim_params()
    sim.update(sensor_preset_params("raw-gz"))
    sim.update({"SIM_SEED": 1})
    steps = []
    class Last:
        def write_step(self, t, sample, out, controller, commands, latency_us, mode):
            if str(mode) == "mission":
                steps.append(out.reference.position[2])
    result = run_flight(default_params().as_dict(), sim.as_dict(), PaperTrajectory(), control_rate_hz=RATE_HZ,
                        start="ground", then="land", observers=[Last()])
    home_z = result.loop_summary["home_z_m"]
    assert result.end == "completed" and result.loop_summary["state_source"] == "ekf"
    assert home_z == pytest.approx(0.140, abs=0.01)  # the ground, as the estimate has it at arming
    assert steps[-1] == pytest.approx(home_z, abs=0.01)  # the paper's 0 m end, up from home
    assert result.saturation_fraction < 0.002
    assert result.rmse_position == pytest.approx(0.01918, rel=0.02)  # deterministic (seed 1)
    # and the estimate this flies on meets the estimator issue's bounds by far on these sensors
    # (README "The estimator"; pinned as measured 2026-12-24 with the climb vertical, the mission
    # placed about the home: 0.0191 m, 0.0155 m, 0.160 deg, 0.172 deg; the climb 1.41 m north as
    # well gave 0.0197 m, 0.0172 m, 0.046 deg, 0.160 deg: its horizontal acceleration told the tilt
    # from the accelerometer's bias estimate sooner)
    e = result.loop_summary["estimation_error"]
    assert e["horizontal_p95_m"] == pytest.approx(0.0191, rel=0.05)
    assert e["vertical_p95_m"] == pytest.approx(0.0155, rel=0.05)
    assert e["tilt_p95_deg"] == pytest.approx(0.160, rel=0.05)
    assert e["heading_p95_deg"] == pytest.approx(0.172, rel=0.05)


def test_the_climb_to_a_high_first_point_gets_the_time_the_envelope_needs():
    """A ground start climbs to the mission's first point in TAKEOFF_TIME_S (8 s), or longer when
    that climb would break the MPC_ limits every leg of a mission is held to (100 m: not 12 m/s)."""
    from flightctl.missions import TAKEOFF_TIME_S, takeoff_time
    from flightctl.trajectory import SIGMA_PEAKS, Envelope
    envelope = Envelope.from_params(default_params().as_dict())
    ground = (0.0, 0.0, 0.0)
    assert takeoff_time(PaperTrajectory(), ground, envelope) == TAKEOFF_TIME_S  # its 8 m fit in 8 s
    high = Hover((0.0, 0.0, 100.0), 10.0)
    climb_s = takeoff_time(high, ground, envelope)
    assert climb_s == pytest.approx(SIGMA_PEAKS[1] * 100.0 / envelope.z_vel_max_up)  # at MPC_Z_VEL_MAX_UP, peak
    assert takeoff_time(high, ground) == TAKEOFF_TIME_S  # without an envelope: the fixed time


def test_an_airborne_start_on_the_truth_flies_the_mission_from_where_the_vehicle_is(tmp_path):
    """A simulator flightctl did not start: the truth's local origin is its first sample (PX4's
    too), so an airborne start reads (0, 0, 0) eight metres up; the mission is moved to begin
    there, and the flight tracks it as on ODOMETRY (HIL_STATE_QUATERNION's 1e-7 deg, about 1 cm, is
    the floor), not 8 m off (before: 8.1 m, exit 6)."""
    port, out = free_port(), tmp_path / "fc.json"
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "--udp", str(port), "--lockstep", "--quiet",
                            "--timeout", "2"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--est", "truth", "--udp", str(port), "--lockstep",
                               "--quiet", "--gcs", "0", "--duration", "10", "--summary-json", str(out)],
                              cwd=ROOT, capture_output=True, text=True, timeout=300)
    finally:
        sim.kill()
        sim.wait()
    assert proc.returncode == 0, proc.stderr
    s = json.loads(out.read_text())
    assert [m[1] for m in s["mode_history"]] == ["mission", "land", "disarmed"] and s["end"] == "completed"
    assert s["rmse_position"] == pytest.approx(0.00436, rel=0.05)  # measured 0.004360 (lockstep: deterministic)
    assert s["max_position_error"] < 0.02
    assert any("flown from where the vehicle is, moved by (-1.41, -0.00, -8.00) m" in e["text"] for e in s["events"])


def test_on_the_truth_of_its_bundled_simulator_flightctl_knows_the_ground(tmp_path):
    """flightctl --with-sim --est truth: the truth's origin is the home flightctl's sim_bridge flies
    about, so heights are above its ground. A hover that starts in the air at rest is an airborne
    start (before: read as (0, 0, 0) at rest, taken for the ground, armed at idle: the vehicle fell
    1 m and hit the ground at 4.4 m/s); it touches down only in its landing, after the 10 s."""
    out = tmp_path / "fc.json"
    proc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--est", "truth", "--udp", str(free_port()), "--with-sim",
                           "--lockstep", "--gcs", "0", "--mission", "hover", "--duration", "10", "--summary-json",
                           str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    s = json.loads(out.read_text())
    assert [m[1] for m in s["mode_history"]] == ["mission", "land", "disarmed"] and s["end"] == "completed"
    assert s["rmse_position"] == pytest.approx(0.00279, rel=0.05)  # measured 0.002795
    touchdown = float(proc.stdout.split("touchdown", 1)[1].split("t =", 1)[1].split("s", 1)[0])
    assert touchdown > 10.0  # in the landing, not at the start
    assert not any("moved by" in e["text"] for e in s["events"])


def test_a_csv_that_lands_on_raw_sensors_completes_its_landing_not_a_saturation_failure(tmp_path):
    """The CSV's last point is on the ground; the estimate reads the ground about 0.1 m above home
    (raw sensors, EKF2's defaults: the vertical drift of README "The estimator"), so the vehicle
    touches down before its reference and the controller winds the rotors down to zero against
    the ground.  Its landing phase tells the land detector that the plan descends (as a PX4
    NAV_LAND does), and from ground contact on a rotor at zero is no saturation: the flight
    completes (exit 0; before, 6.0 % "saturated" steps failed it on FLT_SAT_MAX, exit 6)."""
    csv = tmp_path / "land.csv"
    csv.write_text("t,x,y,z\n0,0,0,0\n8,0,0,2.5\n20,1,0,2.5\n30,1,0,0\n")
    out = tmp_path / "fc.json"
    proc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--udp", str(free_port()), "--with-sim", "--lockstep",
                           "--quiet", "--gcs", "0", "--mission", str(csv), "--summary-json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    s = json.loads(out.read_text())
    assert [m[1] for m in s["mode_history"]][-2:] == ["land", "disarmed"] and s["end"] == "completed"
    assert s["saturation_fraction"] == pytest.approx(0.00693, rel=0.05)  # measured 0.6934 % (lockstep: deterministic)
    assert s["rmse_position"] == pytest.approx(0.07329, rel=0.02)
    # sim_bridge counts in the air too, by its own ground contact: the rotors at zero after the true
    # touchdown are none of its saturation (before: 13.8 % of all its commanded steps)
    sim_saturation = float(proc.stdout.split("saturation fraction", 1)[1].split()[0])
    assert sim_saturation < 1e-3


@pytest.mark.e2e
def test_a_duration_limit_inside_the_takeoff_lands_there(tmp_path):
    """--duration 3 from a ground start (the climb to the paper's first point takes 8 s): the limit
    counts the takeoff too, so the climb turns into a landing at 3 s (before 2026-12-24 the vehicle
    climbed the whole 8 s to 7.9 m first)."""
    out, truth = tmp_path / "fc.json", tmp_path / "truth.csv"
    proc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--udp", str(free_port()), "--with-sim", "--lockstep",
                           "--quiet", "--gcs", "0", "--duration", "3", "--summary-json", str(out),
                           "--", "--truth-log", str(truth)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    s = json.loads(out.read_text())
    assert [m[1] for m in s["mode_history"]] == ["ground", "takeoff", "land", "disarmed"] and s["end"] == "completed"
    import csv as _csv
    peak = max(-float(row["z"]) for row in _csv.DictReader(truth.open()))
    assert peak < 2.5, peak  # measured 2.08 m: 3 s into the 8 s climb, then the landing's ramp
