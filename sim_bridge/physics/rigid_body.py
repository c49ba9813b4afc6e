"""Full rigid-body quadrotor, fixed-step RK4 with the rotor thrusts held over the step.

State vector (13 floats, paper frames): position NWU (m), velocity NWU (m/s), quaternion
body FLU -> NWU (w, x, y, z), body rates FLU (rad/s).

    m p_ddot = R (T e3 + f_D) - m g e3 (+ process noise)        (eq 1 with the full R)
    I w_dot  = tau + tau_D - w x I w   (+ process noise)         (eq 2 corrected: DESIGN.md 3)
    q_dot    = 1/2 q (x) (0, w)
"""
from __future__ import annotations

import math

from flightctl.constants import GRAVITY_MPS2

from .aero import ground_effect_ratio
from .vehicle import VehicleParams

STATE_SIZE = 13
ZERO6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def rotor_wrench(vehicle: VehicleParams, thrusts) -> tuple[float, float, float, float]:
    """Total thrust and body torques (T, tau_phi, tau_theta, tau_psi) of eq 4 for any geometry."""
    k_m = vehicle.yaw_moment_coeff
    geometry = vehicle.geometry
    total = tau_x = tau_y = tau_z = 0.0
    for (xi, yi), sign, ti in zip(geometry.positions, geometry.yaw_sign, thrusts):
        total += ti
        tau_x += yi * ti
        tau_y -= xi * ti
        tau_z += sign * k_m * ti
    return total, tau_x, tau_y, tau_z


def state_derivative(state, thrusts, wind_world, vehicle: VehicleParams,
                     accel_noise=ZERO6, aero_on: bool = True) -> list[float]:
    """d(state)/dt for held rotor thrusts (N), wind (NWU m/s) and process noise (6 accelerations).

    The aerodynamic terms are those of :func:`aero.aerodynamic_disturbance` (the readable form,
    tested against this one), fused with the rotor wrench into one pass for speed.
    """
    px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = state
    # R = quat_to_matrix(q), inline
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    sx, sy, sz = qw * qx, qw * qy, qw * qz
    r00, r01, r02 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - sz), 2.0 * (xz + sy)
    r10, r11, r12 = 2.0 * (xy + sz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - sx)
    r20, r21, r22 = 2.0 * (xz - sy), 2.0 * (yz + sx), 1.0 - 2.0 * (xx + yy)
    positions = vehicle.geometry.positions
    k_m = vehicle.yaw_moment_coeff
    total = tau_x = tau_y = tau_z = 0.0
    fdx = fdy = fdz = 0.0
    if aero_on:
        # eq 5: V_r = R^T (W - V)
        dx, dy, dz = wind_world[0] - vx, wind_world[1] - vy, wind_world[2] - vz
        relx = r00 * dx + r10 * dy + r20 * dz
        rely = r01 * dx + r11 * dy + r21 * dz
        c = vehicle.rotor_drag_coeff
        d = vehicle.rotor_height
        k_g1 = ground_effect_ratio(pz, vehicle.rotor_radius, vehicle.ground_effect_min_height) - 1.0
        for (xi, yi), sign, ti in zip(positions, vehicle.geometry.yaw_sign, thrusts):
            hx = c * ti * (relx + wz * yi)      # eq 6, 11
            hy = c * ti * (rely - wz * xi)
            fdx += hx
            fdy += hy
            total += ti
            tau_x += yi * ti * (1.0 + k_g1) - d * hy            # eq 4 + eq 12 + ground effect
            tau_y += -xi * ti * (1.0 + k_g1) + d * hx
            tau_z += sign * k_m * ti + xi * hy - yi * hx
        fdz = k_g1 * total
    else:
        for (xi, yi), sign, ti in zip(positions, vehicle.geometry.yaw_sign, thrusts):
            total += ti
            tau_x += yi * ti
            tau_y -= xi * ti
            tau_z += sign * k_m * ti
    fbx, fby, fbz = fdx, fdy, total + fdz  # body force: thrust along body z plus f_D
    inv_m = 1.0 / vehicle.mass
    ax = (r00 * fbx + r01 * fby + r02 * fbz) * inv_m + accel_noise[0]
    ay = (r10 * fbx + r11 * fby + r12 * fbz) * inv_m + accel_noise[1]
    az = (r20 * fbx + r21 * fby + r22 * fbz) * inv_m - GRAVITY_MPS2 + accel_noise[2]
    ixx, iyy, izz = vehicle.inertia
    # I w_dot = tau + tau_D - w x (I w), diagonal I
    dwx = (tau_x - (izz - iyy) * wy * wz) / ixx + accel_noise[3]
    dwy = (tau_y - (ixx - izz) * wz * wx) / iyy + accel_noise[4]
    dwz = (tau_z - (iyy - ixx) * wx * wy) / izz + accel_noise[5]
    # q_dot = 1/2 q (x) (0, w)
    return [vx, vy, vz, ax, ay, az,
            0.5 * (-qx * wx - qy * wy - qz * wz), 0.5 * (qw * wx + qy * wz - qz * wy),
            0.5 * (qw * wy - qx * wz + qz * wx), 0.5 * (qw * wz + qx * wy - qy * wx),
            dwx, dwy, dwz]


def rk4_step(state, thrusts, wind_world, vehicle: VehicleParams, dt: float,
             accel_noise=ZERO6, aero_on: bool = True) -> list[float]:
    """One classical RK4 step with inputs held over the step; the quaternion is renormalised."""
    f = state_derivative
    k1 = f(state, thrusts, wind_world, vehicle, accel_noise, aero_on)
    h = 0.5 * dt
    s2 = [s + h * k for s, k in zip(state, k1)]
    k2 = f(s2, thrusts, wind_world, vehicle, accel_noise, aero_on)
    s3 = [s + h * k for s, k in zip(state, k2)]
    k3 = f(s3, thrusts, wind_world, vehicle, accel_noise, aero_on)
    s4 = [s + dt * k for s, k in zip(state, k3)]
    k4 = f(s4, thrusts, wind_world, vehicle, accel_noise, aero_on)
    c = dt / 6.0
    new = [s + c * (a + 2.0 * b + 2.0 * cc + d) for s, a, b, cc, d in zip(state, k1, k2, k3, k4)]
    qw, qx, qy, qz = new[6:10]
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    new[6], new[7], new[8], new[9] = qw / n, qx / n, qy / n, qz / n
    return new
