"""The true vehicle's description: mass, inertia, rotor geometry, aerodynamics (Table 1, docs/paper_corrections.md)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.geometry import FRAMES, RotorGeometry, rotor_command, rotor_geometry  # noqa: F401 (re-exported)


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
    # per-rotor hub positions, body FLU (m), in wire order; None: from frame and arm_length
    rotor_positions: tuple | None = None
    # the motor curve: omega_slope 0 -> T = thrust_max u^2 (rotor_speed holds u); otherwise
    # Gazebo's: omega = omega_slope u + omega_offset when armed (0 disarmed), T = k omega^2
    # (rotor_speed holds omega in rad/s)
    motor_omega_slope: float = 0.0          # rad/s per unit command
    motor_omega_offset: float = 0.0         # rad/s at u = 0, armed
    motor_thrust_coeff: float = 0.0         # N / (rad/s)^2
    motor_time_constant_down: float = 0.0   # s, lag while slowing down; 0 = motor_time_constant

    def __post_init__(self) -> None:
        for name in ("mass", "arm_length", "thrust_max", "rotor_radius"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"vehicle {name} must be finite and > 0, got {value!r}")
        if not all(math.isfinite(i) and i > 0.0 for i in self.inertia):
            raise ValueError(f"vehicle inertia must be finite and > 0, got {self.inertia!r}")
        for name in ("rotor_height", "yaw_moment_coeff", "rotor_drag_coeff",
                     "motor_time_constant", "ground_clamp_height", "motor_omega_slope",
                     "motor_omega_offset", "motor_thrust_coeff", "motor_time_constant_down"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"vehicle {name} must be finite and >= 0, got {value!r}")
        # computed once (it validates the frame name); the physics reads it on every evaluation
        geometry = rotor_geometry(self.frame, self.arm_length)
        if self.rotor_positions is not None:  # the true hubs, rotor by rotor (PX4's CA_ROTORn_PX/PY)
            positions = tuple((float(x), float(y)) for x, y in self.rotor_positions)
            if len(positions) != 4 or not all(math.isfinite(c) for p in positions for c in p):
                raise ValueError(f"vehicle rotor_positions must be 4 finite (x, y) pairs, got {self.rotor_positions!r}")
            geometry = RotorGeometry(positions, geometry.yaw_sign)
        if self.motor_omega_slope > 0.0 and not self.motor_thrust_coeff > 0.0:
            raise ValueError("vehicle motor_thrust_coeff must be > 0 with a rotor-speed motor curve")
        object.__setattr__(self, "geometry", geometry)
        # per-rotor columns the physics sums over on every step: x_i, y_i, yaw sign, x_i^2 + y_i^2
        object.__setattr__(self, "rotor_columns", (
            tuple(x for x, _ in geometry.positions), tuple(y for _, y in geometry.positions),
            tuple(geometry.yaw_sign), tuple(x * x + y * y for x, y in geometry.positions)))
        # docs/paper_corrections.md: eq 13 is singular at z = r/4; clamp the height at max(d, r/2): K_g <= 4/3
        object.__setattr__(self, "ground_effect_min_height",
                           max(self.ground_clamp_height, 0.5 * self.rotor_radius))

    @property
    def rotor_speed_curve(self) -> bool:
        """True: Gazebo's motor model (rotor speed affine in the command, T = k omega^2)."""
        return self.motor_omega_slope > 0.0

    def max_rotor_thrust(self) -> float:
        """One rotor's thrust at full command (N)."""
        if self.rotor_speed_curve:
            return self.motor_thrust_coeff * (self.motor_omega_slope + self.motor_omega_offset) ** 2
        return self.thrust_max

    def rotor_speed_for_thrust(self, thrust: float) -> float:
        """The motor state (u, or omega in rad/s for the rotor-speed curve) giving ``thrust``."""
        if self.rotor_speed_curve:
            return math.sqrt(max(thrust, 0.0) / self.motor_thrust_coeff)
        return rotor_command(thrust, self.thrust_max)
