"""What goes into a controller and what comes out: the types every controller shares.

The flight loop hands each controller a :class:`Measurement` (the vehicle state, in the paper's
frames: inertial North-West-Up, body Front-Left-Up; docs/frames.md) and a :class:`Reference` (the
setpoint, sampled once per step from the mission by the loop), and gets a :class:`ControlOutput`
back.  Every controller follows :class:`Controller`; nothing outside a controller reads its private
parts, only :meth:`Controller.status`.  These are values: no behaviour, no I/O, no clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Optional, Protocol

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)
DEFAULT_Q_TOL = 1e-3  # | |q| - 1 | a controller accepts when the loop's guard (FS_Q_TOL) is not in front of it


@dataclass(slots=True)
class Measurement:
    """The vehicle state a controller acts on (NWU / FLU, SI units)."""

    position: Vec3                                  # m, NWU
    velocity: Vec3                                  # m/s, NWU
    quaternion: tuple[float, float, float, float]  # body FLU -> NWU, scalar first
    rates: Vec3                                     # rad/s, body FLU
    # set by the flight loop's guard (flightctl.guards.SampleGuard) when it accepted this sample:
    # the validity rule below held (and the quaternion was normalised), so a controller need not
    # apply it again.  A measurement built anywhere else starts unchecked; one whose fields are
    # replaced after the check is built anew (the loop never changes an accepted one)
    checked: bool = field(default=False, compare=False, repr=False)


@dataclass(slots=True)
class Reference:
    """One setpoint, NWU: position m, velocity m/s, acceleration m/s^2, jerk m/s^3, snap m/s^4;
    yaw rad (about +z up, 0 = north, counter-clockwise positive), yaw_rate rad/s,
    yaw_acceleration rad/s^2.

    A value: consumers never change one (a frozen dataclass would say so, at 2 us per build,
    once per control step)."""

    position: Vec3
    velocity: Vec3
    acceleration: Vec3
    jerk: Vec3
    snap: Vec3
    yaw: float = 0.0
    yaw_rate: float = 0.0
    yaw_acceleration: float = 0.0


def at_rest(position: Vec3, yaw: float = 0.0) -> Reference:
    """A reference holding ``position`` (m, NWU) and ``yaw`` (rad), every derivative zero."""
    return Reference(tuple(position), ZERO3, ZERO3, ZERO3, ZERO3, yaw, 0.0, 0.0)


@dataclass(slots=True)
class AttitudeReference:
    """What the inner loop tracks: xi_des = [z, phi, theta, psi] and its first two derivatives."""

    xi: tuple[float, float, float, float]
    xi_dot: tuple[float, float, float, float]
    xi_ddot: tuple[float, float, float, float]
    acceleration: Vec3        # commanded acceleration (NWU, m/s^2)
    thrust_per_mass: float    # T/m of eq 31 (m/s^2)
    tilt_clamped: bool


@dataclass(slots=True)
class ControlOutput:
    """One step's result.  ``thrusts`` N per rotor in wire order, in [0, T_max];
    ``rotor_commands`` the normalised u in [0, 1] (geometry.rotor_command); ``reference`` the
    setpoint the step was given; xi, xi_dot the measured [z, phi, theta, psi] and its rate."""

    thrusts: list
    rotor_commands: list
    reference: Reference
    attitude_reference: AttitudeReference
    xi: tuple
    xi_dot: tuple
    saturated: bool


@dataclass(slots=True)
class LearningLoopStatus:
    """One composite-learning NN + DO instance after its last step (eq 17-29), per channel."""

    observer_error: tuple           # e_D = xi_hat - xi (eq 20)
    filtered_error: tuple           # s (eq 17)
    filtered_observer_error: tuple  # s_D (eq 21)
    nn_estimate: tuple              # Delta_hat (eq 23)
    disturbance_estimate: tuple     # D_hat (eq 29)
    weight_norm: float              # |W| (Frobenius)
    saturated: bool
    frozen: bool


@dataclass(slots=True)
class ControllerStatus:
    """A controller's internals, as loggers, the ground station and the figures read them.

    ``inner``: the NN + DO on xi = [z, phi, theta, psi] (None for a controller without one);
    ``translational``: the NN + DO on x, y when it flies (TRN_EN = 1), else None;
    ``translational_updates``: steps the translational loop has taken since the controller was
    built (it runs on a divider of the control rate); ``rejected_measurements``: samples the
    controller's own validity check refused (held the last command)."""

    kind: str
    inner: Optional[LearningLoopStatus] = None
    translational: Optional[LearningLoopStatus] = None
    translational_updates: int = 0
    rejected_measurements: int = 0


def measurement_problem(m, q_tol: float = DEFAULT_Q_TOL) -> str:
    """The one validity rule of a measurement: '' when it has three, three, four and three
    numbers, all finite, and a quaternion whose norm is 1 within ``q_tol``; else the reason,
    ``"non_finite"`` or ``"quaternion"`` (the guard's reason names, flightctl.guards).

    A NaN or an inf anywhere makes the sum non-finite (so does a sum beyond 1e308, which no real
    sample has)."""
    try:
        px, py, pz = m.position
        vx, vy, vz = m.velocity
        q0, q1, q2, q3 = m.quaternion
        wx, wy, wz = m.rates
        total = px + py + pz + vx + vy + vz + q0 + q1 + q2 + q3 + wx + wy + wz
    except (TypeError, ValueError):
        return "non_finite"
    if not math.isfinite(total):
        return "non_finite"
    if abs(math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3) - 1.0) > q_tol:
        return "quaternion"
    return ""


def measurement_is_valid(m, q_tol: float = DEFAULT_Q_TOL) -> bool:
    """:func:`measurement_problem` says nothing against ``m``."""
    return not measurement_problem(m, q_tol)


class Controller(Protocol):
    """The contract of every controller (the NN + DO of flightctl.control.quad, the PX4-style
    cascade of flightctl.control.px4_pid).  Pure: the measurement and the setpoint are handed in.

    - ``step(measurement, reference, dt, freeze)``: one control step of ``dt`` seconds; ``freeze``
      holds every adaptive and integrating state (the loop sets it on the ground).
    - ``reset()``: forget everything learned and integrated (disarm, landing, mode change).
    - ``apply_params(params)``: the one point where parameter values become gains; raises
      ValueError for a change the controller cannot take while it exists (network size, rate).
    - ``status()``: a :class:`ControllerStatus` snapshot.
    - ``state_is_finite()``: every internal state a finite number.
    """

    def step(self, measurement: Measurement, reference: Reference, dt: float,
             freeze: bool = False) -> ControlOutput: ...

    def reset(self) -> None: ...

    def apply_params(self, params: Mapping) -> None: ...

    def status(self) -> ControllerStatus: ...

    def state_is_finite(self) -> bool: ...
