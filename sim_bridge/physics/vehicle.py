"""The true vehicle's description: mass, inertia, rotor geometry, aerodynamics (Table 1, docs/paper_corrections.md)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.geometry import FRAMES, RotorGeometry, rotor_geometry  # noqa: F401 (re-exported)


@dataclass(frozen=True)
class VehicleParams:
    """The true quadrotor (what the simulator flies; the controller has its own nominal copy)."""

    mass: float = 0.58                      # kg, Table 1
    arm_length: float = 0.25                # m, Table 1 (l)
    rotor_height: float = 0.0188            # m, Table 1 (d): rotor plane above the CoG
    inertia: tuple[float, float, float] = (0.01, 0.01, 0.02)  # kg m^2, Table 1
    yaw_moment_coeff: float = 0.6059        # m, Table 1 "K_m" (eq 4's k_m)
    rotor_drag_coeff: float = 0.036         # s/m, c of eq 11 (docs/paper_corrections.md)
    rotor_radius: float = 0.10              # m, r of eq 13 (docs/paper_corrections.md)
    thrust_max: float = 4.0                 # N per rotor (T = T_max u^2)
    motor_time_constant: float = 0.0        # s, first-order rotor lag; 0 = none (the paper)
    ground_clamp_height: float = 0.0188     # m, the paper's d clamp of eq 13 (raised to r/2)
    frame: str = "plus"

    def __post_init__(self) -> None:
        for name in ("mass", "arm_length", "thrust_max", "rotor_radius"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"vehicle {name} must be finite and > 0, got {value!r}")
        if not all(math.isfinite(i) and i > 0.0 for i in self.inertia):
            raise ValueError(f"vehicle inertia must be finite and > 0, got {self.inertia!r}")
        for name in ("rotor_height", "yaw_moment_coeff", "rotor_drag_coeff",
                     "motor_time_constant", "ground_clamp_height"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"vehicle {name} must be finite and >= 0, got {value!r}")
        # computed once (it validates the frame name); the physics reads it on every evaluation
        geometry = rotor_geometry(self.frame, self.arm_length)
        object.__setattr__(self, "geometry", geometry)
        # per-rotor columns the physics sums over on every step: x_i, y_i, yaw sign, x_i^2 + y_i^2
        object.__setattr__(self, "rotor_columns", (
            tuple(x for x, _ in geometry.positions), tuple(y for _, y in geometry.positions),
            tuple(geometry.yaw_sign), tuple(x * x + y * y for x, y in geometry.positions)))
        # docs/paper_corrections.md: eq 13 is singular at z = r/4; clamp the height at max(d, r/2): K_g <= 4/3
        object.__setattr__(self, "ground_effect_min_height",
                           max(self.ground_clamp_height, 0.5 * self.rotor_radius))
