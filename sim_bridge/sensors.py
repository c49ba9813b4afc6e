"""What an estimator delivers: position, velocity and attitude with slowly wandering errors, and a
gyro with white noise and a residual bias, all delayed.  Pure: seeded, no clock, no I/O.

The figures (issue 9), ``light`` / ``typical``:

- position, velocity, attitude: first-order Gauss-Markov errors, the shape an EKF's output error
  has (it follows the GNSS/vision aiding with the filter's time constant): position 1 / 3 cm with
  tau 1 s, velocity 2 / 5 cm/s with tau 0.25 s, attitude 0.1 / 0.3 deg with tau 0.5 s plus a white
  part of 0.02 / 0.05 deg.  The issue's figures, of the order of the 1-sigma position, velocity
  and tilt accuracy PX4's EKF2 reports for itself with RTK or vision aiding (light) and with a
  good GNSS fix (typical); not measured here.
- gyro: white noise density 1e-4 / 3e-4 rad/s/sqrt(Hz): the MPU-6000 datasheet's rate noise
  spectral density 0.005 deg/s/sqrt(Hz) (8.7e-5 rad/s/sqrt(Hz)) rounded up, and the ADIS16448
  datasheet's 0.0135 deg/s/sqrt(Hz) (2.4e-4) rounded up for an airframe's vibration; drawn at the
  physics rate with sigma = density / sqrt(dt) (the discrete-time convention of Kalibr's and
  Gazebo's IMU models: 3.2e-3 / 9.5e-3 rad/s per 1 kHz sample), so an estimator that averages
  would see less.  A residual bias (what the EKF's bias states leave) of 0.5e-3 / 2e-3 rad/s, modelled as a
  slow Gauss-Markov process (tau 100 s) started from its stationary distribution.
- delay: 1 / 5 ms on every channel (the EKF's output-predictor lag plus transport).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from flightctl.rotations import quat_multiply, quat_normalize
from sim_bridge.noise import NormalRows

DEG = math.pi / 180.0
_CHUNK = 2048


@dataclass(frozen=True)
class SensorSpec:
    position_sd: float = 0.0       # m, Gauss-Markov
    position_tau: float = 1.0      # s
    velocity_sd: float = 0.0       # m/s
    velocity_tau: float = 0.25     # s
    attitude_sd: float = 0.0       # rad, Gauss-Markov
    attitude_tau: float = 0.5      # s
    attitude_white: float = 0.0    # rad, white
    gyro_density: float = 0.0      # rad/s/sqrt(Hz)
    gyro_bias_sd: float = 0.0      # rad/s
    gyro_bias_tau: float = 100.0   # s
    delay: float = 0.0             # s

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"sensor {name} must be finite and >= 0, got {value!r}")
        for name in ("position_tau", "velocity_tau", "attitude_tau", "gyro_bias_tau"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"sensor {name} must be > 0")

    @property
    def is_ideal(self) -> bool:
        return not any((self.position_sd, self.velocity_sd, self.attitude_sd, self.attitude_white,
                        self.gyro_density, self.gyro_bias_sd, self.delay))


PRESETS = {
    "ideal": SensorSpec(),
    "light": SensorSpec(0.01, 1.0, 0.02, 0.25, 0.1 * DEG, 0.5, 0.02 * DEG, 1e-4, 0.5e-3, 100.0, 0.001),
    "typical": SensorSpec(0.03, 1.0, 0.05, 0.25, 0.3 * DEG, 0.5, 0.05 * DEG, 3e-4, 2e-3, 100.0, 0.005),
}


class GaussMarkov:
    """x[k+1] = a x[k] + sd sqrt(1 - a^2) n[k], a = exp(-dt / tau): stationary std ``sd``."""

    def __init__(self, sd: float, tau: float, dt: float, x0: float):
        self.a = math.exp(-dt / tau)
        self.b = sd * math.sqrt(1.0 - self.a * self.a)
        self.x = x0


class EstimatorOutputModel:
    """Advance once per physics step (``advance``); ``apply`` reads the current errors."""

    def __init__(self, spec: SensorSpec, dt: float, seed: int):
        self.spec, self.dt = spec, dt
        self._rng = np.random.default_rng(seed)
        start = self._rng.standard_normal(12)  # stationary start: no transient
        s = spec
        self._gm = ([GaussMarkov(s.position_sd, s.position_tau, dt, s.position_sd * start[i]) for i in range(3)]
                    + [GaussMarkov(s.velocity_sd, s.velocity_tau, dt, s.velocity_sd * start[3 + i]) for i in range(3)]
                    + [GaussMarkov(s.attitude_sd, s.attitude_tau, dt, s.attitude_sd * start[6 + i]) for i in range(3)]
                    + [GaussMarkov(s.gyro_bias_sd, s.gyro_bias_tau, dt, s.gyro_bias_sd * start[9 + i]) for i in range(3)])
        self._gyro_sd = s.gyro_density / math.sqrt(dt)
        self._white = [0.0] * 6  # attitude white (3), gyro white (3)
        self.delay_steps = int(round(s.delay / dt))
        self._history: deque = deque(maxlen=self.delay_steps + 1)
        self._normals = NormalRows(self._rng, 18, _CHUNK).next

    def advance(self, true_state) -> None:
        """One physics step: new noise, and the true state into the delay line."""
        n = self._normals()
        for g, ni in zip(self._gm, n):
            g.x = g.a * g.x + g.b * ni
        aw, gs = self.spec.attitude_white, self._gyro_sd
        self._white = [aw * n[12], aw * n[13], aw * n[14], gs * n[15], gs * n[16], gs * n[17]]
        self._history.append(true_state)

    def delayed(self, true_state):
        """The state ``delay`` seconds ago (the oldest available at the very start)."""
        return self._history[0] if self._history else true_state

    def apply(self, position, velocity, quaternion, rates):
        g, w = self._gm, self._white
        position = (position[0] + g[0].x, position[1] + g[1].x, position[2] + g[2].x)
        velocity = (velocity[0] + g[3].x, velocity[1] + g[4].x, velocity[2] + g[5].x)
        dx, dy, dz = g[6].x + w[0], g[7].x + w[1], g[8].x + w[2]
        angle = math.sqrt(dx * dx + dy * dy + dz * dz)
        if angle > 0.0:  # q (x) exp(delta / 2): a small rotation about the body axes
            half = math.sin(0.5 * angle) / angle
            quaternion = quat_normalize(quat_multiply(quaternion, (math.cos(0.5 * angle), half * dx, half * dy, half * dz)))
        rates = (rates[0] + g[9].x + w[3], rates[1] + g[10].x + w[4], rates[2] + g[11].x + w[5])
        return position, velocity, quaternion, rates
