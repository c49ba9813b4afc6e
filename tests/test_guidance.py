"""Guidance loop (section 3.1) with the corrections of docs/paper_corrections.md of eq 30-33, the tilt clamp,
and the trim start on the reference."""
import math

import numpy as np
import pytest

from flightctl.constants import GRAVITY_MPS2 as G
from flightctl.control.guidance import Guidance, GuidanceGains
from flightctl.control.quad import QuadController
from flightctl.control.types import Measurement, Reference
from flightctl.flatness import attitude_from_acceleration, attitude_reference_derivatives
from flightctl.param_decls import default_params
from flightctl.rotations import body_rates_to_euler_rates, quat_to_euler
from flightctl.trajectory import PaperTrajectory
from sim_bridge.simulation import trim_on_reference

pytestmark = pytest.mark.unit


def eq1_horizontal(phi, theta, psi, thrust_per_mass):
    """Rows 1-2 of eq 1 (no disturbance): the horizontal acceleration of attitude and T/m."""
    cphi, sphi, sth = math.cos(phi), math.sin(phi), math.sin(theta)
    cpsi, spsi = math.cos(psi), math.sin(psi)
    return (thrust_per_mass * (cphi * sth * cpsi + sphi * spsi),
            thrust_per_mass * (cphi * sth * spsi - sphi * cpsi))


@pytest.mark.parametrize("psi", [0.0, 0.4, -1.1, 2.0, math.pi, -3.0])
@pytest.mark.parametrize("ax, ay", [(1.2, -0.7), (-2.0, 0.3), (0.0, 1.5), (0.5, 0.0)])
def test_attitude_from_acceleration_inverts_eq1(ax, ay, psi):
    thrust_per_mass = math.sqrt(ax * ax + ay * ay + G * G)
    phi, theta = attitude_from_acceleration(ax, ay, thrust_per_mass, psi)
    assert eq1_horizontal(phi, theta, psi, thrust_per_mass) == pytest.approx((ax, ay), abs=1e-12)
    # and eq 1's third row then gives exactly the gravity compensation
    assert thrust_per_mass * math.cos(phi) * math.cos(theta) == pytest.approx(G, rel=1e-12)


def test_signs_at_zero_yaw():
    """NWU/FLU: accelerating north (+x) needs the nose down, a positive pitch about +y; going
    west (+y) needs the left side down, a negative roll about +x."""
    phi, theta = attitude_from_acceleration(1.0, 0.0, G, 0.0)
    assert theta > 0.0 and phi == pytest.approx(0.0, abs=1e-15)
    phi, theta = attitude_from_acceleration(0.0, 1.0, G, 0.0)
    assert phi < 0.0 and theta == pytest.approx(0.0, abs=1e-15)


def angles_along(traj, t, thrust_per_mass):
    a = traj.sample(t).acceleration
    return attitude_from_acceleration(a[0], a[1], thrust_per_mass, 0.0)


@pytest.mark.parametrize("t", [0.0, 1.3, 2.5, 4.1, 7.7])
@pytest.mark.parametrize("amplitude", [1.0, 15.0])
def test_reference_derivatives_match_finite_differences(t, amplitude):
    """Eq 32-33 re-derived (psi = 0, T/m constant) against central differences of eq 31 as
    corrected, along the paper trajectory's acceleration (scaled up to exercise large angles)."""
    base = PaperTrajectory()

    class Scaled:
        def sample(self, tt):
            r = base.sample(tt)
            return Reference(r.position, r.velocity, tuple(amplitude * c for c in r.acceleration),
                             tuple(amplitude * c for c in r.jerk), tuple(amplitude * c for c in r.snap))

    traj = Scaled()
    thrust_per_mass = 10.5  # held constant, as the derivation assumes
    ref = traj.sample(t)
    phi, theta = angles_along(traj, t, thrust_per_mass)
    dphi, dtheta, ddphi, ddtheta = attitude_reference_derivatives(phi, theta, ref.jerk, ref.snap,
                                                                  thrust_per_mass)
    h = 1e-3
    (p_m, t_m), (p_p, t_p) = angles_along(traj, t - h, thrust_per_mass), angles_along(traj, t + h, thrust_per_mass)
    assert dphi == pytest.approx((p_p - p_m) / (2 * h), abs=1e-6)
    assert dtheta == pytest.approx((t_p - t_m) / (2 * h), abs=1e-6)
    assert ddphi == pytest.approx((p_p - 2 * phi + p_m) / h ** 2, abs=1e-5)
    assert ddtheta == pytest.approx((t_p - 2 * theta + t_m) / h ** 2, abs=1e-5)
    if amplitude > 1.0:
        assert abs(dphi) + abs(dtheta) > 0.1 and abs(phi) + abs(theta) > 0.3  # large, moving angles


def test_tilt_clamp_limits_a_huge_position_error():
    params = default_params().as_dict()
    tilt_max = float(params["GDN_TILT_MAX"])
    guidance = Guidance(GuidanceGains(kp=params["GDN_KP_XY"], kd=params["GDN_KD_XY"],
                                      tilt_max=tilt_max))
    ref = PaperTrajectory().sample(1.0)
    for offset, psi in (((-500.0, 200.0), 0.0), ((300.0, 300.0), 0.8), ((0.0, -1e4), -2.0)):
        position = (ref.position[0] + offset[0], ref.position[1] + offset[1], ref.position[2])
        att = guidance.update(ref, position, ref.velocity, psi)
        phi, theta = att.xi[1], att.xi[2]
        tilt = math.acos(math.cos(phi) * math.cos(theta))  # angle of body z from the vertical
        assert att.tilt_clamped
        assert tilt == pytest.approx(tilt_max, abs=1e-9)
        assert att.xi_dot[1:3] == (0.0, 0.0) and att.xi_ddot[1:3] == (0.0, 0.0)
        # it still pushes towards the reference
        a = np.array(att.acceleration[:2])
        assert a @ -np.array(offset) > 0.0
        assert a / np.linalg.norm(a) == pytest.approx(-np.array(offset) / np.linalg.norm(offset), abs=1e-3)
    # a small error is not clamped and the PD + feed-forward is exact
    att = guidance.update(ref, (ref.position[0] + 0.1, ref.position[1], ref.position[2]),
                          ref.velocity, 0.0)
    assert not att.tilt_clamped
    assert att.acceleration[0] == pytest.approx(ref.acceleration[0] - 4.0 * 0.1)
    assert att.acceleration[1] == pytest.approx(ref.acceleration[1])


@pytest.mark.parametrize("t0", [0.0, 3.3])
def test_trim_start_is_what_guidance_commands(t0):
    """docs/paper_corrections.md: start on the reference with the attitude (and rates) the guidance commands
    for zero tracking error; the inner loop then sees e = 0 and e_dot = 0."""
    traj = PaperTrajectory()
    ref = traj.sample(t0)
    state = trim_on_reference(ref)
    assert state[0:3] == list(ref.position) and state[3:6] == list(ref.velocity)
    phi, theta, psi = quat_to_euler(state[6:10])
    dphi, dtheta, dpsi = body_rates_to_euler_rates(phi, theta, state[10:13])
    att = Guidance(GuidanceGains()).update(ref, ref.position, ref.velocity, psi)
    assert (ref.position[2], phi, theta, psi) == pytest.approx(att.xi, abs=1e-12)
    assert (ref.velocity[2], dphi, dtheta, dpsi) == pytest.approx(att.xi_dot, abs=1e-12)
    assert abs(phi) + abs(theta) > 0.01  # the paper's start is not level
    # the full controller on that state: zero tracking error, near-trim thrust
    ctrl = QuadController(default_params().as_dict())
    out = ctrl.step(Measurement(tuple(state[0:3]), tuple(state[3:6]), tuple(state[6:10]),
                                tuple(state[10:13])), ref, 0.001)
    assert ctrl.inner.status.error == pytest.approx([0.0] * 4, abs=1e-12)
    assert ctrl.inner.status.filtered_error == pytest.approx([0.0] * 4, abs=1e-10)
    assert not out.saturated
    total = sum(out.thrusts) * math.cos(phi) * math.cos(theta)
    assert total == pytest.approx(0.58 * G, rel=0.02)
