"""The PX4-style cascaded PID baseline (flightctl.control.px4_pid): trim, signs per axis in the
paper's NWU/FLU frames, the rate loop's integrator limit and anti-windup, the tilt limit, the
non-finite guard, and closed-loop flights on the true plant.

Signs, from eq 1 (x_ddot = (cos phi sin theta cos psi + sin phi sin psi) T/m,
y_ddot = (cos phi sin theta sin psi - sin phi cos psi) T/m) at psi = 0:
- x_ddot = cos(phi) sin(theta) T/m: to go north (+x) the vehicle needs theta > 0.  In FLU a
  positive rotation about +y (left) turns the nose (+x) down, so "pitch toward north" (nose down)
  is theta > 0 here, and theta < 0 only in PX4's NED/FRD (theta_ned = -theta_nwu, docs/frames.md).
  By eq 4, tau_theta = l (T_3 - T_1) > 0: the back rotor pushes harder than the front one.
- y_ddot = -sin(phi) T/m: to go east (-y) the vehicle needs phi > 0 (right side down);
  tau_phi = l (T_2 - T_4) > 0: the left rotor pushes harder than the right one.
- yaw about +z (up), counter-clockwise: a reference yaw left of the vehicle's needs r > 0,
  tau_psi = k_m (T_1 - T_2 + T_3 - T_4) > 0.
"""
import math

import pytest

from flightctl.constants import GRAVITY_MPS2 as G
from flightctl.control.model import nominal_vehicle_from_params
from flightctl.control.px4_pid import PRESETS, PX4_DEFAULT, Px4CascadedPid, \
    torque_authority
from flightctl.control.quad import QuadController
from flightctl.control.types import AttitudeReference, ControllerStatus, Measurement
from flightctl.param_decls import default_params
from flightctl.rotations import euler_to_quat, quat_to_matrix
from flightctl.trajectory import Hover, PaperTrajectory
from sim_bridge.param_decls import default_sim_params
from sim_bridge.simulation import Simulation, trim_on_reference

pytestmark = pytest.mark.unit

NAN = float("nan")
DT = 0.001
LEVEL = (1.0, 0.0, 0.0, 0.0)
PRESET_NAMES = tuple(PRESETS)


def params(**changes):
    p = default_params().as_dict()
    p.update(changes)
    return p


def at(position=(0.0, 0.0, 5.0), velocity=(0.0, 0.0, 0.0), q=LEVEL, rates=(0.0, 0.0, 0.0)):
    return Measurement(tuple(position), tuple(velocity), tuple(q), tuple(rates))


def wrench(controller, thrusts):
    """[T, tau_phi, tau_theta, tau_psi] of rotor thrusts by the controller's own eq 4."""
    a = controller.model.allocation
    return [sum(a[r][i] * thrusts[i] for i in range(4)) for r in range(4)]


# --- trim and interface --------------------------------------------------------------------------

@pytest.mark.parametrize("frame", [0, 1])
@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_hover_on_reference_at_rest_is_trim(preset, frame):
    p = params(MOT_FRAME=frame)
    traj = Hover((1.0, -2.0, 5.0))
    c = Px4CascadedPid(p, preset)
    for k in range(200):
        out = c.step(at((1.0, -2.0, 5.0)), traj.sample(k * DT), DT)
    trim = p["VEH_MASS"] * G / 4.0
    assert out.thrusts == pytest.approx([trim] * 4, rel=1e-12)
    assert out.rotor_commands == pytest.approx([math.sqrt(trim / p["MOT_T_MAX"])] * 4, rel=1e-12)
    assert not out.saturated
    assert c.velocity_integral == pytest.approx([0.0] * 3, abs=1e-15)
    assert c.rate_integral == pytest.approx([0.0] * 3, abs=1e-15)
    att = out.attitude_reference
    assert isinstance(att, AttitudeReference)
    assert att.xi == pytest.approx((5.0, 0.0, 0.0, 0.0), abs=1e-12)
    assert att.thrust_per_mass == pytest.approx(G, rel=1e-12)
    assert not att.tilt_clamped


def test_same_interface_as_quad_controller():
    for name in ("step", "reset", "apply_params", "status", "state_is_finite"):
        assert callable(getattr(QuadController, name)) and callable(getattr(Px4CascadedPid, name))
    c = Px4CascadedPid(params())
    assert c.rejected_measurements == 0
    ref = PaperTrajectory().sample(0.0)
    out = c.step(at(ref.position, ref.velocity), ref, DT)
    assert isinstance(c.status(), ControllerStatus) and c.status().rejected_measurements == 0
    assert c.state_is_finite()
    assert len(out.thrusts) == 4 and len(out.rotor_commands) == 4
    assert len(out.xi) == 4 and len(out.xi_dot) == 4 and out.reference == ref
    assert all(0.0 <= u <= 1.0 for u in out.rotor_commands)
    with pytest.raises(ValueError):
        Px4CascadedPid(params(), "betaflight")


def test_presets_are_frozen():
    """The values are PX4's (checked once against PX4 v1.15.2's parameter files, see
    px4_pid.py); a test re-typing them would only catch an edit, so none does."""
    with pytest.raises(Exception):
        PX4_DEFAULT.xy_p = 2.0  # frozen dataclass


def test_torque_mapping():
    """PX4's normalised torque 1 = l T_max on roll and pitch, 2 k_m T_max on yaw."""
    p = params(VEH_ARM=0.2, MOT_T_MAX=5.0, VEH_KM=0.02)
    assert torque_authority(nominal_vehicle_from_params(p)) == pytest.approx((1.0, 1.0, 0.2))


# --- signs, one axis at a time -------------------------------------------------------------------

@pytest.mark.parametrize("frame", [0, 1])
@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_reference_north_pitches_nose_down_theta_positive(preset, frame):
    ref = Hover((0.1, 0.0, 5.0)).sample(0.0)
    c = Px4CascadedPid(params(MOT_FRAME=frame), preset)
    out = c.step(at((0.0, 0.0, 5.0)), ref, DT)
    assert not out.saturated  # small errors: every rotor inside [0, T_max], so torques are exact
    att = out.attitude_reference
    assert att.acceleration[0] > 0.0 and att.xi[2] > 0.0 and abs(att.xi[1]) < 1e-12
    # theta > 0 really tilts the thrust (body +z) north in eq 1's R = Rz Ry Rx
    r = quat_to_matrix(euler_to_quat(0.0, att.xi[2], 0.0))
    assert r[0][2] > 0.0 and abs(r[1][2]) < 1e-15
    _, tau_phi, tau_theta, tau_psi = wrench(c, out.thrusts)
    assert tau_theta > 0.0 and abs(tau_phi) < 1e-9 and abs(tau_psi) < 1e-9
    if frame == 0:
        assert out.thrusts[2] > out.thrusts[0] and out.thrusts[1] == pytest.approx(out.thrusts[3])
    # and the mirror case: the vehicle north of the reference pitches nose up (theta < 0)
    c.reset()
    out = c.step(at((0.2, 0.0, 5.0)), ref, DT)
    assert out.attitude_reference.xi[2] < 0.0 and wrench(c, out.thrusts)[2] < 0.0


@pytest.mark.parametrize("frame", [0, 1])
@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_reference_east_rolls_right_phi_positive(preset, frame):
    c = Px4CascadedPid(params(MOT_FRAME=frame), preset)
    out = c.step(at((0.0, 0.0, 5.0)), Hover((0.0, -0.1, 5.0)).sample(0.0), DT)  # east = -y
    assert not out.saturated
    att = out.attitude_reference
    assert att.acceleration[1] < 0.0 and att.xi[1] > 0.0 and abs(att.xi[2]) < 1e-12
    r = quat_to_matrix(euler_to_quat(att.xi[1], 0.0, 0.0))
    assert r[1][2] < 0.0  # body +z leans toward -y, east
    _, tau_phi, tau_theta, tau_psi = wrench(c, out.thrusts)
    assert tau_phi > 0.0 and abs(tau_theta) < 1e-9 and abs(tau_psi) < 1e-9
    if frame == 0:
        assert out.thrusts[1] > out.thrusts[3] and out.thrusts[0] == pytest.approx(out.thrusts[2])


@pytest.mark.parametrize("frame", [0, 1])
@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_yaw_reference_left_turns_counter_clockwise(preset, frame):
    c = Px4CascadedPid(params(MOT_FRAME=frame), preset)
    out = c.step(at(), Hover((0.0, 0.0, 5.0), yaw=0.3).sample(0.0), DT)
    assert not out.saturated
    assert c.rate_setpoint[2] > 0.0
    assert c.rate_setpoint[0] == pytest.approx(0.0, abs=1e-12)
    assert c.rate_setpoint[1] == pytest.approx(0.0, abs=1e-12)
    _, tau_phi, tau_theta, tau_psi = wrench(c, out.thrusts)
    assert tau_psi > 0.0 and abs(tau_phi) < 1e-9 and abs(tau_theta) < 1e-9
    assert out.attitude_reference.xi[3] == pytest.approx(0.3)
    # small yaw error: MC_YAW_P is the yaw gain (the yaw weight is compensated, as in PX4)
    gain = PRESETS[preset].att_p[2]
    c2 = Px4CascadedPid(params(MOT_FRAME=frame), preset)
    c2.step(at(), Hover((0.0, 0.0, 5.0), yaw=1e-4).sample(0.0), DT)
    assert c2.rate_setpoint[2] == pytest.approx(gain * 1e-4, rel=1e-3)


def test_yaw_error_takes_the_short_way_across_pi():
    traj = Hover((0.0, 0.0, 5.0), yaw=3.0)
    c = Px4CascadedPid(params(), "px4")
    c.step(at(q=euler_to_quat(0.0, 0.0, -3.0)), traj.sample(0.0), DT)
    assert c.rate_setpoint[2] < 0.0  # -3.0 -> 3.0 is 0.28 rad clockwise, not 6 rad round
    assert c.step(at(q=euler_to_quat(0.0, 0.0, -3.0)), traj.sample(DT), DT).attitude_reference.xi[3] \
        == pytest.approx(3.0 - 2.0 * math.pi)


# --- rate loop: integrator limit and anti-windup -------------------------------------------------

@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_rate_integrator_stops_at_its_limit(preset, axis):
    """A steady rate error (attitude on its setpoint, the vehicle turning at 0.5 or 1 rad/s)
    winds the integrator to exactly MC_*R_INT_LIM and no further."""
    gains = PRESETS[preset]
    rates = [0.0, 0.0, 0.0]
    rates[axis] = 1.0 if axis == 2 else 0.5
    traj = Hover((0.0, 0.0, 5.0))
    c = Px4CascadedPid(params(), preset)
    needed = int(gains.rate_int_lim[axis] / (gains.rate_i[axis] * rates[axis] * 0.99 * DT)) + 1
    for k in range(needed + 2000):
        out = c.step(at(rates=rates), traj.sample(k * DT), DT)
        assert not out.saturated
    limit = gains.rate_int_lim[axis]
    assert c.rate_integral[axis] == pytest.approx(-limit, rel=1e-12)
    others = [c.rate_integral[i] for i in range(3) if i != axis]
    assert others == pytest.approx([0.0, 0.0], abs=1e-15)
    expected = -gains.rate_p[axis] * rates[axis] - limit
    assert c.torque_normalised[axis] == pytest.approx(expected, rel=1e-9)
    tau = wrench(c, out.thrusts)[axis + 1]
    assert tau == pytest.approx(expected * c.authority[axis], rel=1e-9)


def test_rate_integrator_does_not_wind_up_while_the_rotors_saturate():
    traj = Hover((0.0, 0.0, 5.0))
    c = Px4CascadedPid(params(), "px4")
    for k in range(1000):
        out = c.step(at(rates=(5.0, 0.0, 0.0)), traj.sample(k * DT), DT)  # roll error -5 rad/s
        assert out.saturated
    # one step of integration (before the allocator reported the saturation), then none
    one_step = PX4_DEFAULT.rate_i[0] * 5.0 * DT
    assert -one_step <= c.rate_integral[0] < 0.0
    # the error reverses: once the D kick of the rate step has decayed and the rotors are back
    # inside their range, the integrator moves the other way
    for k in range(300):
        out = c.step(at(rates=(-0.5, 0.0, 0.0)), traj.sample((1000 + k) * DT), DT)
    assert not out.saturated and c.rate_integral[0] > 0.0


# --- tilt limit ----------------------------------------------------------------------------------

@pytest.mark.parametrize("preset", PRESET_NAMES)
@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, -1.0), (0.8, 0.6), (-0.6, 0.8)])
def test_tilt_limited_to_tiltmax_air(preset, direction):
    far = (100.0 * direction[0], 100.0 * direction[1], 5.0)
    c = Px4CascadedPid(params(), preset)
    out = c.step(at(), Hover(far).sample(0.0), DT)
    att = out.attitude_reference
    tilt = math.acos(math.cos(att.xi[1]) * math.cos(att.xi[2]))
    assert att.tilt_clamped
    assert tilt == pytest.approx(PRESETS[preset].tilt_max, rel=1e-9)
    # the commanded thrust holds the weight at that tilt: T cos(tilt) = m g
    assert att.thrust_per_mass * math.cos(tilt) == pytest.approx(G, rel=1e-9)
    # the thrust leans toward the reference
    r = quat_to_matrix(euler_to_quat(att.xi[1], att.xi[2], 0.0))
    lean = (r[0][2], r[1][2])
    assert lean[0] * direction[0] + lean[1] * direction[1] > 0.99 * math.sin(tilt)


def test_small_error_is_not_tilt_clamped():
    c = Px4CascadedPid(params(), "px4")
    att = c.step(at(), Hover((0.5, 0.0, 5.0)).sample(0.0), DT).attitude_reference
    assert not att.tilt_clamped
    assert att.xi[2] == pytest.approx(math.atan(1.8 * 0.95 * 0.5 / G), rel=1e-9)


@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_acc_decouple(preset):
    """MPC_ACC_DECOUPLE = 1 (PX4's default, the px4 preset): body z along (a_x, a_y, g), so a
    vertical acceleration command does not change the tilt; 0 (tuned): along a_sp + g e3."""
    c = Px4CascadedPid(params(), preset)
    att = c.step(at(), Hover((0.1, 0.0, 4.9)).sample(0.0), DT).attitude_reference
    ax, _, az = att.acceleration
    assert az < 0.0 < ax
    vertical = G if PRESETS[preset].acc_decouple else az + G
    assert att.xi[2] == pytest.approx(math.atan(ax / vertical), rel=1e-9)
    # either way the vertical thrust is m (a_z + g)
    assert att.thrust_per_mass * math.cos(att.xi[2]) == pytest.approx(az + G, rel=1e-9)


# --- non-finite guard, reset, parameters ---------------------------------------------------------

@pytest.mark.parametrize("bad", [
    at(position=(NAN, 0.0, 5.0)), at(velocity=(0.0, float("inf"), 0.0)),
    at(q=(NAN, 0.0, 0.0, 0.0)), at(q=(1.1, 0.0, 0.0, 0.0)), at(rates=(0.0, 0.0, NAN)),
    Measurement(None, (0.0, 0.0, 0.0), LEVEL, (0.0, 0.0, 0.0))])
def test_bad_measurement_holds_the_last_command(bad):
    traj = Hover((1.0, 0.0, 5.0))
    c = Px4CascadedPid(params(), "px4")
    first = c.step(bad, traj.sample(0.0), DT)  # before any good sample: trim
    assert first.thrusts == pytest.approx([0.58 * G / 4.0] * 4)
    assert c.rejected_measurements == 1 and c.status().rejected_measurements == 1
    good = c.step(at(), traj.sample(DT), DT)
    integrals = (list(c.velocity_integral), list(c.rate_integral))
    held = c.step(bad, traj.sample(2 * DT), DT)
    assert held.thrusts == good.thrusts and held.rotor_commands == good.rotor_commands
    assert held.thrusts is not good.thrusts
    assert c.rejected_measurements == 2 and c.status().rejected_measurements == 2
    assert (c.velocity_integral, c.rate_integral) == integrals  # nothing integrated
    assert all(math.isfinite(x) for x in held.thrusts)
    assert c.state_is_finite()
    nxt = c.step(at(), traj.sample(3 * DT), DT)
    assert all(math.isfinite(x) for x in nxt.thrusts)


def test_reset_forgets_and_apply_params_takes_the_new_vehicle():
    traj = Hover((0.0, 0.0, 5.0))
    c = Px4CascadedPid(params(), "px4")
    for k in range(500):
        c.step(at(position=(0.0, 0.0, 4.9), rates=(0.2, 0.0, 0.0)), traj.sample(k * DT), DT)
    assert c.velocity_integral[2] > 0.0 and c.rate_integral[0] < 0.0
    c.reset()
    assert c.velocity_integral == [0.0] * 3 and c.rate_integral == [0.0] * 3
    c.apply_params(params(VEH_MASS=0.8))
    out = c.step(at(), traj.sample(0.0), DT)
    assert out.thrusts == pytest.approx([0.8 * G / 4.0] * 4, rel=1e-12)


def test_freeze_stops_both_integrators():
    """step(..., freeze=True) (the flight loop's on-ground freeze): neither the velocity nor the
    rate integrator moves; the same steps unfrozen wind both."""
    traj = Hover((0.0, 0.0, 5.0))
    off = at(position=(0.0, 0.0, 4.9), rates=(0.2, 0.0, 0.0))
    c = Px4CascadedPid(params(), "px4")
    for k in range(500):
        out = c.step(off, traj.sample(k * DT), DT, freeze=True)
        assert not out.saturated
    assert c.velocity_integral == [0.0] * 3 and c.rate_integral == [0.0] * 3
    for k in range(500, 600):
        c.step(off, traj.sample(k * DT), DT)
    assert c.velocity_integral[2] > 0.0 and c.rate_integral[0] < 0.0
    integrals = (list(c.velocity_integral), list(c.rate_integral))
    for k in range(600, 700):  # frozen again: held where they are
        c.step(off, traj.sample(k * DT), DT, freeze=True)
    assert (c.velocity_integral, c.rate_integral) == integrals


# --- closed loop on the true plant ---------------------------------------------------------------

def fly(preset, trajectory, duration, wind=1, start=None, **changes):
    """A bare flight with this controller (no flight loop, unlike sim_bridge.harness.runner):
    1 kHz, one control step per physics step, airborne start in trim on the reference (or at
    ``start``), the setpoint ``trajectory.sample(t)`` handed in at every step."""
    ctrl = params(**{k: v for k, v in changes.items() if not k.startswith("SIM_")})
    sim_params = default_sim_params().as_dict()
    sim_params["SIM_WIND"] = wind
    sim_params.update({k: v for k, v in changes.items() if k.startswith("SIM_")})
    initial = trim_on_reference((start or trajectory).sample(0.0))
    sim = Simulation(sim_params, initial)
    controller = Px4CascadedPid(ctrl, preset)
    dt = sim.dt
    sum_sq = 0.0
    max_error = 0.0
    saturated = 0
    steps = int(round(duration / dt))
    errors = []
    for k in range(steps):
        position, velocity, q, rates = sim.measure()
        out = controller.step(Measurement(position, velocity, q, rates), trajectory.sample(k * dt), dt)
        ref = out.reference.position
        e = [a - b for a, b in zip(position, ref)]
        e2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
        assert e2 < 25.0, f"diverged at t = {k * dt:.3f} s"
        sum_sq += e2
        max_error = max(max_error, math.sqrt(e2))
        saturated += out.saturated
        errors.append(e)
        sim.step(out.rotor_commands)
    return math.sqrt(sum_sq / steps), max_error, saturated / steps, sim, errors


# 10 s of the paper's flight in the paper's wind (SIM_WIND 1), position RMSE measured
# (default parameters): px4 0.118 m, tuned 0.0156 m.
@pytest.mark.closed_loop
@pytest.mark.parametrize("preset, bound", [("px4", 0.14), ("tuned", 0.02)])
def test_paper_flight_in_paper_wind(preset, bound):
    rmse, max_error, saturation, sim, _ = fly(preset, PaperTrajectory(), 10.0, wind=1)
    assert rmse < bound
    assert max_error < 2.0 * bound
    assert saturation == 0.0
    assert abs(sim.wind_now[0]) > 0.0  # the shear really blew


@pytest.mark.closed_loop
def test_tuned_is_stiffer_than_px4_defaults():
    px4 = fly("px4", PaperTrajectory(), 5.0)[0]
    tuned = fly("tuned", PaperTrajectory(), 5.0)[0]
    assert tuned < 0.3 * px4


@pytest.mark.closed_loop
@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_x_frame_hover_converges_like_the_plus_frame(preset):
    """Start at rest 0.3 m south, 0.2 m east, 0.2 m low and 0.4 rad off in yaw; hover with the
    PX4 quad-X geometry and wire order on both sides.  The normalised-torque mapping does not
    depend on the frame, so the X flight follows the plus one closely."""
    target = Hover((0.5, -0.3, 2.0), duration=8.0, yaw=0.4)
    start = Hover((0.2, -0.1, 1.8), yaw=0.0)
    x = fly(preset, target, 8.0, wind=0, start=start, MOT_FRAME=1, SIM_FRAME=1)
    plus = fly(preset, target, 8.0, wind=0, start=start)
    _, _, saturation, sim, errors = x
    assert saturation < 0.01
    final = errors[-1]
    assert math.sqrt(sum(e * e for e in final)) < 0.01
    position = sim.plant.position
    assert position == pytest.approx((0.5, -0.3, 2.0), abs=0.01)
    yaw = math.atan2(2.0 * (sim.plant.quaternion[0] * sim.plant.quaternion[3]
                            + sim.plant.quaternion[1] * sim.plant.quaternion[2]),
                     1.0 - 2.0 * (sim.plant.quaternion[2] ** 2 + sim.plant.quaternion[3] ** 2))
    assert yaw == pytest.approx(0.4, abs=0.01)
    differences = [max(abs(a - b) for a, b in zip(ex, ep)) for ex, ep in zip(errors, plus[4])]
    assert max(differences) < 0.02
