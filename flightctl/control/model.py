"""The controller's nominal quadrotor model: eq 1-4 written as eq 16 for xi = [z, phi, theta, psi].

    z_ddot     = -g + cos(phi) cos(theta) T / m                       (eq 1, third row)
    phi_ddot   = theta_dot psi_dot (Iyy - Izz) / Ixx + tau_phi / Ixx   (eq 2)
    theta_ddot = phi_dot psi_dot (Izz - Ixx) / Iyy + tau_theta / Iyy
    psi_ddot   = theta_dot phi_dot (Ixx - Iyy) / Izz + tau_psi / Izz
    [T, tau_phi, tau_theta, tau_psi] = A [T_1 .. T_4]                   (eq 4)

A comes from flightctl.geometry: the plus or quad-X frame of VEH_ARM and VEH_KM (MOT_FRAME 0, 1)
or PX4's per-rotor CA_ROTORn_PX / PY / KM (MOT_FRAME 2).  Rotor thrusts out of range are
desaturated as PX4's allocator does (MOT_DESAT 1, :class:`SequentialDesaturation`) or clipped.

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
from flightctl.geometry import (CA_ROTOR_COUNT, MOT_FRAMES, MotorCurve, allocation_matrix,
                                motor_curve_from_params, rotor_geometry, rotor_geometry_from_px4)

from .types import AttitudeReference, ControlOutput, Reference


@dataclass(frozen=True)
class NominalVehicle:
    mass: float = 0.58                          # kg
    inertia: tuple[float, float, float] = (0.01, 0.01, 0.02)  # kg m^2
    arm_length: float = 0.25                    # m
    yaw_moment_coeff: float = 0.6059            # m (eq 4's k_m)
    thrust_max: float = 4.0                     # N per rotor
    frame: str = "plus"                         # one of flightctl.geometry.MOT_FRAMES
    motor: MotorCurve | None = None             # the motor curve (None: T = thrust_max u^2)
    # frame "rotors": (CA_ROTORn_PX, CA_ROTORn_PY, CA_ROTORn_KM) per rotor, PX4's body FRD (m) and
    # moment ratio (> 0 counter-clockwise), in wire order; arm_length and yaw_moment_coeff unused
    rotors: tuple | None = None
    desaturate: bool = False                    # PX4's sequential desaturation (MOT_DESAT 1)


# PX4's ControlAllocationSequentialDesaturation (v1.15.2): an actuator whose entry in a
# desaturation direction is below this (the direction normalised as PX4 normalises its mixer)
# is not used to compute that direction's gain
_WEAK_EFFECTIVENESS = 0.2
_YAW_HEADROOM = 0.15  # mixYaw(): the yaw may use 15 % of the range above full thrust, then thrust is lowered


def _gain(sp, direction, lo, hi) -> float:
    """computeDesaturationGain: the step along ``direction`` that brings the rotors back in range
    as far as one step can (the most negative plus the most positive of the needed steps)."""
    k_min = k_max = 0.0
    for value, d in zip(sp, direction):
        if -_WEAK_EFFECTIVENESS < d < _WEAK_EFFECTIVENESS:
            continue
        if value < lo:
            k = (lo - value) / d
            k_min, k_max = min(k_min, k), max(k_max, k)
        if value > hi:
            k = (hi - value) / d
            k_min, k_max = min(k_min, k), max(k_max, k)
    return k_min + k_max


def _desaturate(sp, direction, lo, hi, reduce_only: bool = False) -> list[float]:
    """desaturateActuators: one step along ``direction``, then half of the step still needed.
    ``reduce_only`` (the collective thrust, whose direction is positive here and negative in PX4's
    FRD) skips a first step that would raise it."""
    k = _gain(sp, direction, lo, hi)
    if reduce_only and k > 0.0:
        return sp
    sp = [v + k * d for v, d in zip(sp, direction)]
    k = 0.5 * _gain(sp, direction, lo, hi)
    return [v + k * d for v, d in zip(sp, direction)]


class SequentialDesaturation:
    """PX4's ControlAllocationSequentialDesaturation with MC_AIRMODE 0 (mixAirmodeDisabled), on rotor
    thrusts in N in [lo, hi]: mix thrust, roll and pitch; lower the collective thrust (never raise
    it); reduce the roll, then the pitch torque; add the yaw torque and reduce it into what is left
    (with 15 % of the range above ``hi``); lower the thrust again; clip.  So when the rotors cannot
    give the whole wrench, the yaw torque is given up first and roll and pitch last.

    ``allocation_inverse`` maps [T, tau_phi, tau_theta, tau_psi] to the four rotor thrusts.  The
    directions are its columns normalised as PX4 normalises its mixer (thrust by its mean entry,
    roll and pitch by one common scale, yaw by its largest entry), which matters only for PX4's
    weak-entry threshold: every step's gain is independent of a direction's scale."""

    def __init__(self, allocation_inverse, lo: float, hi: float):
        cols = [[row[j] for row in allocation_inverse] for j in range(4)]
        self.columns = cols
        self.lo, self.hi = lo, hi

        def nonzero(c):
            return sum(1 for v in c if abs(v) > 1e-3 * max(abs(x) for x in c))
        thrust_scale = sum(abs(v) for v in cols[0]) / 4.0
        roll_pitch_scale = max(math.sqrt(sum(v * v for v in c) / (nonzero(c) / 2.0)) for c in cols[1:3])
        yaw_scale = max(abs(v) for v in cols[3])
        scales = (thrust_scale, roll_pitch_scale, roll_pitch_scale, yaw_scale)
        self.directions = [[v / sc if sc > 0.0 else v for v in c] for c, sc in zip(cols, scales)]

    def __call__(self, wrench) -> list[float]:
        """The rotor thrusts for ``wrench`` = [T, tau_phi, tau_theta, tau_psi], in range."""
        c, d, lo, hi = self.columns, self.directions, self.lo, self.hi
        w0, w1, w2, w3 = wrench
        sp = [c[0][i] * w0 + c[1][i] * w1 + c[2][i] * w2 for i in range(4)]
        sp = _desaturate(sp, d[0], lo, hi, reduce_only=True)
        sp = _desaturate(sp, d[1], lo, hi)
        sp = _desaturate(sp, d[2], lo, hi)
        sp = [v + c[3][i] * w3 for i, v in enumerate(sp)]
        sp = _desaturate(sp, d[3], lo, hi + _YAW_HEADROOM * (hi - lo))
        sp = _desaturate(sp, d[0], lo, hi, reduce_only=True)
        return [t if lo <= t <= hi else (hi if t > hi else lo) for t in sp]


class RotorLagLead:
    """A lead on the rotor commands against a first-order rotor lag (MOT_TAU, MOT_TAU_RESP).

    The rotor is modelled as the simulator's and Gazebo's motor model are: its state (the command
    u it has reached, or its speed, affine in u) follows the command with a first-order lag of
    time constant ``tau``.  The lead commands

        u_cmd = u_hat + (a_resp / a) (u - u_hat),   a = 1 - exp(-dt / tau), a_resp = 1 - exp(-dt / tau_resp)

    with u_hat the modelled rotor state (advanced by the clipped u_cmd), so that the modelled
    rotor reaches the wanted u with the shorter time constant ``tau_resp``: the lag tau / tau_resp
    times shorter, at the price of that much more command change at high frequency (the lead is
    (1 + tau s) / (1 + tau_resp s) for small signals).  u_cmd is clipped to [0, 1]; a clipped
    command is a saturated rotor.  Pure: the state is the modelled rotor, reset with the
    controller."""

    def __init__(self, tau: float, tau_resp: float, dt: float):
        if not (tau > 0.0 and 0.0 < tau_resp <= tau and dt > 0.0):
            raise ValueError(f"rotor-lag lead needs MOT_TAU > 0 and 0 < MOT_TAU_RESP <= MOT_TAU "
                             f"(got {tau!r}, {tau_resp!r})")
        self.a = -math.expm1(-dt / tau)
        self.gain = -math.expm1(-dt / tau_resp) / self.a
        self.state: list[float] | None = None

    def reset(self) -> None:
        self.state = None

    def command(self, wanted) -> tuple[list[float], bool]:
        """The commands for the wanted rotor commands ``wanted`` (each in [0, 1]) and whether one
        was clipped."""
        state = self.state
        if state is None:  # the first step: the rotors are taken to be where they are asked to be
            self.state = list(wanted)
            return list(wanted), False
        a, gain = self.a, self.gain
        out, clipped = [], False
        for i, (x, w) in enumerate(zip(state, wanted)):
            u = x + gain * (w - x)
            if not 0.0 <= u <= 1.0:
                clipped = True
                u = 1.0 if u > 1.0 else 0.0
            state[i] = x + a * (u - x)
            out.append(u)
        return out, clipped


class AttitudeAltitudeModel:
    """F, B, B^-1 and the actuator limits of the inner loop (u = rotor thrusts in N)."""

    network_input_scale = (10.0, 0.5, 0.5, 0.5, 4.0, 4.0, 4.0, 4.0)  # z, phi, theta, psi, T_1..4

    def __init__(self, vehicle: NominalVehicle):
        self.vehicle = vehicle
        self.mass = vehicle.mass
        self.ixx, self.iyy, self.izz = vehicle.inertia
        self.thrust_max = vehicle.thrust_max
        self.motor = vehicle.motor if vehicle.motor is not None else MotorCurve(vehicle.thrust_max)
        if vehicle.frame == "rotors":
            if vehicle.rotors is None:
                raise ValueError("frame 'rotors' needs the rotors (CA_ROTORn_PX / PY / KM)")
            self.geometry = rotor_geometry_from_px4(vehicle.rotors)
        else:
            self.geometry = rotor_geometry(vehicle.frame, vehicle.arm_length)
        alloc = np.array(allocation_matrix(self.geometry, vehicle.yaw_moment_coeff))
        # a layout that cannot give every axis (rotors on a line, all at the centre, every KM
        # equal: PX4's defaults) has no inverse; refuse it rather than fly a near-singular one
        if not np.all(np.isfinite(alloc)) or np.linalg.cond(alloc) > 1e6:
            raise ValueError(f"the rotor layout ({vehicle.frame}) gives a singular allocation: it cannot "
                             f"produce thrust, roll, pitch and yaw independently (MOT_FRAME 2: set "
                             f"CA_ROTOR0..3_PX / PY / KM)")
        self.allocation = tuple(tuple(row) for row in alloc.tolist())
        self.allocation_inverse = tuple(tuple(row) for row in np.linalg.inv(alloc).tolist())
        self.thrust_min = self.motor.thrust(0.0)  # a rotor's least thrust, armed (0 for T_max u^2)
        self.desaturation = (SequentialDesaturation(self.allocation_inverse, self.thrust_min, self.thrust_max)
                             if vehicle.desaturate else None)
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
        """The rotor thrusts in [T_min, T_max] (T_min the thrust at zero command, 0 for the
        quadratic curve) and whether the request was out of range (saturated).  Out of range, PX4's
        sequential desaturation (MOT_DESAT 1: yaw given up first) or each rotor clipped; a
        non-finite request becomes T_min (never reaches a motor)."""
        t_min, t_max = self.thrust_min, self.thrust_max
        t0, t1, t2, t3 = thrusts
        if t_min <= t0 <= t_max and t_min <= t1 <= t_max and t_min <= t2 <= t_max and t_min <= t3 <= t_max:
            return [t0, t1, t2, t3], False  # the common case (a NaN fails every comparison)
        if self.desaturation is not None and math.isfinite(t0 + t1 + t2 + t3):
            a = self.allocation
            wrench = [r[0] * t0 + r[1] * t1 + r[2] * t2 + r[3] * t3 for r in a]
            return self.desaturation(wrench), True
        return [t if t_min <= t <= t_max else (t_max if t > t_max else t_min) for t in thrusts], True

    def network_inputs(self, xi, u_prev) -> list[float]:
        """ELM inputs (docs/paper_corrections.md): xi and the previous step's u, which breaks the loop u -> mu -> u."""
        return [xi[0], xi[1], xi[2], xi[3], u_prev[0], u_prev[1], u_prev[2], u_prev[3]]


def nominal_vehicle_from_params(params) -> NominalVehicle:
    frame = MOT_FRAMES[int(params["MOT_FRAME"])]
    rotors = None
    if frame == "rotors":
        rotors = tuple((float(params[f"CA_ROTOR{i}_PX"]), float(params[f"CA_ROTOR{i}_PY"]),
                        float(params[f"CA_ROTOR{i}_KM"])) for i in range(CA_ROTOR_COUNT))
    return NominalVehicle(
        mass=float(params["VEH_MASS"]),
        inertia=(float(params["VEH_IXX"]), float(params["VEH_IYY"]), float(params["VEH_IZZ"])),
        arm_length=float(params["VEH_ARM"]), yaw_moment_coeff=float(params["VEH_KM"]),
        thrust_max=float(params["MOT_T_MAX"]), frame=frame,
        motor=motor_curve_from_params(params), rotors=rotors,
        desaturate=bool(int(params.get("MOT_DESAT", 0))))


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
