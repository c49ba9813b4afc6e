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
    _real("SIM_MOT_TAU", 0.0, 0.0, 1.0, "s", "First-order motor time constant (0: none, 0.03 realistic)"),
    _int("SIM_FRAME", 0, 0, 1, "-", "Rotor geometry and wire order: 0 plus (paper), 1 PX4 quad-X", reboot=True),
    # aerodynamics (eq 5-15)
    _int("SIM_AERO_EN", 1, 0, 1, "-", "Aerodynamic disturbance model on (1) or off (0)"),
    _real("SIM_DRAG_C", 0.036, 0.0, 1.0, "s/m", "Rotor drag coefficient c of eq 11"),
    _real("SIM_ROTOR_R", 0.10, 0.01, 2.0, "m", "Rotor radius r of eq 13 (ground effect)"),
    _real("SIM_GE_CLAMP", 0.0188, 0.0, 1.0, "m", "Ground-effect height clamp d of eq 13 (raised to r/2)"),
    # wind
    _int("SIM_WIND", WIND_CODES["paper"], 0, len(WIND_MODELS) - 1, "-",
         "Wind model: " + ", ".join(f"{i} {n}" for i, n in enumerate(WIND_MODELS))),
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
    _int("SIM_SEED", 0, 0, 1000000, "-", "Seed of every random process of the simulator"),
    # rates
    _real("SIM_RATE_HZ", 1000.0, 100.0, 10000.0, "Hz", "Physics rate (fixed-step RK4)", reboot=True),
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
)


SENSOR_PARAMS = {  # SensorSpec field -> parameter
    "position_sd": "SIM_EP_POS_SD", "position_tau": "SIM_EP_POS_TAU", "velocity_sd": "SIM_EP_VEL_SD",
    "velocity_tau": "SIM_EP_VEL_TAU", "attitude_sd": "SIM_EP_ATT_SD", "attitude_tau": "SIM_EP_ATT_TAU",
    "attitude_white": "SIM_EP_ATT_WN", "gyro_density": "SIM_GYR_ND", "gyro_bias_sd": "SIM_GYR_BIAS_SD",
    "gyro_bias_tau": "SIM_GYR_BIAS_TAU", "delay": "SIM_SNS_DELAY",
}


def sensor_preset_params(name: str) -> dict:
    """The SIM_ parameter values of a sensor preset (ideal, light, typical)."""
    from .sensors import PRESETS
    if name not in PRESETS:
        raise ValueError(f"unknown sensor preset {name!r}; allowed: {', '.join(PRESETS)}")
    spec = PRESETS[name]
    return {param: getattr(spec, field) for field, param in SENSOR_PARAMS.items()}


def default_sim_params() -> ParamSet:
    return ParamSet(DECLARATIONS)
