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
from flightctl.control.px4_pid import Px4CascadedPid
from flightctl.control.quad import QuadController, ndo_gains_from_params
from flightctl.control.rates import translational_divider
from flightctl.control.types import (ControllerStatus, ControlOutput, LearningLoopStatus, Measurement,
                                    measurement_is_valid, measurement_problem)
from flightctl.geometry import rotor_command
from flightctl.param_decls import default_params
from flightctl.rotations import euler_to_quat
from flightctl.trajectory import Hover, PaperTrajectory

pytestmark = pytest.mark.unit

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
    ctrl = QuadController(default_params().as_dict())
    good = dict(position=(0.0, 0.0, 8.0), velocity=(0.0, 0.0, 0.0),
                quaternion=euler_to_quat(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0))
    for k in range(40):
        m = dict(good)
        if k in (0, 5, 20):
            for name in (good if field == "all" else [field]):
                m[name] = tuple(NAN for _ in good[name])
        out = ctrl.step(Measurement(**m), traj.sample(k * 0.001), 0.001)
        check_thrusts(out.thrusts)
        assert all(math.isfinite(c) and 0.0 <= c <= 1.0 for c in out.rotor_commands)
        assert out.rotor_commands == pytest.approx([math.sqrt(t / 4.0) for t in out.thrusts])


def test_controller_recovers_after_one_nan_measurement():
    traj = Hover((0.0, 0.0, 8.0), 10.0)
    ctrl = QuadController(default_params().as_dict())
    good = Measurement((0.0, 0.0, 8.0), (0.0, 0.0, 0.0), euler_to_quat(0.0, 0.0, 0.0),
                       (0.0, 0.0, 0.0))
    bad = Measurement((0.0, 0.0, 8.0), (0.0, 0.0, 0.0), (NAN,) * 4, (0.0, 0.0, 0.0))
    for k in range(5):
        ctrl.step(good, traj.sample(k * 0.001), 0.001)
    ctrl.step(bad, traj.sample(0.005), 0.001)
    assert ctrl.status().rejected_measurements == 1
    for k in range(6, 206):
        out = ctrl.step(good, traj.sample(k * 0.001), 0.001)
    assert ctrl.inner.state_is_finite() and ctrl.state_is_finite()
    assert out.thrusts == pytest.approx([0.58 * 9.81 / 4] * 4, rel=0.1)


def test_measurement_validity_is_on_the_quaternion_norm():
    """| |q| - 1 | <= q_tol (the norm, not its square): 1.0008 passes at 1e-3 although
    |q|^2 - 1 = 0.0016 does not; the reasons are the guard's names."""
    def m(q, position=(0.0, 0.0, 8.0)):
        return Measurement(position, (0.0, 0.0, 0.0), q, (0.0, 0.0, 0.0))
    assert measurement_is_valid(m((1.0008, 0.0, 0.0, 0.0)))                  # default q_tol 1e-3
    assert measurement_problem(m((1.0012, 0.0, 0.0, 0.0))) == "quaternion"
    assert measurement_problem(m((0.0, 0.0, 0.0, 0.9989))) == "quaternion"
    assert measurement_is_valid(m((0.0, 0.6, 0.0, 0.8)))
    assert measurement_is_valid(m((1.05, 0.0, 0.0, 0.0)), q_tol=0.06)
    assert not measurement_is_valid(m((1.05, 0.0, 0.0, 0.0)), q_tol=0.04)
    assert measurement_problem(m((1.0, 0.0, 0.0, 0.0))) == ""
    assert measurement_problem(m((NAN, 0.0, 0.0, 0.0))) == "non_finite"
    assert measurement_problem(m((1.0, 0.0, 0.0, 0.0), (0.0, float("inf"), 8.0))) == "non_finite"
    assert measurement_problem(m((1.0, 0.0, 0.0))) == "non_finite"            # three numbers
    assert measurement_problem(Measurement(None, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3)) == "non_finite"


@pytest.mark.parametrize("make", [QuadController, lambda p: Px4CascadedPid(p, "px4")])
def test_controllers_check_the_quaternion_with_fs_q_tol(make):
    """A controller rejects (holds) a sample by the parameters' FS_Q_TOL."""
    q = (1.005, 0.0, 0.0, 0.0)  # | |q| - 1 | = 0.005
    sample = Measurement((0.0, 0.0, 8.0), (0.0, 0.0, 0.0), q, (0.0, 0.0, 0.0))
    ref = Hover((0.0, 0.0, 8.0), 10.0).sample(0.0)
    for tol, rejected in ((0.01, 0), (0.001, 1)):
        c = make({**default_params().as_dict(), "FS_Q_TOL": tol})
        c.step(sample, ref, 0.001)
        assert c.status().rejected_measurements == rejected


def hover_thrusts(yaw_ref, yaw_measured):
    ctrl = QuadController(default_params().as_dict())
    m = Measurement((0.0, 0.0, 8.0), (0.0, 0.0, 0.0), euler_to_quat(0.0, 0.0, yaw_measured),
                    (0.0, 0.0, 0.0))
    return ctrl.step(m, Hover((0.0, 0.0, 8.0), 10.0, yaw=yaw_ref).sample(0.0), 0.001).thrusts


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


def test_state_is_finite_reports_a_poisoned_state_after_the_next_step():
    """flightctl/control/ndo.py: state_is_finite() is the flag of the last step(); a state made
    non-finite from outside between steps is reported by the step after (every state reaches
    eq 25 or is summed there), and reset() clears it."""
    xi, zero = [8.0, 0.0, 0.0, 0.0], [0.0] * 4
    for name in ("xi_hat", "xi_hat_dot", "eta", "error_integral", "observer_error_integral", "weights"):
        ctrl, _ = paper_model_ndo()
        for _ in range(3):
            ctrl.step(xi, zero, xi, zero, zero, 0.001)
        assert ctrl.state_is_finite()
        if name == "weights":
            ctrl.weights[0, 1] = NAN
        else:
            getattr(ctrl, name)[1] = NAN
        assert ctrl.state_is_finite(), name  # not yet: the flag is the last step's
        check_thrusts(ctrl.step(xi, zero, xi, zero, zero, 0.001))
        assert not ctrl.state_is_finite(), name
        ctrl.reset()
        assert ctrl.state_is_finite()
        ctrl.step(xi, zero, xi, zero, zero, 0.001)
        assert ctrl.state_is_finite(), name


# --- the controller contract (flightctl.control.types.Controller) ----------------------------------

CONTROLLER_KINDS = {"ndo": lambda p: QuadController(p), "px4_pid": lambda p: Px4CascadedPid(p, "px4")}
CONTRACT_REF = Hover((0.5, -0.3, 8.0), 10.0, yaw=0.2).sample(0.0)
# near the reference, slightly off in every state: a step that really computes something, with
# every rotor inside its range
CONTRACT_M = Measurement((0.51, -0.305, 7.99), (0.01, -0.005, 0.004),
                         euler_to_quat(0.002, -0.003, 0.203), (0.004, -0.002, 0.001))


def contract_controller(kind):
    return CONTROLLER_KINDS[kind](default_params().as_dict())


def check_output(out):
    assert isinstance(out, ControlOutput)
    assert len(out.rotor_commands) == 4 and len(out.thrusts) == 4
    assert all(math.isfinite(u) and 0.0 <= u <= 1.0 for u in out.rotor_commands)
    assert out.rotor_commands == [rotor_command(t, 4.0) for t in out.thrusts]


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_controller_contract(kind):
    c = contract_controller(kind)
    out = c.step(CONTRACT_M, CONTRACT_REF, 0.001, freeze=False)
    check_output(out)
    assert out.reference is CONTRACT_REF
    assert not out.saturated
    st = c.status()
    assert isinstance(st, ControllerStatus) and st.kind == c.kind == kind
    assert st.rejected_measurements == 0
    if kind == "ndo":
        assert isinstance(st.inner, LearningLoopStatus) and len(st.inner.observer_error) == 4
        assert isinstance(st.translational, LearningLoopStatus)  # TRN_EN = 1 by default
        assert st.translational_updates == 1
    else:
        assert st.inner is None and st.translational is None
    assert c.state_is_finite()
    for k in range(1, 50):  # and on along the mission, frozen or not
        check_output(c.step(CONTRACT_M, PaperTrajectory().sample(k * 0.001), 0.001, freeze=k % 2 == 0))
    assert c.state_is_finite()


@pytest.mark.parametrize("kind", ["ndo", "px4_pid"])
def test_reset_then_step_equals_a_fresh_controllers_first_step(kind):
    first = contract_controller(kind).step(CONTRACT_M, CONTRACT_REF, 0.001)
    c = contract_controller(kind)
    away = Measurement((0.4, 0.3, 7.5), (0.6, -0.4, 0.3), euler_to_quat(0.1, 0.05, 0.3), (0.2, -0.1, 0.1))
    traj = PaperTrajectory()
    for k in range(300):
        c.step(away, traj.sample(k * 0.001), 0.001)
    c.reset()
    again = c.step(CONTRACT_M, CONTRACT_REF, 0.001)
    assert again.thrusts == first.thrusts and again.rotor_commands == first.rotor_commands
    assert again.attitude_reference == first.attitude_reference
    assert c.state_is_finite()


def test_reset_then_step_equals_a_fresh_first_step_in_the_paper_architecture():
    """The same with TRN_EN = 0 (no command filter to start): exact."""
    p = {**default_params().as_dict(), "TRN_EN": 0}
    first = QuadController(p).step(CONTRACT_M, CONTRACT_REF, 0.001)
    c = QuadController(p)
    traj = PaperTrajectory()
    for k in range(300):
        c.step(Measurement((0.4, 0.3, 7.5), (0.6, -0.4, 0.3), euler_to_quat(0.1, 0.05, 0.3),
                           (0.2, -0.1, 0.1)), traj.sample(k * 0.001), 0.001)
    c.reset()
    again = c.step(CONTRACT_M, CONTRACT_REF, 0.001)
    assert again.thrusts == first.thrusts and again.attitude_reference == first.attitude_reference


@pytest.mark.parametrize("name, value", [("NN_HIDDEN", 21), ("NN_SEED", 2), ("TRN_HIDDEN", 21),
                                         ("TRN_SEED", 5), ("LOOP_RATE_HZ", 500.0),
                                         ("TRN_RATE_HZ", 300.0)])
def test_quad_controller_refuses_a_change_it_cannot_take(name, value):
    p = default_params().as_dict()
    c = QuadController(p)
    c.step(CONTRACT_M, CONTRACT_REF, 0.001)
    assert p[name] != value
    with pytest.raises(ValueError):
        c.apply_params({**p, name: value})
    assert c.params == p  # nothing changed
    fresh = QuadController(p)
    fresh.step(CONTRACT_M, CONTRACT_REF, 0.001)
    # and the controller flies on exactly as one that was never asked
    assert c.step(CONTRACT_M, CONTRACT_REF, 0.001).thrusts == fresh.step(CONTRACT_M, CONTRACT_REF, 0.001).thrusts


def test_translational_divider():
    assert translational_divider(1000, 250) == 4
    assert translational_divider(1000, 1000) == 1
    assert translational_divider(250, 250) == 1
    for loop_hz, trn_hz in ((250, 500), (1000, 300), (1000, 1500)):
        with pytest.raises(ValueError):
            translational_divider(loop_hz, trn_hz)
    p = default_params().as_dict()
    assert (p["LOOP_RATE_HZ"], p["TRN_RATE_HZ"]) == (1000.0, 250.0)  # the declared defaults: 4
    with pytest.raises(ValueError):
        QuadController({**p, "LOOP_RATE_HZ": 250.0, "TRN_RATE_HZ": 500.0})


def test_one_translational_update_per_step_when_the_rates_are_equal():
    c = QuadController({**default_params().as_dict(), "LOOP_RATE_HZ": 250.0, "TRN_RATE_HZ": 250.0,
                        "TRN_EN": 1})
    traj = PaperTrajectory()
    for k in range(37):
        c.step(CONTRACT_M, traj.sample(k / 250.0), 1.0 / 250.0)
        assert c.status().translational_updates == k + 1
    # and at the defaults (1000 / 250 Hz) one every 4 steps
    c = QuadController(default_params().as_dict())
    for k in range(37):
        c.step(CONTRACT_M, traj.sample(k * 0.001), 0.001)
    assert c.status().translational_updates == 10  # steps 0, 4, ..., 36
