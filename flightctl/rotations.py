"""Rotation arithmetic on plain floats: quaternions (scalar first), ZYX Euler angles, matrices.

Pure math with no frame convention of its own: a quaternion here is ``q_body_to_world`` for
whatever pair of right-handed frames the caller uses (the paper's NWU/FLU inside the physics and
the controller).  Conversions *between* conventions (NED/FRD on the wire) live in
:mod:`flightctl.frames` and nowhere else.

Plain ``math`` on tuples is used instead of numpy because every call is on 3- and 4-vectors in
the 1 kHz loop, where numpy's per-call overhead dominates.
"""
from __future__ import annotations

import math

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


def quat_normalize(q: Quat) -> Quat:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0:
        raise ValueError("zero or non-finite quaternion")
    if w < 0.0:  # one canonical hemisphere
        n = -n
    return (w / n, x / n, y / n, z / n)


def quat_multiply(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_conjugate(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def quat_to_matrix(q: Quat) -> Mat3:
    """Rotation matrix R (body -> world) of a unit quaternion: v_world = R v_body (eq 3's R)."""
    w, x, y, z = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return ((1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)),
            (2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)),
            (2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)))


def rotate(q: Quat, v: Vec3) -> Vec3:
    """R v for R = quat_to_matrix(q): body -> world.  The same arithmetic in the same order as
    ``mat_vec(quat_to_matrix(q), v)``, so the same bits, without building the matrix."""
    w, x, y, z = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    a, b, c = v
    return ((1.0 - 2.0 * (yy + zz)) * a + 2.0 * (xy - wz) * b + 2.0 * (xz + wy) * c,
            2.0 * (xy + wz) * a + (1.0 - 2.0 * (xx + zz)) * b + 2.0 * (yz - wx) * c,
            2.0 * (xz - wy) * a + 2.0 * (yz + wx) * b + (1.0 - 2.0 * (xx + yy)) * c)


def rotate_inverse(q: Quat, v: Vec3) -> Vec3:
    """R^T v: world -> body; the bits of ``mat_t_vec(quat_to_matrix(q), v)``."""
    w, x, y, z = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    a, b, c = v
    return ((1.0 - 2.0 * (yy + zz)) * a + 2.0 * (xy + wz) * b + 2.0 * (xz - wy) * c,
            2.0 * (xy - wz) * a + (1.0 - 2.0 * (xx + zz)) * b + 2.0 * (yz + wx) * c,
            2.0 * (xz + wy) * a + 2.0 * (yz - wx) * b + (1.0 - 2.0 * (xx + yy)) * c)


def euler_to_quat(phi: float, theta: float, psi: float) -> Quat:
    """ZYX Euler angles (roll phi, pitch theta, yaw psi) to the quaternion of R = Rz Ry Rx (eq 3)."""
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def quat_to_euler(q: Quat) -> Vec3:
    """Unit quaternion to ZYX Euler angles (phi, theta, psi); theta clamped at +-pi/2."""
    w, x, y, z = q
    phi = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    theta = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    psi = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (phi, theta, psi)


def body_rates_to_euler_rates(phi: float, theta: float, rates: Vec3) -> Vec3:
    """Body rates (p, q, r) to ZYX Euler-angle rates (phi_dot, theta_dot, psi_dot)."""
    p, q, r = rates
    sphi, cphi = math.sin(phi), math.cos(phi)
    ctheta = math.cos(theta)
    ttheta = math.sin(theta) / ctheta
    return (p + (q * sphi + r * cphi) * ttheta,
            q * cphi - r * sphi,
            (q * sphi + r * cphi) / ctheta)


def euler_rates_to_body_rates(phi: float, theta: float, euler_rates: Vec3) -> Vec3:
    """ZYX Euler-angle rates (phi_dot, theta_dot, psi_dot) to body rates (p, q, r)."""
    dphi, dtheta, dpsi = euler_rates
    sphi, cphi = math.sin(phi), math.cos(phi)
    stheta, ctheta = math.sin(theta), math.cos(theta)
    return (dphi - dpsi * stheta,
            dtheta * cphi + dpsi * sphi * ctheta,
            -dtheta * sphi + dpsi * cphi * ctheta)


def mat_vec(m: Mat3, v: Vec3) -> Vec3:
    return (m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
            m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
            m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2])


def mat_t_vec(m: Mat3, v: Vec3) -> Vec3:
    """R^T v: world -> body for a body -> world matrix."""
    return (m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
            m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
            m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2])


def cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
