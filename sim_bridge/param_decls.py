"""sim_bridge's parameters (the true vehicle, aerodynamics, wind, noise), each declared once.

flightctl never sees these names: the controller has its own nominal model (VEH_, MOT_).
"""
from __future__ import annotations

from flightctl.params import Param, ParamSet
from flightctl.params import int_param as _int
from flightctl.params import real_param as _real

from .wind import WIND_MODELS


WIND_CODES = {name: i for i, name in enumerate(WIND_MODELS)}

DECLARATIONS: tuple[Param, ...] = (
    # true vehicle (Table 1, and docs/paper_corrections.md for what the paper omits)
    _real("SIM_MASS", 0.58, 0.05, 20.0, "kg", "True mass"),
    _real("SIM_IXX", 0.01, 1e-5, 10.0, "kg m^2", "True roll inertia"),
    _real("SIM_IYY", 0.01, 1e-5, 10.0, "kg m^2", "True pitch inertia"),
    _real("SIM_IZZ", 0.02, 1e-5, 10.0, "kg m^2", "True yaw inertia"),
    _real("SIM_ARM", 0.25, 0.01, 5.0, "m", "True arm length l"),
    _real("SIM_ROTOR_H", 0.0188, 0.0, 1.0, "m", "Rotor plane height above the CoG (d of eq 12)"),
    _real("SIM_KM", 0.6059, 0.0, 5.0, "m", "True yaw-moment coefficient k_m (eq 4)"),
    _real("SIM_T_MAX", 4.0, 0.1, 100.0, "N", "Thrust of one rotor at full command"),
    _real("SIM_MOT_TAU", 0.0, 0.0, 1.0, "s", "First-order motor time constant, speeding up (0: none; iris 0.0125)"),
    _real("SIM_MOT_TAU_DN", 0.0, 0.0, 1.0, "s",
          "Motor time constant slowing down (0: SIM_MOT_TAU; iris 0.025, Gazebo's timeConstantDown)"),
    _int("SIM_MOT_CURVE", 0, 0, 1, "-", "Motor curve: 0 T = SIM_T_MAX u^2, 1 Gazebo's rotor speed",
         "1: omega = SIM_MOT_W_SLOPE u + SIM_MOT_W_OFS while armed (0 disarmed), lagged by SIM_MOT_TAU"
         " up / SIM_MOT_TAU_DN down, T = SIM_MOT_K_T omega^2 (gazebo_mavlink_interface input_scaling"
         " and zero_position_armed, gazebo_motor_model motorConstant); SIM_T_MAX is then unused.",
         reboot=True),
    _real("SIM_MOT_W_SLOPE", 1000.0, 1.0, 100000.0, "rad/s", "Rotor speed per unit command (SIM_MOT_CURVE 1)", reboot=True),
    _real("SIM_MOT_W_OFS", 100.0, 0.0, 100000.0, "rad/s", "Rotor speed at zero command, armed (SIM_MOT_CURVE 1)", reboot=True),
    _real("SIM_MOT_K_T", 5.84e-6, 1e-9, 1.0, "N/(rad/s)^2", "Rotor thrust coefficient, T = k omega^2 (SIM_MOT_CURVE 1)",
          reboot=True),
    _int("SIM_FRAME", 0, 0, 1, "-", "Rotor geometry and wire order: 0 plus (paper), 1 PX4 quad-X", reboot=True),
    _int("SIM_ROT_POS_EN", 0, 0, 1, "-", "Rotor hubs: 0 from SIM_ARM and SIM_FRAME, 1 from SIM_ROTn_PX/PY",
         reboot=True),
    *[_real(f"SIM_ROT{i}_{axis}", 0.0, -5.0, 5.0, "m",
            f"Rotor {i} (wire order) hub {'forward' if axis == 'PX' else 'right'} of the CoG, body FRD"
            " (as PX4's CA_ROTORn_PX/PY)", reboot=True)
      for i in range(4) for axis in ("PX", "PY")],
    # aerodynamics (eq 5-15)
    _int("SIM_AERO_EN", 1, 0, 1, "-", "Aerodynamic disturbance model on (1) or off (0)"),
    _real("SIM_DRAG_C", 0.036, 0.0, 1.0, "s/m", "Rotor drag coefficient c of eq 11"),
    _real("SIM_ROTOR_R", 0.10, 0.01, 2.0, "m", "Rotor radius r of eq 13 (ground effect)"),
    _real("SIM_GE_CLAMP", 0.0188, 0.0, 1.0, "m", "Ground-effect height clamp d of eq 13 (raised to r/2)"),
    # wind
    _int("SIM_WIND", WIND_CODES["paper"], 0, len(WIND_MODELS) - 1, "-",
         "Wind model: " + ", ".join(f"{i} {n}" for i, n in enumerate(WIND_MODELS))),
    _real("SIM_WIND_SPD", 5.0, 0.0, 40.0, "m/s", "Wind speed: constant's speed, gust's peak, dryden's airspeed",
          "The paper's shear (paper) and the design winds (strong, harder) have their own fixed profiles."),
    _real("SIM_WIND_DIR", 180.0, 0.0, 360.0, "deg", "Direction the constant wind comes from, clockwise from north",
          "Meteorological, as a METAR gives it: 180 (the default) blows from the south towards the north."),
    # noise
    _int("SIM_NOISE_EN", 0, 0, 1, "-", "Band-limited white process noise on the six accelerations"),
    _real("SIM_NOISE_P", 4e-3, 0.0, 10.0, "(m/s^2)^2 s", "Noise power P (std sqrt(P/Ts))"),
    _real("SIM_NOISE_TS", 0.01, 1e-4, 1.0, "s", "Noise sample time Ts"),
    _real("SIM_SNS_POS_SD", 0.0, 0.0, 10.0, "m", "White measurement noise on position, per axis"),
    _real("SIM_SNS_VEL_SD", 0.0, 0.0, 10.0, "m/s", "White measurement noise on velocity, per axis"),
    _real("SIM_SNS_ATT_SD", 0.0, 0.0, 1.0, "rad", "White measurement noise on attitude, per axis"),
    _real("SIM_SNS_RAT_SD", 0.0, 0.0, 10.0, "rad/s", "White measurement noise on body rates, per axis"),
    # estimator-output sensor model (sim_bridge/sensors.py; --sensors light|typical sets these)
    _real("SIM_EP_POS_SD", 0.0, 0.0, 10.0, "m", "Gauss-Markov position error std (estimator output)"),
    _real("SIM_EP_POS_TAU", 1.0, 0.001, 1000.0, "s", "Correlation time of the position error"),
    _real("SIM_EP_VEL_SD", 0.0, 0.0, 10.0, "m/s", "Gauss-Markov velocity error std"),
    _real("SIM_EP_VEL_TAU", 0.25, 0.001, 1000.0, "s", "Correlation time of the velocity error"),
    _real("SIM_EP_ATT_SD", 0.0, 0.0, 1.0, "rad", "Gauss-Markov attitude error std, per axis"),
    _real("SIM_EP_ATT_TAU", 0.5, 0.001, 1000.0, "s", "Correlation time of the attitude error"),
    _real("SIM_EP_ATT_WN", 0.0, 0.0, 1.0, "rad", "White part of the attitude error, per axis"),
    _real("SIM_GYR_ND", 0.0, 0.0, 0.1, "rad/s/sqrt(Hz)", "Gyro white-noise density"),
    _real("SIM_GYR_BIAS_SD", 0.0, 0.0, 1.0, "rad/s", "Residual gyro bias std (slow Gauss-Markov)"),
    _real("SIM_GYR_BIAS_TAU", 100.0, 0.1, 1.0e5, "s", "Correlation time of the residual gyro bias"),
    _real("SIM_SNS_DELAY", 0.0, 0.0, 0.2, "s", "Delay of every measured channel"),
    _int("SIM_ODOM_EN", 1, 0, 1, "-", "Send ODOMETRY (the estimator-output model) with every sample",
         "flightctl flies on it.  PX4's EKF2 fuses an ODOMETRY it receives as external vision"
         " (EKF2_EV_CTRL 15 by default), so the raw presets turn it off: PX4 then flies on its own"
         " estimate from HIL_SENSOR and HIL_GPS."),
    # raw sensors (sim_bridge/raw_sensors.py; --sensors raw|raw-light|raw-gz set these): what HIL_SENSOR
    # and HIL_GPS carry when SIM_RAW_EN is 1, each at its own rate
    _int("SIM_RAW_EN", 0, 0, 1, "-", "Raw sensor model in HIL_SENSOR / HIL_GPS (1), or the estimator's output (0)"),
    _real("SIM_IMU_G_ND", 0.0, 0.0, 0.1, "rad/s/sqrt(Hz)", "Gyro white-noise density (raw IMU)"),
    _real("SIM_IMU_G_RW", 0.0, 0.0, 0.1, "rad/s^2/sqrt(Hz)", "Gyro bias random walk (raw IMU)"),
    _real("SIM_IMU_G_TAU", 1000.0, 1.0, 1.0e5, "s", "Gyro bias correlation time (raw IMU)"),
    _real("SIM_IMU_G_B0", 0.0, 0.0, 1.0, "rad/s", "Gyro turn-on bias std, per axis (raw IMU)"),
    _real("SIM_IMU_A_ND", 0.0, 0.0, 1.0, "m/s^2/sqrt(Hz)", "Accelerometer white-noise density (raw IMU)"),
    _real("SIM_IMU_A_RW", 0.0, 0.0, 1.0, "m/s^3/sqrt(Hz)", "Accelerometer bias random walk (raw IMU)"),
    _real("SIM_IMU_A_TAU", 300.0, 1.0, 1.0e5, "s", "Accelerometer bias correlation time (raw IMU)"),
    _real("SIM_IMU_A_B0", 0.0, 0.0, 5.0, "m/s^2", "Accelerometer turn-on bias std, per axis (raw IMU)"),
    _real("SIM_BAR_RATE", 50.0, 1.0, 1000.0, "Hz", "Barometer rate (raw)"),
    _real("SIM_BAR_SD", 0.0, 0.0, 1000.0, "Pa", "Barometer white noise std (raw)"),
    _real("SIM_BAR_DRIFT", 0.0, -100.0, 100.0, "Pa/s", "Barometer drift rate (raw)"),
    _real("SIM_MAG_RATE", 100.0, 1.0, 1000.0, "Hz", "Magnetometer rate (raw)"),
    _real("SIM_MAG_ND", 0.0, 0.0, 0.1, "gauss/sqrt(Hz)", "Magnetometer white-noise density (raw)"),
    _real("SIM_MAG_RW", 0.0, 0.0, 0.1, "gauss*sqrt(Hz)", "Magnetometer bias random walk (raw)"),
    _real("SIM_MAG_TAU", 600.0, 1.0, 1.0e5, "s", "Magnetometer bias correlation time (raw)"),
    _real("SIM_MAG_STR", 0.4822, 0.1, 1.0, "gauss", "Earth field strength at the home (WMM)",
          "Defaults: the WMM-2020 (epoch 2024.07) at PX4 SITL's home (47.397742 N, 8.545594 E), as"
          " PX4's world magnetic model gives it; set the WMM values of another home (--home) here."),
    _real("SIM_MAG_INC", 63.15, -90.0, 90.0, "deg", "Earth field inclination at the home, down positive (WMM)"),
    _real("SIM_MAG_DEC", 3.35, -180.0, 180.0, "deg", "Earth field declination at the home, east positive (WMM)"),
    _real("SIM_GPS_RATE", 10.0, 1.0, 50.0, "Hz", "GPS rate (HIL_GPS)"),
    _real("SIM_GPS_DELAY", 0.12, 0.0, 1.0, "s", "GPS delay: a HIL_GPS carries the fix of this long ago (raw)"),
    _real("SIM_GPS_H_SD", 0.0, 0.0, 100.0, "m", "GPS horizontal position error std, Gauss-Markov (raw; eph)"),
    _real("SIM_GPS_V_SD", 0.0, 0.0, 100.0, "m", "GPS vertical position error std, Gauss-Markov (raw; epv)"),
    _real("SIM_GPS_TAU", 60.0, 0.1, 1.0e4, "s", "GPS position error correlation time (raw)"),
    _real("SIM_GPS_VH_SD", 0.0, 0.0, 10.0, "m/s", "GPS horizontal velocity white noise std (raw)"),
    _real("SIM_GPS_VV_SD", 0.0, 0.0, 10.0, "m/s", "GPS vertical velocity white noise std (raw)"),
    _int("SIM_SEED", 0, 0, 1000000, "-", "Seed of every random process of the simulator"),
    # rates
    _real("SIM_RATE_HZ", 1000.0, 100.0, 10000.0, "Hz", "Physics rate (fixed-step RK4)", reboot=True),
    _int("SIM_CPU_MASK", 0, 0, 2 ** 24 - 1, "bitmask", "CPUs the simulator runs on (bit i: CPU i); 0 any",
         "sim_bridge pins itself there at start (flightctl has LOOP_CPU_MASK): real time on a small"
         " machine, the two apart.", reboot=True),
    _real("SIM_SPIN_US", 300.0, 0.0, 5000.0, "us",
          "Busy-wait window after each sample sent and before each real-time tick; 0 sleeps",
          "The awaited command is read the moment it arrives (lockstep 1.5-1.7 times faster with"
          " LOOP_SPIN_US, the real-time round trip about 150 us shorter on a 2-core VM,"
          " tools/bench.py) and a real-time step starts on time.  CPU: up to 2 x SIM_SPIN_US per sample."),
    # failsafe
    _real("SIM_CMD_LOSS_T", 0.5, 0.01, 60.0, "s",
          "No actuator command for this long (wall clock): motors to zero, reported",
          "Real time keeps stepping with the motors at zero; lockstep (which steps only on a command)"
          " holds zero as the command and reports it.  A command that arrives later is applied."),
    _real("SIM_LOCKSTEP_T", 1.0, 0.001, 60.0, "s",
          "Lockstep: wait this long (wall clock) for the command of a sample, then step on with the last",
          "Like Gazebo's lockstep poll (1 s): the step is counted (lockstep_timeouts), no timestamp is"
          " ever sent twice.  Longer silences: SIM_CMD_LOSS_T cuts the motors, --timeout ends the run."),
)


SENSOR_PARAMS = {  # SensorSpec field -> parameter
    "position_sd": "SIM_EP_POS_SD", "position_tau": "SIM_EP_POS_TAU", "velocity_sd": "SIM_EP_VEL_SD",
    "velocity_tau": "SIM_EP_VEL_TAU", "attitude_sd": "SIM_EP_ATT_SD", "attitude_tau": "SIM_EP_ATT_TAU",
    "attitude_white": "SIM_EP_ATT_WN", "gyro_density": "SIM_GYR_ND", "gyro_bias_sd": "SIM_GYR_BIAS_SD",
    "gyro_bias_tau": "SIM_GYR_BIAS_TAU", "delay": "SIM_SNS_DELAY",
}


SENSOR_PRESETS = ("ideal", "light", "typical", "raw", "raw-light", "raw-gz")


def sensor_preset_params(name: str) -> dict:
    """The SIM_ parameter values of a sensor preset.  ideal, light, typical: the estimator-output
    model (ODOMETRY, what flightctl flies on; SIM_RAW_EN 0).  raw, raw-light, raw-gz: the raw sensors in
    HIL_SENSOR / HIL_GPS at their own rates (sim_bridge/raw_sensors.py), ODOMETRY off (PX4's EKF2
    would fuse it as vision), the estimator-output model ideal."""
    from .raw_sensors import PRESETS as RAW_PRESETS
    from .raw_sensors import RAW_PARAMS
    from .sensors import PRESETS
    if name in PRESETS:
        spec = PRESETS[name]
        out = {param: getattr(spec, field) for field, param in SENSOR_PARAMS.items()}
        out.update({"SIM_RAW_EN": 0, "SIM_ODOM_EN": 1})
        return out
    if name in RAW_PRESETS:
        ideal = PRESETS["ideal"]
        out = {param: getattr(ideal, field) for field, param in SENSOR_PARAMS.items()}
        raw = RAW_PRESETS[name]
        out.update({param: getattr(raw, field) for field, param in RAW_PARAMS.items()})
        out.update({"SIM_RAW_EN": 1, "SIM_ODOM_EN": 0})
        return out
    raise ValueError(f"unknown sensor preset {name!r}; allowed: {', '.join(SENSOR_PRESETS)}")


# Gazebo's iris as PX4 SITL flies it (docs/px4_sitl.md, "The iris profile"): base_link mass and
# inertia of sitl_gazebo-classic's models/iris/iris.sdf.jinja, the rotor hubs of PX4 airframe 10016
# (CA_ROTORn_PX/PY, KM 0.05 m), Gazebo's motor model (omega = 1000 u + 100 rad/s armed,
# T = 5.84e-6 omega^2, 12.5 ms up / 25 ms down), rotor drag c = 1.75e-4 / (k omega_hover) =
# 0.0377 s/m (Gazebo's rotorDragCoefficient at hover as eq 11's c), rotor radius 0.127 m (10 in
# props), rotor plane 0.023 m above the CoG, quad-X wire order as PX4's, no wind.
IRIS_PROFILE = {
    "SIM_MASS": 1.5, "SIM_IXX": 0.029125, "SIM_IYY": 0.029125, "SIM_IZZ": 0.055225,
    "SIM_ARM": 0.26456, "SIM_ROTOR_H": 0.023, "SIM_KM": 0.05, "SIM_T_MAX": 7.0664,
    "SIM_MOT_TAU": 0.0125, "SIM_MOT_TAU_DN": 0.025, "SIM_MOT_CURVE": 1, "SIM_MOT_W_SLOPE": 1000.0,
    "SIM_MOT_W_OFS": 100.0, "SIM_MOT_K_T": 5.84e-6, "SIM_FRAME": 1, "SIM_ROT_POS_EN": 1,
    "SIM_ROT0_PX": 0.1515, "SIM_ROT0_PY": 0.245, "SIM_ROT1_PX": -0.1515, "SIM_ROT1_PY": -0.1875,
    "SIM_ROT2_PX": 0.1515, "SIM_ROT2_PY": -0.245, "SIM_ROT3_PX": -0.1515, "SIM_ROT3_PY": 0.1875,
    "SIM_DRAG_C": 0.0377, "SIM_ROTOR_R": 0.127, "SIM_GE_CLAMP": 0.023, "SIM_WIND": WIND_CODES["none"],
}
VEHICLES = {"paper": {}, "iris": IRIS_PROFILE}


def default_sim_params() -> ParamSet:
    return ParamSet(DECLARATIONS)
