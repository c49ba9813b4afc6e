"""Numerical guards at the controller's boundaries (guard numbers at every boundary).  Pure: no I/O, no clock.

In: :class:`SampleGuard` rejects a state sample before it reaches the estimator when it is not
finite, its attitude quaternion is not unit within FS_Q_TOL (accepted ones are normalised), a
body rate is beyond the gyro range FS_GYRO_MAX (per axis, as a gyro saturates), it is farther
from the local origin or faster than any flight (POSITION_LIMIT_M, VELOCITY_LIMIT_MPS), or its
position jumped from the previous accepted sample by more than FS_POS_JUMP beyond what the
velocity explains.  An IMU sample (raw sensors) beyond the sensors' range, a rate beyond
FS_GYRO_MAX or a specific force beyond ACCEL_RANGE_MPS2 on any axis, never reaches the estimator
(:meth:`SampleGuard.imu_problem`).  Each rejection is counted by reason in :attr:`SampleGuard.rejected`.

Controller: :func:`guarded_step` is the controller's step as every way of flying takes it (the
MAVLink flight loop and the in-process harness alike, through flightctl.loop.FlightLoop): when
:func:`controller_state_finite` fails (a state of the controller, or the step's output, not
finite) it resets the adaptive parts and repeats the step, which after the reset is the PID
baseline (W = 0, eta = 0, the observer on the measured state: Delta_hat = D_hat = 0, the integral
restarting at zero); if that fails too, equal hover commands.  Then :func:`safe_commands` makes
every rotor command finite and in [0, 1].  :func:`hover_commands` are also the equal commands of
the state-loss failsafe.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.constants import ACCEL_RANGE_MPS2, GRAVITY_MPS2, POSITION_LIMIT_M
from flightctl.control.types import measurement_problem
from flightctl.geometry import motor_curve_from_params

VELOCITY_LIMIT_MPS = 100.0    # faster than any flight of this vehicle
_P2, _V2 = POSITION_LIMIT_M ** 2, VELOCITY_LIMIT_MPS ** 2  # the checks compare squares (a NaN fails them)
REASONS = ("non_finite", "unsupported_frame", "quaternion", "rate_range", "position_range",
           "velocity_range", "position_jump", "imu_gyro_range", "imu_accel_range")


class SampleGuard:
    """Checks each state sample against the previous accepted one; see the module docstring."""

    def __init__(self, params):
        self.params = params
        self.rejected = {reason: 0 for reason in REASONS}
        self._last = None  # (time_usec, x, y, z, vx, vy, vz) of the last accepted sample

    def reset(self) -> None:
        """Forget the previous sample (after a state loss the next one starts afresh)."""
        self._last = None

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def imu_problem(self, imu) -> str:
        """'' or why an IMU sample (finite: sensor_input checked) is beyond the sensors' range: a
        rate beyond FS_GYRO_MAX (the gyro's range) or a specific force beyond ACCEL_RANGE_MPS2 (any
        accelerometer's) on an axis: a broken sensor, whose integration would wreck the estimate."""
        g, a = self.params["FS_GYRO_MAX"], ACCEL_RANGE_MPS2
        gx, gy, gz = imu.gyro
        ax, ay, az = imu.accel
        if not (-g <= gx <= g and -g <= gy <= g and -g <= gz <= g):
            return self._refuse("imu_gyro_range")
        if not (-a <= ax <= a and -a <= ay <= a and -a <= az <= a):
            return self._refuse("imu_accel_range")
        return ""

    def check(self, sample) -> str:
        """'' and the sample accepted (quaternion normalised in place), or the reason it is not."""
        m = sample.measurement
        p = self.params
        gyro_max = p["FS_GYRO_MAX"]
        try:  # the common case first: every range holds (a NaN fails each comparison)
            wx, wy, wz = m.rates
            px, py, pz = m.position
            vx, vy, vz = m.velocity
            qw, qx, qy, qz = m.quaternion
            n2 = qw * qw + qx * qx + qy * qy + qz * qz
            qn = math.sqrt(n2)
            in_range = (-gyro_max <= wx <= gyro_max and -gyro_max <= wy <= gyro_max and -gyro_max <= wz <= gyro_max
                        and px * px + py * py + pz * pz <= _P2 and vx * vx + vy * vy + vz * vz <= _V2
                        and abs(qn - 1.0) <= p["FS_Q_TOL"])
        except (TypeError, ValueError):
            in_range = False
        if not in_range:  # which check failed, in their order: the one validity rule first
            problem = measurement_problem(m, p["FS_Q_TOL"])  # (control.types)
            if problem:
                return self._refuse(problem)
            if not (-gyro_max <= wx <= gyro_max and -gyro_max <= wy <= gyro_max and -gyro_max <= wz <= gyro_max):
                return self._refuse("rate_range")
            if not px * px + py * py + pz * pz <= _P2:
                return self._refuse("position_range")
            return self._refuse("velocity_range")
        last = self._last
        if last is not None:  # the jump beyond what the last velocity explains, in squares
            t_last, lx, ly, lz, lvx, lvy, lvz = last
            gap_s = sample.time_usec - t_last
            gap_s = gap_s * 1e-6 if gap_s > 0 else 0.0
            allowed = p["FS_POS_JUMP"] + math.sqrt(lvx * lvx + lvy * lvy + lvz * lvz) * gap_s
            dx, dy, dz = px - lx, py - ly, pz - lz
            if dx * dx + dy * dy + dz * dz > allowed * allowed:
                return self._refuse("position_jump")
        if n2 != 1.0:
            m.quaternion = (qw / qn, qx / qn, qy / qn, qz / qn)
        m.checked = True  # the controller's own validity check (control.types) is this one's first part
        self._last = (sample.time_usec, px, py, pz, vx, vy, vz)
        return ""

    def _refuse(self, reason: str) -> str:
        self.rejected[reason] += 1
        return reason


def controller_state_finite(controller, out) -> bool:
    """Every state of the controller (its own ``state_is_finite``) and the step's output finite."""
    return (math.isfinite(sum(out.thrusts) + sum(out.rotor_commands) + sum(out.attitude_reference.xi))
            and controller.state_is_finite())


@dataclass(slots=True)
class StepFlags:
    """What the guards did in one step (counted by the flight loop)."""

    numeric_reset: bool = False   # a non-finite state: adaptive parts reset, step repeated
    hover_fallback: bool = False  # still not finite after the reset: equal hover commands
    clamped: bool = False         # a rotor command was not finite or outside [0, 1]


def guarded_step(controller, measurement, reference, dt: float, freeze: bool, params):
    """(output, rotor commands, StepFlags or None) of one controller step with the numerical
    guards of the module docstring: None when no guard acted (the common case, no allocation).
    The commands are finite and in [0, 1] whatever the controller did."""
    flags = None
    out = controller.step(measurement, reference, dt, freeze)
    if not controller_state_finite(controller, out):
        flags = StepFlags(numeric_reset=True)
        controller.reset()
        out = controller.step(measurement, reference, dt, freeze)
        if not controller_state_finite(controller, out):
            flags.hover_fallback = True
            controller.reset()
            out.rotor_commands = hover_commands(params)
    commands, clamped = safe_commands(out.rotor_commands)
    if clamped:
        flags = flags or StepFlags()
        flags.clamped = True
    return out, commands, flags


def safe_commands(commands) -> tuple[list[float], bool]:
    """(commands finite and in [0, 1], whether any had to be changed): NaN -> 0, clipped."""
    if len(commands) == 4:  # the common case, unrolled; a NaN fails every comparison
        u0, u1, u2, u3 = commands
        if 0.0 <= u0 <= 1.0 and 0.0 <= u1 <= 1.0 and 0.0 <= u2 <= 1.0 and 0.0 <= u3 <= 1.0:
            return [float(u0), float(u1), float(u2), float(u3)], False
    elif all(0.0 <= u <= 1.0 for u in commands):
        return [float(u) for u in commands], False
    out = []
    for u in commands:
        v = u if math.isfinite(u) else 0.0
        out.append(min(max(v, 0.0), 1.0))
    return out, True


def hover_commands(params, fraction: float = 1.0, n_rotors: int = 4) -> list[float]:
    """Equal rotor commands giving ``fraction`` of the nominal hover thrust (VEH_MASS g in total):
    zero torque, so the vehicle keeps the attitude it had (there is no state to correct it with)."""
    thrust = fraction * float(params["VEH_MASS"]) * GRAVITY_MPS2 / n_rotors
    return [motor_curve_from_params(params).command(thrust)] * n_rotors
