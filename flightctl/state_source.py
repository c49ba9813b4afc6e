"""Where the flight loop's state comes from (EST_SOURCE), and how the flight is scored against the
truth when the simulator sends it.  Pure: the items of :mod:`flightctl.sensor_input` go in, state
samples come out; no I/O, no clock.

- ``ekf`` (EST_SOURCE 0, the default): our estimator (:mod:`flightctl.estimation`) on HIL_SENSOR
  and HIL_GPS, as PX4 flies on EKF2.  No state until it has aligned at rest.
- ``odometry`` (1): an external estimator's ODOMETRY (vision, motion capture, a companion
  computer; sim_bridge's estimator-output model), flown as it comes.
- ``truth`` (2): HIL_STATE_QUATERNION, the simulator's ground truth, for diagnosis only (no real
  vehicle has it); the loop says so loudly.

:class:`TruthScore` pairs each step with the truth of the same ``time_usec`` (in whichever order
they arrive) and keeps the estimation error (horizontal, vertical, tilt, heading: p95 over the
flight) and the truth's tracking error against each step's reference.  The truth is put in the
local frame of the state: the estimator's origin (its first good GPS fix, as PX4's
initReference), or for ODOMETRY the origin that maps the first truth onto the first ODOMETRY of
the same time, or for the truth itself its first sample.
"""
from __future__ import annotations

import math
from typing import Optional

from flightctl import frames
from flightctl.estimation.estimator import Estimator
from flightctl.loop_stats import RollingPercentiles
from flightctl.messages import StateSample
from flightctl.rotations import quat_to_euler, quat_to_matrix
from flightctl.sensor_input import SensorSample, TruthSample

SOURCES = ("ekf", "odometry", "truth")   # EST_SOURCE 0, 1, 2
PAIR_WINDOW_US = 1_000_000               # a step and its truth farther apart than this are never paired


def source_name(params) -> str:
    return SOURCES[int(params["EST_SOURCE"])]


class EkfSource:
    """Our estimator on the raw sensors; ``estimate`` is its newest output."""

    name = "ekf"

    def __init__(self, params):
        self.estimator = Estimator(params)
        self.estimate = None
        self._landed = True  # the land detector's word (set_landed): dead reckoning matters in the air
        self._last_imu_us: Optional[int] = None
        self._nominal_dt = 1.0 / float(params["LOOP_RATE_HZ"])

    @property
    def origin(self) -> Optional[frames.Home]:
        return self.estimate.origin if self.estimate is not None else None

    def apply_params(self, params, rebuild: bool) -> None:
        if rebuild:  # a reboot-required EKF2_ parameter while disarmed: a fresh filter, realigned
            self.__init__(params)
        else:
            self.estimator.apply_params(params)

    def set_landed(self, landed: bool) -> None:
        self.estimator.set_landed(landed)
        self._landed = landed

    def accept(self, item) -> Optional[StateSample]:
        if not isinstance(item, SensorSample):
            return None
        est = self.estimator
        for fix in item.gps:
            est.fuse_gps(fix)
        if item.mag is not None:
            est.fuse_mag(item.mag)
        if item.baro is not None:
            est.fuse_baro(item.baro)
        t = item.time_usec
        last = self._last_imu_us
        dt = self._nominal_dt if last is None else (t - last) * 1e-6
        self._last_imu_us = t
        est.predict(item.imu, dt, defer_filter=True)  # its filter step after the command: after_command()
        out = self.estimate = est.output()
        if out.measurement is None:
            return None
        if out.flags.dead_reckoning and not self._landed:
            # in the air, no GPS fused for EKF2_NOAID_TOUT: the horizontal position is not valid
            # (PX4: local position lost); no state to fly on, the failsafe's (FS_STATE_T) descent
            return None
        return StateSample(t, out.measurement, "ekf")

    def after_command(self) -> None:
        """The step's command has left: the filter step its sample brought (Estimator.catch_up)."""
        self.estimator.catch_up()

    def status(self) -> dict:
        e = self.estimate
        flags = None if e is None else e.flags
        c = self.estimator.counters
        return {"aligned": bool(flags and flags.aligned), "healthy": bool(flags and flags.healthy),
                "reason": "" if flags is None else flags.reason,
                "fused": dict(c.fused), "rejected": dict(c.rejected), "non_finite": dict(c.non_finite),
                "gps_quality_failures": c.quality, "resets": dict(c.resets)}


class OdometrySource:
    name = "odometry"
    origin = None
    estimate = None

    def apply_params(self, params, rebuild: bool) -> None:
        pass

    def set_landed(self, landed: bool) -> None:
        pass

    def accept(self, item) -> Optional[StateSample]:
        return item if isinstance(item, StateSample) else None

    def after_command(self) -> None:
        pass

    def status(self) -> dict:
        return {}


class TruthSource:
    name = "truth"
    estimate = None

    def __init__(self):
        self.origin: Optional[frames.Home] = None

    def apply_params(self, params, rebuild: bool) -> None:
        pass

    def set_landed(self, landed: bool) -> None:
        pass

    def accept(self, item) -> Optional[StateSample]:
        if not isinstance(item, TruthSample):
            return None
        if self.origin is None:  # the first truth sample is the local origin
            self.origin = frames.Home(item.lat_deg, item.lon_deg, item.alt_m)
        return StateSample(item.time_usec, item.measurement(self.origin), "truth")

    def after_command(self) -> None:
        pass

    def status(self) -> dict:
        return {}


def make_source(params):
    name = source_name(params)
    if name == "ekf":
        return EkfSource(params)
    return OdometrySource() if name == "odometry" else TruthSource()


def _tilt_deg(q_a, q_b) -> float:
    """Angle between the two attitudes' body z axes (deg)."""
    za, zb = quat_to_matrix(q_a), quat_to_matrix(q_b)
    dot = za[0][2] * zb[0][2] + za[1][2] * zb[1][2] + za[2][2] * zb[2][2]
    return math.degrees(math.acos(max(-1.0, min(1.0, dot))))


def _heading_deg(q_a, q_b) -> float:
    return abs(math.degrees(math.remainder(quat_to_euler(q_a)[2] - quat_to_euler(q_b)[2], 2.0 * math.pi)))


class TruthScore:
    """The flight against the truth (module docstring).  ``step(time_usec, measurement, reference,
    scored)`` for each step flown, ``truth(item, source)`` for each TruthSample."""

    def __init__(self):
        self.origin: Optional[frames.Home] = None
        self.truth_samples = 0
        self.paired = 0
        self.scored_steps = 0
        self.sum_sq_position = 0.0
        self.max_sq_position = 0.0
        self._steps: dict[int, tuple] = {}    # time_usec -> (measurement, reference, scored)
        self._truths: dict[int, TruthSample] = {}
        # errors in mm and millidegrees (the histogram's resolution starts at 0.1)
        self.horizontal, self.vertical = RollingPercentiles(), RollingPercentiles()
        self.tilt, self.heading = RollingPercentiles(), RollingPercentiles()
        self.last_errors: Optional[tuple[float, float, float, float]] = None

    def _origin_for(self, truth: TruthSample, source) -> Optional[frames.Home]:
        if self.origin is None:
            if source.origin is not None:
                self.origin = source.origin
            elif source.name == "odometry":
                step = self._steps.get(truth.time_usec)
                if step is not None:  # the origin that puts this truth where ODOMETRY says the vehicle is
                    here = frames.Home(truth.lat_deg, truth.lon_deg, truth.alt_m)
                    n, e, d = frames.vec_nwu_to_ned(step[0].position)
                    self.origin = frames.Home(*frames.ned_to_geodetic((-n, -e, -d), here))
        return self.origin

    def step(self, time_usec: int, measurement, reference, scored: bool, source) -> None:
        self._steps[time_usec] = (measurement, reference, scored)
        truth = self._truths.pop(time_usec, None)
        if truth is not None:
            self._pair(truth, source)
        self._forget(time_usec)

    def truth(self, item: TruthSample, source) -> None:
        self.truth_samples += 1
        if item.time_usec in self._steps:
            self._pair(item, source)
        else:
            self._truths[item.time_usec] = item
            self._forget(item.time_usec)

    def _forget(self, now_us: int) -> None:
        if len(self._steps) > 64:
            for t in [t for t in self._steps if t < now_us - PAIR_WINDOW_US]:
                del self._steps[t]
        if len(self._truths) > 64:
            for t in [t for t in self._truths if t < now_us - PAIR_WINDOW_US]:
                del self._truths[t]

    def _pair(self, truth: TruthSample, source) -> None:
        origin = self._origin_for(truth, source)
        step = self._steps.pop(truth.time_usec, None)
        if origin is None or step is None:
            return
        measurement, reference, scored = step
        true = truth.measurement(origin)
        p, q = true.position, measurement.position
        dh, dv = math.hypot(q[0] - p[0], q[1] - p[1]), abs(q[2] - p[2])
        tilt, heading = _tilt_deg(measurement.quaternion, true.quaternion), _heading_deg(measurement.quaternion,
                                                                                          true.quaternion)
        self.paired += 1
        self.last_errors = (dh, dv, tilt, heading)
        self.horizontal.add(dh * 1e3)
        self.vertical.add(dv * 1e3)
        self.tilt.add(tilt * 1e3)
        self.heading.add(heading * 1e3)
        if scored:
            r = reference.position
            sq = (p[0] - r[0]) ** 2 + (p[1] - r[1]) ** 2 + (p[2] - r[2]) ** 2
            self.scored_steps += 1
            self.sum_sq_position += sq
            self.max_sq_position = max(self.max_sq_position, sq)

    def summary(self) -> Optional[dict]:
        """None without any step paired with its truth."""
        if not self.paired:
            return None
        n = self.scored_steps
        p95 = lambda h, scale: None if h.count == 0 else h.percentile(95.0) * scale  # noqa: E731
        return {"estimation_error": {"horizontal_p95_m": p95(self.horizontal, 1e-3),
                                     "vertical_p95_m": p95(self.vertical, 1e-3),
                                     "tilt_p95_deg": p95(self.tilt, 1e-3),
                                     "heading_p95_deg": p95(self.heading, 1e-3),
                                     "paired_steps": self.paired},
                "rmse_position": math.sqrt(self.sum_sq_position / n) if n else None,
                "max_position_error": math.sqrt(self.max_sq_position) if n else None,
                "scored_steps": n}
