"""The estimator (flightctl/estimation): its parameters, its pieces, and the filter on synthetic
raw sensors (tests/synthetic_sensors.py) with known truth.

Bounds are stated where they are asserted and pinned near what the filter reaches (a measured
figure with a margin of about 1.2 to 3, so a regression shows); the design and its comparison
with EKF2 are in flightctl/estimation/__init__.py.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from flightctl.constants import GRAVITY_MPS2
from flightctl.estimation import (EST_DECLARATIONS, BaroSample, Estimator, GpsFix, ImuSample, MagSample,
                                  estimator_params)
from flightctl.estimation.buffers import ImuDownSampler, OutputPredictor
from flightctl.estimation.ekf import ErrorStateEkf, quat_exp, rotation_error
from flightctl.rotations import quat_multiply
from flightctl.estimation.params import EstimatorConfig
from flightctl.frames import (quat_ned_to_nwu, quat_nwu_to_ned, rates_flu_to_frd, rates_frd_to_flu, vec_flu_to_frd,
                              vec_ned_to_nwu)
from flightctl.params import NAME_MAX, ParamSet
from flightctl.rotations import euler_to_quat, quat_to_matrix
from tests.synthetic_sensors import (FIELD, BaroSpec, Flight, GpsSpec, ImuSpec, LinearAcceleration, MagSpec, Scenario, Static,
                                     Turntable, feed, fly, gauss_markov_floor, generate, heading_between,
                                     tilt_between)

DEG = math.pi / 180.0
QUIET_IMU = ImuSpec(gyro_turn_on=0.0, accel_turn_on=0.0)
GOOD_GPS = GpsSpec(pos_sd=0.0, pos_tau=1.0, vert_sd=0.0, white_sd=0.3, vel_sd=0.05)


def params(**values) -> ParamSet:
    """The estimator's declarations alone, at their defaults, with the synthetic field's
    declination and ``values``."""
    ps = estimator_params()
    ps.set("EKF2_MAG_DECL", FIELD[2])
    ps.update(values)
    return ps


@functools.lru_cache(maxsize=None)
def samples_of(sc: Scenario):
    return generate(sc)


def run(sc: Scenario, landed_until=None, **values):
    est = Estimator(params(**values))
    return est, fly(est, sc, samples_of(sc), landed_until)


def feed_between(est, samples, t0: float, t1: float, landed=True):
    """Feed the instants in [t0, t1) s (integer microseconds: no instant twice or never)."""
    a, b = int(round(t0 * 1e6)), int(round(t1 * 1e6))
    for s in samples:
        if a <= s.time_usec - 1000 < b:
            feed(est, s, landed)


# ---- parameters --------------------------------------------------------------------------------

PX4_DEFAULTS = {  # PX4 v1.15.2 src/modules/ekf2/module.yaml
    "EKF2_GYR_NOISE": 0.015, "EKF2_ACC_NOISE": 0.35, "EKF2_GYR_B_NOISE": 0.001, "EKF2_ACC_B_NOISE": 0.003,
    "EKF2_GPS_DELAY": 110.0, "EKF2_GPS_P_NOISE": 0.5, "EKF2_GPS_V_NOISE": 0.3, "EKF2_BARO_NOISE": 3.5,
    "EKF2_HEAD_NOISE": 0.3, "EKF2_GPS_P_GATE": 5.0, "EKF2_GPS_V_GATE": 5.0, "EKF2_BARO_GATE": 5.0,
    "EKF2_HDG_GATE": 2.6, "EKF2_TAU_VEL": 0.25, "EKF2_TAU_POS": 0.25, "EKF2_REQ_EPH": 3.0, "EKF2_REQ_EPV": 5.0,
    "EKF2_REQ_SACC": 0.5, "EKF2_REQ_NSATS": 6, "EKF2_REQ_PDOP": 2.5, "EKF2_REQ_HDRIFT": 0.1,
    "EKF2_REQ_VDRIFT": 0.2, "EKF2_GPS_CHECK": 245, "EKF2_PREDICT_US": 10000, "EKF2_DELAY_MAX": 200.0,
    "EKF2_REQ_GPS_H": 10.0, "EKF2_GPS_CTRL": 7, "EKF2_BARO_CTRL": 1, "EKF2_NOAID_NOISE": 10.0,
    "EKF2_GBIAS_INIT": 0.1, "EKF2_ABIAS_INIT": 0.2, "EKF2_ANGERR_INIT": 0.1, "EKF2_GYR_B_LIM": 0.15,
    "EKF2_ABL_LIM": 0.4, "EKF2_NOAID_TOUT": 5000000, "EKF2_BARO_DELAY": 0.0, "EKF2_MAG_DELAY": 0.0,
}


@pytest.mark.unit
def test_declarations_use_px4_names_and_defaults():
    ps = estimator_params()
    assert all(len(p.name) <= NAME_MAX for p in EST_DECLARATIONS)
    assert {p.group for p in EST_DECLARATIONS} == {"EKF2", "EST"}
    for name, value in PX4_DEFAULTS.items():
        assert ps[name] == value, name
    # the stated departures
    assert ps["EKF2_HGT_REF"] == 1 and ps.decl("EKF2_HGT_REF").max == 1
    assert ps["EKF2_MAG_DECL"] == pytest.approx(3.2, abs=1e-3)
    assert ps["EST_SOURCE"] == 0 and (ps.decl("EST_SOURCE").min, ps.decl("EST_SOURCE").max) == (0, 2)
    assert ps.decl("EKF2_GPS_DELAY").reboot_required


@pytest.mark.unit
def test_config_from_a_mapping_is_checked_and_derived():
    cfg = EstimatorConfig.from_params({"EKF2_GPS_DELAY": 250.0, "NDO_K1_Z": 3.0})  # other groups ignored
    assert cfg.gps_delay_us == 250_000 and cfg.horizon_us == 250_000  # the horizon covers the largest delay
    assert cfg.align_us == 1_000_000
    with pytest.raises(ValueError, match="unknown estimator parameter"):
        EstimatorConfig.from_params({"EKF2_GPS_DELAYS": 1.0})
    with pytest.raises(ValueError):
        EstimatorConfig.from_params({"EKF2_GPS_DELAY": 400.0})  # outside PX4's range


# ---- pieces --------------------------------------------------------------------------------------

def _numeric_heading(q_est, m_body):
    R = quat_to_matrix(q_est)
    mn = sum(R[0][i] * m_body[i] for i in range(3))
    me = sum(R[1][i] * m_body[i] for i in range(3))
    return math.atan2(me, mn)


@pytest.mark.unit
def test_magnetometer_heading_row_is_the_jacobian():
    """The observed yaw error d - heading(R_est m) against the earth-frame attitude error: the
    analytic row (with its tan(inclination) tilt terms) equals finite differences, for a field
    along the declination (the row is the expected field's: see the next test)."""
    est = Estimator(params())
    d = math.radians(FIELD[2])
    B = (0.2 * math.cos(d), 0.2 * math.sin(d), -0.5)
    q_true = euler_to_quat(0.05, -0.08, 0.7)
    m_body = tuple(sum(quat_to_matrix(q_true)[j][i] * B[j] for j in range(3)) for i in range(3))
    est.ekf.set_attitude(q_true)
    (hn, he, hd), heading = est._mag_heading_row(m_body)
    h = 1e-6
    for axis, analytic in enumerate((hn, he, hd)):
        dtheta = [0.0, 0.0, 0.0]
        dtheta[axis] = h
        # q_true = exp(dtheta) q_est  ->  q_est = exp(-dtheta) q_true
        q_est = quat_multiply(quat_exp(*(-x for x in dtheta)), q_true)
        observed = -(_numeric_heading(q_est, m_body) - heading) / h  # d - heading, d fixed
        assert observed == pytest.approx(analytic, rel=1e-4, abs=1e-6)


@pytest.mark.physics
def test_white_magnetometer_noise_alone_moves_no_bias_and_no_tilt():
    """A vehicle at rest for 60 s on a perfect IMU, GPS and barometer, the magnetometer with
    3 mgauss of white noise (today's Gazebo, sim_bridge --sensors raw-gz).  Zero-mean noise must
    leave the biases and the tilt where they are.  The heading row used to be built from each
    sample's own field, whose noise also makes the innovation: the update then had a mean, and
    it walked the pitch-gyro bias and the x accelerometer bias by themselves (here to 1.1e-4
    rad/s and 0.060 m/s^2 by 60 s, the tilt to 0.36 deg; now 7.5e-6 rad/s, 8e-5 m/s^2 and
    0.0008 deg)."""
    sc = Scenario(Static(), 60.0, imu=ImuSpec(gyro_density=0.0, accel_density=0.0, gyro_walk=0.0, accel_walk=0.0,
                                              gyro_turn_on=0.0, accel_turn_on=0.0),
                  gps=GpsSpec(pos_sd=0.0, pos_tau=1.0, vert_sd=0.0, white_sd=0.0, vel_sd=0.0),
                  baro=BaroSpec(noise_sd=0.0, drift=0.0), mag=MagSpec(noise_sd=0.003), seed=2)
    est = Estimator(params(EKF2_REQ_GPS_H=2.0))
    rec = fly(est, sc, landed_until=0.0)  # not landed: no zero-rate update holds the gyro bias
    e = est.output()
    assert max(abs(b) for b in e.gyro_bias) < 2e-5
    assert max(abs(b) for b in e.accel_bias) < 5e-4
    assert float(np.degrees(rec.window(50.0).tilt.max())) < 0.005


@pytest.mark.unit
def test_fusion_is_the_kalman_update():
    rng = np.random.default_rng(5)
    A = rng.standard_normal((16, 16))
    P0 = A @ A.T * 0.01 + np.eye(16) * 0.01
    for start, n in ((3, 3), (6, 2), (8, 1), (2, 1)):
        ekf = ErrorStateEkf()
        ekf.P = P0.copy()
        innov, var = list(rng.standard_normal(n) * 0.1), list(rng.uniform(0.05, 0.2, n))
        H = np.zeros((n, 16))
        H[np.arange(n), start + np.arange(n)] = 1.0
        S = H @ P0 @ H.T + np.diag(var)
        K = P0 @ H.T @ np.linalg.inv(S)
        assert ekf.fuse_direct(start, n, innov, var)
        np.testing.assert_allclose(ekf.P, P0 - K @ H @ P0, atol=1e-14)
        dx = K @ np.array(innov)
        np.testing.assert_allclose(ekf.v + ekf.p, np.concatenate([dx[3:6], dx[6:9]]), atol=1e-14)
    ekf = ErrorStateEkf()
    ekf.P = P0.copy()
    assert ekf.fuse_scalar(((8, -1.0), (15, 1.0)), 0.3, 0.1)
    H = np.zeros((1, 16))
    H[0, 8], H[0, 15] = -1.0, 1.0
    K = P0 @ H.T / (H @ P0 @ H.T + 0.1)
    np.testing.assert_allclose(ekf.P, P0 - K @ H @ P0, atol=1e-14)
    assert ekf.hb == pytest.approx(float(K[15, 0] * 0.3), abs=1e-15)
    ekf.P[8, 8] = -1.0  # not positive: refused, nothing changed
    before = ekf.P.copy()
    assert not ekf.fuse_direct(8, 1, [1.0], [-0.5])
    np.testing.assert_array_equal(ekf.P, before)


@pytest.mark.unit
def test_down_sampler_integrates_a_constant_rotation_exactly():
    w, dt = (0.3, -0.2, 1.1), 0.004
    ds = ImuDownSampler(3)
    entry = None
    for k in range(3):
        entry = ds.add(k, *(c * dt for c in w), 0.0, 0.0, 0.0, dt)
    assert entry is not None and entry.dt == pytest.approx(0.012)
    np.testing.assert_allclose(entry.dang, [c * 0.012 for c in w], rtol=1e-12)  # one axis: no coning
    # a delta velocity fixed in the start frame while the body turns: rotated back at mid-samples
    ds = ImuDownSampler(2)
    ds.add(0, 0.0, 0.0, 0.01, 1.0, 0.0, 0.0, dt)
    entry = ds.add(1, 0.0, 0.0, 0.01, 1.0, 0.0, 0.0, dt)
    assert entry.dvel[1] == pytest.approx(0.005 + 0.015, rel=1e-12)  # (I + [phi]x) with phi 0.005 and 0.015


@pytest.mark.unit
def test_output_history_shift_equals_px4s_per_entry_correction():
    """Applying the corrections by a running sum gives what PX4's loop over every entry gives."""
    op = OutputPredictor(5, 0.25, 0.25)
    op.reset(0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), [0, 1, 2, 3, 4])
    reference = [list(h[2]) + list(h[3]) for h in op._hist]
    rng = np.random.default_rng(1)
    for k in range(5, 40):
        op.update(k, 0.0, 0.0, 0.0, 0.01, -0.02, -GRAVITY_MPS2 * 0.004 + 0.003, 0.004)
        op.push()
        reference.append(list(op.v) + list(op.p))
        reference = reference[-5:]
        v_ekf, p_ekf = tuple(rng.standard_normal(3) * 0.1), tuple(rng.standard_normal(3) * 0.1)
        v_before, p_before = list(op.v), list(op.p)
        op.correct((1.0, 0.0, 0.0, 0.0), v_ekf, p_ekf, k - 4, 0.012, (0.0,) * 3, (0.0,) * 3)
        dv = [op.v[i] - v_before[i] for i in range(3)]
        dp = [op.p[i] - p_before[i] for i in range(3)]
        reference = [[r[i] + dv[i] for i in range(3)] + [r[3 + i] + dp[i] for i in range(3)] for r in reference]
        stored = [[h[2][i] + op._cv[i] for i in range(3)] + [h[3][i] + op._cp[i] for i in range(3)] for h in op._hist]
        np.testing.assert_allclose(stored, reference, atol=1e-12)


# ---- alignment -------------------------------------------------------------------------------------

TILTED = (5.0 * DEG, -3.0 * DEG, 120.0 * DEG)


@pytest.mark.physics
@pytest.mark.parametrize("declination_set", [True, False])
def test_alignment_at_rest_tilt_and_heading(declination_set):
    """Static, tilted (roll 5, pitch -3, yaw 120 deg), Gazebo IMU noise and bias walks but no
    turn-on biases, a field with 12.8 deg declination and -64.5 deg inclination: aligned within
    0.5 s after EST_ALIGN_T (1 s) of rest, tilt within 0.15 deg and heading within 0.5 deg 5 s later
    (measured 0.10 and 0.02 deg); with EKF2_MAG_DECL left at 0 the heading is off by the
    declination (so it is the declination that is handled, not a coincidence)."""
    sc = Scenario(Static(euler=TILTED), 5.0, imu=QUIET_IMU, gps=None, seed=3)
    est = Estimator(params(**({} if declination_set else {"EKF2_MAG_DECL": 0.0})))
    first = None
    for s in samples_of(sc):
        feed(est, s)
        if est.aligned and first is None:
            first = (s.time_usec - 1000) * 1e-6
    assert first is not None and 1.0 <= first <= 1.5  # the rest detector's filters settle within 0.5 s
    q = quat_nwu_to_ned(est.output().measurement.quaternion)
    q_true = euler_to_quat(*TILTED)
    assert tilt_between(q, q_true) < 0.15 * DEG
    heading = heading_between(q, q_true)
    if declination_set:
        assert abs(heading) < 0.5 * DEG
    else:
        assert heading == pytest.approx(-FIELD[2] * DEG, abs=0.5 * DEG)


@pytest.mark.physics
def test_not_aligned_while_moving():
    """Rotating at 0.5 rad/s from the start, or accelerating at 1 m/s^2 (a constant acceleration the
    IMU alone would not see: the GPS speed does): never aligned; once still, aligned."""
    spin = Scenario(Turntable(rate=(0.0, 0.0, 0.5), start=0.0, ramp=0.5), 8.0, imu=QUIET_IMU, gps=GOOD_GPS)
    est = Estimator(params())
    feed_between(est, samples_of(spin), 0.0, 8.0)
    assert not est.aligned and est.output().measurement is None and not est.output().flags.aligned
    sled = Scenario(LinearAcceleration(accel=(1.0, 0.0, 0.0), start=0.0, ramp=0.2), 8.0, imu=QUIET_IMU,
                    gps=GOOD_GPS)
    est = Estimator(params())
    feed_between(est, samples_of(sled), 0.0, 8.0)
    assert not est.aligned
    still = Scenario(Turntable(rate=(0.0, 0.0, 0.5), start=3.0, ramp=0.5), 3.0, imu=QUIET_IMU, gps=None)
    est = Estimator(params())
    for s in samples_of(still):  # still for 3 s, then spinning
        feed(est, s)
    assert est.aligned


# ---- biases and motion -----------------------------------------------------------------------------

BIASED = ImuSpec(gyro_bias=(0.02, -0.015, 0.01), accel_bias=(0.1, -0.08, 0.3))


@pytest.mark.physics
def test_static_vehicle_biases_converge():
    """Static and landed, Gazebo IMU noise and random walks, turn-on gyro bias (0.02, -0.015, 0.01)
    rad/s and accelerometer bias (0.1, -0.08, 0.3) m/s^2, GPS and baro and mag.  Stated bounds:
    gyro bias within 6e-4 rad/s on every axis 5 s after alignment (zero-rate update and the
    aligned mean; measured 5.0e-4 on x, 4.9e-4 before the heading row was made the expected
    field's, when the bound was 5e-4); vertical accelerometer bias within 0.03 m/s^2 30 s after alignment.  The
    horizontal accelerometer bias is not observable at rest at constant heading: it reads as a
    tilt of b/g, so the estimated tilt plus bias reproduces the specific force (within 0.01 m/s^2)
    while each alone need not converge."""
    sc = Scenario(Static(), 40.0, imu=BIASED, gps=GOOD_GPS, seed=4)
    est = Estimator(params(EKF2_REQ_GPS_H=2.0))
    samples = samples_of(sc)
    t_align = None
    for s in samples:
        t = (s.time_usec - 1000) * 1e-6
        feed(est, s)
        if est.aligned and t_align is None:
            t_align = t
        if t_align is not None and abs(t - (t_align + 5.0)) < 0.002:
            e = est.output()
            gb = rates_flu_to_frd(e.gyro_bias)  # the estimate is FLU, the truth FRD
            assert max(abs(gb[i] - s.gyro_bias[i]) for i in range(3)) < 6e-4
    e = est.output()
    s = samples[-1]
    ba = vec_flu_to_frd(e.accel_bias)
    assert abs(ba[2] - s.accel_bias[2]) < 0.03
    # tilt + bias explain the horizontal specific force
    q = quat_nwu_to_ned(e.measurement.quaternion)
    R = quat_to_matrix(q)
    f_pred = [sum(R[j][i] * (0.0, 0.0, -GRAVITY_MPS2)[j] for j in range(3)) + ba[i] for i in range(3)]
    f_true = [s.accel_bias[0], s.accel_bias[1]]  # at rest the accelerometer reads R^T(-g) + b, level
    assert abs(f_pred[0] - f_true[0]) < 0.01 and abs(f_pred[1] - f_true[1]) < 0.01


@pytest.mark.physics
def test_constant_rotation_tracks_and_makes_the_accelerometer_bias_observable():
    """A turntable yawing at 0.5 rad/s for 60 s, biased IMU (see above).  At rest the attitude is off
    by what the horizontal accelerometer bias makes unobservable (tilt b / g, heading tan(I) b / g:
    1.2 deg here); the rotation adds no error of its own while it separates bias from tilt, and
    from 20 s into it the attitude error stays below 0.35 deg; 40 s into it the accelerometer bias
    is within 0.05 m/s^2 on every axis (it random-walks at 6e-3 m/s^3/sqrt(Hz)) and the tilt within
    0.2 deg."""
    sc = Scenario(Turntable(rate=(0.0, 0.0, 0.5), start=15.0, ramp=2.0), 75.0, imu=BIASED, gps=GOOD_GPS, seed=5)
    est = Estimator(params(EKF2_REQ_GPS_H=2.0))
    error = {}  # t -> attitude error (rad)
    for s in samples_of(sc):
        t = (s.time_usec - 1000) * 1e-6
        feed(est, s, landed=True)
        if t > 14.0 and est.aligned:
            q = quat_nwu_to_ned(est.output().measurement.quaternion)
            error[t] = math.sqrt(sum(c * c for c in rotation_error(s.quaternion, q)))
        if abs(t - 55.0) < 0.002:
            e = est.output()
            ba = vec_flu_to_frd(e.accel_bias)
            assert max(abs(ba[i] - s.accel_bias[i]) for i in range(3)) < 0.05
            q = quat_nwu_to_ned(e.measurement.quaternion)
            assert tilt_between(q, s.quaternion) < 0.2 * DEG
    before = max(v for t, v in error.items() if t < 15.0)  # the unobservable part at rest: b / g, tan(I) b / g
    assert before > 1.0 * DEG
    assert max(v for t, v in error.items() if 15.0 <= t < 35.0) < before + 0.25 * DEG  # the spin-up adds 0.15
    assert max(v for t, v in error.items() if t >= 35.0) < 0.35 * DEG


@pytest.mark.unit
def test_a_deferred_filter_step_changes_only_when_its_correction_shows():
    """predict(defer_filter=True), output(), catch_up() -- what the flight loop does to send its
    command before the filter step -- against predict() alone, on a biased IMU turning in yaw with
    GPS, barometer and magnetometer: after each catch_up the filter (state, biases, covariance) is
    the same to the bit; so is the output of every sample that brought no filter step, and of every
    one that did, the output differs only by that step's correction.  An estimator never told to
    catch up (a sample refused before its command) runs the pending step at its next call, before
    that call's sample is queued: its filter is always one sample behind, and the same."""
    sc = Scenario(Turntable(rate=(0.0, 0.0, 0.5), start=8.0, ramp=2.0), 20.0, imu=BIASED, gps=GOOD_GPS, seed=6)
    now, deferred, lazy = (Estimator(params(EKF2_REQ_GPS_H=2.0)) for _ in range(3))
    filter_of = lambda e: (e.q, tuple(e.v), tuple(e.p), tuple(e.bg), tuple(e.ba), e.hb, e.time_us, e.P.copy())  # noqa: E731
    steps = same_outputs = 0
    for s in samples_of(sc):
        previous, was_aligned = filter_of(now.ekf), now.aligned  # (the alignment itself is not deferred)
        feed(now, s, landed=True)
        for m in s.messages:  # the messages first: each call catches up before it queues
            {GpsFix: lazy.fuse_gps, BaroSample: lazy.fuse_baro}.get(type(m), lazy.fuse_mag)(m)
        lazy.predict(s.imu, s.dt, defer_filter=True)
        *state, P = filter_of(lazy.ekf)
        if was_aligned:
            assert state == list(previous[:-1]) and np.array_equal(P, previous[-1]), s.time_usec
        deferred.set_landed(True)
        for m in s.messages:
            {GpsFix: deferred.fuse_gps, BaroSample: deferred.fuse_baro}.get(type(m), deferred.fuse_mag)(m)
        before_us = deferred.ekf.time_us
        deferred.predict(s.imu, s.dt, defer_filter=True)
        a, b = now.output().measurement, deferred.output().measurement
        deferred.catch_up()
        if deferred.ekf.time_us != before_us and deferred.aligned:  # a filter step ran (after the output)
            steps += 1
            same_outputs += a == b
        else:
            assert a == b, s.time_usec
        *a, P_now = filter_of(now.ekf)
        *b, P_deferred = filter_of(deferred.ekf)
        assert a == b and np.array_equal(P_now, P_deferred), s.time_usec
    assert now.aligned and now.origin is not None  # it aligned, took its origin and fused GPS
    assert steps > 1500 and same_outputs < steps / 2  # the correction shows at its own sample


@pytest.mark.physics
def test_constant_acceleration():
    """A sled at 1 m/s^2 north for 8 s (reaching 7.75 m/s), no turn-on biases: during the
    acceleration velocity within 0.1 m/s, horizontal position within 0.25 m (GPS with 0.3 m white
    noise, EKF2_GPS_P_NOISE 0.5) and attitude within 0.5 deg (measured maxima: 0.07 m/s, 0.16 m,
    0.39 deg)."""
    sc = Scenario(LinearAcceleration(accel=(1.0, 0.0, 0.0), start=15.0, ramp=0.5), 23.0, imu=QUIET_IMU,
                  gps=GOOD_GPS, seed=6)
    est, rec = run(sc, landed_until=15.0, EKF2_REQ_GPS_H=2.0)
    r = rec.window(15.0)
    assert r.truth_velocity[-1, 0] == pytest.approx(7.75, abs=0.01)  # 1 m/s^2 for 8 s less half the ramp
    assert np.max(np.abs(r.velocity - r.truth_velocity)) < 0.1
    assert np.max(r.horizontal_error()) < 0.25
    assert np.max(r.tilt) < 0.5 * DEG and np.max(np.abs(r.heading)) < 0.5 * DEG


# ---- the delayed horizon -----------------------------------------------------------------------------

def _quiet_static(seconds, **gps):
    return Scenario(Static(), seconds, imu=QUIET_IMU, gps=GpsSpec(pos_sd=0.0, white_sd=0.01, vel_sd=0.01, **gps),
                    seed=7)


@pytest.mark.physics
def test_gps_is_fused_at_its_time_of_validity():
    """Every fix is fused when the filter's delayed time reaches its receipt time minus
    EKF2_GPS_DELAY, within half a filter period (6 ms at 250 Hz): not at arrival and not a
    period late.  The horizon itself is EKF2_DELAY_MAX (200 ms, 17 periods of 12 ms = 204 ms)."""
    sc = _quiet_static(20.0, delay=0.11)
    est = Estimator(params(EKF2_REQ_GPS_H=2.0))
    receipts, fused = [], []
    for s in samples_of(sc):
        receipts += [m.time_usec for m in s.messages if isinstance(m, GpsFix)]
        feed(est, s)
        if est.last_gps_fusion is not None and (not fused or est.last_gps_fusion != fused[-1]):
            fused.append(est.last_gps_fusion)
            assert est.horizon_us == 204_000
            # fused at the filter time of the newest received fix that is due, as EKF2 does
            newest_due = max(r for r in receipts if r - 110_000 - 6000 <= est.last_gps_fusion[1])
            assert abs(est.last_gps_fusion[1] - (newest_due - 110_000)) <= 6000
    assert len(fused) > 150 and len(fused) >= len(receipts) - 25  # every fix after the GPS start


@pytest.mark.physics
def test_a_position_step_reaches_the_output_when_it_is_fused():
    """The vehicle at rest, the GPS-reported position steps 1 m east (seen by no other sensor).
    The step is valid from t_s; its first fix arrives 120 ms later, and it is fused when the
    delayed horizon (204 ms) reaches t_s: the output starts to move then, with the output
    predictor carrying the correction to the present, not at the fix's arrival (that would be
    a filter fusing old data as current) and not a horizon late."""
    t_s = 19.98  # the fixes valid from t_s on (received from t_s + 0.12 = 20.1 s on) report the step
    sc = Scenario(Static(), 28.0, imu=QUIET_IMU, gps=GpsSpec(pos_sd=0.0, white_sd=0.0, vel_sd=0.0, delay=0.12),
                  seed=8, gps_offsets=((t_s + 0.12, math.inf, (0.0, 1.0, 0.0)),))
    est = Estimator(params(EKF2_REQ_GPS_H=2.0, EKF2_GPS_DELAY=120.0))
    trace = []
    for s in samples_of(sc):
        t = (s.time_usec - 1000) * 1e-6
        feed(est, s, landed=False)  # no zero-velocity hold pulling against it
        if t > t_s - 0.5:
            trace.append((t, -est.output().measurement.position[1]))  # east = -west
    t = np.array([r[0] for r in trace])
    east = np.array([r[1] for r in trace])
    east -= east[(t >= t_s - 0.05) & (t < t_s)].mean()
    after = t >= t_s - 0.05
    moved = t[after][np.argmax(np.abs(east[after]) > 2e-3)]
    assert t_s + 0.198 <= moved <= t_s + 0.216  # the horizon (204 ms) after the step, within a period
    assert np.all(np.abs(east[(t > t_s - 0.05) & (t < t_s + 0.19)]) < 1e-3)  # not at the fix's arrival (+0.12)
    assert east[t > t_s + 7.0].mean() > 0.9  # slowly: the GPS velocity says 0 all along


@pytest.mark.physics
def test_a_wrong_gps_delay_costs_accuracy():
    """A quick move east (1.25 m/s^2 for 2 s, then as hard a brake: 2.5 m/s, 5 m) with GPS fixes
    120 ms late, Gazebo's IMU with turn-on biases, PX4's default noises: with EKF2_GPS_DELAY =
    120 ms the RMS horizontal error over the move is 0.029 m; telling the filter 60 ms gives 0.16 m,
    0 ms (old positions fused as current) 0.30 m and 240 ms 0.26 m."""
    class Dash(LinearAcceleration):
        def kinematics(self, t):
            p1, v1, a1 = LinearAcceleration.kinematics(self, t)
            p2, v2, a2 = LinearAcceleration.kinematics(self, t - 2.0)  # the brake: the same, 2 s later
            return tuple(a - b for a, b in zip(p1, p2)), tuple(a - b for a, b in zip(v1, v2)), \
                tuple(a - b for a, b in zip(a1, a2))

        def attitude(self, t):
            return (1.0, 0.0, 0.0, 0.0)

    sc = Scenario(Dash(accel=(0.0, 1.25, 0.0), start=16.0, ramp=0.3), 22.0, imu=ImuSpec(),
                  gps=GpsSpec(pos_sd=0.0, white_sd=0.05, vel_sd=0.05, delay=0.12), seed=9)
    rms = {}
    for delay in (0.0, 60.0, 120.0, 240.0):
        _, rec = run(sc, landed_until=16.0, EKF2_GPS_DELAY=delay, EKF2_REQ_GPS_H=2.0)
        rms[delay] = float(np.sqrt(np.mean(rec.window(16.0, 21.0).horizontal_error() ** 2)))
    assert rms[120.0] < 0.045  # measured 0.029 m
    assert rms[60.0] > 3.0 * rms[120.0]  # 0.16 m
    assert rms[0.0] > 6.0 * rms[120.0] and rms[240.0] > 6.0 * rms[120.0]  # 0.30 and 0.26 m


# ---- GPS: gating, quality, the origin -------------------------------------------------------------

@pytest.mark.physics
def test_a_50_m_jump_is_rejected_and_a_persistent_offset_reset_as_px4_does():
    """A 50 m GPS jump lasting 2 s: every fix of it rejected and counted, the estimate undisturbed
    (within 0.2 m during and after it).  A 50 m offset that stays: rejected until the position has not been fused for
    2 x 7 s (PX4's shouldResetGpsFusion; the velocity keeps fusing), then the horizontal position is
    reset to GPS once and follows it."""
    jump = ((25.0, 27.0, (50.0, 0.0, 0.0)),)
    sc = Scenario(Static(), 32.0, imu=QUIET_IMU, gps=GOOD_GPS, seed=10, gps_offsets=jump)
    est, rec = run(sc, EKF2_REQ_GPS_H=2.0)
    assert est.counters.rejected["gps_pos"] == 20
    assert est.counters.resets.get("gps_pos", 0) == 0
    assert np.max(rec.window(25.0).horizontal_error()) < 0.2  # measured 0.11 m (GPS white noise 0.3 m)
    assert est.counters.rejected["gps_vel"] == 0
    stays = ((25.0, math.inf, (50.0, 0.0, 0.0)),)
    sc = Scenario(Static(), 45.0, imu=QUIET_IMU, gps=GOOD_GPS, seed=10, gps_offsets=stays)
    est = Estimator(params(EKF2_REQ_GPS_H=2.0))
    t_reset = None
    for s in samples_of(sc):
        feed(est, s)
        if t_reset is None and est.counters.resets.get("gps_pos"):
            t_reset = (s.time_usec - 1000) * 1e-6
    # the last fused position was valid at 24.9 - 0.116 s; 14 s of filter time later, plus the horizon
    assert t_reset is not None and 24.9 - 0.116 + 14.0 + 0.204 - 0.012 <= t_reset <= 24.9 - 0.116 + 14.0 + 0.204 + 0.012
    assert est.counters.resets["gps_pos"] == 1
    assert est.output().measurement.position[0] == pytest.approx(50.0, abs=0.5)


@pytest.mark.physics
def test_a_bad_fix_is_not_the_origin():
    """For 15 s the receiver reports 4 satellites and eph 5 m, with its positions 20 m off: no
    origin, no GPS fusion.  Then good fixes: after EKF2_REQ_GPS_H (here 3 s) of passing checks the
    origin is the first good fix (within 1 m of the true start, nowhere near the bad ones)."""
    bad = ((0.0, 15.0, (20.0, 20.0, 0.0)),)
    sc = Scenario(Static(), 25.0, imu=QUIET_IMU, gps=GOOD_GPS, seed=11, gps_offsets=bad,
                  gps_overrides=((0.0, 15.0, (("satellites", 4), ("eph", 5.0))),))
    est = Estimator(params(EKF2_REQ_GPS_H=3.0))
    samples = samples_of(sc)
    feed_between(est, samples, 0.0, 15.0)
    e = est.output()
    assert e.origin is None and not e.flags.gps_pos and not e.flags.gps_checks_passed
    assert est.counters.quality == 148 and set(est.gps_check_failures()) >= {"nsats", "hacc"}  # fixes 0.2-14.9 s
    t_origin = None
    for s in samples:
        t = (s.time_usec - 1000) * 1e-6
        if s.time_usec - 1000 < 15_000_000:
            continue
        feed(est, s)
        if t_origin is None and est.output().origin is not None:
            t_origin = t
    from tests.synthetic_sensors import HOME
    from flightctl.frames import geodetic_to_ned
    o = est.output().origin
    offset = geodetic_to_ned(o.lat_deg, o.lon_deg, o.alt_m, HOME)
    assert math.hypot(offset[0], offset[1]) < 1.0
    # the last bad fix arrived at 14.9 s; the checks pass from 17.9 s on, and that fix (valid 110 ms
    # earlier) reaches the horizon 204 ms after its validity
    assert 14.9 + 3.0 + 0.204 - 0.116 - 0.004 <= t_origin <= 14.9 + 3.0 + 0.204 - 0.116 + 0.012
    assert est.output().flags.gps_pos


@pytest.mark.physics
def test_fixes_failing_the_checks_in_flight_are_skipped_then_fusion_stops():
    """In the air, 3 s of fixes with 5 satellites are skipped (counted), GPS fusion continues;
    9 s of them stop GPS fusion (7 s without a usable fix, PX4: at 32.8 s), and the flag says so;
    once fixes pass again for EKF2_REQ_GPS_H / 2, fusion restarts (reset to GPS)."""
    over = ((20.05, 23.05, (("satellites", 5),)), (26.05, 35.05, (("satellites", 5),)))
    sc = Scenario(Static(), 38.0, imu=QUIET_IMU, gps=GOOD_GPS, seed=12, gps_overrides=over)
    est = Estimator(params(EKF2_REQ_GPS_H=2.0))
    samples = samples_of(sc)
    feed_between(est, samples, 0.0, 24.0, landed=False)
    assert est.output().flags.gps_pos and est.counters.quality == 30
    feed_between(est, samples, 24.0, 32.7, landed=False)
    assert est.output().flags.gps_pos
    feed_between(est, samples, 32.7, 35.5, landed=False)
    assert not est.output().flags.gps_pos and est.counters.quality == 120
    feed_between(est, samples, 35.5, 38.0, landed=False)
    assert est.output().flags.gps_pos


# ---- health, inputs, determinism ---------------------------------------------------------------------

@pytest.mark.physics
def test_non_finite_and_out_of_order_inputs_are_counted_and_dropped():
    sc = _quiet_static(12.0)
    est = Estimator(params(EKF2_REQ_GPS_H=2.0))
    samples = samples_of(sc)
    feed_between(est, samples, 0.0, 10.0)
    before = est.output()
    t = samples[2500].time_usec
    nan, inf = math.nan, math.inf
    est.predict(ImuSample(t + 1, (nan, 0.0, -9.81), (0.0, 0.0, 0.0)), 0.004)
    est.predict(ImuSample(t + 2, (0.0, 0.0, -9.81), (0.0, 0.0, 0.0)), nan)
    est.predict(ImuSample(t - 10_000, (0.0, 0.0, -9.81), (0.0, 0.0, 0.0)), 0.004)  # older than the last
    est.fuse_gps(GpsFix(t, nan, 151.0, 30.0, (0.0, 0.0, 0.0), 0.5, 0.8, satellites=12))
    est.fuse_gps(GpsFix(t, -33.0, 151.0, 30.0, (inf, 0.0, 0.0), 0.5, 0.8, satellites=12))
    est.fuse_baro(BaroSample(t, pressure_hpa=-1.0))
    est.fuse_baro(BaroSample(t, altitude_m=inf))
    est.fuse_mag(MagSample(t, (0.2, nan, 0.4)))
    est.fuse_mag(MagSample(t - 500_000, (0.2, 0.0, 0.4)))  # older than the last magnetometer sample
    c = est.counters
    assert (c.non_finite["imu"], c.non_finite["gps"], c.non_finite["baro"], c.non_finite["mag"]) == (2, 2, 2, 1)
    assert c.out_of_order["imu"] == 1 and c.out_of_order["mag"] == 1
    after = est.output()
    assert after.measurement == before.measurement and after.time_usec == before.time_usec
    feed_between(est, samples, 10.004, 12.0)
    e = est.output()
    assert e.flags.healthy, e.flags.reason
    assert np.all(np.isfinite(est.covariance()))
    assert all(math.isfinite(x) for x in (*e.measurement.position, *e.measurement.velocity, *e.position_sd))


@pytest.mark.physics
def test_health_flags_a_gps_velocity_that_disagrees():
    """A GPS whose velocity reads 3 m/s north while its position says at rest (the gate is 5 sigma
    of about 0.3 m/s): the velocity innovations fail their gate (counted) and the health flag
    names them; before, healthy."""
    sc = Scenario(Static(), 30.0, imu=QUIET_IMU, gps=GOOD_GPS, seed=13,
                  gps_overrides=((20.0, 30.0, (("vel_ned", (3.0, 0.0, 0.0)),)),))
    est = Estimator(params(EKF2_REQ_GPS_H=2.0))
    samples = samples_of(sc)
    feed_between(est, samples, 0.0, 19.9, landed=False)
    assert est.output().flags.healthy
    feed_between(est, samples, 19.9, 30.0, landed=False)
    e = est.output()
    assert est.counters.rejected["gps_vel"] > 50
    assert not e.flags.healthy and e.flags.reason == "innovations: gps_vel"


@pytest.mark.physics
def test_same_seeded_inputs_give_bit_identical_outputs():
    sc = Scenario(Flight(takeoff=12.0, climb=4.0), 24.0, seed=21)
    outs = []
    for _ in range(2):
        est = Estimator(params(EKF2_REQ_GPS_H=2.0))
        rows = []
        for s in generate(sc):  # generated afresh: the generator is deterministic too
            feed(est, s, landed=s.time_usec < 12e6)
            e = est.output()
            if e.measurement is not None:
                rows.append((*e.measurement.position, *e.measurement.quaternion, *e.position_sd, *e.gyro_bias))
        outs.append(np.array(rows))
    assert outs[0].shape[0] > 4000
    assert np.array_equal(outs[0], outs[1])
    other = Estimator(params(EKF2_REQ_GPS_H=2.0))
    rec = fly(other, Scenario(Flight(takeoff=12.0, climb=4.0), 24.0, seed=22))
    assert rec.position.shape != outs[0][:, :3].shape or not np.array_equal(rec.position, outs[0][:, :3])


@pytest.mark.unit
def test_a_numerical_failure_restarts_the_filter_and_never_reaches_the_output():
    sc = _quiet_static(6.0)
    est = Estimator(params())
    samples = samples_of(sc)
    feed_between(est, samples, 0.0, 3.0)
    assert est.aligned
    est.ekf.P[4, 7] = math.nan  # as a numerical fault would
    feed_between(est, samples, 3.0, 3.02)
    e = est.output()
    assert not est.aligned and e.measurement is None and est.counters.resets["numerical"] == 1
    assert not e.flags.healthy and "numerical" in e.flags.reason
    feed_between(est, samples, 3.02, 6.0)  # still at rest: it aligns again
    assert est.aligned and all(math.isfinite(x) for x in est.output().measurement.position)


@pytest.mark.unit
def test_output_is_the_internal_state_through_frames():
    """The Measurement is the output predictor's NED / FRD state converted by flightctl.frames only."""
    sc = _quiet_static(3.0)
    est = Estimator(params())
    for s in samples_of(sc):
        feed(est, s)
    t, q, v, p = est.output_state_ned()
    m = est.output().measurement
    assert m.position == vec_ned_to_nwu(p) and m.velocity == vec_ned_to_nwu(v)
    assert m.quaternion == quat_ned_to_nwu(q)
    w = est._gyro_latest
    bg = est.ekf.bg
    assert m.rates == rates_frd_to_flu(tuple(w[i] - bg[i] for i in range(3)))


@pytest.mark.unit
def test_reset_forgets_everything_but_the_counters():
    sc = _quiet_static(4.0)
    est = Estimator(params())
    for s in samples_of(sc):
        feed(est, s)
    assert est.aligned
    est.counters.non_finite["imu"] = 3
    est.reset()
    e = est.output()
    assert not est.aligned and e.measurement is None and e.origin is None and not e.flags.aligned
    assert est.counters.non_finite["imu"] == 3 and est.counters.resets["explicit"] == 1


# ---- the realistic flight -----------------------------------------------------------------------------

GAZEBO_GPS = GpsSpec(pos_sd=0.0028, pos_tau=0.24, vert_sd=0.0056, white_sd=0.0, vel_sd=0.0126)
BRIEF_GPS = GpsSpec(pos_sd=0.5, pos_tau=10.0)  # 0.5 m per axis (0.75 m vertical), 10 s, + 0.05 m white
TUNED = {"EKF2_BARO_NOISE": 0.15, "EKF2_HGT_REF": 0}  # the barometer as it is (0.1 m), as the height
# reference (the other choice, GPS, is test_gps_as_the_height_reference's); everything else PX4's defaults


def realistic(seed: int, gps: GpsSpec, yaw_amp: float = 0.0, skip: float = 0.0) -> dict:
    """Fly the realistic flight and return the p95 figures over the circle (from ``skip`` s into it)
    with the floors the sensors set: ``tilt_floor_deg`` = |horizontal accelerometer turn-on bias| / g
    (unobservable at constant heading), ``baro_floor`` = p95 of the barometer's own drift since
    alignment (the height reference), and ``healthy`` over the window."""
    sc = Scenario(Flight(yaw_amp=yaw_amp), 84.0, seed=seed, gps=gps)
    est, rec = run(sc, **TUNED)
    t0 = sc.motion.circle_start + skip
    r = rec.window(t0).p95()
    samples = samples_of(sc)
    b = samples[0].accel_bias
    r["tilt_floor_deg"] = math.degrees(math.hypot(b[0], b[1]) / GRAVITY_MPS2)
    drift0 = samples[250].baro_drift  # the drift at alignment (1 s)
    drift = np.array([s.baro_drift for s in samples if (s.time_usec - 1000) * 1e-6 >= t0]) - drift0
    r["baro_floor"] = float(np.percentile(np.abs(drift), 95))
    r["healthy"] = bool(rec.window(t0).healthy.all())
    r["rejected"] = sum(est.counters.rejected.values())
    return r


@pytest.mark.physics
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_realistic_flight_on_the_briefs_gps(seed):
    """The paper's x, y sinusoids (1 m, 10 s) at 8 m with a 0.5 m vertical oscillation, 64 s after
    a 14 s ground phase and a 6 s climb; Gazebo's iris IMU (noise, random walks, turn-on biases);
    GPS at 10 Hz, 120 ms late, with a 0.5 m Gauss-Markov error of correlation time 10 s; barometer
    0.1 m + drift; magnetometer noise; EKF2_BARO_NOISE 0.15 m, PX4's defaults otherwise.

    Horizontal (absolute): the estimate follows the receiver's slowly wandering error, p95 within
    20 % of the GPS's own error's p95 (0.86-1.26 m on these seeds) -- the issue's 0.10 m is not
    reachable with this receiver by any filter (the optimal linear filter for exactly this model
    reaches 0.44 m p95; see test_a_slowly_wandering_gps_error_is_not_removable).  Vertical: the
    barometer's own drift plus at most 0.07 m (measured 0.08-0.10 m p95, drift 0.04-0.06 m).  Tilt: at most 1.3 x the unobservable |b_h| / g plus
    0.3 deg; heading: at most tan(I) (2.1) x that plus 1 deg."""
    r = realistic(seed, BRIEF_GPS)
    assert 0.8 * r["gps_horizontal"] <= r["horizontal_abs"] <= 1.2 * r["gps_horizontal"]
    assert_height_and_attitude_at_their_floors(r)


def assert_height_and_attitude_at_their_floors(r):
    """Vertical within 0.07 m of the barometer's own drift; tilt within 1.3 x the unobservable
    |b_h| / g + 0.3 deg, heading within tan(I) (2.1) x that + 1 deg; healthy."""
    assert r["vertical"] <= r["baro_floor"] + 0.07
    assert r["tilt_deg"] <= 1.3 * r["tilt_floor_deg"] + 0.3
    assert r["heading_deg"] <= 2.1 * r["tilt_floor_deg"] + 1.0
    assert r["healthy"]


@pytest.mark.physics
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_realistic_flight_on_a_gazebo_class_gps(seed):
    """The same flight with Gazebo's own GPS error model (gazebo_gps_plugin as it computes it per
    250 Hz physics step: a random walk of 2 m/s/sqrt(Hz) scaled by dt^1.5 and a 1/60 decay per step,
    i.e. 2.8 mm horizontally, correlated over 0.24 s, 120 ms late): horizontal p95 <= 0.07 m, the
    issue's 0.10 m pinned tighter (absolute and local; measured 0.033-0.050 m), vertical <= the barometer drift + 0.07 m, tilt and
    heading as above."""
    r = realistic(seed, GAZEBO_GPS)
    assert r["horizontal_abs"] <= 0.07 and r["horizontal"] <= 0.07  # the 0.10 m, pinned tighter
    assert_height_and_attitude_at_their_floors(r)


@pytest.mark.physics
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_realistic_flight_yawing_meets_the_attitude_targets(seed):
    """The same flight yawing +-86 deg (period 20 s): the rotation separates the accelerometer bias
    from the tilt, and from 20 s into it tilt p95 <= 1 deg and heading p95 <= 3 deg."""
    r = realistic(seed, GAZEBO_GPS, yaw_amp=1.5, skip=20.0)
    assert r["tilt_deg"] <= 1.0 and r["heading_deg"] <= 1.5
    assert r["horizontal_abs"] <= 0.2 and r["vertical"] <= r["baro_floor"] + 0.07


@pytest.mark.physics
@pytest.mark.parametrize("values, vertical, horizontal", [
    ({"EKF2_HGT_REF": 1}, 0.12, 0.05),                             # measured 0.089 / 0.032 m
    ({"EKF2_HGT_REF": 1, "EKF2_GPS_P_NOISE": 0.05}, 0.05, 0.03),  # 0.032 / 0.019 m
    ({"EKF2_BARO_CTRL": 0}, 0.15, 0.05),                           # 0.115 / 0.032 m
])
def test_gps_as_the_height_reference(values, vertical, horizontal):
    """Gazebo's millimetre GPS, seed 1.  GPS height as the reference (PX4's default EKF2_HGT_REF 1)
    with PX4's EKF2_GPS_P_NOISE 0.5 m (height noise max(epv, 1.5 x 0.5 m), as PX4) gives no better
    height than our barometer reference (0.089 against 0.092 m p95: the issue's EKF2 figure of
    6-7 cm on Gazebo is this); told the receiver's real accuracy (EKF2_GPS_P_NOISE 0.05 m) it gives
    0.032 m vertical and 0.019 m horizontal.  Without a barometer (EKF2_BARO_CTRL 0) GPS height
    becomes the reference by itself (0.115 m)."""
    sc = Scenario(Flight(), 84.0, seed=1, gps=GAZEBO_GPS)
    _, rec = run(sc, **{**TUNED, **values})
    r = rec.window(sc.motion.circle_start).p95()
    assert r["vertical"] <= vertical and r["horizontal_abs"] <= horizontal


@pytest.mark.unit
def test_parameters_apply_while_running():
    sc = _quiet_static(3.0)
    est = Estimator(params())
    for s in samples_of(sc):
        feed(est, s)
    ps = params(EKF2_TAU_VEL=0.5, EKF2_GPS_DELAY=200.0)
    est.apply_params(ps)
    assert est._out.tau_vel == 0.5 and est.cfg.gps_delay_us == 200_000
    assert est._active.gps_delay_us == 110_000  # reboot-required: at the next reset
    est.reset()
    assert est._active.gps_delay_us == 200_000


def _ekf2_vertical_channel(ramp_start: float, rate: float, t_end: float, window: float, dt: float = 0.012):
    """EKF2's vertical channel as a linear Kalman filter: height and vertical velocity (down), the
    accelerometer's z bias and the barometer's offset state, with EKF2's default noises
    (EKF2_ACC_NOISE 0.35 and EKF2_ACC_B_NOISE 0.003 per filter sample, EST_HGT_B_NSD 0.13 as a
    density; GPS velocity 1.5 x 0.3 m/s and height 1.5 x 0.5 m at 5 Hz, barometer 3.5 m at 50 Hz)
    on a vehicle at rest whose z bias drifts at ``rate`` m/s^3 from ``ramp_start``.  Returns the
    mean height and vertical-velocity errors over the last ``window`` s."""
    F = np.array([[1.0, dt, 0.0, 0.0], [0.0, 1.0, -dt, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    Q = np.diag([0.0, (0.35 * dt) ** 2, (0.003 * dt) ** 2, 0.13 ** 2 * dt])
    P = np.diag([0.25, 0.01, 0.2 ** 2, 3.5 ** 2])
    gps = ((np.array([0.0, 1.0, 0.0, 0.0]), (1.5 * 0.3) ** 2), (np.array([1.0, 0.0, 0.0, 0.0]), (1.5 * 0.5) ** 2))
    baro = ((np.array([-1.0, 0.0, 0.0, 1.0]), 3.5 ** 2),)
    x, bias, errors = np.zeros(4), 0.0, []
    for k in range(1, int(round(t_end / dt)) + 1):
        t = k * dt
        if t > ramp_start:
            bias += rate * dt
        x = np.array([x[0] + dt * x[1], x[1] + dt * (bias - x[2]), x[2], x[3]])  # the truth is at rest
        P = F @ P @ F.T + Q
        due = (gps if abs(t / 0.2 - round(t / 0.2)) * 0.2 < dt / 2 else ()) + \
              (baro if abs(t / 0.02 - round(t / 0.02)) * 0.02 < dt / 2 else ())
        for H, R in due:
            K = P @ H / (H @ P @ H + R)
            x = x - K * (H @ x)
            P = P - np.outer(K, H @ P)
        if t >= t_end - window:
            errors.append(x[:2].copy())
    return tuple(np.mean(errors, axis=0))


@pytest.mark.physics
def test_with_ekf2s_defaults_the_vertical_channel_lags_a_drifting_bias_as_ekf2s_equations_do():
    """The README's account of the vertical error on EKF2's defaults: at rest in the air (no
    zero-velocity updates), on a near-perfect GPS and barometer, an accelerometer z bias drifting
    at -0.0022 m/s^3 (about seed 2's over the paper's last 30 s) makes the height run 0.3 m and the
    vertical velocity 0.2 m/s off after 40 s, because EKF2's noise floors let the filter trust
    its accelerometer.  Our filter gives what the 4-state linear model of EKF2's vertical channel
    gives, within 15 % (measured: -0.315 / -0.195 against -0.302 / -0.182), so the error is EKF2's
    tuning, not our filter.  The parameter file for the sensors (GPS 0.05 m and 0.05 m/s, barometer
    0.15 m) cuts it by more than 2x (measured -0.038 / -0.084)."""
    ramp_start, rate, t_end = 40.0, -0.0022, 80.0
    sc = Scenario(Static(), t_end, imu=ImuSpec(gyro_turn_on=0.0, accel_turn_on=0.0, gyro_walk=0.0, accel_walk=0.0,
                                              accel_bias=(0.0, 0.0, 0.0),
                                              accel_bias_ramp=(ramp_start, (0.0, 0.0, rate))),
                  gps=GpsSpec(rate_hz=5.0, pos_sd=0.0, vert_sd=0.0, white_sd=0.01, vel_sd=0.01),
                  baro=BaroSpec(noise_sd=0.1, drift=0.0), seed=3)

    def errors(**values):
        w = fly(Estimator(params(EKF2_REQ_GPS_H=2.0, **values)), sc, samples_of(sc), landed_until=20.0).window(70.0)
        return (float(np.mean(w.position[:, 2] - w.truth_local[:, 2])),
                float(np.mean(w.velocity[:, 2] - w.truth_velocity[:, 2])))

    height, velocity = errors()
    ref_height, ref_velocity = _ekf2_vertical_channel(ramp_start, rate, t_end, 10.0)
    assert ref_height == pytest.approx(-0.302, abs=0.005) and ref_velocity == pytest.approx(-0.182, abs=0.005)
    assert height == pytest.approx(ref_height, rel=0.15)
    assert velocity == pytest.approx(ref_velocity, rel=0.15)
    matched_height, matched_velocity = errors(EKF2_GPS_V_NOISE=0.05, EKF2_GPS_P_NOISE=0.05, EKF2_BARO_NOISE=0.15)
    assert abs(matched_height) < abs(height) / 5 and abs(matched_velocity) < abs(velocity) / 2


@pytest.mark.physics
@pytest.mark.parametrize("tau, floor_p95", [(1.0, 0.256), (10.0, 0.444), (60.0, 0.661)])
def test_a_slowly_wandering_gps_error_is_not_removable(tau, floor_p95):
    """What any filter can remove from a Gauss-Markov GPS error of sigma 0.5 m per axis: the
    steady-state error of the optimal linear filter for exactly this sensor model (GPS position
    with that error plus 0.05 m white, GPS velocity with 0.05 m/s white, the accelerometer's noise
    and bias walk; tests/synthetic_sensors.gauss_markov_floor) is, as a horizontal p95 (2.448 sigma),
    0.26 m at tau 1 s, 0.44 m at 10 s, 0.66 m at 60 s: above 0.10 m whenever tau >= 1 s; only a
    receiver error correlated over less than about 0.1 s or below about 0.1 m allows it.  Our
    filter, like EKF2, treats the GPS position as white: on the flight its error follows the
    receiver's (within 20 % of its p95)."""
    sigma = gauss_markov_floor(0.5, tau, 10.0, 0.05, 0.05, 4e-3, 6e-3)
    assert 2.448 * sigma == pytest.approx(floor_p95, abs=0.002)
    assert 2.448 * gauss_markov_floor(0.3, 1.0, 10.0, 0.05, 0.05, 4e-3, 6e-3) > 0.10
    assert 2.448 * gauss_markov_floor(0.1, 0.1, 10.0, 0.05, 0.05, 4e-3, 6e-3) < 0.10
    if tau == 10.0:
        r = realistic(1, GpsSpec(pos_sd=0.5, pos_tau=tau))
        assert 0.8 * r["gps_horizontal"] <= r["horizontal_abs"] <= 1.2 * r["gps_horizontal"]
        assert r["horizontal_abs"] > 2.0 * floor_p95 * 0.8  # the white-GPS assumption costs about 2x


@pytest.mark.unit
def test_the_truth_score_pairs_a_step_and_its_truth_in_either_order():
    """sim_bridge now sends the truth after the sensors (flightctl reads it after its command),
    the in-process transport before them: the same steps and truths give the same figures,
    each step paired once, a truth without its step never."""
    from flightctl import frames
    from flightctl.control.types import Measurement, Reference
    from flightctl.sensor_input import TruthSample
    from flightctl.state_source import TruthScore

    class Source:  # an estimator's source: its origin is known
        name, origin = "ekf", frames.PX4_SITL_HOME

    home = frames.PX4_SITL_HOME
    steps, truths = [], []
    for k in range(1, 200):
        t_us = 4000 * k
        true_ned = (0.01 * k, -0.02 * k, -1.0 - 0.001 * k)
        lat, lon, alt = frames.ned_to_geodetic(true_ned, home)
        truths.append(TruthSample(t_us, lat, lon, alt, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
        est_nwu = frames.vec_ned_to_nwu((true_ned[0] + 0.03 * math.sin(k), true_ned[1], true_ned[2] + 0.05))
        steps.append((t_us, Measurement(est_nwu, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                      Reference(frames.vec_ned_to_nwu(true_ned), (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3,
                                0.0, 0.0, 0.0)))
    summaries = []
    for truth_first in (True, False):
        score = TruthScore()
        for (t_us, m, r), truth in zip(steps, truths):
            if truth_first:
                score.truth(truth, Source)
                score.step(t_us, m, r, True, Source)
            else:
                score.step(t_us, m, r, True, Source)
                score.truth(truth, Source)
        stray = truths[0]
        score.truth(TruthSample(10_000_000, stray.lat_deg, stray.lon_deg, stray.alt_m, (0.0,) * 3,
                                (1.0, 0.0, 0.0, 0.0), (0.0,) * 3), Source)  # no step of its time: never paired
        summaries.append(score.summary())
        assert score.paired == len(steps)
    assert summaries[0] == summaries[1]
    e = summaries[0]["estimation_error"]
    assert e["vertical_p95_m"] == pytest.approx(0.05, abs=0.002)
    assert 0.02 < e["horizontal_p95_m"] < 0.031
    assert summaries[0]["rmse_position"] == pytest.approx(0.0, abs=1e-6)  # the truth is on its reference
