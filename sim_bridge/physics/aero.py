"""The paper's aerodynamic disturbance model, eq 5-15, with the corrections of docs/paper_corrections.md.

All vectors in the paper's frames: inertial NWU, body FLU.  Plain floats for speed (called four
times per RK4 step).
"""
from __future__ import annotations

from flightctl.rotations import Mat3, Vec3, mat_t_vec

from .vehicle import VehicleParams


def ground_effect_ratio(height: float, rotor_radius: float, min_height: float) -> float:
    """K_g = T_IGE / T_OGE of eq 13 (Cheeseman-Bennett), height clamped at ``min_height``.

    docs/paper_corrections.md: the printed clamp z >= d is below the singularity z = r/4 for any real rotor;
    we clamp at max(d, r/2), so 1 <= K_g <= 4/3, and K_g -> 1 far from the ground.
    """
    z = height if height > min_height else min_height
    ratio = rotor_radius / (4.0 * z)
    return 1.0 / (1.0 - ratio * ratio)


def aerodynamic_disturbance(vehicle: VehicleParams, rotation: Mat3, velocity_world: Vec3,
                            rates_body: Vec3, wind_world: Vec3, thrusts: tuple[float, ...],
                            height: float) -> tuple[Vec3, Vec3]:
    """Lumped disturbance force f_D and torque tau_D, both in body FLU (eq 14-15 via eq 5-12).

    - eq 5: relative wind in the body frame V_r = R^T (W - V_I);
    - eq 6: per-rotor relative velocity V_i = V_r - Omega x r_i (r_i the hub position);
    - eq 9, 11: H_i = c T_i V_h,i (rotor drag, horizontal in the body frame);
    - eq 12: tau_D,i = [x_i, y_i, d] x H_i;
    - eq 13-14 with the fix of docs/paper_corrections.md: ground effect adds (K_g - 1) T_i along body z at each rotor
      (not a second full thrust), so it adds (K_g - 1) T to f_D and the matching roll/pitch moment.
    The stray ``1`` in eq 15's second row is not reproduced (docs/paper_corrections.md).
    """
    rel = mat_t_vec(rotation, (wind_world[0] - velocity_world[0],
                               wind_world[1] - velocity_world[1],
                               wind_world[2] - velocity_world[2]))  # eq 5
    wx, wy, wz = rates_body
    c = vehicle.rotor_drag_coeff
    d = vehicle.rotor_height
    k_g1 = ground_effect_ratio(height, vehicle.rotor_radius, vehicle.ground_effect_min_height) - 1.0
    fx = fy = 0.0
    tx = ty = tz = 0.0
    thrust_total = 0.0
    for (xi, yi), ti in zip(vehicle.geometry.positions, thrusts):
        # eq 6: V_i = V_r - Omega x r_i with r_i = (x_i, y_i, 0)
        vix = rel[0] + wz * yi
        viy = rel[1] - wz * xi
        hx = c * ti * vix  # eq 11
        hy = c * ti * viy
        fx += hx
        fy += hy
        # eq 12: (x_i, y_i, d) x (hx, hy, 0), plus the ground-effect thrust increment's moment
        tx += -d * hy + k_g1 * ti * yi
        ty += d * hx - k_g1 * ti * xi
        tz += xi * hy - yi * hx
        thrust_total += ti
    return (fx, fy, k_g1 * thrust_total), (tx, ty, tz)
