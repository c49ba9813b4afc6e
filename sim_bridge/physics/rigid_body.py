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
from flightctl.rotations import quat_to_matrix

from .aero import aerodynamic_disturbance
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
    """d(state)/dt for held rotor thrusts (N), wind (NWU m/s) and process noise (6 accelerations)."""
    px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = state
    q = (qw, qx, qy, qz)
    rot = quat_to_matrix(q)
    total, tau_x, tau_y, tau_z = rotor_wrench(vehicle, thrusts)
    if aero_on:
        (fdx, fdy, fdz), (tdx, tdy, tdz) = aerodynamic_disturbance(
            vehicle, rot, (vx, vy, vz), (wx, wy, wz), wind_world, thrusts, pz)
    else:
        fdx = fdy = fdz = tdx = tdy = tdz = 0.0
    fbx, fby, fbz = fdx, fdy, total + fdz  # body force: thrust along body z plus f_D
    inv_m = 1.0 / vehicle.mass
    ax = (rot[0][0] * fbx + rot[0][1] * fby + rot[0][2] * fbz) * inv_m + accel_noise[0]
    ay = (rot[1][0] * fbx + rot[1][1] * fby + rot[1][2] * fbz) * inv_m + accel_noise[1]
    az = (rot[2][0] * fbx + rot[2][1] * fby + rot[2][2] * fbz) * inv_m - GRAVITY_MPS2 + accel_noise[2]
    ixx, iyy, izz = vehicle.inertia
    # I w_dot = tau + tau_D - w x (I w), diagonal I
    dwx = (tau_x + tdx - (wy * izz * wz - wz * iyy * wy)) / ixx + accel_noise[3]
    dwy = (tau_y + tdy - (wz * ixx * wx - wx * izz * wz)) / iyy + accel_noise[4]
    dwz = (tau_z + tdz - (wx * iyy * wy - wy * ixx * wx)) / izz + accel_noise[5]
    # q_dot = 1/2 q (x) (0, w)
    dqw = 0.5 * (-qx * wx - qy * wy - qz * wz)
    dqx = 0.5 * (qw * wx + qy * wz - qz * wy)
    dqy = 0.5 * (qw * wy - qx * wz + qz * wx)
    dqz = 0.5 * (qw * wz + qx * wy - qy * wx)
    return [vx, vy, vz, ax, ay, az, dqw, dqx, dqy, dqz, dwx, dwy, dwz]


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
