"""Rotor order and placement: the wire convention both programs share (DESIGN.md section 2).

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
