"""The simulator core: the true plant with its wind, process noise and sensor noise, built from
sim_bridge's parameters.  No I/O and no clock: the MAVLink endpoint and the in-process runner both
drive it with ``step()`` and read it with ``measure()``.
"""
from __future__ import annotations

import math

import numpy as np

from flightctl.constants import GRAVITY_MPS2
from flightctl.flatness import attitude_from_acceleration, attitude_reference_derivatives
from flightctl.frames import vec_frd_to_flu
from flightctl.geometry import FRAMES

from .noise import BandLimitedWhiteNoise, SensorNoise
from .param_decls import SENSOR_PARAMS
from .sensors import EstimatorOutputModel, SensorSpec
from .physics.plant import Plant, trim_state
from .physics.rigid_body import ZERO6
from .physics.vehicle import VehicleParams
from .wind import WIND_MODELS, make_wind


def control_divider(physics_rate_hz: float, control_rate_hz: float) -> int:
    """Physics steps per sample/control step; the control rate must divide the physics rate
    (ValueError naming both otherwise)."""
    ratio = physics_rate_hz / control_rate_hz
    n = int(round(ratio))
    if n < 1 or abs(ratio - n) > 1e-9:
        raise ValueError(f"control rate {control_rate_hz:g} Hz does not divide the physics rate "
                         f"{physics_rate_hz:g} Hz")
    return n


def rotor_positions_from_params(p):
    """SIM_ROT_POS_EN 1: the four hubs from SIM_ROTn_PX / SIM_ROTn_PY (body FRD, PX4's CA_ROTORn_PX
    / PY convention) as body FLU (flightctl.frames); 0: None (from SIM_ARM and SIM_FRAME)."""
    if not int(p.get("SIM_ROT_POS_EN", 0)):
        return None
    return tuple(vec_frd_to_flu((float(p[f"SIM_ROT{i}_PX"]), float(p[f"SIM_ROT{i}_PY"]), 0.0))[:2]
                 for i in range(4))


def vehicle_from_params(p) -> VehicleParams:
    rotor_speed = int(p.get("SIM_MOT_CURVE", 0)) == 1
    return VehicleParams(
        mass=float(p["SIM_MASS"]), arm_length=float(p["SIM_ARM"]),
        rotor_height=float(p["SIM_ROTOR_H"]),
        inertia=(float(p["SIM_IXX"]), float(p["SIM_IYY"]), float(p["SIM_IZZ"])),
        yaw_moment_coeff=float(p["SIM_KM"]), rotor_drag_coeff=float(p["SIM_DRAG_C"]),
        rotor_radius=float(p["SIM_ROTOR_R"]), thrust_max=float(p["SIM_T_MAX"]),
        motor_time_constant=float(p["SIM_MOT_TAU"]), ground_clamp_height=float(p["SIM_GE_CLAMP"]),
        frame=FRAMES[int(p["SIM_FRAME"])], rotor_positions=rotor_positions_from_params(p),
        motor_omega_slope=float(p["SIM_MOT_W_SLOPE"]) if rotor_speed else 0.0,
        motor_omega_offset=float(p["SIM_MOT_W_OFS"]) if rotor_speed else 0.0,
        motor_thrust_coeff=float(p["SIM_MOT_K_T"]) if rotor_speed else 0.0,
        motor_time_constant_down=float(p.get("SIM_MOT_TAU_DN", 0.0)))


def trim_on_reference(reference) -> list[float]:
    """Start in trim on the reference (docs/paper_corrections.md, "initial state"): its position
    and velocity, and the attitude (and attitude rates) that fly its acceleration with zero
    tracking error (flightctl.flatness, the same corrected eq 31-33 the guidance inverts)."""
    a = reference.acceleration
    thrust_per_mass = math.sqrt(a[0] ** 2 + a[1] ** 2 + (a[2] + GRAVITY_MPS2) ** 2)
    phi, theta = attitude_from_acceleration(a[0], a[1], thrust_per_mass, reference.yaw)
    dphi, dtheta, _, _ = attitude_reference_derivatives(phi, theta, reference.jerk, reference.snap,
                                                        thrust_per_mass)
    return trim_state(reference.position, reference.velocity, (phi, theta, reference.yaw),
                      (dphi, dtheta, reference.yaw_rate))


STARTS = ("air", "ground")
ZERO4 = (0.0, 0.0, 0.0, 0.0)


def initial_state(start: str, reference) -> list[float]:
    """The plant's state at t = 0 for a flight whose first setpoint is ``reference``: ``air``, in
    trim on it (:func:`trim_on_reference`); ``ground``, resting level at z = 0 below its x, y, with
    its yaw."""
    if start == "air":
        return trim_on_reference(reference)
    if start == "ground":
        return trim_state((reference.position[0], reference.position[1], 0.0), (0.0, 0.0, 0.0),
                          (0.0, 0.0, reference.yaw))
    raise ValueError(f"start must be one of {STARTS}, not {start!r}")


def wind_options_from_params(name: str, p) -> dict:
    """The wind model's options that SIM_WIND_SPD and SIM_WIND_DIR set (the others keep theirs)."""
    speed = float(p.get("SIM_WIND_SPD", 5.0))
    if name == "constant":
        from_rad = math.radians(float(p.get("SIM_WIND_DIR", 180.0)))
        # blowing towards the opposite of where it comes from; NWU: x north, y west
        north, west = -math.cos(from_rad), math.sin(from_rad)
        north, west = (round(v, 12) for v in (north, west))  # exact at the compass points
        return {"vector": (speed * north, speed * west, 0.0)}
    if name == "gust":
        return {"peak": speed}
    if name == "dryden":
        return {"airspeed": speed}
    return {}


class Simulation:
    """Plant + wind + noise at the physics rate ``SIM_RATE_HZ``; seeded by ``SIM_SEED``."""

    def __init__(self, sim_params, initial_state=None, wind_options=None):
        p = dict(sim_params)
        self.params = p
        self.vehicle = vehicle_from_params(p)
        self.dt = 1.0 / float(p["SIM_RATE_HZ"])
        seed = int(p["SIM_SEED"])
        wind_seed, process_seed, sensor_seed, estimator_seed = np.random.SeedSequence(seed).generate_state(4)
        self.wind_name = WIND_MODELS[int(p["SIM_WIND"])]
        if wind_options is None:
            wind_options = wind_options_from_params(self.wind_name, p)
        self.wind = make_wind(self.wind_name, seed=int(wind_seed), **wind_options)
        self.process_noise = (BandLimitedWhiteNoise(float(p["SIM_NOISE_P"]), float(p["SIM_NOISE_TS"]),
                                                    6, int(process_seed))
                              if int(p["SIM_NOISE_EN"]) else None)
        stds = [float(p[k]) for k in ("SIM_SNS_POS_SD", "SIM_SNS_VEL_SD", "SIM_SNS_ATT_SD", "SIM_SNS_RAT_SD")]
        self.sensor_noise = SensorNoise(*stds, seed=int(sensor_seed)) if any(stds) else None
        self.plant = Plant(self.vehicle, initial_state, aero_on=bool(int(p["SIM_AERO_EN"])))
        spec = SensorSpec(**{field: float(p[name]) for field, name in SENSOR_PARAMS.items()})
        self.estimator = None if spec.is_ideal else EstimatorOutputModel(spec, self.dt, int(estimator_seed))
        if self.estimator is not None:
            self.estimator.advance(self._true_measurement())
        self.wind_now = self.wind.velocity(0.0, self.plant.position)

    @property
    def time(self) -> float:
        return self.plant.time

    def step(self, rotor_commands, armed: bool = True) -> None:
        """One physics step with the rotor commands (normalised, [0, 1]) held over it; ``armed``
        matters only to a rotor-speed motor curve (disarmed: rotors stopped)."""
        t = self.plant.time
        wind = self.wind.velocity(t, self.plant.position)  # held over the step, like the commands
        noise = self.process_noise.value(t) if self.process_noise is not None else ZERO6
        self.wind_now = wind
        self.plant.step(rotor_commands, wind, noise, self.dt, armed)
        if self.estimator is not None:
            self.estimator.advance(self._true_measurement())

    def freewheel_step(self) -> None:
        """One physics step before the controller's first command (docs/mavlink.md, "Freewheeling
        start"): on the ground, the physics with zero commands, disarmed (the vehicle at rest);
        airborne, the plant held at its state while time, wind, noise and the sensor models
        advance as in :meth:`step`."""
        plant = self.plant
        if plant.on_ground:
            self.step(ZERO4, armed=False)
            return
        t = plant.time
        self.wind_now = self.wind.velocity(t, plant.position)
        if self.process_noise is not None:
            self.process_noise.value(t)
        plant.time += self.dt
        plant.steps += 1
        if self.estimator is not None:
            self.estimator.advance(self._true_measurement())

    def _true_measurement(self):
        return self.plant.kinematics()

    def measure(self):
        """What the vehicle's sensors report: (position, velocity, quaternion, rates), NWU/FLU."""
        position, velocity, q, rates = self._true_measurement()
        if self.estimator is not None:  # delayed, with the estimator-output errors and the gyro's
            position, velocity, q, rates = self.estimator.apply(*self.estimator.delayed((position, velocity, q, rates)))
        if self.sensor_noise is not None:
            position, velocity, q, rates = self.sensor_noise.apply(position, velocity, q, rates)
        return position, velocity, q, rates
