"""What a PX4-protocol simulator sends, as values: the one reader of the vehicle link's state
messages, shared by both transports (MAVLink and in process), so they read the same numbers.

:class:`SimulatorMessages` takes decoded messages one at a time, in arrival order, and gives back
the items they make, each stamped with the simulator's clock (the IMU's ``time_usec``):

- :class:`SensorSample` from each HIL_SENSOR whose accelerometer and gyro fields are marked in
  ``fields_updated`` (one per IMU sample: the step's clock), with its magnetometer and barometer
  only when their fields are marked (PX4 requires every bit of a group; a HIL_SENSOR with only
  those is no step, its readings come with the next IMU sample), and the HIL_GPS fixes that
  arrived since the previous one, each stamped with the newest IMU time seen when it arrived (as
  PX4 stamps a fix with its own clock on receipt: EKF2 then subtracts EKF2_GPS_DELAY);
- a :class:`flightctl.messages.StateSample` from each ODOMETRY (an external estimator's output);
- :class:`UnusableSample` from a HIL_SENSOR without a usable IMU sample (answered, not flown);
- :class:`TruthSample` from each HIL_STATE_QUATERNION (ground truth in PX4's protocol: never
  flown on unless EST_SOURCE says truth; it scores the flight and the estimator).

Items are paired by time, never by arrival order: a truth sample and the step it scores carry
the same ``time_usec`` whatever order the simulator sends them in (Gazebo's differs from
sim_bridge's).  :meth:`SimulatorMessages.report` says what arrived, how often, in a line a user
reads.  Frames: FRD / NED values stay as the messages carry them; the estimator (and
flightctl.frames, for the truth) convert them.  No I/O, no clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

from flightctl import frames, messages
from flightctl.control.types import Measurement
from flightctl.estimation.types import BaroSample, GpsFix, ImuSample, MagSample

# HIL_SENSOR.fields_updated groups (PX4's simulator_mavlink: each needs all of its bits)
FIELDS_ACCEL, FIELDS_GYRO, FIELDS_MAG = 0x007, 0x038, 0x1C0
FIELDS_BARO = (1 << 9) | (1 << 11) | (1 << 12)   # abs_pressure, pressure_alt, temperature
FIELDS_IMU = FIELDS_ACCEL | FIELDS_GYRO
GPS_FIX_3D = 3


@dataclass(slots=True)
class SensorSample:
    """One IMU sample and what came with it: the step's raw sensors."""

    time_usec: int
    imu: ImuSample
    mag: Optional[MagSample]
    baro: Optional[BaroSample]
    gps: tuple
    source = "sensors"


@dataclass(slots=True)
class UnusableSample:
    """A step sample that gives no state, still answered (a lockstep simulator waits for the
    answer) and never flown: a HIL_SENSOR whose IMU fields are not marked or not finite, one
    beyond the sensors' range (the flight loop's guard), or a sample of a simulator whose clock
    went back (flightctl.vehicle_io: restarted).  ``reason`` is what the summary counts."""

    time_usec: int
    reason: str
    source = "unusable"


@dataclass(slots=True)
class TruthSample:
    """HIL_STATE_QUATERNION: the true state at ``time_usec``, geodetic (lat, lon degrees, alt m
    AMSL), velocity NED (m/s), attitude q body FRD -> NED, body rates FRD (rad/s)."""

    time_usec: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    velocity_ned: tuple
    q_ned: tuple
    rates_frd: tuple

    def measurement(self, origin: frames.Home) -> Measurement:
        """The truth in the controller's frames about the local ``origin``."""
        position_ned = frames.geodetic_to_ned(self.lat_deg, self.lon_deg, self.alt_m, origin)
        return Measurement(frames.vec_ned_to_nwu(position_ned), frames.vec_ned_to_nwu(self.velocity_ned),
                           frames.quat_ned_to_nwu(self.q_ned), frames.rates_frd_to_flu(self.rates_frd))


def _finite(values) -> bool:
    return all(math.isfinite(v) for v in values)


class SimulatorMessages:
    """See the module docstring.  ``counts``: messages by type; ``unusable``: what could not be
    read, by reason."""

    KINDS = ("HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION", "ODOMETRY")

    def __init__(self):
        self.counts = dict.fromkeys(self.KINDS, 0)
        self.first_us = dict.fromkeys(self.KINDS)   # simulator time of each kind's first message
        self.last_us = dict.fromkeys(self.KINDS)
        self.fields_seen = 0                         # every fields_updated bit seen
        self.unusable = {"non_finite": 0, "unsupported_frame": 0, "no_imu_fields": 0, "no_3d_fix": 0,
                         "clock_back": 0}
        self._imu_us: Optional[int] = None           # the newest IMU time seen
        self._gps: list[GpsFix] = []
        self._pending_mag: Optional[MagSample] = None  # from a HIL_SENSOR without IMU fields
        self._pending_baro: Optional[BaroSample] = None

    def _seen(self, kind: str, time_usec: Optional[int]) -> None:
        self.counts[kind] += 1
        t = self._imu_us if time_usec is None else time_usec
        if t is not None:
            if self.first_us[kind] is None:
                self.first_us[kind] = t
            self.last_us[kind] = t

    def feed(self, msg):
        """The item ``msg`` makes, or None (it only adds to a later one, or is not ours)."""
        kind = msg.get_type()
        if kind == "HIL_SENSOR":
            return self._sensor(msg)
        if kind == "HIL_GPS":
            self._fix(msg)
            return None
        if kind == "HIL_STATE_QUATERNION":
            return self._truth(msg)
        if kind == "ODOMETRY":
            self._seen(kind, msg.time_usec)
            sample = messages.sample_from_odometry(msg)
            if sample is None:
                self.unusable["unsupported_frame" if msg.frame_id != messages.MAV_FRAME_LOCAL_NED
                              else "non_finite"] += 1
            return sample
        return None

    def _sensor(self, msg):
        self._seen("HIL_SENSOR", msg.time_usec)
        fields = int(msg.fields_updated)
        self.fields_seen |= fields
        t = int(msg.time_usec)
        mag = baro = None
        if fields & FIELDS_MAG == FIELDS_MAG:
            field = (msg.xmag, msg.ymag, msg.zmag)
            mag = MagSample(t, field) if _finite(field) else None
        if fields & FIELDS_BARO == FIELDS_BARO:
            baro = BaroSample(t, pressure_hpa=msg.abs_pressure, altitude_m=msg.pressure_alt)
        if fields & FIELDS_IMU != FIELDS_IMU:
            # no IMU sample, so no step (PX4 takes each field group on its own): its magnetometer
            # and barometer come with the next IMU sample
            self.unusable["no_imu_fields"] += 1
            self._pending_mag, self._pending_baro = mag or self._pending_mag, baro or self._pending_baro
            return None
        accel, gyro = (msg.xacc, msg.yacc, msg.zacc), (msg.xgyro, msg.ygyro, msg.zgyro)
        if not _finite(accel + gyro):
            self.unusable["non_finite"] += 1
            return UnusableSample(t, "non_finite")
        self._imu_us = t
        if mag is None and self._pending_mag is not None:
            mag = self._pending_mag
        if baro is None and self._pending_baro is not None:
            baro = self._pending_baro
        self._pending_mag = self._pending_baro = None
        gps, self._gps = tuple(self._gps), []
        for fix in gps:
            if fix.time_usec is None:  # arrived before any IMU sample: stamped with this one
                fix.time_usec = t
        return SensorSample(t, ImuSample(t, accel, gyro), mag, baro, gps)

    def _fix(self, msg) -> None:
        # its own clock (UTC in PX4's protocol) when it has one: the rate is then known even while no
        # IMU sample is usable; else the newest IMU time
        self._seen("HIL_GPS", int(msg.time_usec) if msg.time_usec > 0 else None)
        if msg.fix_type < GPS_FIX_3D:
            self.unusable["no_3d_fix"] += 1
            return
        eph = frames.cm_to_m(msg.eph) if msg.eph != 65535 else math.nan
        epv = frames.cm_to_m(msg.epv) if msg.epv != 65535 else math.nan
        self._gps.append(GpsFix(self._imu_us, frames.degE7_to_deg(msg.lat), frames.degE7_to_deg(msg.lon),
                                frames.mm_to_m(msg.alt),
                                tuple(frames.cmps_to_mps(v) for v in (msg.vn, msg.ve, msg.vd)), eph, epv,
                                satellites=msg.satellites_visible if msg.satellites_visible != 255 else 0,
                                fix_type=msg.fix_type))

    def _truth(self, msg):
        self._seen("HIL_STATE_QUATERNION", msg.time_usec)
        q = tuple(msg.attitude_quaternion)
        velocity = tuple(frames.cmps_to_mps(v) for v in (msg.vx, msg.vy, msg.vz))
        rates = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if not _finite(q + velocity + rates):
            self.unusable["non_finite"] += 1
            return None
        return TruthSample(int(msg.time_usec), frames.degE7_to_deg(msg.lat), frames.degE7_to_deg(msg.lon),
                           frames.mm_to_m(msg.alt), velocity, q, rates)

    def rate_hz(self, kind: str) -> Optional[float]:
        """Mean rate of ``kind`` on the simulator's clock (None: fewer than two)."""
        n, first, last = self.counts[kind], self.first_us[kind], self.last_us[kind]
        if n < 2 or first is None or last is None or last <= first:
            return None
        return (n - 1) / ((last - first) * 1e-6)

    def report(self) -> str:
        """What the simulator sends: each kind with its count and rate, and HIL_SENSOR's field groups."""
        parts = []
        for kind in self.KINDS:
            n = self.counts[kind]
            if n:
                rate = self.rate_hz(kind)
                parts.append(f"{kind} x{n}" + (f" at {rate:.0f} Hz" if rate else ""))
        if self.counts["HIL_SENSOR"]:
            groups = [name for name, bits in (("accel", FIELDS_ACCEL), ("gyro", FIELDS_GYRO), ("mag", FIELDS_MAG),
                                              ("baro", FIELDS_BARO)) if self.fields_seen & bits == bits]
            parts.append("HIL_SENSOR fields: " + (", ".join(groups) or "none"))
        return "; ".join(parts) or "nothing"

    def missing_for(self, source: str) -> str:
        """What a state source needs that has not arrived ('' when nothing is missing)."""
        need = {"ekf": ("HIL_SENSOR", "HIL_GPS"), "odometry": ("ODOMETRY",), "truth": ("HIL_STATE_QUATERNION",)}[source]
        missing = [k for k in need if not self.counts[k]]
        if source == "ekf" and self.counts["HIL_SENSOR"]:  # the barometer is not needed (GPS height)
            for name, bits in (("accel", FIELDS_ACCEL), ("gyro", FIELDS_GYRO), ("mag", FIELDS_MAG)):
                if self.fields_seen & bits != bits:
                    missing.append(f"HIL_SENSOR {name} fields")
        return ", ".join(missing)
