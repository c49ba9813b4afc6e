"""Loop timing statistics: percentiles of every step's latency and compute time, cheap enough to
update on every control step and to summarise from inside the loop."""
from __future__ import annotations

import math


class RollingPercentiles:
    """p50/p99/max of every value seen, from a log-spaced histogram (3.5 % bins from 0.1 to 1e7).

    ``add`` is O(1) with no allocation; ``summary`` costs a cumulative sum over a few hundred bins,
    cheap enough to report once a second from inside the loop.
    """

    LOW, DECADES, BINS_PER_DECADE = 0.1, 8, 66

    def __init__(self):
        self._counts = [0] * (self.DECADES * self.BINS_PER_DECADE + 2)
        self._scale = self.BINS_PER_DECADE / math.log(10.0)
        self._log_low = math.log(self.LOW)
        self._last_bin = len(self._counts) - 1
        self.count = 0
        self.maximum = 0.0

    def add(self, value: float) -> None:
        if value > self.LOW:
            i = 1 + int((math.log(value) - self._log_low) * self._scale)
            if i > self._last_bin:
                i = self._last_bin
        else:
            i = 0
        self._counts[i] += 1
        self.count += 1
        if value > self.maximum:
            self.maximum = value

    def _bin_value(self, i: int) -> float:
        if i == 0:
            return self.LOW
        return math.exp(self._log_low + (i - 0.5) / self._scale)  # geometric centre of the bin

    def percentile(self, q: float) -> float | None:
        if self.count == 0:
            return None
        rank = q / 100.0 * self.count
        seen = 0
        for i, c in enumerate(self._counts):
            seen += c
            if seen >= rank and c:
                return min(self._bin_value(i), self.maximum)
        return self.maximum

    def summary(self) -> dict:
        if self.count == 0:
            return {"p50": None, "p99": None, "max": None}
        return {"p50": self.percentile(50), "p99": self.percentile(99), "max": float(self.maximum)}


class LoopStats:
    """Per step: state received -> command sent (latency), and estimator+controller compute time."""

    def __init__(self):
        self.latency_us = RollingPercentiles()
        self.compute_us = RollingPercentiles()
        self.missed_deadlines = 0
        self.skipped_samples = 0  # newer sample already waiting: older one never acted on
        self.first_sample_ns = None
        self.last_sample_ns = None
        self.steps = 0

    def record(self, received_ns: int, compute_ns: int, sent_ns: int, period_s: float | None) -> None:
        latency = (sent_ns - received_ns) * 1e-3
        self.latency_us.add(latency)
        self.compute_us.add(compute_ns * 1e-3)
        if period_s is not None and latency > period_s * 1e6:
            self.missed_deadlines += 1
        if self.steps == 0:
            self.first_sample_ns = received_ns
        self.last_sample_ns = received_ns
        self.steps += 1

    def rate_hz(self) -> float | None:
        if self.steps < 2 or self.last_sample_ns == self.first_sample_ns:
            return None
        return (self.steps - 1) / ((self.last_sample_ns - self.first_sample_ns) * 1e-9)
