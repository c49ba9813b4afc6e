"""Rotor order and placement: the wire convention both programs share (docs/frames.md).

This is a convention, not a model of the true plant: the controller allocates with its own nominal
arm length and yaw coefficient, the simulator places its rotors with the true ones.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

FRAMES = ("plus", "x")


@dataclass(frozen=True, slots=True)
class RotorGeometry:
    """Rotor hub positions in body FLU (m) and yaw-moment signs, in wire order.

    ``yaw_sign[i] * k_m * T_i`` is rotor i's reaction torque about body z (up): a rotor spinning
    clockwise seen from above pushes the body counter-clockwise (+z).
    """

    positions: tuple[tuple[float, float], ...]
    yaw_sign: tuple[float, ...]


def rotor_geometry(frame: str, arm_length: float) -> RotorGeometry:
    """plus: the paper's eq 4 / eq 12: rotor 1 front (+x), 2 left (+y), 3 back, 4 right; 1, 3 at +k_m.
    x: PX4 quad-X: M1 front-right CCW, M2 rear-left CCW, M3 front-left CW, M4 rear-right CW.
    """
    if frame == "plus":
        l = arm_length
        return RotorGeometry(((l, 0.0), (0.0, l), (-l, 0.0), (0.0, -l)), (1.0, -1.0, 1.0, -1.0))
    if frame == "x":
        a = arm_length / math.sqrt(2.0)
        return RotorGeometry(((a, -a), (-a, a), (a, a), (-a, -a)), (-1.0, -1.0, 1.0, 1.0))
    raise ValueError(f"frame must be one of {FRAMES}, not {frame!r}")


def allocation_matrix(geometry: RotorGeometry, yaw_moment_coeff: float) -> tuple[tuple[float, ...], ...]:
    """Eq 4 for any geometry: [T, tau_phi, tau_theta, tau_psi] = A [T_1 .. T_4]."""
    return (tuple(1.0 for _ in geometry.positions),
            tuple(y for _, y in geometry.positions),
            tuple(-x for x, _ in geometry.positions),
            tuple(s * yaw_moment_coeff for s in geometry.yaw_sign))


def rotor_command(thrust_n: float, thrust_max_n: float) -> float:
    """The motor curve (docs/mavlink.md, "Motor command"): T = T_max u^2, so u = sqrt(T / T_max),
    clipped to [0, 1] (a non-finite or negative thrust gives 0).  The normalised command is what
    HIL_ACTUATOR_CONTROLS carries."""
    if not thrust_n > 0.0:  # also NaN
        return 0.0
    if thrust_n >= thrust_max_n:
        return 1.0
    return math.sqrt(thrust_n / thrust_max_n)


def rotor_thrust(command: float, thrust_max_n: float) -> float:
    """The inverse of :func:`rotor_command`: T = T_max u^2 for u in [0, 1]."""
    return thrust_max_n * command * command
