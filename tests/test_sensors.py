"""The estimator-output sensor model: statistics, correlation times, bias, delay, determinism."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.param_decls import default_sim_params, sensor_preset_params
from sim_bridge.sensors import PRESETS, EstimatorOutputModel, GaussMarkov, SensorSpec
from sim_bridge.simulation import Simulation, trim_on_reference
from flightctl.trajectory import PaperTrajectory

pytestmark = pytest.mark.physics

STILL = ((1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def errors(spec: SensorSpec, n: int, dt: float = 0.001, seed: int = 1) -> np.ndarray:
    model = EstimatorOutputModel(spec, dt, seed)
    out = np.empty((n, 12))
    for k in range(n):
        model.advance(STILL)
        p, v, q, w = model.apply(*STILL)
        out[k, 0:3] = np.subtract(p, STILL[0])
        out[k, 3:6] = np.subtract(v, STILL[1])
        out[k, 6:9] = 2.0 * np.array(q[1:4])  # small-angle rotation vector
        out[k, 9:12] = w
    return out


def lag_correlation(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


def test_gauss_markov_errors_have_the_declared_std_and_correlation_time():
    spec = SensorSpec(position_sd=0.03, position_tau=1.0, velocity_sd=0.05, velocity_tau=0.25,
                      attitude_sd=0.005, attitude_tau=0.5)
    e = errors(spec, 200_000, dt=0.001)  # 200 s: 200 correlation times of the slowest
    assert np.std(e[:, 0:3]) == pytest.approx(0.03, rel=0.15)
    assert np.std(e[:, 3:6]) == pytest.approx(0.05, rel=0.1)
    assert np.std(e[:, 6:9]) == pytest.approx(0.005, rel=0.1)
    # correlation at one time constant is exp(-1)
    for cols, tau in ((slice(0, 3), 1.0), (slice(3, 6), 0.25), (slice(6, 9), 0.5)):
        r = np.mean([lag_correlation(e[:, c], int(tau / 0.001)) for c in range(cols.start, cols.stop)])
        assert r == pytest.approx(math.exp(-1.0), abs=0.12)


def test_gyro_white_noise_and_residual_bias():
    dt = 0.001
    spec = SensorSpec(gyro_density=3e-4, gyro_bias_sd=2e-3, gyro_bias_tau=100.0)
    e = errors(spec, 100_000, dt)
    rates = e[:, 9:12]
    white = np.diff(rates, axis=0) / math.sqrt(2.0)  # the slow bias cancels in a difference
    assert np.std(white) == pytest.approx(3e-4 / math.sqrt(dt), rel=0.05)
    assert abs(lag_correlation(rates[:, 0] - rates[:, 0].mean() - 0, 1)) < 0.5  # mostly white at 1 kHz
    # the bias is a slow offset: over 100 s it barely moves, and across seeds its spread is its sd
    biases = [errors(spec, 2000, dt, seed)[:, 9].mean() for seed in range(40)]
    assert np.std(biases) == pytest.approx(2e-3, rel=0.35)


def test_delay_is_exactly_what_was_asked():
    dt = 0.001
    model = EstimatorOutputModel(SensorSpec(delay=0.005), dt, seed=3)
    for k in range(20):
        model.advance(((float(k), 0.0, 0.0), (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3))
    p, _, _, _ = model.apply(*model.delayed(STILL))
    assert p[0] == 19.0 - 5.0  # 5 physics steps = 5 ms old


def test_same_seed_same_errors_other_seed_other_errors():
    spec = PRESETS["typical"]
    a, b, c = errors(spec, 500, seed=4), errors(spec, 500, seed=4), errors(spec, 500, seed=5)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_presets_reach_the_simulation_through_parameters():
    params = default_sim_params()
    params.update(sensor_preset_params("light"))
    sim = Simulation(params.as_dict(), trim_on_reference(PaperTrajectory().sample(0.0)))
    assert sim.estimator is not None and sim.estimator.delay_steps == 1
    measured = sim.measure()
    assert measured[0] != sim.plant.position
    ideal = Simulation(default_sim_params().as_dict())
    assert ideal.estimator is None and ideal.measure()[0] == ideal.plant.position
    with pytest.raises(ValueError):
        sensor_preset_params("perfect")


def test_gauss_markov_coefficients():
    g = GaussMarkov(2.0, 0.5, 0.001, 0.0)
    assert g.a == pytest.approx(math.exp(-0.002))
    assert g.b ** 2 / (1 - g.a ** 2) == pytest.approx(4.0)


def test_gyro_bias_walks_with_the_declared_intensity():
    """The residual bias is a slow Gauss-Markov process: over a lag L its change has variance
    2 sd^2 (1 - exp(-L / tau)), i.e. a random walk of intensity sd sqrt(2 / tau) for L << tau."""
    dt, sd, tau = 0.01, 2e-3, 100.0
    spec = SensorSpec(gyro_bias_sd=sd, gyro_bias_tau=tau)  # no white part: the rates are the bias
    bias = errors(spec, 100_000, dt, seed=7)[:, 9:12]       # 1000 s, 10 correlation times
    for lag_s in (1.0, 10.0):
        lag = int(lag_s / dt)
        steps = bias[lag:] - bias[:-lag]
        assert np.var(steps) == pytest.approx(2 * sd ** 2 * (1 - math.exp(-lag_s / tau)), rel=0.15)
    one_second = np.std(bias[100:] - bias[:-100])
    assert one_second == pytest.approx(sd * math.sqrt(2.0 / tau), rel=0.1)  # rad/s per sqrt(s)


@pytest.mark.parametrize("delay_s, steps", [(0.002, 2), (0.005, 5)])
def test_simulation_delays_every_channel_by_exactly_the_parameter(delay_s, steps):
    params = default_sim_params()
    params.update({"SIM_SNS_DELAY": delay_s, "SIM_WIND": 1})
    sim = Simulation(params.as_dict(), trim_on_reference(PaperTrajectory().sample(0.0)))
    truth = [(sim.plant.position, sim.plant.velocity, sim.plant.quaternion, sim.plant.rates)]
    for k in range(20):
        sim.step([0.62, 0.6, 0.61, 0.6])  # unequal: every channel moves
        truth.append((sim.plant.position, sim.plant.velocity, sim.plant.quaternion, sim.plant.rates))
        measured = sim.measure()
        expected = truth[max(0, len(truth) - 1 - steps)]
        assert measured == expected  # exactly the state `steps` physics steps ago
    assert sim.measure() != truth[-1]


def test_sim_bridge_sends_the_same_measurements_as_the_runner_sees():
    """The MAVLink vehicle's ODOMETRY carries Simulation.measure(): the same seeded model the
    in-process runner gives its controller."""
    from flightctl.frames import vec_nwu_to_ned
    from flightctl.link import mavlink
    from sim_bridge.sim_messages import sample_messages
    params = default_sim_params()
    params.update({**sensor_preset_params("typical"), "SIM_SEED": 11})
    start = trim_on_reference(PaperTrajectory().sample(0.0))
    sender, twin = Simulation(params.as_dict(), start), Simulation(params.as_dict(), list(start))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    for k in range(30):
        odometry = [m for m in sample_messages(mav, k * 1000, sender, False) if m.get_type() == "ODOMETRY"][0]
        position = vec_nwu_to_ned(twin.measure()[0])
        assert (odometry.x, odometry.y, odometry.z) == pytest.approx(position, abs=1e-6)
        assert position != pytest.approx(vec_nwu_to_ned(twin.plant.position), abs=1e-4)
        for sim in (sender, twin):
            sim.step([0.6] * 4)
