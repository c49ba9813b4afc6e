"""The estimator's parameters, declared once (flightctl.params), and their values as the filter
uses them (:class:`EstimatorConfig`).

Names, meanings, units, defaults and ranges are PX4 v1.15's EKF2_ parameters
(src/modules/ekf2/module.yaml and params_volatile.yaml) wherever ours means the same thing, so a
PX4 tuning carries over.  Where we depart, the declaration says so:

- ``EKF2_HGT_REF`` offers only 0 (barometer) and 1 (GPS, PX4's default and ours): PX4's 2 (range)
  and 3 (vision) have no sensor here.  On a receiver whose vertical error wanders metres, 0 is the
  better choice; on Gazebo-class GPS (sim_bridge's raw sensors) GPS height is.
- ``EKF2_MAG_DECL`` defaults to the declination of the project's Earth field
  (flightctl.atmosphere, 3.2 deg east at PX4 SITL's home) where PX4 defaults to 0: PX4 replaces its
  parameter by the World Magnetic Model at the first GPS fix (EKF2_DECL_TYPE), and we have no WMM
  table.  Another place needs its own value.
- ``EKF2_GPS_CTRL`` accepts bits 0-2 only (no dual-antenna heading).

Parameters of ours, without a PX4 counterpart, are in the ``EST_`` group.  The integrator adds
:data:`EST_DECLARATIONS` to flightctl's declarations; until then a ParamSet built from them alone
(or any mapping) configures an :class:`~flightctl.estimation.estimator.Estimator`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from flightctl.atmosphere import EARTH_FIELD_NED_GAUSS
from flightctl.frames import EARTH_RADIUS_M, PX4_SITL_HOME
from flightctl.params import Param, ParamSet
from flightctl.params import int_param as _int
from flightctl.params import real_param as _real

DECLINATION_VALID_KM = 300.0  # how far from PX4 SITL's home EKF2_MAG_DECL's default is taken to hold
PROJECT_DECLINATION_DEG = round(math.degrees(math.atan2(EARTH_FIELD_NED_GAUSS[1], EARTH_FIELD_NED_GAUSS[0])), 3)

# GPS check bits (EKF2_GPS_CHECK), as PX4's gps_checks.cpp
GPS_CHECK_NSATS, GPS_CHECK_PDOP, GPS_CHECK_HACC, GPS_CHECK_VACC, GPS_CHECK_SACC = 1, 2, 4, 8, 16
GPS_CHECK_HDRIFT, GPS_CHECK_VDRIFT, GPS_CHECK_HSPD, GPS_CHECK_VSPD = 32, 64, 128, 256
# EKF2_GPS_CTRL bits
GPS_CTRL_HPOS, GPS_CTRL_HGT, GPS_CTRL_VEL = 1, 2, 4
HGT_REF_BARO, HGT_REF_GPS = 0, 1
EST_SOURCE_EKF, EST_SOURCE_ODOMETRY, EST_SOURCE_TRUTH = 0, 1, 2

EST_DECLARATIONS: tuple[Param, ...] = (
    # --- EST: ours ------------------------------------------------------------------------
    _int("EST_SOURCE", 0, 0, 2, "-", "State source: 0 our EKF, 1 an external ODOMETRY, 2 truth (diagnosis only)",
         "0 estimates from HIL_SENSOR and HIL_GPS (the default against any PX4-protocol simulator); 1 flies an"
         " external estimator's ODOMETRY (vision, motion capture, companion); 2 flies HIL_STATE_QUATERNION,"
         " which is ground truth, for diagnosis only."),
    _real("EST_HGT_B_NSD", 0.13, 0.0, 10.0, "m/s/sqrt(Hz)",
          "Random walk of the height-bias state (the height sensor that is not EKF2_HGT_REF)",
          "PX4's hard-coded baro_bias_nsd / gps_hgt_bias_nsd (0.13): how fast the offset between the two"
          " height sensors may wander."),
    _real("EST_ALIGN_T", 1.0, 0.25, 60.0, "s", "Time at rest before the filter aligns (tilt and heading)",
          "Never less than the delayed horizon (EKF2_DELAY_MAX): the whole IMU buffer must be at rest."),
    _real("EST_REST_GYR", 0.1, 0.001, 1.0, "rad/s", "At rest: largest low-passed body rate (bias included)"),
    _real("EST_REST_ACC", 0.5, 0.01, 5.0, "m/s^2",
          "At rest: largest RMS deviation of the specific force from its mean, and of its norm from g"),
    _real("EST_REST_VEL", 0.3, 0.01, 5.0, "m/s", "At rest: largest GPS speed (when a fix arrived within 1 s)"),
    # --- EKF2: PX4's names and meanings ---------------------------------------------------
    _int("EKF2_PREDICT_US", 10000, 1000, 20000, "us", "EKF prediction period (IMU samples are accumulated to it)",
         "As PX4's ImuDownSampler: round(EKF2_PREDICT_US / IMU period) samples per covariance prediction"
         " (3 at 250 Hz, i.e. 12 ms); the output predictor runs at every IMU sample.", reboot=True),
    _real("EKF2_DELAY_MAX", 200.0, 0.0, 1000.0, "ms", "Maximum delay of all the aiding sensors (delayed horizon)",
          "The filter runs this far behind the newest IMU sample (at least the largest EKF2_*_DELAY).",
          reboot=True),
    _real("EKF2_GPS_DELAY", 110.0, 0.0, 300.0, "ms", "GPS measurement delay relative to IMU measurements",
          reboot=True),
    _real("EKF2_BARO_DELAY", 0.0, 0.0, 300.0, "ms", "Barometer measurement delay relative to IMU measurements",
          reboot=True),
    _real("EKF2_MAG_DELAY", 0.0, 0.0, 300.0, "ms", "Magnetometer measurement delay relative to IMU measurements",
          reboot=True),
    _real("EKF2_GYR_NOISE", 0.015, 0.0001, 0.1, "rad/s", "Rate gyro noise for covariance prediction"),
    _real("EKF2_ACC_NOISE", 0.35, 0.01, 1.0, "m/s^2", "Accelerometer noise for covariance prediction"),
    _real("EKF2_GYR_B_NOISE", 0.001, 0.0, 0.01, "rad/s^2", "Process noise for IMU rate gyro bias prediction"),
    _real("EKF2_ACC_B_NOISE", 0.003, 0.0, 0.01, "m/s^3", "Process noise for IMU accelerometer bias prediction"),
    _real("EKF2_GPS_V_NOISE", 0.3, 0.01, 5.0, "m/s", "Measurement noise for GNSS velocity",
          "The variance used is max(speed accuracy, this)^2, 1.5^2 times that vertically."),
    _real("EKF2_GPS_P_NOISE", 0.5, 0.01, 10.0, "m", "Measurement noise for GNSS position",
          "The variance used is max(eph, this)^2 horizontally, max(epv, 1.5 x this)^2 vertically."),
    _real("EKF2_NOAID_NOISE", 10.0, 0.5, 50.0, "m", "Measurement noise for non-aiding position hold"),
    _real("EKF2_BARO_NOISE", 3.5, 0.01, 15.0, "m", "Measurement noise for barometric altitude"),
    _real("EKF2_HEAD_NOISE", 0.3, 0.01, 1.0, "rad", "Measurement noise for magnetic heading fusion"),
    _real("EKF2_GPS_P_GATE", 5.0, 1.0, 100.0, "SD", "Gate size for GNSS position fusion"),
    _real("EKF2_GPS_V_GATE", 5.0, 1.0, 100.0, "SD", "Gate size for GNSS velocity fusion"),
    _real("EKF2_BARO_GATE", 5.0, 1.0, 100.0, "SD", "Gate size for barometric and GPS height fusion"),
    _real("EKF2_HDG_GATE", 2.6, 1.0, 100.0, "SD", "Gate size for heading fusion"),
    _real("EKF2_TAU_VEL", 0.25, 0.01, 1.0, "s", "Time constant of the velocity output prediction and smoothing filter"),
    _real("EKF2_TAU_POS", 0.25, 0.1, 1.0, "s", "Time constant of the position output prediction and smoothing filter"),
    _int("EKF2_GPS_CHECK", 245, 0, 511, "-", "Integer bitmask controlling GPS checks",
         "Bits: 0 satellites (EKF2_REQ_NSATS), 1 PDOP (EKF2_REQ_PDOP), 2 eph (EKF2_REQ_EPH), 3 epv"
         " (EKF2_REQ_EPV), 4 speed accuracy (EKF2_REQ_SACC), 5 horizontal drift, 6 vertical drift, 7 horizontal"
         " speed (EKF2_REQ_HDRIFT / VDRIFT, at rest only), 8 vertical velocity discrepancy.  A fix without 3-D"
         " fix type always fails."),
    _real("EKF2_REQ_EPH", 3.0, 2.0, 100.0, "m", "Required EPH to use GPS"),
    _real("EKF2_REQ_EPV", 5.0, 2.0, 100.0, "m", "Required EPV to use GPS"),
    _real("EKF2_REQ_SACC", 0.5, 0.5, 5.0, "m/s", "Required speed accuracy to use GPS"),
    _int("EKF2_REQ_NSATS", 6, 4, 12, "-", "Required satellite count to use GPS"),
    _real("EKF2_REQ_PDOP", 2.5, 1.5, 5.0, "-", "Maximum PDOP to use GPS"),
    _real("EKF2_REQ_HDRIFT", 0.1, 0.1, 1.0, "m/s", "Maximum horizontal drift speed to use GPS"),
    _real("EKF2_REQ_VDRIFT", 0.2, 0.1, 1.5, "m/s", "Maximum vertical drift speed to use GPS"),
    _real("EKF2_REQ_GPS_H", 10.0, 0.1, 100.0, "s", "Required GPS health time on startup",
          "The checks must pass continuously this long before the first fix becomes the origin.", reboot=True),
    _int("EKF2_GPS_CTRL", 7, 0, 7, "-", "GNSS sensor aiding: bit 0 lat/lon, 1 altitude, 2 3-D velocity",
         "PX4's bit 3 (dual-antenna heading) is not supported.  Not changed in flight: a ground station that"
         " turned GPS and barometer off mid-mission had the vehicle sink to the ground on a dead-reckoned"
         " estimate, so the aiding sources are set disarmed (the filter realigns).", reboot=True),
    _int("EKF2_BARO_CTRL", 1, 0, 1, "-", "Barometric sensor height aiding", "Not changed in flight (EKF2_GPS_CTRL).",
         reboot=True),
    _int("EKF2_HGT_REF", 1, 0, 1, "-", "Height reference: 0 barometer, 1 GPS (PX4's default)",
         "The other height sensor is fused with an offset state (EST_HGT_B_NSD).  A GPS whose vertical"
         " error wanders metres (a single-frequency receiver) is better served by 0, the barometer, whose"
         " drift over minutes is centimetres.  PX4's 2 (range) and 3 (vision) are not supported.  Not changed"
         " in flight (EKF2_GPS_CTRL).",
         reboot=True),
    _real("EKF2_MAG_DECL", PROJECT_DECLINATION_DEG, -180.0, 180.0, "deg", "Magnetic declination (east positive)",
          "PX4 defaults to 0 and looks the World Magnetic Model up at the first fix (EKF2_DECL_TYPE); we have no"
          " WMM, so the default is the declination of the project's Earth field (flightctl.atmosphere, PX4"
          " SITL's home).  Set it for another place."),
    _real("EKF2_GBIAS_INIT", 0.1, 0.0, 0.2, "rad/s", "1-sigma IMU gyro switch-on bias", reboot=True),
    _real("EKF2_ABIAS_INIT", 0.2, 0.0, 0.5, "m/s^2", "1-sigma IMU accelerometer switch-on bias", reboot=True),
    _real("EKF2_ANGERR_INIT", 0.1, 0.0, 0.5, "rad", "1-sigma tilt angle uncertainty after gravity vector alignment",
          reboot=True),
    _real("EKF2_GYR_B_LIM", 0.15, 0.0, 0.4, "rad/s", "Gyro bias learning limit"),
    _real("EKF2_ABL_LIM", 0.4, 0.0, 0.8, "m/s^2", "Accelerometer bias learning limit"),
    _int("EKF2_NOAID_TOUT", 5000000, 500000, 10000000, "us",
         "Time without horizontal aiding after which the horizontal solution is invalid"),
)

_NAMES = frozenset(p.name for p in EST_DECLARATIONS)


def estimator_params() -> ParamSet:
    """A ParamSet of the estimator's declarations alone, at their defaults."""
    return ParamSet(EST_DECLARATIONS)


def _values(params) -> dict:
    """Every declared value: the defaults, overridden by those ``params`` (a ParamSet or any
    mapping) carries.  A name of ours that is not declared is an error, not a silent default."""
    values = {p.name: p.default for p in EST_DECLARATIONS}
    if params is None:
        return values
    names = params.names() if isinstance(params, ParamSet) else list(params.keys())
    for name in names:
        if name.startswith(("EKF2_", "EST_")):
            if name not in _NAMES:
                raise ValueError(f"unknown estimator parameter {name!r}")
            values[name] = params[name]
    return values


@dataclass(frozen=True)
class EstimatorConfig:
    """The parameters in the units and forms the filter uses (seconds, microseconds, radians,
    variances).  Built once per :meth:`Estimator.apply_params`."""

    predict_us: int
    horizon_us: int
    gps_delay_us: int
    baro_delay_us: int
    mag_delay_us: int
    gyro_noise: float
    accel_noise: float
    gyro_bias_noise: float
    accel_bias_noise: float
    gps_vel_noise: float
    gps_pos_noise: float
    noaid_noise: float
    baro_noise: float
    head_noise: float
    gps_pos_gate: float
    gps_vel_gate: float
    baro_gate: float
    hdg_gate: float
    tau_vel: float
    tau_pos: float
    gps_check: int
    req_eph: float
    req_epv: float
    req_sacc: float
    req_nsats: int
    req_pdop: float
    req_hdrift: float
    req_vdrift: float
    req_gps_health_us: int
    gps_ctrl: int
    baro_ctrl: bool
    hgt_ref: int
    declination: float
    gyro_bias_init: float
    accel_bias_init: float
    tilt_init: float
    gyro_bias_lim: float
    accel_bias_lim: float
    noaid_timeout_us: int
    hgt_bias_nsd: float
    align_us: int
    rest_gyro: float
    rest_accel: float
    rest_vel: float
    source: int

    @classmethod
    def from_params(cls, params: Mapping | ParamSet | None = None) -> "EstimatorConfig":
        v = _values(params)
        if isinstance(params, ParamSet) or params is None:
            pass
        else:  # a plain mapping was not validated by a ParamSet: do it now
            checked = estimator_params()
            checked.update({k: val for k, val in v.items()})
            v = checked.as_dict()
        ms = 1000.0
        delays = (v["EKF2_GPS_DELAY"], v["EKF2_BARO_DELAY"], v["EKF2_MAG_DELAY"])
        horizon_ms = max(v["EKF2_DELAY_MAX"], *delays)
        return cls(
            predict_us=int(v["EKF2_PREDICT_US"]),
            horizon_us=int(round(horizon_ms * ms)),
            gps_delay_us=int(round(v["EKF2_GPS_DELAY"] * ms)),
            baro_delay_us=int(round(v["EKF2_BARO_DELAY"] * ms)),
            mag_delay_us=int(round(v["EKF2_MAG_DELAY"] * ms)),
            gyro_noise=v["EKF2_GYR_NOISE"], accel_noise=v["EKF2_ACC_NOISE"],
            gyro_bias_noise=v["EKF2_GYR_B_NOISE"], accel_bias_noise=v["EKF2_ACC_B_NOISE"],
            gps_vel_noise=v["EKF2_GPS_V_NOISE"], gps_pos_noise=v["EKF2_GPS_P_NOISE"],
            noaid_noise=v["EKF2_NOAID_NOISE"], baro_noise=v["EKF2_BARO_NOISE"], head_noise=v["EKF2_HEAD_NOISE"],
            gps_pos_gate=v["EKF2_GPS_P_GATE"], gps_vel_gate=v["EKF2_GPS_V_GATE"], baro_gate=v["EKF2_BARO_GATE"],
            hdg_gate=v["EKF2_HDG_GATE"], tau_vel=v["EKF2_TAU_VEL"], tau_pos=v["EKF2_TAU_POS"],
            gps_check=int(v["EKF2_GPS_CHECK"]), req_eph=v["EKF2_REQ_EPH"], req_epv=v["EKF2_REQ_EPV"],
            req_sacc=v["EKF2_REQ_SACC"], req_nsats=int(v["EKF2_REQ_NSATS"]), req_pdop=v["EKF2_REQ_PDOP"],
            req_hdrift=v["EKF2_REQ_HDRIFT"], req_vdrift=v["EKF2_REQ_VDRIFT"],
            req_gps_health_us=int(round(v["EKF2_REQ_GPS_H"] * 1e6)),
            gps_ctrl=int(v["EKF2_GPS_CTRL"]), baro_ctrl=bool(v["EKF2_BARO_CTRL"]), hgt_ref=int(v["EKF2_HGT_REF"]),
            declination=math.radians(v["EKF2_MAG_DECL"]),
            gyro_bias_init=v["EKF2_GBIAS_INIT"], accel_bias_init=v["EKF2_ABIAS_INIT"],
            tilt_init=v["EKF2_ANGERR_INIT"], gyro_bias_lim=v["EKF2_GYR_B_LIM"], accel_bias_lim=v["EKF2_ABL_LIM"],
            noaid_timeout_us=int(v["EKF2_NOAID_TOUT"]), hgt_bias_nsd=v["EST_HGT_B_NSD"],
            align_us=int(round(max(v["EST_ALIGN_T"] * 1e6, horizon_ms * ms))),
            rest_gyro=v["EST_REST_GYR"], rest_accel=v["EST_REST_ACC"], rest_vel=v["EST_REST_VEL"],
            source=int(v["EST_SOURCE"]),
        )


def declination_warning(params: Mapping, origin) -> str:
    """'' or what to say when the estimator's local ``origin`` (frames.Home, its first good fix)
    is far from PX4 SITL's home while EKF2_MAG_DECL still has its default, the declination there:
    every heading is then off by the difference (we have no World Magnetic Model to look it up)."""
    if abs(float(params["EKF2_MAG_DECL"]) - PROJECT_DECLINATION_DEG) > 1e-6:
        return ""
    lat1, lat2 = math.radians(PX4_SITL_HOME.lat_deg), math.radians(origin.lat_deg)
    dlat, dlon = lat2 - lat1, math.radians(origin.lon_deg - PX4_SITL_HOME.lon_deg)
    a = math.sin(dlat / 2.0) ** 2 + math.cos(lat1) * math.cos(lat2) * math.sin(dlon / 2.0) ** 2
    km = 2.0 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(a))) * 1e-3
    if not km > DECLINATION_VALID_KM:
        return ""
    return (f"EKF2_MAG_DECL is {PROJECT_DECLINATION_DEG:g} deg, the declination at PX4 SITL's home (Zurich), but the"
            f" vehicle is at {origin.lat_deg:.4f}, {origin.lon_deg:.4f}, {km:.0f} km away: set EKF2_MAG_DECL to the"
            " declination of the magnetic field there (Gazebo's: the World Magnetic Model's; sim_bridge's: SIM_MAG_DEC),"
            " or every heading is off by the difference (no World Magnetic Model lookup here)")
