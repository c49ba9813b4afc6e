"""Physics of the true plant: rigid body, rotors, aerodynamic disturbance (eq 5-15 as corrected by
docs/paper_corrections.md), ground effect and contact, integrator accuracy, motor lag.

Frames are the paper's: inertial North-West-Up, body Front-Left-Up (docs/frames.md).
"""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flightctl.constants import GRAVITY_MPS2 as G
from flightctl.control.model import AttitudeAltitudeModel, NominalVehicle
from flightctl.geometry import allocation_matrix, rotor_command, rotor_geometry, rotor_thrust
from flightctl.rotations import euler_to_quat, quat_to_matrix
from sim_bridge.param_decls import default_sim_params
from sim_bridge.physics.aero import aerodynamic_disturbance, ground_effect_ratio
from sim_bridge.physics.plant import Plant, trim_state
from sim_bridge.physics.rigid_body import rk4_step, rotor_wrench, state_derivative
from sim_bridge.physics.vehicle import VehicleParams
from sim_bridge.simulation import Simulation

pytestmark = pytest.mark.physics

DT = 0.001
FAR = 1.0e5  # m: so far from the ground that K_g - 1 = r^2 / (16 z^2) ~ 6e-13 is invisible
VEH = VehicleParams()
HOVER_T = VEH.mass * G / 4.0


def command_for(thrust, vehicle=VEH):
    """Rotor command of a thrust (docs/frames.md: T = T_max u^2)."""
    return math.sqrt(thrust / vehicle.thrust_max)


def level_state(z, velocity=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0)):
    state = trim_state((0.0, 0.0, z), velocity, euler)
    state[10:13] = rates
    return state


def max_abs_diff(a, b):
    return max(abs(x - y) for x, y in zip(a, b, strict=True))


# --- equilibria and exact motions ---------------------------------------------------------------

@pytest.mark.parametrize("frame", ["plus", "x"])
@pytest.mark.parametrize("aero_on, height", [(False, 1.0), (True, FAR)])
def test_hover_equilibrium_stays_put(frame, aero_on, height):
    """m g / 4 on each rotor, level, at rest in still air: nothing moves (with aero on the rotor
    drag vanishes at zero relative velocity; far from the ground K_g = 1)."""
    vehicle = VehicleParams(frame=frame)
    plant = Plant(vehicle, level_state(height), aero_on=aero_on)
    start = list(plant.state)
    u = command_for(HOVER_T, vehicle)
    for _ in range(1000):
        plant.step([u] * 4, (0.0, 0.0, 0.0), dt=DT)
    assert abs(plant.time - 1.0) < 1e-12
    assert max_abs_diff(plant.state[0:3], start[0:3]) < 1e-9
    assert max_abs_diff(plant.state, start) < 1e-9


def test_hover_in_ground_effect_needs_less_thrust():
    """Eq 13 with the fix of docs/paper_corrections.md: in ground effect the rotors lift K_g T, so m g / (4 K_g) per
    rotor hovers at 0.3 m, while m g / 4 there climbs with (K_g - 1) g."""
    height = 0.3
    k_g = ground_effect_ratio(height, VEH.rotor_radius, VEH.ground_effect_min_height)
    assert k_g > 1.0 + 1e-3
    plant = Plant(VEH, level_state(height))
    start = list(plant.state)
    u = command_for(HOVER_T / k_g)
    for _ in range(1000):
        plant.step([u] * 4, dt=DT)
    assert max_abs_diff(plant.state, start) < 1e-9
    d = state_derivative(level_state(height), (HOVER_T,) * 4, (0.0, 0.0, 0.0), VEH)
    assert d[5] == pytest.approx((k_g - 1.0) * G, rel=1e-12)


def test_free_fall_is_exact_parabola():
    """Zero thrust from 100 m (aero on: no thrust, no rotor drag): z = z0 - g t^2 / 2."""
    plant = Plant(VEH, level_state(100.0), aero_on=True)
    for k in range(1, 2001):
        plant.step([0.0] * 4, (0.3, -0.2, 0.1), dt=DT)
        if k % 250 == 0:
            t = k * DT
            assert abs(plant.state[2] - (100.0 - 0.5 * G * t * t)) < 1e-9
            assert abs(plant.state[5] + G * t) < 1e-9
            assert max(abs(v) for v in plant.state[0:2] + plant.state[3:5]) < 1e-12
    assert plant.touchdown is None


def test_quaternion_norm_stays_one_while_tumbling():
    rng = np.random.default_rng(42)
    plant = Plant(VEH, level_state(500.0, rates=(3.0, -2.0, 1.5)), aero_on=True)
    q0 = plant.quaternion
    for _ in range(2000):
        plant.step(rng.uniform(0.0, 1.0, 4).tolist(), (1.0, 0.5, 0.0), dt=DT)
        q = plant.quaternion
        assert abs(math.sqrt(sum(c * c for c in q)) - 1.0) < 1e-12
    angles_moved = 2.0 * math.acos(min(1.0, abs(sum(a * b for a, b in zip(q0, plant.quaternion)))))
    assert angles_moved > 0.5  # it really tumbled
    assert all(math.isfinite(v) for v in plant.state)
    assert plant.kinematics() == (plant.position, plant.velocity, plant.quaternion, plant.rates)


def test_torque_free_rotation_conserves_angular_momentum_and_energy():
    """No thrust, aero off, asymmetric inertia: d/dt (R I w) = 0 and 1/2 w.I w is constant."""
    inertia = np.array([0.01, 0.02, 0.03])
    vehicle = VehicleParams(inertia=tuple(inertia))
    plant = Plant(vehicle, level_state(100.0, rates=(1.0, 2.0, -3.0)), aero_on=False)

    def momentum_energy():
        w = np.array(plant.rates)
        rot = np.array(quat_to_matrix(plant.quaternion))
        return rot @ (inertia * w), 0.5 * w @ (inertia * w)

    l0, e0 = momentum_energy()
    worst_l = worst_e = 0.0
    rates_changed = 0.0
    for _ in range(2000):
        plant.step([0.0] * 4, dt=DT)
        l, e = momentum_energy()
        worst_l = max(worst_l, np.max(np.abs(l - l0)) / np.linalg.norm(l0))
        worst_e = max(worst_e, abs(e - e0) / e0)
        rates_changed = max(rates_changed, np.max(np.abs(np.array(plant.rates) - (1.0, 2.0, -3.0))))
    assert rates_changed > 0.5  # the body rates do change (gyroscopic coupling is at work)
    assert worst_l < 1e-8
    assert worst_e < 1e-8


# --- rotors --------------------------------------------------------------------------------------

def test_plus_allocation_is_eq4_exactly():
    l, k_m = 0.25, 0.6059
    a = allocation_matrix(rotor_geometry("plus", l), k_m)
    assert np.array_equal(np.array(a), np.array([[1, 1, 1, 1], [0, l, 0, -l], [-l, 0, l, 0],
                                                 [k_m, -k_m, k_m, -k_m]], dtype=float))


@pytest.mark.parametrize("frame", ["plus", "x"])
def test_allocation_inverse(frame):
    a = np.array(allocation_matrix(rotor_geometry(frame, 0.25), 0.02))
    assert np.allclose(a @ np.linalg.inv(a), np.eye(4), atol=1e-12)
    model = AttitudeAltitudeModel(NominalVehicle(frame=frame, yaw_moment_coeff=0.02))
    assert np.allclose(np.array(model.allocation) @ np.array(model.allocation_inverse), np.eye(4),
                       atol=1e-12)


A_X = 0.25 / math.sqrt(2.0)
# frame, rotor index (wire order), hub (x, y) in FLU, spin seen from above (docs/frames.md):
# a rotor spinning counter-clockwise pushes the body clockwise (-z) and vice versa.
ROTORS = [
    ("plus", 0, (0.25, 0.0), "CW"),     # 1 front, +k_m
    ("plus", 1, (0.0, 0.25), "CCW"),    # 2 left,  -k_m
    ("plus", 2, (-0.25, 0.0), "CW"),    # 3 back,  +k_m
    ("plus", 3, (0.0, -0.25), "CCW"),   # 4 right, -k_m
    ("x", 0, (A_X, -A_X), "CCW"),       # M1 front-right
    ("x", 1, (-A_X, A_X), "CCW"),       # M2 rear-left
    ("x", 2, (A_X, A_X), "CW"),         # M3 front-left
    ("x", 3, (-A_X, -A_X), "CW"),       # M4 rear-right
]
# expected signs of (tau_x, tau_y, tau_z) for extra thrust on that rotor, worked by hand:
# thrust on the left (+y) lifts the left side: +tau_x; thrust in front (+x) lifts the nose, which
# about +y (FLU) is a negative rotation: -tau_y.
SIGNS = {("plus", 0): (0, -1, 1), ("plus", 1): (1, 0, -1), ("plus", 2): (0, 1, 1),
         ("plus", 3): (-1, 0, -1), ("x", 0): (-1, -1, -1), ("x", 1): (1, 1, -1),
         ("x", 2): (1, -1, 1), ("x", 3): (-1, 1, 1)}


@pytest.mark.parametrize("frame, index, hub, spin", ROTORS)
def test_each_rotor_torque_sign_and_angular_acceleration(frame, index, hub, spin):
    k_m = 0.02
    vehicle = VehicleParams(frame=frame, yaw_moment_coeff=k_m, inertia=(0.01, 0.015, 0.02))
    extra = 0.5
    thrusts = [HOVER_T] * 4
    thrusts[index] += extra
    total, tx, ty, tz = rotor_wrench(vehicle, thrusts)
    expected = np.cross([hub[0], hub[1], 0.0], [0.0, 0.0, extra])
    expected[2] = (-1.0 if spin == "CCW" else 1.0) * k_m * extra
    assert total == pytest.approx(4 * HOVER_T + extra, rel=1e-14)
    assert np.allclose((tx, ty, tz), expected, atol=1e-14)
    assert tuple(int(np.sign(round(v, 12))) for v in (tx, ty, tz)) == SIGNS[(frame, index)]
    # the angular acceleration the rigid body gets from it, at rest, level, far from the ground
    d = state_derivative(level_state(FAR), thrusts, (0.0, 0.0, 0.0), vehicle, aero_on=True)
    assert np.allclose(d[10:13], expected / np.array(vehicle.inertia), rtol=1e-9, atol=1e-9)
    assert d[5] == pytest.approx(extra / vehicle.mass, rel=1e-9)
    # the controller's nominal model allocates with the same convention
    model = AttitudeAltitudeModel(NominalVehicle(frame=frame, yaw_moment_coeff=k_m,
                                                 inertia=vehicle.inertia))
    b_u = model.apply_input((10.0, 0.0, 0.0, 0.0), thrusts)
    assert np.allclose(b_u[1:], d[10:13], rtol=1e-12, atol=1e-12)


# --- aerodynamic disturbance (eq 5-15) -----------------------------------------------------------

IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def test_rotor_drag_opposes_motion_in_still_air():
    v = 2.0
    force, torque = aerodynamic_disturbance(VEH, IDENTITY, (v, 0.0, 0.0), (0.0, 0.0, 0.0),
                                            (0.0, 0.0, 0.0), (HOVER_T,) * 4, FAR)
    c, total = VEH.rotor_drag_coeff, 4 * HOVER_T
    assert force == pytest.approx((-c * total * v, 0.0, 0.0), abs=1e-10)
    # drag acts at the rotor plane, d above the CoG: (0, 0, d) x (-F, 0, 0) = (0, -d F, 0)
    assert torque == pytest.approx((0.0, -VEH.rotor_height * c * total * v, 0.0), abs=1e-10)


def test_wind_pushes_a_vehicle_at_rest_downwind():
    w = 1.5
    force, torque = aerodynamic_disturbance(VEH, IDENTITY, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                            (0.0, w, 0.7), (HOVER_T,) * 4, FAR)
    c, total = VEH.rotor_drag_coeff, 4 * HOVER_T
    assert force[1] == pytest.approx(c * total * w, rel=1e-12)
    assert force[0] == pytest.approx(0.0, abs=1e-12)
    assert force[2] == pytest.approx(0.0, abs=1e-9)  # the vertical wind gives no rotor drag (eq 9)


@pytest.mark.parametrize("psi", [0.3, 1.2, -2.5, math.pi])
def test_drag_of_a_yawed_vehicle_rotates_with_it(psi):
    """Moving +x (world) in still air: body drag = c T (R^T (W - V))_xy, which in the world is
    still -c T v along x whatever the yaw."""
    v = 1.7
    rot = quat_to_matrix(euler_to_quat(0.0, 0.0, psi))
    force, _ = aerodynamic_disturbance(VEH, rot, (v, 0.0, 0.0), (0.0, 0.0, 0.0),
                                       (0.0, 0.0, 0.0), (HOVER_T,) * 4, FAR)
    c, total = VEH.rotor_drag_coeff, 4 * HOVER_T
    assert force[0] == pytest.approx(-c * total * v * math.cos(psi), abs=1e-12)
    assert force[1] == pytest.approx(c * total * v * math.sin(psi), abs=1e-12)
    world = np.array(rot) @ np.array(force)
    assert np.allclose(world, (-c * total * v, 0.0, 0.0), atol=1e-9)


def test_yaw_rate_gives_a_damping_yaw_torque():
    """Eq 6 and eq 15's last row at rest in still air with equal thrusts: tau_z = -c l^2 r T."""
    r = 2.0
    force, torque = aerodynamic_disturbance(VEH, IDENTITY, (0.0, 0.0, 0.0), (0.0, 0.0, r),
                                            (0.0, 0.0, 0.0), (HOVER_T,) * 4, FAR)
    c, l, total = VEH.rotor_drag_coeff, VEH.arm_length, 4 * HOVER_T
    assert torque[2] == pytest.approx(-c * l * l * r * total, rel=1e-12)
    assert torque[2] < 0.0
    assert force[0] == pytest.approx(0.0, abs=1e-12) and force[1] == pytest.approx(0.0, abs=1e-12)


def skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])  # eq 7


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_eq_14_15_written_out(seed):
    """The code against the paper's closed forms, plus frame, far from the ground (K_g = 1),
    with eq 15's stray 1 read as 0 (docs/paper_corrections.md)."""
    rng = np.random.default_rng(seed)
    euler = rng.uniform(-0.5, 0.5, 3)
    rot = np.array(quat_to_matrix(euler_to_quat(*euler)))
    velocity, wind, rates = rng.normal(0, 2, 3), rng.normal(0, 2, 3), rng.normal(0, 1.5, 3)
    thrusts = rng.uniform(0.5, 3.0, 4)
    c, l, d = VEH.rotor_drag_coeff, VEH.arm_length, VEH.rotor_height
    v_r = rot.T @ (wind - velocity)                                   # eq 5
    e1, e2 = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    om = skew(rates)
    v_i = [-l * om @ e1 + v_r, -l * om @ e2 + v_r, l * om @ e1 + v_r, l * om @ e2 + v_r]  # eq 6
    t1, t2, t3, t4 = thrusts
    total = thrusts.sum()
    f_eq14 = c * total * np.array([v_r[0], v_r[1], 0.0]) \
        + c * l * rates[2] * np.array([t2 - t4, t3 - t1, 0.0])
    tau_eq15 = d * c * total * np.array([-v_r[1], v_r[0], 0.0]) \
        + d * c * l * rates[2] * np.array([t1 - t3, t2 - t4, 0.0]) \
        + c * l * np.array([0.0, 0.0, t1 * v_i[0][1] - t2 * v_i[1][0] - t3 * v_i[2][1]
                            + t4 * v_i[3][0]])
    # eq 11-12 summed rotor by rotor
    hubs = [(l, 0.0, d), (0.0, l, d), (-l, 0.0, d), (0.0, -l, d)]
    h = [c * t * np.array([v[0], v[1], 0.0]) for t, v in zip(thrusts, v_i)]
    tau_eq12 = sum(np.cross(p, hh) for p, hh in zip(hubs, h))
    force, torque = aerodynamic_disturbance(VEH, tuple(map(tuple, rot)), tuple(velocity),
                                            tuple(rates), tuple(wind), tuple(thrusts), FAR)
    assert np.allclose(force, f_eq14, atol=1e-9)
    assert np.allclose(sum(h), f_eq14, atol=1e-12)
    assert np.allclose(torque, tau_eq15, atol=1e-9)
    assert np.allclose(tau_eq12, tau_eq15, atol=1e-12)


# --- ground effect and ground contact -------------------------------------------------------------

def test_ground_effect_ratio_shape():
    r, clamp = VEH.rotor_radius, VEH.ground_effect_min_height
    assert clamp == max(VEH.ground_clamp_height, r / 2) == 0.05
    assert VehicleParams(ground_clamp_height=0.2).ground_effect_min_height == 0.2
    for z in (0.0, 0.01, r / 4, 0.0188, clamp):  # r/4 is where the raw eq 13 is singular
        assert ground_effect_ratio(z, r, clamp) == pytest.approx(4.0 / 3.0, rel=1e-14)
    heights = np.linspace(clamp, 10.0, 400)
    k = np.array([ground_effect_ratio(z, r, clamp) for z in heights])
    assert np.all(np.isfinite(k)) and np.all(k > 1.0)
    assert np.all(np.diff(k) < 0.0)  # monotone decreasing with height
    assert ground_effect_ratio(0.3, r, clamp) == pytest.approx(1.0 / (1.0 - r * r / (16 * 0.09)))
    assert ground_effect_ratio(10.0, r, clamp) < 1.001
    assert ground_effect_ratio(1000.0, r, clamp) - 1.0 < 1e-8


def test_ground_effect_adds_only_the_increment():
    """docs/paper_corrections.md (eq 14): f_D gets (K_g - 1) T along body z, not a second full thrust."""
    height = 0.2
    k_g = ground_effect_ratio(height, VEH.rotor_radius, VEH.ground_effect_min_height)
    thrusts = (1.0, 1.5, 1.2, 0.9)
    force, torque = aerodynamic_disturbance(VEH, IDENTITY, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                            (0.0, 0.0, 0.0), thrusts, height)
    assert force == pytest.approx((0.0, 0.0, (k_g - 1.0) * sum(thrusts)), rel=1e-12, abs=1e-15)
    l = VEH.arm_length
    # the increment acts at each rotor, so it has eq 4's roll and pitch moments too
    assert torque == pytest.approx(((k_g - 1) * l * (1.5 - 0.9), (k_g - 1) * l * (1.2 - 1.0), 0.0),
                                   rel=1e-12, abs=1e-15)


def test_resting_on_the_ground_is_steady():
    plant = Plant(VEH, level_state(0.0, euler=(0.0, 0.0, 0.4)))
    start = list(plant.state)
    for _ in range(2000):
        plant.step([0.0] * 4, (1.0, 1.0, 0.0), dt=DT)
    assert plant.state == start
    assert plant.on_ground and plant.touchdown is None


def test_drop_touchdown_rest_and_liftoff():
    plant = Plant(VEH, level_state(1.0))
    steps = 0
    while plant.touchdown is None and steps < 2000:
        plant.step([0.0] * 4, dt=DT)
        steps += 1
    td = plant.touchdown
    assert td is not None
    assert td.time == pytest.approx(math.sqrt(2.0 / G), abs=2 * DT)
    assert td.vertical_speed == pytest.approx(math.sqrt(2.0 * G), abs=2 * G * DT)
    assert td.horizontal_speed == pytest.approx(0.0, abs=1e-12)
    for _ in range(1000):
        plant.step([0.0] * 4, dt=DT)
        assert plant.state[2] == 0.0 and plant.state[5] == 0.0
    assert plant.on_ground
    for _ in range(500):  # full thrust: T / m g = 16 / 5.69 lifts it off again
        plant.step([1.0] * 4, dt=DT)
    assert not plant.on_ground
    assert plant.state[2] > 0.5 and plant.state[5] > 0.0


# --- integration accuracy, motors, robustness ------------------------------------------------------

def test_rk4_against_solve_ivp():
    """Constant commands slightly off hover, aero on, constant wind, 2 s: fixed-step RK4 at 1 kHz
    agrees with an adaptive high-order reference."""
    thrusts = tuple(HOVER_T * f for f in (1.004, 1.0, 0.997, 1.001))
    wind = (1.0, -0.5, 0.2)
    y0 = level_state(3.0, velocity=(0.5, 0.2, 0.0), rates=(0.05, -0.03, 0.1))
    state = list(y0)
    for _ in range(2000):
        state = rk4_step(state, thrusts, wind, VEH, DT)
    ref = solve_ivp(lambda t, y: state_derivative(y, thrusts, wind, VEH), (0.0, 2.0), y0,
                    method="DOP853", rtol=1e-10, atol=1e-12)
    assert ref.success
    final = ref.y[:, -1]
    assert np.max(np.abs(final - y0)) > 0.1  # it went somewhere
    assert np.max(np.abs(np.array(state) - final)) < 1e-8  # (explicit Euler: 2e-3)


def test_motor_first_order_lag():
    params = default_sim_params().as_dict()
    params["SIM_MOT_TAU"] = 0.03
    sim = Simulation(params, initial_state=level_state(20.0))
    w0 = sim.plant.rotor_speed[0]
    assert w0 == pytest.approx(command_for(sim.vehicle.mass * G / 4, sim.vehicle))
    tau, dt = 0.03, sim.dt
    for k in range(1, 151):
        sim.step([1.0] * 4)
        fraction = (sim.plant.rotor_speed[0] - w0) / (1.0 - w0)
        assert fraction == pytest.approx(1.0 - math.exp(-k * dt / tau), abs=1e-12)
        if k == 30:  # one time constant
            assert fraction == pytest.approx(0.632, abs=1e-3)
    assert sim.plant.thrusts()[0] == pytest.approx(4.0 * sim.plant.rotor_speed[0] ** 2)
    # no lag: the command is applied at once
    params["SIM_MOT_TAU"] = 0.0
    sim = Simulation(params, initial_state=level_state(20.0))
    sim.step([0.8] * 4)
    assert sim.plant.rotor_speed == [0.8] * 4


def test_plant_and_controller_share_the_motor_curve():
    """flightctl.geometry's T = T_max u^2 (rotor_command / rotor_thrust) is the curve the plant
    flies: a commanded thrust is the thrust the plant's rotors give (no lag), for every u."""
    t_max = VEH.thrust_max
    for thrust in (0.0, 0.1, HOVER_T, 2.5, t_max):
        u = rotor_command(thrust, t_max)
        assert u == pytest.approx(command_for(thrust), rel=1e-15, abs=0.0)
        assert rotor_thrust(u, t_max) == pytest.approx(thrust, rel=1e-12, abs=1e-15)
        plant = Plant(VEH, level_state(50.0))
        plant.step([u] * 4, dt=DT)
        assert plant.thrusts() == pytest.approx((thrust,) * 4, rel=1e-12, abs=1e-15)
    # outside [0, T_max] the command clips; a non-finite thrust commands 0
    assert rotor_command(-1.0, t_max) == 0.0 and rotor_command(float("nan"), t_max) == 0.0
    assert rotor_command(2.0 * t_max, t_max) == 1.0 and rotor_command(float("inf"), t_max) == 1.0


def test_the_motor_curves_four_rotor_path_is_rotor_command_bit_for_bit():
    """MotorCurve.commands maps four thrusts inside (0, T_max) on a path of its own: the same bits
    as rotor_command, and any set with one thrust outside (or NaN) takes rotor_command itself."""
    from flightctl.geometry import MotorCurve
    t_max = VEH.thrust_max
    curve = MotorCurve(t_max)
    rng = np.random.default_rng(7)
    sets = [list(rng.uniform(1e-9, t_max * (1 - 1e-12), 4)) for _ in range(200)]
    sets += [[0.0, 1.0, 2.0, 3.0], [1.0, t_max, 2.0, 3.0], [1.0, 2.0, float("nan"), 3.0], [-1.0, 2.0, 3.0, 9e9]]
    for thrusts in sets:
        assert curve.commands(thrusts) == [rotor_command(t, t_max) for t in thrusts]
    assert curve.commands([1.0, 2.0, float("nan"), 3.0])[2] == 0.0


def test_non_finite_rotor_commands_never_reach_the_physics():
    plant = Plant(VEH, level_state(50.0))
    for _ in range(200):
        plant.step([float("nan"), float("inf"), -float("inf"), 0.6], dt=DT)
        assert all(math.isfinite(v) for v in plant.state)
        assert all(0.0 <= w <= 1.0 for w in plant.rotor_speed)
    assert plant.rotor_speed[0] == 0.0 and plant.rotor_speed[3] == 0.6
    sim = Simulation(default_sim_params().as_dict(), initial_state=level_state(8.0))
    for _ in range(100):
        sim.step([float("nan")] * 4)
    assert all(math.isfinite(v) for v in sim.plant.state)


def test_fused_derivative_equals_the_readable_equations():
    """state_derivative fuses eq 4-15 for speed; it must equal aerodynamic_disturbance + eq 4 + Euler's equations."""
    import random
    from flightctl.rotations import mat_vec, quat_to_matrix
    from sim_bridge.physics.aero import aerodynamic_disturbance
    from sim_bridge.physics.plant import trim_state
    rng = random.Random(7)
    for frame in ("plus", "x"):
        v = VehicleParams(frame=frame, inertia=(0.01, 0.015, 0.02))
        for _ in range(50):
            s = trim_state((1.0, 0.0, rng.uniform(0.0, 2.0)), [rng.uniform(-2, 2) for _ in range(3)],
                           [rng.uniform(-0.5, 0.5) for _ in range(3)], [rng.uniform(-1, 1) for _ in range(3)])
            thrusts = [rng.uniform(0.0, 4.0) for _ in range(4)]
            wind = [rng.uniform(-3, 3) for _ in range(3)]
            rot = quat_to_matrix(tuple(s[6:10]))
            (fx, fy, fz), (tx, ty, tz) = aerodynamic_disturbance(v, rot, tuple(s[3:6]), tuple(s[10:13]), wind, thrusts, s[2])
            total, a, b, c = rotor_wrench(v, thrusts)
            acc = mat_vec(rot, (fx, fy, total + fz))
            i = v.inertia
            wx, wy, wz = s[10:13]
            gyro = ((i[2] - i[1]) * wy * wz, (i[0] - i[2]) * wz * wx, (i[1] - i[0]) * wx * wy)
            expected = [acc[0] / v.mass, acc[1] / v.mass, acc[2] / v.mass - 9.81,
                        (a + tx - gyro[0]) / i[0], (b + ty - gyro[1]) / i[1], (c + tz - gyro[2]) / i[2]]
            d = state_derivative(s, thrusts, wind, v)
            assert d[3:6] + d[10:13] == pytest.approx(expected, abs=1e-12)
