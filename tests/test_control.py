"""The controller's pure core: nominal model (eq 1-4 as eq 16), ELM basis (eq 23), the composite
learning NN + DO update laws (eq 17-29, eq 27 read through eq 28-29), freezing, bounds, reset and
NaN safety."""
import math

import numpy as np
import pytest

from flightctl.constants import GRAVITY_MPS2 as G
from flightctl.control.elm import ExtremeLearningMachine
from flightctl.control.model import AttitudeAltitudeModel, NominalVehicle
from flightctl.control.ndo import CompositeLearningNdo, NdoGains
from flightctl.control.quad import Measurement, QuadController, ndo_gains_from_params
from flightctl.param_decls import default_params
from flightctl.rotations import euler_to_quat
from flightctl.trajectory import Hover, PaperTrajectory

NAN = float("nan")


# --- nominal model ------------------------------------------------------------------------------

ATTITUDES = [(8.0, 0.0, 0.0, 0.0), (2.0, 0.3, -0.2, 0.5), (5.0, -0.5, 0.4, -2.0),
             (1.0, 0.1, 0.6, 3.0)]


@pytest.mark.parametrize("frame", ["plus", "x"])
@pytest.mark.parametrize("xi", ATTITUDES)
def test_solve_input_inverts_apply_input(frame, xi):
    model = AttitudeAltitudeModel(NominalVehicle(frame=frame))
    rng = np.random.default_rng(3)
    for _ in range(5):
        v = rng.normal(0.0, [3.0, 20.0, 20.0, 5.0]).tolist()
        u = model.solve_input(xi, v)
        assert np.allclose(model.apply_input(xi, u), v, rtol=1e-12, atol=1e-10)   # B B^-1 = I
        thrusts = rng.uniform(0.0, 4.0, 4).tolist()
        assert np.allclose(model.solve_input(xi, model.apply_input(xi, thrusts)), thrusts,
                           rtol=1e-12, atol=1e-10)                                 # B^-1 B = I


def test_vertical_row_of_b_is_eq1():
    """z row: B u = cos(phi) cos(theta) T / m (eq 1); angle rows: tau / I (eq 2)."""
    vehicle = NominalVehicle()
    model = AttitudeAltitudeModel(vehicle)
    xi = (3.0, 0.3, -0.2, 1.0)
    thrusts = (1.0, 1.5, 2.0, 0.5)
    b_u = model.apply_input(xi, thrusts)
    l, k_m = vehicle.arm_length, vehicle.yaw_moment_coeff
    assert b_u[0] == pytest.approx(math.cos(0.3) * math.cos(-0.2) * 5.0 / vehicle.mass, rel=1e-14)
    assert b_u[1] == pytest.approx(l * (1.5 - 0.5) / 0.01, rel=1e-14)
    assert b_u[2] == pytest.approx(l * (2.0 - 1.0) / 0.01, rel=1e-14)
    assert b_u[3] == pytest.approx(k_m * (1.0 - 1.5 + 2.0 - 0.5) / 0.02, rel=1e-14)


@pytest.mark.parametrize("frame", ["plus", "x"])
def test_hover_trim_balances_gravity(frame):
    model = AttitudeAltitudeModel(NominalVehicle(frame=frame))
    xi, xi_dot = (8.0, 0.0, 0.0, 0.7), (0.0, 0.0, 0.0, 0.0)
    u = model.trim_input()
    assert u == pytest.approx((0.58 * G / 4,) * 4)
    total = [f + b for f, b in zip(model.drift(xi, xi_dot), model.apply_input(xi, u))]
    assert total == pytest.approx([0.0] * 4, abs=1e-12)
    assert model.solve_input(xi, [G, 0.0, 0.0, 0.0]) == pytest.approx(u, rel=1e-12)


def test_drift_is_eq2_gyroscopic_column():
    model = AttitudeAltitudeModel(NominalVehicle(inertia=(0.01, 0.02, 0.03)))
    f = model.drift((1.0, 0.1, 0.2, 0.3), (0.5, 1.0, -2.0, 3.0))
    assert f == pytest.approx([-G, -2.0 * 3.0 * (0.02 - 0.03) / 0.01,
                               1.0 * 3.0 * (0.03 - 0.01) / 0.02, -2.0 * 1.0 * (0.01 - 0.02) / 0.03])


def test_saturate_clips_and_zeroes_non_finite():
    model = AttitudeAltitudeModel(NominalVehicle())
    assert model.saturate([1.0, 2.0, 3.0, 3.5]) == ([1.0, 2.0, 3.0, 3.5], False)
    assert model.saturate([-1.0, 5.0, NAN, float("inf")]) == ([0.0, 4.0, 0.0, 4.0], True)


# --- ELM ------------------------------------------------------------------------------------------

SCALE = AttitudeAltitudeModel(NominalVehicle()).network_input_scale


def test_elm_features_are_sigmoids_in_open_unit_interval():
    net = ExtremeLearningMachine(8, 20, SCALE, seed=1)
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = rng.uniform(-3.0, 3.0, 8) * np.array(SCALE)
        mu = net.features(x)
        assert mu.shape == (20,)
        assert np.all(mu > 0.0) and np.all(mu < 1.0)
        expected = 1.0 / (1.0 + np.exp(-(net.input_weights @ (x / np.array(SCALE)) + net.bias)))
        assert np.allclose(mu, expected, rtol=1e-12)
    assert np.all(np.abs(net.input_weights) <= 1.0) and np.all(np.abs(net.bias) <= 1.0)


def test_elm_is_deterministic_per_seed():
    x = [8.0, 0.1, -0.1, 0.0, 1.4, 1.5, 1.3, 1.6]
    a = ExtremeLearningMachine(8, 20, SCALE, seed=7).features(x)
    b = ExtremeLearningMachine(8, 20, SCALE, seed=7).features(x)
    c = ExtremeLearningMachine(8, 20, SCALE, seed=8).features(x)
    assert np.array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-2


# --- the update laws on a double integrator --------------------------------------------------------

class DoubleIntegrator:
    """xi_ddot = u + d: F = 0, B = I, no saturation (or a symmetric clip when ``limit`` is set)."""

    def __init__(self, n, limit=None):
        self.n = n
        self.limit = limit
        self.network_input_scale = (1.0,) * n

    def trim_input(self):
        return (0.0,) * self.n

    def drift(self, xi, xi_dot):
        return [0.0] * self.n

    def apply_input(self, xi, u):
        return list(u)

    def solve_input(self, xi, v):
        return list(v)

    def saturate(self, u):
        if self.limit is None:
            return list(u), False
        out = [max(-self.limit, min(self.limit, x)) for x in u]
        return out, out != list(u)

    def network_inputs(self, xi, u_prev):
        return list(xi)


D_TRUE = np.array([2.0, -1.0])


def gains(**kw):
    base = dict(lambda1=(2.5, 2.5), lambda2=(0.875, 0.875), k1=(200.0, 200.0), k2=(50.0, 50.0),
                k3=(20.0, 20.0), k4=(1.0, 1.0), gamma=60.0, sigma_w=0.001, use_integral=False)
    base.update(kw)
    return NdoGains(**base)


def fly(g, seconds=6.0, dt=0.001, d=D_TRUE, limit=None, hook=None, amplitude=0.3):
    """Euler-integrate xi_ddot = u + d at 1 kHz tracking xi_des(t) = A sin(t) on both axes."""
    ctrl = CompositeLearningNdo(DoubleIntegrator(2, limit), g, n_hidden=20, seed=1)
    xi, xi_dot = np.zeros(2), np.zeros(2)
    errors = []
    for k in range(int(round(seconds / dt))):
        t = k * dt
        ref = amplitude * math.sin(t)
        u = np.array(ctrl.step(xi.tolist(), xi_dot.tolist(), [ref] * 2,
                               [amplitude * math.cos(t)] * 2, [-ref] * 2, dt))
        if hook is not None:
            hook(ctrl)
        xi_dot = xi_dot + dt * (u + d)
        xi = xi + dt * xi_dot
        errors.append(np.abs(xi - amplitude * math.sin(t + dt)))
    errors = np.array(errors)
    return ctrl, errors[-500:].max(axis=0)  # worst error over the last 0.5 s


def test_nn_and_do_learn_a_constant_disturbance():
    ctrl, err_full = fly(gains())
    estimate = np.array(ctrl.status.nn_estimate) + np.array(ctrl.status.disturbance_estimate)
    assert np.allclose(estimate, D_TRUE, rtol=0.03)
    _, err_pd = fly(gains(use_nn=False, use_do=False))
    # PD with the same gains: e -> d / (k1 lambda1) = 0.004, 0.002
    assert np.allclose(err_pd, np.abs(D_TRUE) / (200.0 * 2.5), rtol=0.1)
    assert np.all(err_full < 0.05 * err_pd)


def test_nn_alone_reduces_the_error():
    ctrl, err_nn = fly(gains(use_do=False))
    _, err_pd = fly(gains(use_nn=False, use_do=False))
    assert ctrl.status.disturbance_estimate == [0.0, 0.0]
    assert np.allclose(ctrl.status.nn_estimate, D_TRUE, rtol=0.05)
    assert np.all(err_nn < 0.2 * err_pd)


@pytest.mark.parametrize("composite", [True, False])
def test_do_alone_converges_to_the_disturbance(composite):
    observer_errors = []
    ctrl, err = fly(gains(use_nn=False, use_composite=composite), seconds=10.0, amplitude=0.0,
                    hook=lambda c: observer_errors.append(np.abs(c.status.observer_error)))
    st = ctrl.status
    assert st.nn_estimate == [0.0, 0.0]
    assert np.allclose(st.disturbance_estimate, D_TRUE, rtol=0.02)
    # e_D -> 0: it rises while D_hat is learned, then decays (slowly: the lambda2 integral of
    # eq 21 gives the observer-error filter a pole near -0.42 1/s)
    peak = np.max(observer_errors, axis=0)
    assert np.all(peak > 5e-4)
    assert np.all(np.abs(st.observer_error) < 0.05 * peak)
    assert np.all(np.abs(st.filtered_observer_error) < 1e-5)  # s_D -> (D_hat - d) / k1 -> 0
    assert np.all(err < 5e-5)
    # and while tracking a moving reference, D_hat still converges
    moving, _ = fly(gains(use_nn=False, use_composite=composite), seconds=8.0)
    assert np.allclose(moving.status.disturbance_estimate, D_TRUE, rtol=0.02)


def test_filtered_observer_error_measures_the_unlearned_disturbance():
    """Eq 21-22: s_D settles at (Delta_hat + D_hat - d) / k1: -d / k1 with nothing learning,
    ~0 once the DO has learned d."""
    on, _ = fly(gains(use_nn=False), seconds=8.0)
    off, _ = fly(gains(use_nn=False, use_do=False), seconds=8.0)
    assert np.allclose(off.status.filtered_observer_error, -D_TRUE / 200.0, rtol=0.02)
    assert np.all(np.abs(on.status.filtered_observer_error) < 0.01 * np.abs(D_TRUE) / 200.0)


def test_adaptation_freezes_while_saturated():
    """A clip at |u| <= 0.5 against d = (2, -1): saturated on every step, W, eta, int(e) frozen."""
    frozen_states = []

    def record(ctrl):
        assert ctrl.status.saturated
        frozen_states.append((ctrl.weights.copy(), list(ctrl.eta), list(ctrl.error_integral)))

    fly(gains(use_integral=True), seconds=0.5, limit=0.5, hook=record)
    assert len(frozen_states) == 500
    for w, eta, integral in frozen_states:
        assert not np.any(w) and eta == [0.0, 0.0] and integral == [0.0, 0.0]
    # the same flight without freezing does adapt (the check above can fail)
    ctrl, _ = fly(gains(use_integral=True, freeze_on_saturation=False), seconds=0.5, limit=0.5)
    assert ctrl.weight_norm() > 1e-3 and all(abs(e) > 1e-3 for e in ctrl.eta)
    assert not ctrl.status.frozen and ctrl.status.saturated


def test_weight_norm_bound():
    bound = 1e-3
    norms = []
    fly(gains(weight_norm_max=bound), seconds=1.0, hook=lambda c: norms.append(c.weight_norm()))
    assert max(norms) <= bound * (1.0 + 1e-12)
    assert max(norms) > 0.99 * bound  # the projection is active
    unbounded = []
    fly(gains(), seconds=1.0, hook=lambda c: unbounded.append(c.weight_norm()))
    assert max(unbounded) > 10 * bound


def test_reset_clears_memory():
    ctrl, _ = fly(gains(use_integral=True), seconds=1.0)
    assert ctrl.weight_norm() > 0 and any(ctrl.eta) and any(ctrl.error_integral)
    assert any(ctrl.observer_error_integral)
    ctrl.reset()
    assert not np.any(ctrl.weights)
    assert ctrl.eta == [0.0, 0.0]
    assert ctrl.error_integral == [0.0, 0.0] and ctrl.observer_error_integral == [0.0, 0.0]
    assert ctrl.u_prev == [0.0, 0.0]
    # the next step starts the observer on the measured state again (e_D = 0)
    ctrl.step([0.4, -0.2], [0.1, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], 0.001)
    assert ctrl.status.observer_error == [0.0, 0.0]
    assert ctrl.status.disturbance_estimate == [0.0, 0.0]


def test_reset_makes_a_rerun_identical():
    a, _ = fly(gains(use_integral=True), seconds=0.3)
    w_first = a.weights.copy()
    a.reset()
    xi, xi_dot = np.zeros(2), np.zeros(2)
    for k in range(300):  # same flight as fly() on the reset controller
        t = k * 0.001
        u = np.array(a.step(xi.tolist(), xi_dot.tolist(), [0.3 * math.sin(t)] * 2,
                            [0.3 * math.cos(t)] * 2, [-0.3 * math.sin(t)] * 2, 0.001))
        xi_dot = xi_dot + 0.001 * (u + D_TRUE)
        xi = xi + 0.001 * xi_dot
    assert np.array_equal(a.weights, w_first)


# --- NaN safety -----------------------------------------------------------------------------------

def paper_model_ndo():
    p = default_params().as_dict()
    model = AttitudeAltitudeModel(NominalVehicle())
    return CompositeLearningNdo(model, ndo_gains_from_params(p), n_hidden=20, seed=1), model


def check_thrusts(u, t_max=4.0):
    assert len(u) == 4
    assert all(math.isfinite(t) and 0.0 <= t <= t_max for t in u)


@pytest.mark.parametrize("bad", ["xi", "xi_dot"])
def test_nan_state_never_gives_nan_thrust(bad):
    ctrl, model = paper_model_ndo()
    xi, xi_dot = [8.0, 0.0, 0.0, 0.0], [0.0] * 4
    for k in range(50):
        x, xd = list(xi), list(xi_dot)
        if k in (0, 10, 11, 30):
            (x if bad == "xi" else xd)[k % 4] = NAN
        u = ctrl.step(x, xd, xi, [0.0] * 4, [0.0] * 4, 0.001)
        check_thrusts(u)


@pytest.mark.parametrize("field", ["position", "velocity", "quaternion", "rates", "all"])
def test_nan_measurement_never_gives_nan_rotor_command(field):
    traj = PaperTrajectory()
    ctrl = QuadController(default_params().as_dict(), traj)
    good = dict(position=(0.0, 0.0, 8.0), velocity=(0.0, 0.0, 0.0),
                quaternion=euler_to_quat(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0))
    for k in range(40):
        m = dict(good)
        if k in (0, 5, 20):
            for name in (good if field == "all" else [field]):
                m[name] = tuple(NAN for _ in good[name])
        out = ctrl.step(Measurement(**m), k * 0.001, 0.001)
        check_thrusts(out.thrusts)
        assert all(math.isfinite(c) and 0.0 <= c <= 1.0 for c in out.rotor_commands)
        assert out.rotor_commands == pytest.approx([math.sqrt(t / 4.0) for t in out.thrusts])


def test_controller_recovers_after_one_nan_measurement():
    ctrl = QuadController(default_params().as_dict(), Hover((0.0, 0.0, 8.0), 10.0))
    good = Measurement((0.0, 0.0, 8.0), (0.0, 0.0, 0.0), euler_to_quat(0.0, 0.0, 0.0),
                       (0.0, 0.0, 0.0))
    bad = Measurement((0.0, 0.0, 8.0), (0.0, 0.0, 0.0), (NAN,) * 4, (0.0, 0.0, 0.0))
    for k in range(5):
        ctrl.step(good, k * 0.001, 0.001)
    ctrl.step(bad, 0.005, 0.001)
    for k in range(6, 206):
        out = ctrl.step(good, k * 0.001, 0.001)
    assert ctrl.inner.state_is_finite()
    assert out.thrusts == pytest.approx([0.58 * 9.81 / 4] * 4, rel=0.1)


def hover_thrusts(yaw_ref, yaw_measured):
    ctrl = QuadController(default_params().as_dict(), Hover((0.0, 0.0, 8.0), 10.0, yaw=yaw_ref))
    m = Measurement((0.0, 0.0, 8.0), (0.0, 0.0, 0.0), euler_to_quat(0.0, 0.0, yaw_measured),
                    (0.0, 0.0, 0.0))
    return ctrl.step(m, 0.0, 0.001).thrusts


def test_yaw_error_sign_away_from_the_wrap():
    """Measured yaw 0.015 rad left of (above) the reference: a negative yaw torque, i.e. more
    thrust on rotors 2 and 4 (-k_m) than on 1 and 3 (+k_m)."""
    t = hover_thrusts(0.49, 0.505)
    assert t[1] > t[0] + 1e-3 and t[3] > t[2] + 1e-3
    assert t[0] == t[2] and t[1] == t[3]


def test_yaw_error_is_wrapped_across_pi():
    """The same physical situation as above, 0.015 rad across the +-pi seam."""
    near_seam = hover_thrusts(math.pi - 0.01, -math.pi + 0.005)
    assert near_seam == pytest.approx(hover_thrusts(0.49, 0.505), abs=1e-6)
