"""Reference trajectories: the paper's mission (eq 34-35), straight rest-to-rest waypoint legs, the
vehicle's envelope, file loaders."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flightctl.control.types import Reference
from flightctl.param_decls import default_params
from flightctl.trajectory import (SIGMA_PEAKS, TRAJECTORIES, EARTH_RADIUS_M, Envelope, Hover, PaperTrajectory, Step,
                                  Waypoints, check_envelope, leg_time, load_qgc_plan, load_waypoint_csv,
                                  make_trajectory)

pytestmark = pytest.mark.unit

DERIVATIVE_CHAIN = ("position", "velocity", "acceleration", "jerk", "snap")


def assert_derivatives_match_finite_differences(trajectory, times, h=1e-4, rtol=1e-6, atol=1e-6):
    """Each analytic derivative equals the central difference of the quantity below it."""
    for t in times:
        before, at, after = trajectory.sample(t - h), trajectory.sample(t), trajectory.sample(t + h)
        for lower, upper in zip(DERIVATIVE_CHAIN, DERIVATIVE_CHAIN[1:]):
            numeric = (np.array(getattr(after, lower)) - np.array(getattr(before, lower))) / (2 * h)
            np.testing.assert_allclose(getattr(at, upper), numeric, rtol=rtol, atol=atol,
                                       err_msg=f"{upper} vs d/dt {lower} at t = {t}")
        # yaw is returned wrapped: difference it on the circle
        yaw_rate = math.remainder(after.yaw - before.yaw, math.tau) / (2 * h)
        assert at.yaw_rate == pytest.approx(yaw_rate, rel=rtol, abs=atol)
        yaw_acceleration = (after.yaw_rate - before.yaw_rate) / (2 * h)
        assert at.yaw_acceleration == pytest.approx(yaw_acceleration, rel=rtol, abs=atol)


# --- the paper's mission ----------------------------------------------------------------------

def test_paper_trajectory_hand_worked_values():
    paper = PaperTrajectory()
    start = paper.initial()
    assert start == paper.sample(0.0)
    assert start.position == pytest.approx((math.sqrt(2.0), 0.0, 8.0), abs=1e-12)
    w = math.pi / 5.0
    assert start.velocity == pytest.approx((w * math.sqrt(2.0) / 2.0, -w, 0.0), abs=1e-12)
    # t = 2.5: phases 3 pi/4 and 3 pi/2; t = 5: 5 pi/4 and 2 pi
    assert paper.sample(2.5).position[:2] == pytest.approx((math.sqrt(2.0), -1.0), abs=1e-12)
    assert paper.sample(5.0).position[:2] == pytest.approx((0.0, 0.0), abs=1e-12)
    assert paper.sample(2.5).acceleration[:2] == pytest.approx((-w * w * math.sqrt(2.0) / 2.0, w * w))
    # height: 8 m until 10 s, then 0.2 m/s down, touchdown at the 50 s end
    assert paper.duration == 50.0
    for t in (0.0, 5.0, 10.0):
        assert paper.sample(t).position[2] == 8.0 and paper.sample(t).velocity[2] == 0.0
    assert paper.sample(10.25).position[2] == pytest.approx(7.95)
    assert paper.sample(30.0).position[2] == pytest.approx(4.0)
    assert paper.sample(30.0).velocity[2] == pytest.approx(-0.2)
    assert paper.sample(50.0).position[2] == pytest.approx(0.0, abs=1e-12)
    assert paper.sample(60.0).position[2] == 0.0 and paper.sample(60.0).velocity[2] == 0.0
    assert all(paper.sample(t).yaw == 0.0 for t in (0.0, 17.0))


def test_paper_trajectory_derivatives_are_consistent():
    paper = PaperTrajectory()
    assert_derivatives_match_finite_differences(paper, (0.3, 3.7, 9.1, 12.1, 27.4, 44.9))
    assert abs(paper.sample(0.3).snap[0]) > 0.1  # not trivially zero (amplitude (pi/5)^4)


def test_paper_trajectory_rejects_bad_options():
    with pytest.raises(ValueError):
        PaperTrajectory(descent_rate=-0.2)
    with pytest.raises(ValueError):
        PaperTrajectory(z0=float("nan"))


def test_hover_and_step():
    hover = Hover(position=(1.0, 2.0, 3.0), duration=4.0, yaw=0.5)
    assert hover.duration == 4.0 and hover.sample(2.0).position == (1.0, 2.0, 3.0)
    assert hover.sample(2.0).yaw == 0.5 and hover.sample(2.0).velocity == (0.0, 0.0, 0.0)
    step = Step(start=(0, 0, 1), end=(2, 0, 1), step_time=1.5, duration=5.0)
    assert step.initial().position == (0.0, 0.0, 1.0)
    assert step.sample(1.49).position == (0.0, 0.0, 1.0)
    assert step.sample(1.5).position == (2.0, 0.0, 1.0)
    assert step.sample(1.5).acceleration == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        Hover(position=(0.0, 1.0))


# --- waypoints: straight rest-to-rest legs ----------------------------------------------------

TIMES = (0.0, 2.0, 5.0, 6.0, 9.0)
POSITIONS = ((0.0, 0.0, 0.0), (1.0, 2.0, 3.0), (4.0, 0.0, 1.0), (4.0, 4.0, 4.0), (0.0, 1.0, 2.0))
YAWS = (0.0, 1.0, -0.5, 0.3, 0.0)


@pytest.fixture(scope="module")
def path():
    return Waypoints(TIMES, POSITIONS, YAWS)


def test_waypoints_pass_through_each_waypoint_at_its_time_at_rest(path):
    assert path.duration == TIMES[-1]
    for t, position, yaw in zip(TIMES, POSITIONS, YAWS):
        r = path.sample(t)
        assert r.position == pytest.approx(position, abs=1e-9)
        assert r.yaw == pytest.approx(yaw, abs=1e-9)
        for name in ("velocity", "acceleration", "jerk"):  # stops at every waypoint
            assert getattr(r, name) == pytest.approx((0, 0, 0), abs=1e-9), (t, name)
    assert path.sample(-1.0) == Reference(POSITIONS[0], (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert path.sample(100.0).position == POSITIONS[-1]
    assert path.sample(100.0).snap == (0.0, 0.0, 0.0)


def test_waypoints_are_continuous_to_the_jerk_and_the_snap_steps(path):
    eps = 1e-9
    for t in TIMES[1:-1]:
        left, right = path.sample(t - eps), path.sample(t + eps)
        for name in ("position", "velocity", "acceleration", "jerk"):
            assert getattr(left, name) == pytest.approx(getattr(right, name), abs=1e-4), (t, name)
    # the snap steps at a waypoint (840 dp / T^4 of the leg out, against -840 dp / T^4 in): the
    # price of stopping there
    t = TIMES[1]
    leg_out = np.subtract(POSITIONS[2], POSITIONS[1]) * 840.0 / (TIMES[2] - TIMES[1]) ** 4
    leg_in = np.subtract(POSITIONS[1], POSITIONS[0]) * -840.0 / (TIMES[1] - TIMES[0]) ** 4  # sigma""(1) = -840
    assert path.sample(t + eps).snap == pytest.approx(tuple(leg_out), rel=1e-6)
    assert path.sample(t - eps).snap == pytest.approx(tuple(leg_in), rel=1e-6)


def test_the_reference_never_leaves_the_box_of_two_consecutive_waypoints():
    """Randomly timed, randomly placed waypoints (the minimum-snap path through such a mission
    swung 4 times beyond its waypoints): every sample stays on the straight segment."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(3, 8))
        times = np.cumsum(rng.uniform(0.3, 12.0, n))
        points = rng.uniform(-5.0, 5.0, (n, 3))
        path = Waypoints(times, points)
        for i in range(n - 1):
            lo, hi = np.minimum(points[i], points[i + 1]), np.maximum(points[i], points[i + 1])
            for t in np.linspace(times[i], times[i + 1], 97):
                p = np.array(path.sample(t).position)
                assert np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9), (i, t)


def test_a_repeated_waypoint_is_a_hold():
    path = Waypoints((0.0, 8.0, 40.0), ((0, 0, 0), (0, 0, 2.5), (0, 0, 2.5)))
    for t in np.linspace(8.0, 40.0, 33):
        r = path.sample(t)
        assert r.position == pytest.approx((0, 0, 2.5), abs=1e-12) and r.velocity == (0.0, 0.0, 0.0)
    assert max(path.sample(t).position[2] for t in np.linspace(0, 40, 4001)) == pytest.approx(2.5, abs=1e-12)


def test_leg_peaks_are_the_smooth_steps_and_bound_the_samples(path):
    for i in range(len(TIMES) - 1):
        v_xy, v_up, v_dn, a_xy, a_z, jerk = path.leg_peaks(i)
        ts = np.linspace(TIMES[i], TIMES[i + 1], 4001)
        refs = [path.sample(t) for t in ts]
        assert max(math.hypot(r.velocity[0], r.velocity[1]) for r in refs) == pytest.approx(v_xy, rel=1e-6)
        assert max(max(r.velocity[2], 0.0) for r in refs) == pytest.approx(v_up, rel=1e-6, abs=1e-12)
        assert max(max(-r.velocity[2], 0.0) for r in refs) == pytest.approx(v_dn, rel=1e-6, abs=1e-12)
        assert max(math.hypot(r.acceleration[0], r.acceleration[1]) for r in refs) == pytest.approx(a_xy, rel=1e-4)
        assert max(math.dist(r.jerk, (0, 0, 0)) for r in refs) == pytest.approx(jerk, rel=1e-4)
    assert SIGMA_PEAKS[1] == 35 / 16


def test_waypoints_derivatives_match_finite_differences(path):
    assert_derivatives_match_finite_differences(path, (0.4, 1.3, 3.1, 4.6, 5.5, 7.2, 8.8),
                                                h=1e-5, rtol=1e-6, atol=1e-4)


def test_single_segment_is_the_rest_to_rest_septic():
    """One leg from rest to rest: p(s) = 35 s^4 - 84 s^5 + 70 s^6 - 20 s^7, s = t / T (the
    minimum-snap path of one leg: the takeoff climb is unchanged by stopping at waypoints)."""
    leg = Waypoints((0.0, 4.0), ((0.0, 0.0, 0.0), (2.0, -1.0, 3.0)))
    for s in (0.1, 0.25, 0.5, 0.8):
        fraction = 35 * s**4 - 84 * s**5 + 70 * s**6 - 20 * s**7
        assert leg.sample(4.0 * s).position == pytest.approx((2 * fraction, -fraction, 3 * fraction))


def test_yaw_takes_the_short_way_and_stays_wrapped():
    turn = Waypoints((0.0, 2.0), ((0, 0, 1), (0, 0, 1)), yaws=(3.0, -3.0))
    middle = turn.sample(1.0)  # through pi, not through 0
    assert abs(middle.yaw) == pytest.approx(math.pi, abs=1e-9)
    assert middle.yaw_rate > 0.0
    assert all(-math.pi <= turn.sample(t).yaw <= math.pi for t in np.linspace(0, 2, 41))


# --- the vehicle's envelope ---------------------------------------------------------------------

def test_the_envelope_refuses_what_the_vehicle_cannot_fly_naming_the_leg(tmp_path):
    ok = tmp_path / "ok.csv"
    ok.write_text("t,x,y,z\n0,0,0,0\n8,0,0,2.5\n40,0,0,2.5\n")
    check_envelope(load_waypoint_csv(ok), Envelope())
    check_envelope(PaperTrajectory(), Envelope())  # the paper's mission fits, sampled
    far = tmp_path / "far.csv"
    far.write_text("t,x,y,z\n0,0,0,1\n5,50000,0,1\n")  # 50 km: within the 100 km a mission may reach
    with pytest.raises(ValueError, match=r"far.csv:2 to .*far.csv:3: peak horizontal speed 2.19e\+04 exceeds MPC_XY_VEL_MAX"):
        check_envelope(load_waypoint_csv(far), Envelope())
    under = tmp_path / "under.csv"
    under.write_text("t,x,y,z\n0,0,0,1\n5,0,0,-3\n")
    with pytest.raises(ValueError, match=r"under.csv:3: z = -3 m is below home"):
        check_envelope(load_waypoint_csv(under), Envelope())
    fast = tmp_path / "fast.csv"
    fast.write_text("t,x,y,z\n0,0,0,1\n1,2,0,1\n")  # 2 m in 1 s: 4.4 m/s, but 15 m/s^2
    with pytest.raises(ValueError, match="horizontal acceleration 15 exceeds MPC_ACC_HOR"):
        check_envelope(load_waypoint_csv(fast), Envelope())
    with pytest.raises(ValueError, match=r"at t = 0.00 s: z = -1 m is below home"):
        check_envelope(Hover((0, 0, -1.0), 1.0), Envelope())
    turn = tmp_path / "turn.csv"
    turn.write_text("t,x,y,z,yaw\n0,0,0,1,0\n2,0,0,1,3\n")  # 3 rad in 2 s: 188 deg/s at the leg's peak
    with pytest.raises(ValueError, match=r"turn.csv:3: peak yaw rate 188 deg/s exceeds MPC_YAWRAUTO_MAX 45"):
        check_envelope(load_waypoint_csv(turn), Envelope())
    turn.write_text("t,x,y,z,yaw\n0,0,0,1,0\n8,0,0,1,3\n")  # 47 deg/s: still too fast; 9 s is 41.8
    with pytest.raises(ValueError, match="peak yaw rate 47"):
        check_envelope(load_waypoint_csv(turn), Envelope())
    turn.write_text("t,x,y,z,yaw\n0,0,0,1,0\n9,0,0,1,3\n")
    check_envelope(load_waypoint_csv(turn), Envelope())
    params = default_params().as_dict()
    assert Envelope.from_params(params).acc_hor_max == 3.0  # MPC_ACC_HOR, below g tan(0.6) = 6.7
    assert Envelope.from_params(params).yaw_rate_max == pytest.approx(math.radians(45.0))  # MPC_YAWRAUTO_MAX, PX4's
    assert Envelope.from_params({**params, "GDN_TILT_MAX": 0.1}).acc_hor_max == pytest.approx(9.81 * math.tan(0.1), rel=1e-3)


@pytest.mark.parametrize("times, positions, yaws, message", [
    ((0.0,), ((0, 0, 0),), None, "at least 2"),
    ((0.0, 1.0), ((0, 0, 0),), None, "one position per time"),
    ((0.0, 1.0, 1.0), ((0, 0, 0),) * 3, None, "strictly increasing"),
    ((0.0, 2.0, 1.0), ((0, 0, 0),) * 3, None, "strictly increasing"),
    ((0.0, 1.0), ((0, 0, 0), (0, float("inf"), 0)), None, "finite"),
    ((0.0, float("nan")), ((0, 0, 0),) * 2, None, "finite"),
    ((0.0, 1.0), ((0, 0), (0, 0)), None, "3 components"),
    ((0.0, 1.0), ((0, 0, 0),) * 2, (0.0,), "one yaw per time"),
])
def test_waypoints_reject_bad_input(times, positions, yaws, message):
    with pytest.raises(ValueError, match=message):
        Waypoints(times, positions, yaws)


# --- loaders ----------------------------------------------------------------------------------

def test_csv_loader_reads_waypoints_and_yaw(tmp_path):
    file = tmp_path / "square.csv"
    file.write_text("# a square at 2 m\nt, x, y, z, yaw\n0,0,0,2,0\n3,2,0,2,0.5\n\n6,2,2,2,1.0\n")
    path = load_waypoint_csv(file)
    assert path.duration == 6.0
    assert path.sample(3.0).position == pytest.approx((2.0, 0.0, 2.0), abs=1e-9)
    assert path.sample(3.0).yaw == pytest.approx(0.5, abs=1e-9)
    plain = tmp_path / "plain.csv"
    plain.write_text("t,x,y,z\n0,0,0,1\n2,1,1,1\n")
    assert load_waypoint_csv(plain).sample(1.0).yaw == 0.0


@pytest.mark.parametrize("text, where", [
    ("t,x,y,z\n0,0,0,1\n1,0,zero,1\n", ":3:"),
    ("t,x,y,z\n0,0,0,1\n\n1,0,0\n", ":4:"),
    ("t,x,y,z\n0,0,0,1\n2,0,0,1\n1,0,0,1\n", ":4:"),
    ("t,x,y,z\n0,0,0,1\n1,0,nan,1\n", ":3:"),
    ("time,north,west,up\n0,0,0,1\n", ":1:"),
    ("# nothing\n", "empty"),
    ("t,x,y,z\n0,0,0,1\n", "at least 2"),
    ("t,x,y,z\n0,0,0,1e300\n8,0,0,1\n", ":2: position"),  # beyond the state guard's 100 km: refused, not flown
])
def test_csv_loader_errors_name_file_and_line(tmp_path, text, where):
    file = tmp_path / "bad.csv"
    file.write_text(text)
    with pytest.raises(ValueError, match="bad.csv") as error:
        load_waypoint_csv(file)
    assert where in str(error.value)
    assert str(error.value).count("bad.csv") == 1


def test_csv_loader_names_a_file_that_is_not_text(tmp_path):
    file = tmp_path / "junk.csv"
    file.write_bytes(bytes(range(128, 256)))
    with pytest.raises(ValueError, match=r"junk.csv: not a text file"):
        load_waypoint_csv(file)


HOME = (47.0, 8.0, 488.0)


def plan_item(command, lat, lon, alt, frame=3):
    return {"type": "SimpleItem", "command": command, "frame": frame, "autoContinue": True,
            "params": [0, 0, 0, None, lat, lon, alt]}


def write_plan(directory, items, name="mission.plan"):
    file = directory / name
    file.write_text(json.dumps({"fileType": "Plan", "version": 1, "mission": {
        "version": 2, "items": items, "plannedHomePosition": list(HOME)}}))
    return file


def test_qgc_plan_loader_converts_to_local_nwu(tmp_path):
    metres_per_degree = math.radians(1.0) * EARTH_RADIUS_M  # 111 195 m
    north = 0.001 * metres_per_degree
    west = -0.001 * metres_per_degree * math.cos(math.radians(HOME[0]))  # east of home
    file = write_plan(tmp_path, [
        plan_item(22, HOME[0], HOME[1], 10.0),                # take off to 10 m over home
        plan_item(16, HOME[0] + 0.001, HOME[1], 10.0),        # 111 m north
        plan_item(16, HOME[0] + 0.001, HOME[1] + 0.001, HOME[2] + 10.0, frame=0),  # east, AMSL
        plan_item(21, None, None, 0.0)])                      # land where it is
    path = load_qgc_plan(file, cruise_speed=2.0)
    expected = [(0, 0, 0), (0, 0, 10), (north, 0, 10), (north, west, 10), (north, west, 0)]
    legs = [leg_time(a, b, 2.0, Envelope()) for a, b in zip(expected, expected[1:])]
    assert path.times == pytest.approx(np.concatenate([[0.0], np.cumsum(legs)]))
    for t, position in zip(path.times, expected):
        assert path.sample(t).position == pytest.approx(position, abs=1e-6)
    assert north == pytest.approx(111.195, abs=1e-3) and west == pytest.approx(-75.835, abs=1e-3)
    # each leg peaks at the cruise speed (long legs) and within the envelope (every leg)
    assert path.leg_peaks(1)[0] == pytest.approx(2.0, rel=1e-9)
    check_envelope(path, Envelope())
    assert path.labels[1].endswith("mission item 1") and path.labels[-1].endswith("mission item 4")
    # a short leg is as slow as its jerk needs (52.5 d / T^3 <= MPC_JERK_AUTO), and at least 1 s
    short = load_qgc_plan(write_plan(tmp_path, [plan_item(22, None, None, 0.5)], "s.plan"))
    assert short.times == pytest.approx((0.0, (52.5 * 0.5 / 4.0) ** (1 / 3)))
    tiny = load_qgc_plan(write_plan(tmp_path, [plan_item(22, None, None, 0.01)], "t.plan"))
    assert tiny.times == (0.0, 1.0)


@pytest.mark.parametrize("content, message", [
    ("{not json", "not JSON"),
    (json.dumps({"mission": {"items": []}}), "plannedHomePosition"),
    (json.dumps({"version": 1}), "mission"),
    (json.dumps({"mission": {"items": [plan_item(178, 0, 0, 0)],
                             "plannedHomePosition": list(HOME)}}), "unsupported command 178"),
    (json.dumps({"mission": {"items": [{"type": "ComplexItem"}],
                             "plannedHomePosition": list(HOME)}}), "SimpleItem"),
    (json.dumps({"mission": {"items": [{"type": "SimpleItem", "command": 16, "params": [0, 0]}],
                             "plannedHomePosition": list(HOME)}}), "params"),
    (json.dumps({"mission": {"items": [], "plannedHomePosition": list(HOME)}}), "goes nowhere"),
])
def test_qgc_plan_loader_errors_name_the_file(tmp_path, content, message):
    file = tmp_path / "broken.plan"
    file.write_text(content)
    with pytest.raises(ValueError, match=message) as error:
        load_qgc_plan(file)
    assert "broken.plan" in str(error.value)


def test_make_trajectory_by_name_and_file(tmp_path):
    assert TRAJECTORIES == ("paper", "hover", "step")
    assert isinstance(make_trajectory("paper"), PaperTrajectory)
    assert make_trajectory("paper", z0=5.0).initial().position[2] == 5.0
    assert make_trajectory("hover", position=(1, 2, 3)).initial().position == (1.0, 2.0, 3.0)
    assert isinstance(make_trajectory("step"), Step)
    csv_file = tmp_path / "w.csv"
    csv_file.write_text("t,x,y,z\n0,0,0,1\n2,1,0,1\n")
    assert make_trajectory(str(csv_file)).duration == 2.0
    plan = write_plan(tmp_path, [plan_item(22, None, None, 4.0)])
    assert make_trajectory(str(plan), cruise_speed=0.5).duration == pytest.approx(
        leg_time((0, 0, 0), (0, 0, 4.0), 0.5, Envelope()))
    with pytest.raises(ValueError, match="unknown trajectory"):
        make_trajectory("figure8")
    with pytest.raises(ValueError, match="bad options"):
        make_trajectory("hover", altitude=3.0)
