"""Noise models of the simulator: process noise on the plant's accelerations and sensor noise.

Pure: no clock, no I/O, no global RNG.  Each model owns a ``numpy.random.Generator`` created
from the integer ``seed`` given to its constructor; ``reset()`` recreates it, so the same seed
repeats the same sequence.  Random numbers are drawn in chunks so a per-step call is scalar math.
"""
from __future__ import annotations

import math

import numpy as np

from flightctl.rotations import quat_multiply, quat_normalize

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

_CHUNK = 1024  # samples (or measurements) drawn at a time


class NormalRows:
    """Rows of ``width`` standard normals from ``rng``, drawn ``chunk`` rows per numpy call (one
    call instead of one per step; the sequence is the same whatever the chunk)."""

    def __init__(self, rng, width: int, chunk: int = _CHUNK):
        self._rng, self._shape = rng, (chunk, width)
        self._draws: list[list[float]] = []
        self._next = 0

    def next(self) -> list[float]:
        if self._next >= len(self._draws):
            self._draws = self._rng.standard_normal(self._shape).tolist()
            self._next = 0
        row = self._draws[self._next]
        self._next += 1
        return row


def _seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _non_negative(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not (math.isfinite(x) and x >= 0.0):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return x


class BandLimitedWhiteNoise:
    """Simulink's Band-Limited White Noise block (docs/paper_corrections.md's process noise).

    At each t = k * sample_time (s) a new independent Gaussian vector of ``size`` components, each
    of std sqrt(power / sample_time), is drawn and held until the next sample instant (zero-order
    hold).  ``power`` (the noise PSD height, unit^2 * s, e.g. (m/s^2)^2 s for an acceleration) is
    one number or one per component.  ``value(t)`` is a pure function of t for a given seed: it
    does not depend on how often, or in which order, it is called.
    """

    def __init__(self, power, sample_time: float, size: int, seed: int):
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
            raise ValueError(f"size must be a positive integer, got {size!r}")
        self.size = int(size)
        self.sample_time = _non_negative("sample_time", sample_time)
        if self.sample_time == 0.0:
            raise ValueError("sample_time must be > 0")
        powers = list(power) if np.ndim(power) else [power] * self.size
        if len(powers) != self.size:
            raise ValueError(f"power must be one number or {self.size}, got {power!r}")
        self.power = tuple(_non_negative("power", p) for p in powers)
        self.std = np.sqrt(np.array(self.power) / self.sample_time)  # per component
        self.seed = _seed(seed)
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._chunk_index = -1
        self._chunk: list[tuple[float, ...]] = []

    def _load_chunk(self, index: int) -> None:
        if index < self._chunk_index:  # went back: replay the sequence from the seed
            self.reset()
        while self._chunk_index < index:
            draws = self._rng.standard_normal((_CHUNK, self.size)) * self.std
            self._chunk_index += 1
            self._chunk = [tuple(row) for row in draws.tolist()]

    def value(self, t: float) -> tuple[float, ...]:
        """The held noise sample at time t >= 0 (s): a tuple of ``size`` floats."""
        k = math.floor(t / self.sample_time + 1e-6)
        if k < 0:
            raise ValueError(f"t must be >= 0, got {t!r}")
        index, row = divmod(k, _CHUNK)
        if index != self._chunk_index:
            self._load_chunk(index)
        return self._chunk[row]


class SensorNoise:
    """White Gaussian measurement noise on the measured state (NWU/FLU, SI units).

    ``apply(position, velocity, attitude_quat, rates)`` returns the same four things with noise
    added: position (m) std ``position_std``, velocity (m/s) std ``velocity_std``, body rates
    (rad/s) std ``rate_std``, each per axis; the attitude (unit quaternion (w, x, y, z), body to
    world) is rotated by a small random rotation about the body axes, rotation vector of std
    ``attitude_std`` rad per axis: q_measured = q * exp(delta / 2), normalised, w >= 0.  A group with std 0 is returned
    unchanged (the same object), so all stds zero is the exact identity.  Every call draws a fresh,
    independent noise vector.
    """

    def __init__(self, position_std: float, velocity_std: float, attitude_std: float,
                 rate_std: float, seed: int):
        self.position_std = _non_negative("position_std", position_std)
        self.velocity_std = _non_negative("velocity_std", velocity_std)
        self.attitude_std = _non_negative("attitude_std", attitude_std)
        self.rate_std = _non_negative("rate_std", rate_std)
        self.seed = _seed(seed)
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._normals = NormalRows(self._rng, 12).next  # position, velocity, attitude, rates (3 each)

    @staticmethod
    def _add(v: Vec3, std: float, n: list[float]) -> Vec3:
        return (v[0] + std * n[0], v[1] + std * n[1], v[2] + std * n[2])

    def apply(self, position: Vec3, velocity: Vec3, attitude_quat: Quat,
              rates: Vec3) -> tuple[Vec3, Vec3, Quat, Vec3]:
        n = self._normals()
        if self.position_std:
            position = self._add(position, self.position_std, n[0:3])
        if self.velocity_std:
            velocity = self._add(velocity, self.velocity_std, n[3:6])
        if self.attitude_std:
            dx, dy, dz = (self.attitude_std * a for a in n[6:9])
            angle = math.sqrt(dx * dx + dy * dy + dz * dz)
            # exp map of the rotation vector delta; sin(a/2)/a -> 1/2 as a -> 0
            half = 0.5 if angle < 1e-12 else math.sin(0.5 * angle) / angle
            small = (math.cos(0.5 * angle), half * dx, half * dy, half * dz)
            attitude_quat = quat_normalize(quat_multiply(attitude_quat, small))
        if self.rate_std:
            rates = self._add(rates, self.rate_std, n[9:12])
        return position, velocity, attitude_quat, rates
