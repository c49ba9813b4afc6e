"""Beyond the paper (issue 7): the composite-learning NN + DO on the translational loop.

The second instance of the generic controller on p_ddot = v + Delta_t + D_t (x, y), its tilt
clamp and freezing, the command filter between it and the attitude loop, the wiring in the
quadrotor controller, and closed-loop flights against the PID baselines in the same framework."""
import math

import numpy as np
import pytest

from flightctl.constants import GRAVITY_MPS2 as G
from flightctl.control.quad import QuadController, trn_gains_from_params
from flightctl.control.types import Measurement
from flightctl.control.translational import CommandFilter, TranslationalModel, horizontal_limit
from flightctl.control.ndo import CompositeLearningNdo
from flightctl.param_decls import default_params
from flightctl.rotations import euler_to_quat
from flightctl.trajectory import Hover, PaperTrajectory
from sim_bridge.param_decls import default_sim_params
from sim_bridge.harness.runner import run_flight
from sim_bridge.harness.scenarios import apply_condition
from sim_bridge.harness.variants import VARIANTS

pytestmark = pytest.mark.unit

DT = 0.001
TILT_MAX = 0.6
LIMIT = horizontal_limit(0.0, TILT_MAX)  # g tan(0.6) = 6.7 m/s^2


def declared(**changes):
    p = default_params().as_dict()
    p.update(changes)
    return p


def translational_loop(**changes):
    """The controller's own translational instance and filter, from the declared parameters."""
    p = declared(**changes)
    f = CommandFilter(float(p["TRN_FLT_BW"]))
    model = TranslationalModel(f, TILT_MAX)
    ndo = CompositeLearningNdo(model, trn_gains_from_params(p), n_hidden=int(p["TRN_HIDDEN"]),
                               seed=int(p["TRN_SEED"]))
    return ndo, model, f


def fly_point_mass(force, seconds=8.0, hook=None, freeze=None, offset=(0.0, 0.0), onset=0.5,
                   **changes):
    """p_ddot = a_filtered + d on x, y holding the origin, the force d switched on at ``onset``
    (s); the filter's output is what acts over each step, as the attitude loop gives it to the
    vehicle.  Returns the controller and the position error norm per step."""
    ndo, model, f = translational_loop(**changes)
    d = np.asarray(force, dtype=float)
    p, v = np.array(offset, dtype=float), np.zeros(2)
    f.reset((0.0, 0.0))
    zero = [0.0, 0.0]
    errors = []
    for k in range(int(round(seconds / DT))):
        t = k * DT
        u = ndo.step(p.tolist(), v.tolist(), zero, zero, zero, DT, freeze=bool(freeze and freeze(t)))
        (ax, ay), _, _ = f.step(u, model.limit, DT)
        if hook is not None:
            hook(ndo, t)
        v = v + DT * (np.array([ax, ay]) + (d if t >= onset else 0.0))
        p = p + DT * v
        errors.append(float(np.hypot(*p)))
    return ndo, np.array(errors)


# --- the translational instance -----------------------------------------------------------------

def test_translational_instance_learns_a_constant_horizontal_force():
    force = (0.8, -0.5)  # m/s^2, a steady wind's rotor drag
    ndo, err = fly_point_mass(force)
    st = ndo.status
    estimate = np.array(st.nn_estimate) + np.array(st.disturbance_estimate)
    assert estimate == pytest.approx(force, abs=0.005)           # the lumped estimate converges
    assert np.linalg.norm(st.nn_estimate) > 0.5 * np.linalg.norm(force)  # the network carries most
    peak = err.max()
    assert peak > 1e-3                                           # the force did push the vehicle off
    assert err[-1000:].max() < 0.01 * peak                       # the error shrinks
    # the same loop, gains and filter without NN and DO (its integral also removes a constant
    # force, slowly): the learning about halves the peak and settles several times sooner
    # (measured with the declared Gamma = 3, k4 = 4: peak 0.51 times the PID's, integrated
    # error after 3 s 0.27 times)
    _, err_pid = fly_point_mass(force, TRN_NN_EN=0, TRN_DO_EN=0)
    assert peak < 0.6 * err_pid.max()
    assert err[3000:].sum() < 0.32 * err_pid[3000:].sum()
    assert ndo.state_is_finite()


def test_composite_term_keeps_the_fast_network_stable():
    """With the declared Gamma the network alone, without the k3 s_D terms, oscillates."""
    _, err = fly_point_mass((0.8, -0.5))
    _, err_no_k3 = fly_point_mass((0.8, -0.5), TRN_CL_EN=0)
    assert err_no_k3[-2000:].max() > 3.0 * err[-2000:].max()


def test_tilt_clamp_is_the_saturation_and_freezes_adaptation():
    model = TranslationalModel(None, TILT_MAX)
    assert model.saturate([3.0, -4.0]) == ([3.0, -4.0], False)
    (ax, ay), clamped = model.saturate([30.0, -40.0])
    assert clamped and math.hypot(ax, ay) == pytest.approx(LIMIT, rel=1e-12)
    assert ay / ax == pytest.approx(-4.0 / 3.0)                   # the direction is kept
    assert model.saturate([float("nan"), 1.0]) == ([0.0, 0.0], True)

    states = []

    def record(ndo, t):
        assert ndo.status.saturated and ndo.status.frozen
        states.append((ndo.weights.copy(), list(ndo.eta), list(ndo.error_integral)))

    # 1 m off (a command of -34 m/s^2) while 20 m/s^2 > g tan(0.6) pushes on: clamped throughout
    fly_point_mass((20.0, 0.0), seconds=0.5, hook=record, offset=(1.0, 0.0), onset=0.0)
    assert len(states) == 500
    for w, eta, integral in states:
        assert not np.any(w) and eta == [0.0, 0.0] and integral == [0.0, 0.0]
    # without freezing the same flight winds up
    ndo, _ = fly_point_mass((20.0, 0.0), seconds=0.5, offset=(1.0, 0.0), onset=0.0, TRN_SAT_FRZ=0)
    assert ndo.weight_norm() > 1e-2 and abs(ndo.eta[0]) > 1e-2


def test_freezes_while_a_rotor_saturates():
    """The inner loop's rotor saturation reaches the outer instance as an external freeze."""
    frozen_w = []

    def record(ndo, t):
        if 1.0 <= t < 1.5:
            assert ndo.status.frozen and not ndo.status.saturated
            frozen_w.append(ndo.weights.copy())

    ndo, _ = fly_point_mass((0.8, -0.5), seconds=2.0, hook=record, freeze=lambda t: 1.0 <= t < 1.5)
    assert len(frozen_w) == 500
    assert all(np.array_equal(w, frozen_w[0]) for w in frozen_w)
    assert not np.array_equal(ndo.weights, frozen_w[0])          # and it learns again after


def test_quad_controller_freezes_the_outer_loop_after_rotor_saturation():
    traj = Hover((0.0, 0.0, 8.0), 10.0)
    ctrl = QuadController(declared())
    level = Measurement((0.0, 0.0, 8.0), (0.0, 0.0, 0.0), euler_to_quat(0.0, 0.0, 0.0), (0.0,) * 3)
    ctrl.step(level, traj.sample(0.0), DT)
    assert not ctrl.trans.status.frozen
    # a large attitude error saturates the rotors (k1 = 200); the next outer step is frozen
    tilted = Measurement((0.0, 0.0, 8.0), (0.0, 0.0, 0.0), euler_to_quat(0.3, 0.0, 0.0), (0.0,) * 3)
    assert ctrl.step(tilted, traj.sample(0.001), DT).saturated
    assert ctrl.status().translational_updates == 1
    for k in range(ctrl._trn_divider):                            # up to the outer loop's next step
        ctrl.step(tilted, traj.sample(0.002 + k * DT), DT)
    assert ctrl.status().translational_updates == 2
    assert ctrl.trans.status.frozen and not ctrl.trans.status.saturated
    assert ctrl.status().translational.frozen and not ctrl.status().translational.saturated
    assert ctrl.trans.eta == [0.0, 0.0] and ctrl.trans.error_integral == [0.0, 0.0]


@pytest.mark.parametrize("loop_hz, trn_hz, divider", [(1000.0, 500.0, 2), (1000.0, 250.0, 4),
                                                      (250.0, 250.0, 1), (1000.0, 1000.0, 1)])
def test_outer_loop_runs_on_a_divider_of_the_control_rate(loop_hz, trn_hz, divider):
    """TRN_RATE_HZ: the NN + DO steps every divider-th control step with dt = divider / rate and
    its command is held; the filter (and so the attitude reference) moves at every step."""
    dt = 1.0 / loop_hz
    traj = PaperTrajectory()
    ctrl = QuadController(declared(LOOP_RATE_HZ=loop_hz, TRN_RATE_HZ=trn_hz))
    calls = []
    step = ctrl.trans.step
    ctrl.trans.step = lambda *a, **kw: calls.append(a[5]) or step(*a, **kw)
    m = Measurement((0.72, 0.02, 8.0), (0.45, -0.6, 0.0), euler_to_quat(0.0, 0.03, 0.0), (0.0,) * 3)
    thetas = [ctrl.step(m, traj.sample(k * dt), dt).attitude_reference.xi[2] for k in range(4 * divider)]
    assert calls == [pytest.approx(divider * dt)] * 4
    assert ctrl.status().translational_updates == 4
    assert len(set(thetas)) == len(thetas)


@pytest.mark.parametrize("loop_hz, trn_hz", [(250.0, 500.0), (1000.0, 300.0), (1000.0, 400.0)])
def test_a_translational_rate_that_does_not_divide_the_control_rate_is_refused(loop_hz, trn_hz):
    with pytest.raises(ValueError):
        QuadController(declared(LOOP_RATE_HZ=loop_hz, TRN_RATE_HZ=trn_hz))
    ctrl = QuadController(declared())                             # nor taken in flight
    with pytest.raises(ValueError):
        ctrl.apply_params(declared(TRN_RATE_HZ=300.0))
    assert ctrl._trn_divider == 4 and ctrl.params["TRN_RATE_HZ"] == 250.0


# --- the command filter ---------------------------------------------------------------------------

def test_command_filter_step_response_is_critically_damped():
    wn = 20.0
    f = CommandFilter(wn)
    f.reset((0.0, 0.0))
    a, j, s = [], [], []
    for _ in range(1000):
        (ax, _), (jx, _), (sx, _) = f.step((1.0, -0.5), LIMIT, DT)
        a.append(ax), j.append(jx), s.append(sx)
    a, j, s = map(np.array, (a, j, s))
    t = np.arange(1000) * DT
    exact = 1.0 - (1.0 + wn * t) * np.exp(-wn * t)
    assert np.max(np.abs(a - exact)) < 0.01                       # second order, double pole at -wn
    assert a.max() <= 1.0 + 1e-9                                  # no overshoot
    assert a[-1] == pytest.approx(1.0, abs=1e-6) and f.ay == pytest.approx(-0.5, abs=1e-6)
    # the returned rate and acceleration are the derivatives of the returned acceleration
    assert np.allclose(np.diff(a) / DT, j[1:], atol=0.05 * np.abs(j).max())
    assert np.allclose(np.diff(j) / DT, s[:-1], atol=0.01 * np.abs(s).max())


def test_command_filter_stays_within_the_tilt_limit():
    f = CommandFilter(20.0)
    f.reset((0.0, 0.0), (50.0, 0.0))                             # even with a large initial rate
    norms = []
    for k in range(2000):
        command = (100.0, 100.0) if k < 1000 else (-100.0, 30.0)
        (ax, ay), (jx, jy), _ = f.step(command, LIMIT, DT)
        norms.append(math.hypot(ax, ay))
        assert math.isfinite(jx) and math.isfinite(jy)
    assert max(norms) <= LIMIT * (1.0 + 1e-12)
    assert norms[999] == pytest.approx(LIMIT, rel=1e-6)           # it reaches the limit ...
    assert (f.ax, f.ay) == pytest.approx(tuple(LIMIT * np.array([-100.0, 30.0]) / math.hypot(100, 30)),
                                         rel=1e-3)                # ... and follows the direction
    # an unstarted filter starts on its (clamped) first command, without a transient
    g = CommandFilter(20.0)
    (ax, ay), (jx, jy), _ = g.step((50.0, 0.0), LIMIT, DT)
    assert (ax, ay) == pytest.approx((LIMIT, 0.0)) and (jx, jy) == (0.0, 0.0)


def test_command_filter_rejects_a_bad_bandwidth():
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            CommandFilter(bad)


def test_horizontal_limit_follows_the_vertical_acceleration():
    assert horizontal_limit(0.0, 0.6) == pytest.approx(G * math.tan(0.6))
    assert horizontal_limit(2.0, 0.6) == pytest.approx((G + 2.0) * math.tan(0.6))
    assert horizontal_limit(-50.0, 0.6) == pytest.approx(0.1 * G * math.tan(0.6))  # as the guidance


# --- wiring ---------------------------------------------------------------------------------------

def test_variants_and_declared_defaults():
    p = declared()
    assert p["TRN_EN"] == 1                                      # ours is the default ...
    paper = default_params()
    paper.load("params/paper.params")
    assert paper["TRN_EN"] == 0                                  # ... the paper's file flies the paper
    # and holds our TRN_ tuning, so the trans variant on it flies the declared translational loop
    assert {k: v for k, v in paper.as_dict().items() if k.startswith("TRN_") and k != "TRN_EN"} == \
        {k: v for k, v in p.items() if k.startswith("TRN_") and k != "TRN_EN"}
    for name in ("trans", "trans_pid", "stiff_pid"):
        assert VARIANTS[name]["TRN_EN"] == 1
    for name in ("trans_pid", "stiff_pid"):
        assert VARIANTS[name]["TRN_NN_EN"] == 0 and VARIANTS[name]["TRN_DO_EN"] == 0
    # stiff_pid is a = a_ref - 18 e_dot - 81 e - 108 int(e): kd = lam1 + k1, kp = lam2 + k1 lam1,
    # ki = k1 lam2 (eq 17 and 25 with Delta_hat = D_hat = 0)
    g = trn_gains_from_params({**p, **VARIANTS["stiff_pid"]})
    for lam1, lam2, k1 in zip(g.lambda1, g.lambda2, g.k1):
        assert (lam1 + k1, lam2 + k1 * lam1, k1 * lam2) == (18.0, 81.0, 108.0)


def test_paper_architecture_never_steps_the_translational_loop():
    traj = PaperTrajectory()
    ctrl = QuadController(declared(TRN_EN=0))
    m = Measurement((0.8, 0.1, 8.0), (0.4, -0.5, 0.0), euler_to_quat(0.02, -0.03, 0.0), (0.0,) * 3)
    for k in range(20):
        ctrl.step(m, traj.sample(k * DT), DT)
    assert not ctrl.command_filter.started and not any(ctrl.trans.error_integral)
    st = ctrl.status()
    assert st.translational is None and st.translational_updates == 0 and st.inner is not None


def test_mode_change_in_flight_resets_the_outer_loop():
    traj = Hover((0.0, 0.0, 8.0), 10.0)
    ctrl = QuadController(declared())
    m = Measurement((0.05, -0.02, 8.0), (0.0, 0.0, 0.0), euler_to_quat(0.0, 0.0, 0.0), (0.0,) * 3)
    for k in range(200):
        ctrl.step(m, traj.sample(k * DT), DT)
    assert any(ctrl.trans.error_integral) and ctrl.command_filter.started
    ctrl.apply_params(declared(TRN_EN=0))
    assert not ctrl.translational and not ctrl.command_filter.started
    assert ctrl.trans.error_integral == [0.0, 0.0] and not np.any(ctrl.trans.weights)
    out = ctrl.step(m, traj.sample(0.2), DT)                      # the guidance PD now
    assert out.attitude_reference.acceleration[0] == pytest.approx(-4.0 * 0.05)
    ctrl.apply_params(declared())
    out = ctrl.step(m, traj.sample(0.201), DT)                    # back: the filter starts on the
    assert out.attitude_reference.acceleration[:2] == pytest.approx((-0.2, 0.08))  # last command


# --- closed loop ----------------------------------------------------------------------------------

def strong_wind(variant, seconds=20.0):
    ctrl, sim = apply_condition("strong_wind", {**default_params().as_dict(), **VARIANTS[variant]},
                                default_sim_params().as_dict())
    return run_flight(ctrl, sim, PaperTrajectory(), duration=seconds, record=True)


@pytest.mark.closed_loop
def test_strong_wind_flight_beats_the_same_loop_without_learning():
    """docs/paper_corrections.md strong_wind (5 m/s steady + 5 m/s gust at 15 s) for 20 s, flown through the
    flight loop (sim_bridge.harness.runner): measured 0.0057 m for trans, 0.018 m for trans_pid,
    gust peak 0.018 m (at the declared TRN_RATE_HZ 250 Hz; 0.00566 and 0.0180 m at 500 Hz), with
    the defaults softened for measured sensors (issue 9: filter 15 rad/s, k1 5.5, k4 4, Gamma 3;
    issue 7's stiffer tuning: 0.0026 and 0.013 m; the paper's architecture: 0.46 m over 50 s)."""
    trans, pid = strong_wind("trans"), strong_wind("trans_pid")
    for result in (trans, pid):
        assert not result.diverged and result.steps == 20000
        assert result.saturation_fraction < 0.001
    assert trans.rmse_position < 0.007
    assert pid.rmse_position > 2.0 * trans.rmse_position
    rec = trans.record
    error = np.linalg.norm(rec["position"] - rec["position_ref"], axis=1)
    gust = (rec["t"][:, 0] >= 15.0) & (rec["t"][:, 0] < 20.0)
    assert error[gust].max() < 0.025                              # through the gust
    assert rec["xi"][:, 1:3].max() < 0.6 + 1e-3                   # within the tilt limit
