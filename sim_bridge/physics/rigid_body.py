"""Full rigid-body quadrotor, fixed-step RK4 with the rotor thrusts held over the step.

State vector (13 floats, paper frames): position NWU (m), velocity NWU (m/s), quaternion
body FLU -> NWU (w, x, y, z), body rates FLU (rad/s).

    m p_ddot = R (T e3 + f_D) - m g e3 (+ process noise)        (eq 1 with the full R)
    I w_dot  = tau + tau_D - w x I w   (+ process noise)         (eq 2 corrected: docs/paper_corrections.md)
    q_dot    = 1/2 q (x) (0, w)

Speed (issue 5): the thrusts are held over an RK4 step, so every sum over the rotors that does
not depend on the state is formed once per step (:class:`RotorSums`), and each of the four
derivative evaluations is straight-line arithmetic on floats.  :func:`aero.aerodynamic_disturbance`
keeps the readable per-rotor form of eq 5-15; a test holds the two equal.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.constants import GRAVITY_MPS2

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


@dataclass(slots=True)  # not frozen: a frozen dataclass costs 2 us to build, this is per step
class RotorSums:
    """Sums over the rotors of the held thrusts T_i at hub positions (x_i, y_i), formed once per
    step.  With them the per-rotor terms of eq 6, 11 and 12 sum in closed form: for
    H_i = c T_i (V_r,h + w_z (y_i, -x_i)),

        f_D,xy = c sum(T_i) V_r,h + w_z (c sum(y_i T_i), -c sum(x_i T_i))
        sum(x_i H_y,i - y_i H_x,i) = c sum(x_i T_i) V_ry - c sum(y_i T_i) V_rx
                                     - w_z c sum((x_i^2 + y_i^2) T_i)
    """

    total: float       # sum T_i                                  (eq 4, N)
    roll: float        # sum y_i T_i                              (eq 4, N m)
    pitch: float       # sum x_i T_i
    yaw: float         # k_m sum sign_i T_i                       (eq 4)
    drag: float        # c sum T_i                                (eq 11, N s/m)
    drag_x: float      # c sum x_i T_i
    drag_y: float      # c sum y_i T_i
    drag_r2: float     # c sum (x_i^2 + y_i^2) T_i

    @classmethod
    def of(cls, vehicle: VehicleParams, thrusts) -> "RotorSums":
        (x0, x1, x2, x3), (y0, y1, y2, y3), (s0, s1, s2, s3), (r0, r1, r2, r3) = vehicle.rotor_columns
        t0, t1, t2, t3 = thrusts
        total = t0 + t1 + t2 + t3
        roll = y0 * t0 + y1 * t1 + y2 * t2 + y3 * t3
        pitch = x0 * t0 + x1 * t1 + x2 * t2 + x3 * t3
        c = vehicle.rotor_drag_coeff
        return cls(total, roll, pitch, vehicle.yaw_moment_coeff * (s0 * t0 + s1 * t1 + s2 * t2 + s3 * t3),
                   c * total, c * pitch, c * roll, c * (r0 * t0 + r1 * t1 + r2 * t2 + r3 * t3))


def state_derivative(state, thrusts, wind_world, vehicle: VehicleParams,
                     accel_noise=ZERO6, aero_on: bool = True) -> list[float]:
    """d(state)/dt for held rotor thrusts (N), wind (NWU m/s) and process noise (6 accelerations).

    The aerodynamic terms are those of :func:`aero.aerodynamic_disturbance` (the readable form,
    tested against this one), fused with the rotor wrench for speed.
    """
    return _derivative(state, RotorSums.of(vehicle, thrusts), wind_world, vehicle, accel_noise,
                       aero_on)


def _derivative(state, sums: RotorSums, wind_world, vehicle: VehicleParams, accel_noise,
                aero_on: bool, slope=None, h: float = 0.0) -> list[float]:
    """d(state)/dt at ``state + h * slope`` (an RK4 stage; ``slope`` None: at ``state``)."""
    if slope is None:
        px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = state
    else:  # the stage's state, formed here as s + h k (the same arithmetic as a list of them)
        _, _, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11, s12 = state
        _, _, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11, k12 = slope
        pz, vx, vy, vz = s2 + h * k2, s3 + h * k3, s4 + h * k4, s5 + h * k5  # x, y do not enter
        qw, qx, qy, qz = s6 + h * k6, s7 + h * k7, s8 + h * k8, s9 + h * k9
        wx, wy, wz = s10 + h * k10, s11 + h * k11, s12 + h * k12
    # R = quat_to_matrix(q), inline
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    sx, sy, sz = qw * qx, qw * qy, qw * qz
    r00, r01, r02 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - sz), 2.0 * (xz + sy)
    r10, r11, r12 = 2.0 * (xy + sz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - sx)
    r20, r21, r22 = 2.0 * (xz - sy), 2.0 * (yz + sx), 1.0 - 2.0 * (xx + yy)
    total = sums.total
    if aero_on:
        # eq 5: V_r = R^T (W - V), its horizontal body part
        dx, dy, dz = wind_world[0] - vx, wind_world[1] - vy, wind_world[2] - vz
        relx = r00 * dx + r10 * dy + r20 * dz
        rely = r01 * dx + r11 * dy + r21 * dz
        # eq 13 with docs/paper_corrections.md's clamp: K_g - 1, the ground effect's fraction of each thrust
        z_min = vehicle.ground_effect_min_height
        z = pz if pz > z_min else z_min
        ratio = vehicle.rotor_radius / (4.0 * z)
        k_g = 1.0 / (1.0 - ratio * ratio)
        fdx = sums.drag * relx + wz * sums.drag_y              # eq 6, 11 summed
        fdy = sums.drag * rely - wz * sums.drag_x
        fdz = (k_g - 1.0) * total
        d = vehicle.rotor_height
        tau_x = k_g * sums.roll - d * fdy                      # eq 4 + eq 12 + ground effect
        tau_y = -k_g * sums.pitch + d * fdx
        tau_z = sums.yaw + sums.drag_x * rely - sums.drag_y * relx - wz * sums.drag_r2
    else:
        fdx = fdy = fdz = 0.0
        tau_x, tau_y, tau_z = sums.roll, -sums.pitch, sums.yaw
    fbz = total + fdz  # body force: thrust along body z plus f_D
    inv_m = 1.0 / vehicle.mass
    ax = (r00 * fdx + r01 * fdy + r02 * fbz) * inv_m + accel_noise[0]
    ay = (r10 * fdx + r11 * fdy + r12 * fbz) * inv_m + accel_noise[1]
    az = (r20 * fdx + r21 * fdy + r22 * fbz) * inv_m - GRAVITY_MPS2 + accel_noise[2]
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
    f = _derivative
    sums = RotorSums.of(vehicle, thrusts)
    k1 = f(state, sums, wind_world, vehicle, accel_noise, aero_on)
    h = 0.5 * dt
    k2 = f(state, sums, wind_world, vehicle, accel_noise, aero_on, k1, h)
    k3 = f(state, sums, wind_world, vehicle, accel_noise, aero_on, k2, h)
    k4 = f(state, sums, wind_world, vehicle, accel_noise, aero_on, k3, dt)
    c = dt / 6.0
    # s + c (k1 + 2 (k2 + k3) + k4) per element, written out (a comprehension costs twice the bytecode)
    s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11, s12 = state
    a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12 = k1
    b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12 = k2
    c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12 = k3
    d0, d1, d2, d3, d4, d5, d6, d7, d8, d9, d10, d11, d12 = k4
    qw = s6 + c * (a6 + 2.0 * (b6 + c6) + d6)
    qx = s7 + c * (a7 + 2.0 * (b7 + c7) + d7)
    qy = s8 + c * (a8 + 2.0 * (b8 + c8) + d8)
    qz = s9 + c * (a9 + 2.0 * (b9 + c9) + d9)
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    return [s0 + c * (a0 + 2.0 * (b0 + c0) + d0), s1 + c * (a1 + 2.0 * (b1 + c1) + d1),
            s2 + c * (a2 + 2.0 * (b2 + c2) + d2), s3 + c * (a3 + 2.0 * (b3 + c3) + d3),
            s4 + c * (a4 + 2.0 * (b4 + c4) + d4), s5 + c * (a5 + 2.0 * (b5 + c5) + d5),
            qw / n, qx / n, qy / n, qz / n,
            s10 + c * (a10 + 2.0 * (b10 + c10) + d10), s11 + c * (a11 + 2.0 * (b11 + c11) + d11),
            s12 + c * (a12 + 2.0 * (b12 + c12) + d12)]
