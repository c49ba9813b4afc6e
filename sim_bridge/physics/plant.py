"""The true plant as a small stepper: motors, rigid body, disturbances, ground contact.

``Plant.step(rotor_commands, wind_world, accel_noise, dt)`` advances one fixed physics step.  It
owns no clock, no RNG and no I/O: wind and process noise are inputs (the caller samples them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.constants import GRAVITY_MPS2
from flightctl.geometry import rotor_command
from flightctl.rotations import Vec3, euler_rates_to_body_rates, euler_to_quat, \
    quat_conjugate, quat_multiply, quat_normalize, quat_to_euler, quat_to_matrix, rotate_inverse

from .aero import aerodynamic_disturbance
from .rigid_body import ZERO6, rk4_step, state_derivative
from .vehicle import VehicleParams

SETTLE_RATE_RADPS = 2.0  # a vehicle resting tilted on flat ground tips onto its legs this fast


@dataclass(slots=True)
class Touchdown:
    time: float          # s
    vertical_speed: float  # m/s, positive down, at contact
    horizontal_speed: float  # m/s


def trim_state(position: Vec3, velocity: Vec3, euler: Vec3, euler_rates: Vec3 = (0.0, 0.0, 0.0)) -> list[float]:
    """A 13-float state at the given position, velocity, ZYX attitude and Euler-angle rates."""
    q = euler_to_quat(*euler)
    rates = euler_rates_to_body_rates(euler[0], euler[1], euler_rates)
    return [*position, *velocity, *q, *rates]


def _settle(state, dt: float) -> list[float]:
    """One step of a vehicle resting on flat ground: tilted, it tips towards level about the tilt
    axis at SETTLE_RATE_RADPS, the body rates saying so (a gyro sees the rotation); level, it rests
    with zero rates."""
    q = state[6:10]
    _, _, psi = quat_to_euler(q)
    q_err = quat_multiply(quat_conjugate(q), euler_to_quat(0.0, 0.0, psi))  # body -> level, in the body
    w, x, y, z = q_err if q_err[0] >= 0.0 else tuple(-c for c in q_err)
    half_sin = math.sqrt(x * x + y * y + z * z)
    angle = 2.0 * math.atan2(half_sin, w)
    if angle < 1e-9:
        if state[10] == state[11] == state[12] == 0.0:
            return state
        return [*state[0:10], 0.0, 0.0, 0.0]
    step = min(angle, SETTLE_RATE_RADPS * dt)
    axis = (x / half_sin, y / half_sin, z / half_sin)
    s_half = math.sin(0.5 * step)
    q_new = quat_normalize(quat_multiply(q, (math.cos(0.5 * step), axis[0] * s_half, axis[1] * s_half,
                                             axis[2] * s_half)))
    rate = step / dt
    return [*state[0:6], *q_new, axis[0] * rate, axis[1] * rate, axis[2] * rate]


def _motor_command(u: float) -> float:
    """A rotor command clamped to [0, 1]; a NaN becomes 0 (never reaches the physics)."""
    if not math.isfinite(u) or u <= 0.0:
        return 0.0
    return 1.0 if u >= 1.0 else u


class Plant:
    """The simulated quadrotor.  Rotor commands are normalised, u in [0, 1], T_i = T_max u_i^2."""

    def __init__(self, vehicle: VehicleParams, state=None, aero_on: bool = True):
        self.vehicle = vehicle
        self.aero_on = aero_on
        self.state = list(state) if state is not None else trim_state((0.0, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3)
        self.time = 0.0
        self.contact_dv: Vec3 = (0.0, 0.0, 0.0)  # world velocity change of contacts since take_contact_dv()
        if vehicle.rotor_speed_curve:
            hover = vehicle.rotor_speed_for_thrust(vehicle.mass * GRAVITY_MPS2 / 4.0)
        else:
            hover = rotor_command(vehicle.mass * GRAVITY_MPS2 / 4.0, vehicle.thrust_max)
        # after the motor lag: normalised rotor speeds (T = T_max u^2), or rad/s (rotor-speed curve)
        self.on_ground = self.state[2] <= 0.0
        self.rotor_speed = [0.0 if self.on_ground else hover] * 4  # a ground start: rotors at rest
        self._lag_dt = self._lag_gain = self._lag_gain_down = None  # 1 - exp(-dt / tau), for the last dt
        self.on_ground = self.state[2] <= 0.0
        self.touchdown: Touchdown | None = None
        self.saturated_steps = 0
        self.steps = 0

    # --- inputs -> thrusts -----------------------------------------------------------------
    def thrusts(self) -> tuple[float, float, float, float]:
        """T_i = T_max u_i^2 of the lagged rotor speeds (flightctl.geometry.rotor_thrust, unrolled),
        or k omega_i^2 for the rotor-speed curve."""
        v = self.vehicle
        t_max = v.motor_thrust_coeff if v.motor_omega_slope > 0.0 else v.thrust_max
        u0, u1, u2, u3 = self.rotor_speed
        return (t_max * u0 * u0, t_max * u1 * u1, t_max * u2 * u2, t_max * u3 * u3)

    def _advance_motors(self, rotor_commands, dt: float, armed: bool = True) -> None:
        c0, c1, c2, c3 = rotor_commands
        if 0.0 < c0 < 1.0 and 0.0 < c1 < 1.0 and 0.0 < c2 < 1.0 and 0.0 < c3 < 1.0:
            commands = [c0, c1, c2, c3]  # the common case (a NaN fails every comparison)
        else:
            commands = [_motor_command(u) for u in rotor_commands]
            if any(u < 0.0 or u > 1.0 for u in rotor_commands):
                self.saturated_steps += 1  # beyond the range (a NaN is cut, not counted)
        v = self.vehicle
        if v.motor_omega_slope > 0.0:  # Gazebo: omega_ref = slope u + offset armed, 0 disarmed
            slope, offset = v.motor_omega_slope, v.motor_omega_offset
            commands = [slope * u + offset for u in commands] if armed else [0.0] * 4
        tau = v.motor_time_constant
        tau_down = v.motor_time_constant_down
        if tau <= 0.0 and tau_down <= 0.0:
            self.rotor_speed = commands
            return
        if dt != self._lag_dt:  # exact first-order lag over the step, then held
            self._lag_dt = dt
            self._lag_gain = 1.0 - math.exp(-dt / tau) if tau > 0.0 else 1.0
            self._lag_gain_down = 1.0 - math.exp(-dt / tau_down) if tau_down > 0.0 else self._lag_gain
        a, a_down = self._lag_gain, self._lag_gain_down
        if a_down == a:
            self.rotor_speed = [w + a * (c - w) for w, c in zip(self.rotor_speed, commands)]
        else:  # Gazebo's motor model: its own time constant up and down
            self.rotor_speed = [w + (a if c > w else a_down) * (c - w) for w, c in zip(self.rotor_speed, commands)]

    # --- stepping ---------------------------------------------------------------------------
    def step(self, rotor_commands, wind_world: Vec3 = (0.0, 0.0, 0.0), accel_noise=ZERO6,
             dt: float = 0.001, armed: bool = True) -> list[float]:
        """Advance one physics step of ``dt`` seconds; returns the new state list.  ``armed``
        matters only to the rotor-speed motor curve (disarmed: the rotors stop)."""
        self._advance_motors(rotor_commands, dt, armed)
        thrusts = self.thrusts()
        state = self.state
        if self.on_ground:
            deriv = state_derivative(state, thrusts, wind_world, self.vehicle, ZERO6, self.aero_on)
            if deriv[5] <= 0.0:  # thrust cannot lift it: resting on the ground (settling level)
                self.state = _settle(state, dt)
                self.time += dt
                self.steps += 1
                return self.state
            self.on_ground = False
        new = rk4_step(state, thrusts, wind_world, self.vehicle, dt, accel_noise, self.aero_on)
        if new[2] < 0.0:  # ground contact: the vehicle cannot sink below z = 0
            if self.touchdown is None:
                self.touchdown = Touchdown(self.time + dt, -new[5], math.hypot(new[3], new[4]))
            # an inelastic contact: it stops (velocity and rates to zero) where it is; the attitude
            # stays continuous, so what the gyro integrates is the attitude (no jump to level)
            dv = self.contact_dv
            self.contact_dv = (dv[0] - new[3], dv[1] - new[4], dv[2] - new[5])  # what the stop took away
            new = [new[0], new[1], 0.0, 0.0, 0.0, 0.0, *new[6:10], 0.0, 0.0, 0.0]
            self.on_ground = True
        self.state = new
        self.time += dt
        self.steps += 1
        return new

    # --- what sensors and scoring read ------------------------------------------------------
    @property
    def position(self) -> Vec3:
        return tuple(self.state[0:3])

    @property
    def velocity(self) -> Vec3:
        return tuple(self.state[3:6])

    @property
    def quaternion(self):
        return tuple(self.state[6:10])

    @property
    def rates(self) -> Vec3:
        return tuple(self.state[10:13])

    def kinematics(self):
        """(position, velocity, quaternion, rates) at once: the four properties above in one call."""
        s = self.state
        return tuple(s[0:3]), tuple(s[3:6]), tuple(s[6:10]), tuple(s[10:13])

    def specific_force_body(self, wind_world: Vec3 = (0.0, 0.0, 0.0)) -> Vec3:
        """What an accelerometer reads, body FLU (m/s^2): (a - g) rotated into the body."""
        if self.on_ground:
            return rotate_inverse(self.quaternion, (0.0, 0.0, GRAVITY_MPS2))
        d = state_derivative(self.state, self.thrusts(), wind_world, self.vehicle, ZERO6, self.aero_on)
        return rotate_inverse(self.quaternion, (d[3], d[4], d[5] + GRAVITY_MPS2))

    def take_contact_dv(self) -> Vec3:
        """The world-frame velocity change (m/s) the ground contacts imposed since the last call,
        and reset: an accelerometer averaging over its sample period sees it as a specific force
        (an instantaneous stop in the physics is a spike in the IMU, not nothing)."""
        dv, self.contact_dv = self.contact_dv, (0.0, 0.0, 0.0)
        return dv

    def disturbance(self, wind_world: Vec3 = (0.0, 0.0, 0.0)) -> tuple[Vec3, Vec3]:
        """The true lumped f_D, tau_D (body FLU) at the current state, for plots and tests."""
        if not self.aero_on:
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        return aerodynamic_disturbance(self.vehicle, quat_to_matrix(self.quaternion), self.velocity,
                                       self.rates, wind_world, self.thrusts(), self.state[2])
