"""The error-state extended Kalman filter at the delayed horizon: nominal state, error covariance,
prediction and the fusion primitives.  No sensors, no timing: :mod:`.estimator` decides what is
fused when.

State, in the filter's own frames (the sensors' NED / FRD, as EKF2; the conversion to the
controller's NWU / FLU happens once, in the output, through :mod:`flightctl.frames`):

==============  ====  ====================================================================
nominal         dims  error state (index)
==============  ====  ====================================================================
q  FRD -> NED   4     delta_theta (0-2): rotation error about the NED axes, q_true = exp(dtheta) q
v  NED m/s      3     delta_v (3-5)
p  NED m        3     delta_p (6-8)
b_g rad/s FRD   3     delta_b_g (9-11)
b_a m/s^2 FRD   3     delta_b_a (12-14)
h_b m           1     delta_h_b (15): offset of the height sensor that is not the reference
==============  ====  ====================================================================

The attitude error is the earth-frame (left) one of PX4's derivation (EKF/python/ekf_derivation/
derivation.py: ``Rot3(dtheta / 2, 1) * q``), so its dynamics do not depend on the body rate:

    dtheta' = -R db_g,    dv' = -[R f]x dtheta - R db_a,    dp' = dv.

Discretised per filter step (EKF2_PREDICT_US, about 12 ms at 250 Hz) with F = I + the blocks above
times dt and PX4's process noise convention (EKF2_GYR_NOISE^2 dt^2 on the delta angle,
EKF2_ACC_NOISE^2 dt^2 on the delta velocity, (dt EKF2_GYR_B_NOISE)^2 and (dt EKF2_ACC_B_NOISE)^2 on
the biases per step), so PX4's tunings mean the same here.

Cost (CPython, numpy 16 x 16 on this 2-core VM, where one small numpy call costs 1.5-3 us): the
nominal state is plain floats; the covariance prediction is two ``np.dot`` and one diagonal add
(F is preallocated and only its 21 changing entries are written); a fusion is one block update of
1-3 rows (the 2 x 2 or 3 x 3 innovation covariance inverted in plain Python).
"""
from __future__ import annotations

import math

import numpy as np
from numpy.lib.stride_tricks import as_strided

from flightctl.constants import GRAVITY_MPS2
from flightctl.rotations import quat_conjugate, quat_multiply, quat_to_matrix

N_STATES = 16
TH, VEL, POS, BG, BA, HB = 0, 3, 6, 9, 12, 15
STATE_NAMES = ("th_n", "th_e", "th_d", "vn", "ve", "vd", "pn", "pe", "pd",
               "bgx", "bgy", "bgz", "bax", "bay", "baz", "hb")
SYMMETRISE_EVERY = 8  # covariance predictions between explicit symmetrisations


def quat_exp(rx: float, ry: float, rz: float):
    """Unit quaternion of the rotation vector (rx, ry, rz) rad."""
    a2 = rx * rx + ry * ry + rz * rz
    if a2 < 1e-12:  # second order: exact to double precision below 1e-6 rad
        return (1.0 - a2 * 0.125, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    a = math.sqrt(a2)
    s = math.sin(0.5 * a) / a
    return (math.cos(0.5 * a), s * rx, s * ry, s * rz)


def quat_unit(q):
    w, x, y, z = q
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w * n, x * n, y * n, z * n)


def rotation_error(q_from, q_to):
    """The earth-frame rotation vector e with q_to = exp(e) q_from (small-angle sign handled)."""
    w, x, y, z = quat_multiply(q_to, quat_conjugate(q_from))
    s = 2.0 if w >= 0.0 else -2.0
    return (s * x, s * y, s * z)


class ErrorStateEkf:
    """Nominal state (plain floats) and error covariance ``P`` (numpy 16 x 16) at ``time_us``."""

    def __init__(self) -> None:
        self.P = np.zeros((N_STATES, N_STATES))
        self._F = np.eye(N_STATES)
        # one view on the two -R dt blocks (rows 0-2 x cols 9-11 and rows 3-5 x cols 12-14), so
        # both are written by one assignment
        step = self._F.strides[1]
        self._F_rdt = as_strided(self._F[0:, 9:], shape=(2, 3, 3),
                                 strides=(3 * self._F.strides[0] + 3 * step, self._F.strides[0], step))
        self._Qd = np.zeros(N_STATES)
        self._q_key = None
        self._predictions = 0
        self.reset_state()

    # ---- state -----------------------------------------------------------------------------
    def reset_state(self) -> None:
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.R = quat_to_matrix(self.q)
        self.v = [0.0, 0.0, 0.0]
        self.p = [0.0, 0.0, 0.0]
        self.bg = [0.0, 0.0, 0.0]
        self.ba = [0.0, 0.0, 0.0]
        self.hb = 0.0
        self.time_us = 0
        self.P[:] = 0.0

    def set_attitude(self, q) -> None:
        self.q = quat_unit(q)
        self.R = quat_to_matrix(self.q)

    def set_variances(self, start: int, variances) -> None:
        """Uncorrelate states start .. start + len - 1 and give them these variances."""
        n = len(variances)
        self.P[start:start + n, :] = 0.0
        self.P[:, start:start + n] = 0.0
        for i, var in enumerate(variances):
            self.P[start + i, start + i] = var

    # ---- prediction ------------------------------------------------------------------------
    def predict(self, dang, dvel, dt: float, q_att: float, q_vel: float, q_bg: float, q_ba: float,
                q_hb: float, bias_lim_g: float, bias_lim_a: float) -> None:
        """Advance by one accumulated IMU interval: ``dang`` (rad) and ``dvel`` (m/s) in body FRD,
        ``dvel`` expressed in the body frame at the start of the interval, ``dt`` s.  ``q_*``: the
        process noise variances of this step."""
        bg, ba = self.bg, self.ba
        rx, ry, rz = dang[0] - bg[0] * dt, dang[1] - bg[1] * dt, dang[2] - bg[2] * dt
        ux, uy, uz = dvel[0] - ba[0] * dt, dvel[1] - ba[1] * dt, dvel[2] - ba[2] * dt
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self.R
        dvn = r00 * ux + r01 * uy + r02 * uz
        dve = r10 * ux + r11 * uy + r12 * uz
        dvd = r20 * ux + r21 * uy + r22 * uz
        v = self.v
        v0, v1, v2 = v
        n0, n1, n2 = v0 + dvn, v1 + dve, v2 + dvd + GRAVITY_MPS2 * dt
        half = 0.5 * dt
        p = self.p
        p[0] += (v0 + n0) * half
        p[1] += (v1 + n1) * half
        p[2] += (v2 + n2) * half
        v[0], v[1], v[2] = n0, n1, n2
        a2 = rx * rx + ry * ry + rz * rz
        if a2 < 0.01:  # fourth-order small-angle quaternion (|delta angle| < 0.1 rad per step)
            k = 0.5 - a2 * (1.0 / 48.0)
            e = (1.0 - a2 * (0.125 - a2 * (1.0 / 384.0)), k * rx, k * ry, k * rz)
        else:
            e = quat_exp(rx, ry, rz)
        self.q = quat_unit(quat_multiply(self.q, e))
        self.R = quat_to_matrix(self.q)

        # covariance: F = I + dt * (blocks), P = F P F^T + Q
        F = self._F
        mdt = -dt
        self._F_rdt[...] = ((r00 * mdt, r01 * mdt, r02 * mdt), (r10 * mdt, r11 * mdt, r12 * mdt),
                            (r20 * mdt, r21 * mdt, r22 * mdt))
        # -[dv_n]x
        F[3, 1] = dvd
        F[3, 2] = -dve
        F[4, 0] = -dvd
        F[4, 2] = dvn
        F[5, 0] = dve
        F[5, 1] = -dvn
        F[6, 3] = F[7, 4] = F[8, 5] = dt
        Qd = self._Qd
        key = (q_att, q_vel, q_bg, q_ba, q_hb)
        if key != self._q_key:  # the noise changes only with dt or a parameter
            self._q_key = key
            Qd[0:3] = q_att
            Qd[3:6] = q_vel
            Qd[9:12] = q_bg
            Qd[12:15] = q_ba
            Qd[15] = q_hb
        P = np.dot(np.dot(F, self.P), F.T)
        P.flat[::N_STATES + 1] += Qd
        self._predictions += 1
        if self._predictions % SYMMETRISE_EVERY == 0:
            P += P.T
            P *= 0.5
        self.P = P

    # ---- fusion ----------------------------------------------------------------------------
    def innovation_variances(self, start: int, n: int, variances) -> list:
        """Diagonal of H P H^T + R for a direct observation of states start .. start + n - 1."""
        d = self.P.diagonal()
        return [float(d[start + i]) + variances[i] for i in range(n)]

    def fuse_direct(self, start: int, n: int, innovations, variances) -> bool:
        """Fuse a direct observation of the n consecutive states from ``start`` (n = 1, 2, 3), with
        ``innovations`` = measurement - prediction and their noise ``variances``.  Returns False
        (nothing changed) when the innovation covariance is not positive definite."""
        P = self.P
        if n == 1:  # the common case (heading, baro, a bias): four numpy calls
            c = P[start]  # row = column (P symmetric); the outer product is formed before P changes
            s = float(c[start]) + variances[0]
            if not (s > 0.0 and s < math.inf):
                return False
            k = c * (1.0 / s)
            P -= np.multiply.outer(k, c)
            self._inject_scaled(k.tolist(), innovations[0])
            return True
        C = P[:, start:start + n]
        S = P[start:start + n, start:start + n].tolist()
        for i in range(n):
            S[i][i] += variances[i]
        Sinv = _inverse(S)
        if Sinv is None:
            return False
        K = np.dot(C, Sinv)
        dx = np.dot(K, innovations)
        P -= np.dot(K, C.T)
        self._inject(dx.tolist())
        return True

    def scalar_innovation_variance(self, h, variance: float) -> float:
        """H P H^T + R for a sparse row ``h`` = ((index, coefficient), ...)."""
        P = self.P
        s = variance
        for i, ci in h:
            for j, cj in h:
                s += ci * cj * float(P[i, j])
        return s

    def fuse_scalar(self, h, innovation: float, variance: float) -> bool:
        """Fuse one scalar observation with the sparse row ``h`` = ((index, coefficient), ...)."""
        P = self.P
        s = self.scalar_innovation_variance(h, variance)
        if not s > 0.0 or not math.isfinite(s):
            return False
        (i0, c0), *rest = h
        pht = P[i0] * c0
        for i, c in rest:
            pht = pht + P[i] * c
        k = pht * (1.0 / s)
        P -= np.multiply.outer(k, pht)
        self._inject_scaled(k.tolist(), innovation)
        return True

    def row3_innovation_variance(self, start: int, coeffs, variance: float):
        """(H P, H P H^T + R) for a row whose only non-zeros are ``coeffs`` on states start .. start + 2."""
        pht = np.dot(coeffs, self.P[start:start + 3])
        a, b, c = pht[start:start + 3].tolist()
        return pht, coeffs[0] * a + coeffs[1] * b + coeffs[2] * c + variance

    def fuse_row3(self, pht, s: float, innovation: float, frozen: int = 0) -> bool:
        """Fuse one scalar observation from :meth:`row3_innovation_variance`'s (H P, S).  The
        gains of the first ``frozen`` states are zeroed (PX4's update_tilt = false), the covariance
        updated as P - K H P, then made symmetric again."""
        if not (s > 0.0 and s < math.inf):
            return False
        k = pht * (1.0 / s)
        if frozen:
            k[:frozen] = 0.0
            P = self.P
            P -= np.multiply.outer(k, pht)
            P[:frozen, :] = P[:, :frozen].T
        else:
            self.P -= np.multiply.outer(k, pht)
        self._inject_scaled(k.tolist(), innovation)
        return True

    def _inject_scaled(self, k, innovation: float) -> None:
        self._inject([x * innovation for x in k])

    def _inject(self, dx) -> None:
        """Add an error-state correction to the nominal state (attitude: q <- exp(dtheta) q)."""
        rx, ry, rz = dx[0], dx[1], dx[2]
        a2 = rx * rx + ry * ry + rz * rz
        if a2 < 0.01:  # fourth-order small-angle quaternion, as in the output predictor
            e0 = 1.0 - a2 * (0.125 - a2 * (1.0 / 384.0))
            kk = 0.5 - a2 * (1.0 / 48.0)
            e = (e0, kk * rx, kk * ry, kk * rz)
        else:
            e = quat_exp(rx, ry, rz)
        # exp(dtheta) is unit to fourth order: the product is renormalised at the next prediction
        self.q = quat_multiply(e, self.q)
        self.R = quat_to_matrix(self.q)
        v, p, bg, ba = self.v, self.p, self.bg, self.ba
        v[0] += dx[3]
        v[1] += dx[4]
        v[2] += dx[5]
        p[0] += dx[6]
        p[1] += dx[7]
        p[2] += dx[8]
        bg[0] += dx[9]
        bg[1] += dx[10]
        bg[2] += dx[11]
        ba[0] += dx[12]
        ba[1] += dx[13]
        ba[2] += dx[14]
        self.hb += dx[15]

    def limit_biases(self, gyro_lim: float, accel_lim: float) -> None:
        for b, lim in ((self.bg, gyro_lim), (self.ba, accel_lim)):
            for i in range(3):
                if b[i] > lim:
                    b[i] = lim
                elif b[i] < -lim:
                    b[i] = -lim

    # ---- health ----------------------------------------------------------------------------
    def is_finite(self) -> bool:
        total = (sum(self.q) + sum(self.v) + sum(self.p) + sum(self.bg) + sum(self.ba) + self.hb)
        return math.isfinite(total) and math.isfinite(float(self.P.trace()))

    def variances(self) -> list:
        return self.P.diagonal().tolist()


def _inverse(S):
    """Inverse of a symmetric 1 x 1, 2 x 2 or 3 x 3 matrix (nested lists), or None if it is not
    positive definite (or not finite)."""
    n = len(S)
    if n == 1:
        s = S[0][0]
        return ((1.0 / s,),) if s > 0.0 and math.isfinite(s) else None
    if n == 2:
        a, b = S[0]
        c, d = S[1]
        b = 0.5 * (b + c)
        det = a * d - b * b
        if not (a > 0.0 and det > 0.0 and math.isfinite(det)):
            return None
        r = 1.0 / det
        return ((d * r, -b * r), (-b * r, a * r))
    (a, b, c), (_, d, e), (_, _, f) = S
    # symmetric: use the upper triangle
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    det = a * A + b * B + c * C
    if not (a > 0.0 and a * d - b * b > 0.0 and det > 0.0 and math.isfinite(det)):
        return None
    r = 1.0 / det
    D = a * f - c * c
    E = b * c - a * e
    G = a * d - b * b
    return ((A * r, B * r, C * r), (B * r, D * r, E * r), (C * r, E * r, G * r))
