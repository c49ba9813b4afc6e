"""The controller's nominal quadrotor model: eq 1-4 written as eq 16 for xi = [z, phi, theta, psi].

    z_ddot     = -g + cos(phi) cos(theta) T / m                       (eq 1, third row)
    phi_ddot   = theta_dot psi_dot (Iyy - Izz) / Ixx + tau_phi / Ixx   (eq 2)
    theta_ddot = phi_dot psi_dot (Izz - Ixx) / Iyy + tau_theta / Iyy
    psi_ddot   = theta_dot phi_dot (Ixx - Iyy) / Izz + tau_psi / Izz
    [T, tau_phi, tau_theta, tau_psi] = A [T_1 .. T_4]                   (eq 4)

so F(xi, xi_dot) is the gravity/gyroscopic column and B(xi) = diag(c_phi c_theta / m, 1/Ixx,
1/Iyy, 1/Izz) A.  This is the controller's own belief about the vehicle (VEH_ and MOT_
parameters); it may differ from the simulator's true plant, and the difference is part of what
the network and the observer learn.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightctl.constants import GRAVITY_MPS2
from flightctl.geometry import FRAMES, MotorCurve, allocation_matrix, motor_curve_from_params, rotor_geometry

from .types import AttitudeReference, ControlOutput, Reference


@dataclass(frozen=True)
class NominalVehicle:
    mass: float = 0.58                          # kg
    inertia: tuple[float, float, float] = (0.01, 0.01, 0.02)  # kg m^2
    arm_length: float = 0.25                    # m
    yaw_moment_coeff: float = 0.6059            # m (eq 4's k_m)
    thrust_max: float = 4.0                     # N per rotor
    frame: str = "plus"
    motor: MotorCurve | None = None             # the motor curve (None: T = thrust_max u^2)


class AttitudeAltitudeModel:
    """F, B, B^-1 and the actuator limits of the inner loop (u = rotor thrusts in N)."""

    network_input_scale = (10.0, 0.5, 0.5, 0.5, 4.0, 4.0, 4.0, 4.0)  # z, phi, theta, psi, T_1..4

    def __init__(self, vehicle: NominalVehicle):
        self.vehicle = vehicle
        self.mass = vehicle.mass
        self.ixx, self.iyy, self.izz = vehicle.inertia
        self.thrust_max = vehicle.thrust_max
        self.motor = vehicle.motor if vehicle.motor is not None else MotorCurve(vehicle.thrust_max)
        self.geometry = rotor_geometry(vehicle.frame, vehicle.arm_length)
        alloc = np.array(allocation_matrix(self.geometry, vehicle.yaw_moment_coeff))
        self.allocation = tuple(tuple(row) for row in alloc.tolist())
        self.allocation_inverse = tuple(tuple(row) for row in np.linalg.inv(alloc).tolist())
        self._gyro = ((self.iyy - self.izz) / self.ixx, (self.izz - self.ixx) / self.iyy,
                      (self.ixx - self.iyy) / self.izz)
        scale = list(self.network_input_scale)
        scale[4:] = [vehicle.thrust_max] * 4
        self.network_input_scale = tuple(scale)

    def trim_input(self) -> tuple[float, ...]:
        return (self.mass * GRAVITY_MPS2 / 4.0,) * 4

    def drift(self, xi, xi_dot) -> list[float]:
        """F(xi, xi_dot): gravity on z, gyroscopic coupling on the angles (eq 1-2)."""
        _, dphi, dtheta, dpsi = xi_dot
        a1, a2, a3 = self._gyro
        return [-GRAVITY_MPS2, dtheta * dpsi * a1, dphi * dpsi * a2, dtheta * dphi * a3]

    def _vertical_gain(self, xi) -> float:
        return math.cos(xi[1]) * math.cos(xi[2]) / self.mass

    def apply_input(self, xi, thrusts) -> list[float]:
        """B(xi) u: the wrench A u of eq 4 (unrolled 4 x 4 product), scaled per channel."""
        t0, t1, t2, t3 = thrusts
        (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), (a30, a31, a32, a33) = \
            self.allocation
        return [self._vertical_gain(xi) * (a00 * t0 + a01 * t1 + a02 * t2 + a03 * t3),
                (a10 * t0 + a11 * t1 + a12 * t2 + a13 * t3) / self.ixx,
                (a20 * t0 + a21 * t1 + a22 * t2 + a23 * t3) / self.iyy,
                (a30 * t0 + a31 * t1 + a32 * t2 + a33 * t3) / self.izz]

    def solve_input(self, xi, v) -> list[float]:
        """u = B(xi)^-1 v (eq 25's inverse), with cos(phi) cos(theta) kept away from zero."""
        gain = self._vertical_gain(xi)
        if gain < 0.05 / self.mass:
            gain = 0.05 / self.mass
        w0, w1, w2, w3 = v[0] / gain, v[1] * self.ixx, v[2] * self.iyy, v[3] * self.izz
        (b00, b01, b02, b03), (b10, b11, b12, b13), (b20, b21, b22, b23), (b30, b31, b32, b33) = \
            self.allocation_inverse
        return [b00 * w0 + b01 * w1 + b02 * w2 + b03 * w3, b10 * w0 + b11 * w1 + b12 * w2 + b13 * w3,
                b20 * w0 + b21 * w1 + b22 * w2 + b23 * w3, b30 * w0 + b31 * w1 + b32 * w2 + b33 * w3]

    def saturate(self, thrusts) -> tuple[list[float], bool]:
        """Clip each rotor thrust to [0, T_max]; a non-finite request becomes 0 (never reaches a motor)."""
        t_max = self.thrust_max
        t0, t1, t2, t3 = thrusts
        if 0.0 <= t0 <= t_max and 0.0 <= t1 <= t_max and 0.0 <= t2 <= t_max and 0.0 <= t3 <= t_max:
            return [t0, t1, t2, t3], False  # the common case (a NaN fails every comparison)
        return [t if 0.0 <= t <= t_max else (t_max if t > t_max else 0.0) for t in thrusts], True

    def network_inputs(self, xi, u_prev) -> list[float]:
        """ELM inputs (docs/paper_corrections.md): xi and the previous step's u, which breaks the loop u -> mu -> u."""
        return [xi[0], xi[1], xi[2], xi[3], u_prev[0], u_prev[1], u_prev[2], u_prev[3]]


def nominal_vehicle_from_params(params) -> NominalVehicle:
    return NominalVehicle(
        mass=float(params["VEH_MASS"]),
        inertia=(float(params["VEH_IXX"]), float(params["VEH_IYY"]), float(params["VEH_IZZ"])),
        arm_length=float(params["VEH_ARM"]), yaw_moment_coeff=float(params["VEH_KM"]),
        thrust_max=float(params["MOT_T_MAX"]), frame=FRAMES[int(params["MOT_FRAME"])],
        motor=motor_curve_from_params(params))


def hold_output(last: ControlOutput | None, reference: Reference, model, thrust_per_mass: float) -> ControlOutput:
    """What a controller answers to a rejected sample: its last output again with this step's
    reference, or before any output the model's trim thrusts at a level attitude."""
    if last is None:
        thrusts = list(model.trim_input())
        commands = [model.motor.command(tt) for tt in thrusts]
        att = AttitudeReference((reference.position[2], 0.0, 0.0, reference.yaw), (0.0,) * 4,
                                (0.0,) * 4, (0.0, 0.0, 0.0), thrust_per_mass, False)
        return ControlOutput(thrusts, commands, reference, att, att.xi, (0.0,) * 4, False)
    return ControlOutput(list(last.thrusts), list(last.rotor_commands), reference,
                         last.attitude_reference, last.xi, last.xi_dot, last.saturated)
