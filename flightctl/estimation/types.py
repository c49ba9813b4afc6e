"""The values that go into the estimator and the one that comes out.

Inputs are what PX4's simulator protocol carries, in its frames and SI units (sim_bridge/
sim_messages.py, docs/mavlink.md), already unpacked by the caller: HIL_SENSOR's specific force and
rates in body **FRD**, its magnetic field in body FRD (gauss) and its static pressure (hPa) or
pressure altitude (m); HIL_GPS's fix (degrees, metres AMSL, NED velocity in m/s, accuracies in
metres).  Every input carries ``time_usec``: when it was *received*, on the clock of the IMU
samples (HIL_SENSOR's ``time_usec``).  The estimator subtracts the sensor's declared delay
(EKF2_GPS_DELAY, EKF2_BARO_DELAY, EKF2_MAG_DELAY) to find when the sample was *valid*, as EKF2
does with the receipt timestamp of a uORB sample.

The output, :class:`Estimate`, carries the state as a :class:`flightctl.control.types.Measurement`
in the controller's frames (NWU / FLU, converted by :mod:`flightctl.frames` and nowhere else), its
standard deviations, the bias estimates, the time it is valid at and the health flags.

Values: no behaviour, no I/O, no clock.  ``slots`` dataclasses, not frozen (a frozen dataclass costs
about 2 us to build, and one is built per IMU sample); consumers never change one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

from flightctl.control.types import Measurement
from flightctl.frames import Home

Vec3 = tuple[float, float, float]
NAN = math.nan


@dataclass(slots=True)
class ImuSample:
    """One HIL_SENSOR IMU reading: ``accel`` specific force (m/s^2) and ``gyro`` body rates
    (rad/s), both in body FRD, the instant ``time_usec`` (us)."""

    time_usec: int
    accel: Vec3
    gyro: Vec3


@dataclass(slots=True)
class GpsFix:
    """One HIL_GPS fix.  ``time_usec``: when it was received (us, the IMU's clock); it describes the
    vehicle EKF2_GPS_DELAY earlier.  ``lat_deg``, ``lon_deg`` WGS-84 degrees, ``alt_m`` metres
    AMSL, ``vel_ned`` m/s, ``eph`` / ``epv`` the receiver's 1-sigma horizontal / vertical position
    accuracy (m), ``sacc`` its speed accuracy (m/s, NaN when the receiver does not say),
    ``satellites`` used, ``fix_type`` (GPS_FIX_TYPE: 3 = 3-D), ``pdop`` (NaN when unknown: the PDOP
    check then passes, as PX4 SITL's pdop of 0 does)."""

    time_usec: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_ned: Vec3
    eph: float
    epv: float
    sacc: float = NAN
    satellites: int = 0
    fix_type: int = 3
    pdop: float = NAN


@dataclass(slots=True)
class BaroSample:
    """One barometer reading, received at ``time_usec``: static pressure in hPa (HIL_SENSOR
    abs_pressure, what PX4 uses) or, when ``pressure_hpa`` is NaN, the pressure altitude in m
    (HIL_SENSOR pressure_alt).  Pressure becomes height through the ISA of
    :mod:`flightctl.atmosphere`."""

    time_usec: int
    pressure_hpa: float = NAN
    altitude_m: float = NAN


@dataclass(slots=True)
class MagSample:
    """One magnetometer reading, received at ``time_usec``: the field in body FRD, gauss."""

    time_usec: int
    field: Vec3


@dataclass(slots=True)
class EstimatorFlags:
    """Health and mode of the estimator.  ``healthy`` is the one a flight loop reads: aligned,
    finite, covariance sane, no divergence, and every sensor in use passing its innovation test on
    average; ``reason`` names the first thing wrong ('' when healthy)."""

    aligned: bool = False            # tilt and heading initialised at rest: flying is allowed
    at_rest: bool = False            # the rest detector (IMU still, GPS speed small if present)
    landed: bool = True              # the hint handed in (set_landed): enables zero-velocity/-rate updates
    gps_checks_passed: bool = False  # EKF2_GPS_CHECK passed for EKF2_REQ_GPS_H, latched
    origin_set: bool = False         # the local origin is the first good fix (initReference)
    gps_pos: bool = False            # fusing GPS horizontal position
    gps_vel: bool = False            # fusing GPS velocity
    gps_hgt: bool = False            # fusing GPS height
    baro_hgt: bool = False           # fusing barometric height
    mag_hdg: bool = False            # fusing magnetic heading
    dead_reckoning: bool = False     # no GPS position / velocity fused for EKF2_NOAID_TOUT (or never):
    #                                  the horizontal position is not valid, whatever ``healthy`` says
    healthy: bool = False
    reason: str = "not aligned"


@dataclass(slots=True)
class Estimate:
    """The state for the controller at ``time_usec`` (the newest IMU sample), from the output
    predictor, and what the filter knows about it.

    ``measurement``: position, velocity (NWU), attitude (body FLU -> NWU), bias-corrected rates
    (body FLU); ``None`` until aligned: never fly on it before.  Standard deviations are per axis
    (x, y, z of the output frames; a standard deviation has no sign, so the NWU and NED values are
    the same numbers), from the covariance at the delayed horizon ``delayed_time_usec``:
    ``attitude_sd`` is the rotation error about the world x, y, z axes (rad), ``tilt_sd`` its
    horizontal part and ``heading_sd`` the z part.  Biases in body FLU: ``gyro_bias`` rad/s,
    ``accel_bias`` m/s^2; ``height_bias`` (m) is the offset of the height sensor that is not the
    reference (EKF2_HGT_REF).  ``origin``: the local frame's origin (the first good GPS fix,
    horizontally; altitude AMSL of z = 0), ``None`` before it is set."""

    time_usec: int
    delayed_time_usec: int
    measurement: Optional[Measurement]
    position_sd: Vec3
    velocity_sd: Vec3
    attitude_sd: Vec3
    tilt_sd: float
    heading_sd: float
    gyro_bias: Vec3
    gyro_bias_sd: Vec3
    accel_bias: Vec3
    accel_bias_sd: Vec3
    height_bias: float
    height_bias_sd: float
    origin: Optional[Home]
    flags: EstimatorFlags


SENSORS = ("imu", "gps", "gps_pos", "gps_vel", "gps_hgt", "baro", "mag")


@dataclass(slots=True)
class EstimatorCounters:
    """What the estimator refused or did, by sensor (:data:`SENSORS` keys).

    ``non_finite``: inputs with a NaN or inf anywhere, dropped; ``rejected``: innovation-gate
    rejections; ``out_of_order``: inputs older than the previous one of their kind, dropped;
    ``fused``: accepted fusions; ``quality``: GPS fixes failing EKF2_GPS_CHECK (a passing fix
    may still wait for EKF2_REQ_GPS_H / 2 of health); ``resets``: state resets by cause
    (e.g. ``gps_pos`` after a persistent rejection, ``covariance``)."""

    non_finite: dict = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    rejected: dict = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    out_of_order: dict = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    fused: dict = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    quality: int = 0
    resets: dict = field(default_factory=dict)

    def count_reset(self, cause: str) -> None:
        self.resets[cause] = self.resets.get(cause, 0) + 1
