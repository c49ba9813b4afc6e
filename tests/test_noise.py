"""Noise models: Simulink-style band-limited white noise and sensor noise."""
import math

import numpy as np
import pytest

from flightctl.rotations import euler_to_quat, quat_conjugate, quat_multiply
from sim_bridge.noise import BandLimitedWhiteNoise, SensorNoise

pytestmark = pytest.mark.physics

TS, POWER = 0.01, 4e-3  # docs/paper_corrections.md's process noise


def samples(noise, count, offset=0.5):
    return np.array([noise.value((k + offset) * noise.sample_time) for k in range(count)])


def test_band_limited_std_is_sqrt_power_over_sample_time():
    x = samples(BandLimitedWhiteNoise(POWER, TS, 6, seed=3), 40_000)
    assert x.shape == (40_000, 6)
    np.testing.assert_allclose(x.std(axis=0), math.sqrt(POWER / TS), rtol=0.02)  # 0.632
    assert np.abs(x.mean(axis=0)).max() < 0.02


def test_band_limited_power_per_component():
    x = samples(BandLimitedWhiteNoise((1e-3, 0.0, 9e-3), 0.02, 3, seed=1), 20_000)
    np.testing.assert_allclose(x.std(axis=0)[[0, 2]], np.sqrt([0.05, 0.45]), rtol=0.03)
    assert np.all(x[:, 1] == 0.0)


def test_band_limited_held_between_samples_and_new_at_each_instant():
    noise = BandLimitedWhiteNoise(POWER, TS, 6, seed=5)
    for k in (0, 1, 17, 1500):
        at = noise.value(k * TS)
        assert all(noise.value((k + f) * TS) == at for f in (0.1, 0.5, 0.999))
        assert noise.value((k + 1) * TS) != at


def test_band_limited_independent_between_samples_and_components():
    x = samples(BandLimitedWhiteNoise(POWER, TS, 2, seed=9), 50_000)
    for c in range(2):
        lag1 = np.corrcoef(x[:-1, c], x[1:, c])[0, 1]
        assert abs(lag1) < 0.02
    assert abs(np.corrcoef(x[:, 0], x[:, 1])[0, 1]) < 0.02


def test_band_limited_deterministic_and_independent_of_call_pattern():
    sparse = BandLimitedWhiteNoise(POWER, TS, 6, seed=21)
    dense = BandLimitedWhiteNoise(POWER, TS, 6, seed=21)
    at_samples = [sparse.value(k * TS) for k in range(3000)]
    at_physics_steps = [dense.value(j * 0.001) for j in range(30_000)]  # 1 kHz calls
    assert at_physics_steps[::10] == at_samples
    assert dense.value(5.0 * TS) == at_samples[5]  # going back replays the same sequence
    other = BandLimitedWhiteNoise(POWER, TS, 6, seed=22)
    assert [other.value(k * TS) for k in range(3000)] != at_samples
    sparse.reset()
    assert [sparse.value(k * TS) for k in range(3000)] == at_samples


@pytest.mark.parametrize("kwargs, word", [
    ({"power": -1.0}, "power"), ({"power": float("nan")}, "power"),
    ({"sample_time": 0.0}, "sample_time"), ({"size": 0}, "size"),
    ({"power": (1.0, 2.0)}, "power"), ({"seed": -1}, "seed"),
])
def test_band_limited_bad_input(kwargs, word):
    args = {"power": POWER, "sample_time": TS, "size": 3, "seed": 0, **kwargs}
    with pytest.raises(ValueError, match=word):
        BandLimitedWhiteNoise(**args)


Q = euler_to_quat(0.3, -0.2, 1.0)
STATE = ((1.0, -2.0, 8.0), (0.5, 0.25, -0.2), Q, (0.01, -0.02, 0.3))


def test_sensor_noise_zero_is_identity():
    out = SensorNoise(0.0, 0.0, 0.0, 0.0, seed=1).apply(*STATE)
    assert all(a is b for a, b in zip(out, STATE, strict=True))
    only_position = SensorNoise(0.1, 0.0, 0.0, 0.0, seed=1).apply(*STATE)
    assert only_position[0] != STATE[0] and all(a is b for a, b in zip(only_position[1:], STATE[1:]))


def test_sensor_noise_statistics_and_unit_quaternion():
    stds = (0.05, 0.2, 0.01, 0.03)
    noise = SensorNoise(*stds, seed=4)
    pos, vel, att, rate = [], [], [], []
    for _ in range(20_000):
        p, v, q, r = noise.apply(*STATE)
        assert abs(math.sqrt(sum(c * c for c in q)) - 1.0) < 1e-12
        error = quat_multiply(quat_conjugate(Q), q)  # body-frame error rotation
        sign = 1.0 if error[0] >= 0.0 else -1.0
        att.append([2.0 * sign * c for c in error[1:]])  # small-angle rotation vector
        pos.append(np.subtract(p, STATE[0]))
        vel.append(np.subtract(v, STATE[1]))
        rate.append(np.subtract(r, STATE[3]))
    for errors, std in zip((pos, vel, att, rate), stds):
        errors = np.array(errors)
        np.testing.assert_allclose(errors.std(axis=0), std, rtol=0.03)
        assert np.abs(errors.mean(axis=0)).max() < 0.05 * std


def test_sensor_noise_deterministic_with_seed():
    def run(seed):
        noise = SensorNoise(0.05, 0.2, 0.01, 0.03, seed=seed)
        return [noise.apply(*STATE) for _ in range(100)], noise
    first, noise = run(8)
    assert run(8)[0] == first and run(9)[0] != first
    noise.reset()
    assert [noise.apply(*STATE) for _ in range(100)] == first


@pytest.mark.parametrize("index, name", [(0, "position_std"), (1, "velocity_std"),
                                         (2, "attitude_std"), (3, "rate_std")])
def test_sensor_noise_bad_std(index, name):
    stds = [0.1, 0.1, 0.1, 0.1]
    stds[index] = -0.1
    with pytest.raises(ValueError, match=name):
        SensorNoise(*stds, seed=0)
