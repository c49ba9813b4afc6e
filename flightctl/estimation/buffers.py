"""Time handling: the IMU down-sampler, the observation buffers of the delayed horizon and the
output predictor that brings the delayed filter state to the present.

The filter (:mod:`.ekf`) runs ``horizon`` behind the newest IMU sample (EKF2_DELAY_MAX, at least the
largest sensor delay), so that every measurement, stamped with its time of validity (receipt time
minus the sensor's delay), is fused when the filter's time reaches it, against the state of that
time.  The controller needs the present: the output predictor integrates every IMU sample at the
present and is pulled towards the filter's state at the horizon by a complementary filter
(EKF2_TAU_VEL, EKF2_TAU_POS), the velocity and position correction applied to its whole history.
This is PX4's arrangement (EKF/estimator_interface.cpp, EKF/output_predictor.cpp,
EKF/imu_down_sampler.cpp), in plain floats.

One departure: PX4 adds the velocity and position corrections to every entry of the output
history (a loop over ~20 entries per filter step); here the history stores each entry relative
to a running correction sum, so applying a correction is O(1) and reading an entry adds it back.
"""
from __future__ import annotations

import math
from collections import deque

from flightctl.constants import GRAVITY_MPS2
from flightctl.estimation.ekf import quat_exp, quat_unit, rotation_error
from flightctl.rotations import quat_conjugate, quat_multiply, quat_to_matrix


class ImuEntry:
    """One down-sampled IMU interval ending at ``time_us``: delta angle ``dang`` (rad) and delta
    velocity ``dvel`` (m/s) in body FRD, ``dvel`` expressed in the body frame at the start of the
    interval; ``dt`` s; ``at_rest`` what the rest detector said of it."""

    __slots__ = ("time_us", "dang", "dvel", "dt", "at_rest")

    def __init__(self, time_us, dang, dvel, dt, at_rest):
        self.time_us, self.dang, self.dvel, self.dt, self.at_rest = time_us, dang, dvel, dt, at_rest


class ImuDownSampler:
    """Accumulates IMU samples into intervals of ``required`` samples (PX4: round half up of
    EKF2_PREDICT_US over the IMU period, at least 1).  The delta angle accumulates with the coning
    term of the rotation-vector (Bortz) equation to first order; each delta velocity is rotated to
    the start of the interval at its mid-sample attitude."""

    def __init__(self, required: int):
        self.required = max(1, int(required))
        self.reset()

    def reset(self) -> None:
        self._a = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._dt = 0.0
        self._n = 0

    def add(self, time_us: int, dax: float, day: float, daz: float, dvx: float, dvy: float, dvz: float,
            dt: float):
        """Add one sample's delta angle and velocity; return an :class:`ImuEntry` when the interval
        is complete, else None."""
        a, v = self._a, self._v
        ax, ay, az = a
        # delta velocity at the mid-sample attitude, in the interval's start frame: (I + [phi]x) dv
        px, py, pz = ax + 0.5 * dax, ay + 0.5 * day, az + 0.5 * daz
        v[0] += dvx + py * dvz - pz * dvy
        v[1] += dvy + pz * dvx - px * dvz
        v[2] += dvz + px * dvy - py * dvx
        # rotation vector with the coning correction 1/2 alpha x delta_alpha
        a[0] = ax + dax + 0.5 * (ay * daz - az * day)
        a[1] = ay + day + 0.5 * (az * dax - ax * daz)
        a[2] = az + daz + 0.5 * (ax * day - ay * dax)
        self._dt += dt
        self._n += 1
        if self._n < self.required:
            return None
        entry = ImuEntry(time_us, (a[0], a[1], a[2]), (v[0], v[1], v[2]), self._dt, False)
        self.reset()
        return entry


class ObservationBuffer:
    """Samples of one sensor waiting for the delayed horizon, in order of their validity time.

    ``push`` refuses a sample older than the newest one (out of order); ``pop`` returns the newest
    sample valid at or before the horizon and drops the older ones (PX4's pop_first_older_than:
    at most one sample of a sensor per filter step).  ``maxlen`` bounds the memory; a full buffer
    drops its oldest sample (counted in ``dropped``)."""

    def __init__(self, maxlen: int = 64):
        self._q: deque = deque()
        self._maxlen = maxlen
        self.newest_us = None
        self.dropped = 0

    def clear(self) -> None:
        self._q.clear()
        self.newest_us = None

    def push(self, t_valid_us: int, sample) -> bool:
        if self.newest_us is not None and t_valid_us < self.newest_us:
            return False
        if len(self._q) >= self._maxlen:
            self._q.popleft()
            self.dropped += 1
        self._q.append((t_valid_us, sample))
        self.newest_us = t_valid_us
        return True

    def pop(self, horizon_us: int):
        """(validity time, sample) of the newest sample with validity <= horizon, or None."""
        q = self._q
        if not q or q[0][0] > horizon_us:
            return None
        item = q.popleft()
        while q and q[0][0] <= horizon_us:
            self.dropped += 1
            item = q.popleft()
        return item

    def __len__(self) -> int:
        return len(self._q)


class OutputPredictor:
    """The state at the present: integrates every IMU sample with the filter's biases, and is
    corrected towards the filter state at the delayed horizon once per filter step.

    Attitude: a delta-angle correction of gain 0.5 dt_imu / (t_now - t_delayed) per sample (PX4's
    fixed damping of about 0.7).  Velocity and position: a PI complementary filter of time
    constants ``tau_vel``, ``tau_pos`` whose correction shifts the whole history, so the present
    gets it at once (no loop delay; PX4's applyCorrectionToOutputBuffer)."""

    def __init__(self, length: int, tau_vel: float, tau_pos: float):
        self.length = length
        self.tau_vel, self.tau_pos = tau_vel, tau_pos
        self._hist: deque = deque(maxlen=length)
        self.reset(0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), ())

    def reset(self, time_us: int, q, v, p, history_times) -> None:
        """Start at state (q, v, p) at ``time_us``, the history filled with the same state at
        ``history_times`` (the IMU buffer's entry times: the vehicle is at rest at alignment)."""
        self.time_us = time_us
        self.q = quat_unit(q)
        self.R = quat_to_matrix(self.q)
        self.v = list(v)
        self.p = list(p)
        self.bg = [0.0, 0.0, 0.0]
        self.ba = [0.0, 0.0, 0.0]
        self._corr = (0.0, 0.0, 0.0)
        self._cv = [0.0, 0.0, 0.0]  # running velocity correction (history entries are stored without it)
        self._cp = [0.0, 0.0, 0.0]
        self._vel_integ = [0.0, 0.0, 0.0]
        self._pos_integ = [0.0, 0.0, 0.0]
        self.dt_imu_avg = 0.0
        self.dt_ekf_avg = 0.0
        self.tracking_error = (0.0, 0.0, 0.0)  # attitude rad, velocity m/s, position m
        self._hist.clear()
        for t in history_times:
            self._hist.append((t, self.q, tuple(self.v), tuple(self.p)))

    def update(self, time_us: int, dax: float, day: float, daz: float, dvx: float, dvy: float, dvz: float,
               dt: float) -> None:
        """One IMU sample: raw delta angle and velocity (body FRD) over ``dt`` s ending at ``time_us``.
        Inlined plain-float arithmetic: this runs at every IMU sample."""
        bg, ba, c = self.bg, self.ba, self._corr
        rx, ry, rz = dax - bg[0] * dt + c[0], day - bg[1] * dt + c[1], daz - bg[2] * dt + c[2]
        ux, uy, uz = dvx - ba[0] * dt, dvy - ba[1] * dt, dvz - ba[2] * dt
        # at the mid-sample attitude: (I + [r/2]x) u, then to NED with the attitude at the start
        hx, hy, hz = 0.5 * rx, 0.5 * ry, 0.5 * rz
        wx, wy, wz = ux + hy * uz - hz * uy, uy + hz * ux - hx * uz, uz + hx * uy - hy * ux
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self.R
        v, p = self.v, self.p
        v0, v1, v2 = v
        n0 = v0 + r00 * wx + r01 * wy + r02 * wz
        n1 = v1 + r10 * wx + r11 * wy + r12 * wz
        n2 = v2 + r20 * wx + r21 * wy + r22 * wz + GRAVITY_MPS2 * dt
        half = 0.5 * dt
        p[0] += (v0 + n0) * half
        p[1] += (v1 + n1) * half
        p[2] += (v2 + n2) * half
        v[0], v[1], v[2] = n0, n1, n2
        # q <- q (x) exp(r): the small-angle quaternion to fourth order (|r| < 0.1 rad per sample:
        # the error is below 1e-9), then renormalised
        a2 = rx * rx + ry * ry + rz * rz
        if a2 < 0.01:
            e0 = 1.0 - a2 * (0.125 - a2 * (1.0 / 384.0))
            k = 0.5 - a2 * (1.0 / 48.0)
            e1, e2, e3 = k * rx, k * ry, k * rz
        else:
            e0, e1, e2, e3 = quat_exp(rx, ry, rz)
        w, x, y, z = self.q
        qw = w * e0 - x * e1 - y * e2 - z * e3
        qx = w * e1 + x * e0 + y * e3 - z * e2
        qy = w * e2 - x * e3 + y * e0 + z * e1
        qz = w * e3 + x * e2 - y * e1 + z * e0
        n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if qw < 0.0:
            n = -n
        qw, qx, qy, qz = qw * n, qx * n, qy * n, qz * n
        self.q = (qw, qx, qy, qz)
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
        self.R = ((1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz_), 2.0 * (xz + wy_)),
                  (2.0 * (xy + wz_), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx_)),
                  (2.0 * (xz - wy_), 2.0 * (yz + wx_), 1.0 - 2.0 * (xx + yy)))
        self.time_us = time_us
        self.dt_imu_avg = 0.8 * self.dt_imu_avg + 0.2 * dt if self.dt_imu_avg else dt

    def push(self) -> None:
        """Store the present state in the history (once per filter step, with the IMU buffer)."""
        cv, cp, v, p = self._cv, self._cp, self.v, self.p
        self._hist.append((self.time_us, self.q, (v[0] - cv[0], v[1] - cv[1], v[2] - cv[2]),
                           (p[0] - cp[0], p[1] - cp[1], p[2] - cp[2])))

    def oldest_time(self) -> int:
        return self._hist[0][0]

    def correct(self, q_ekf, v_ekf, p_ekf, time_delayed_us: int, dt_ekf: float, bg, ba) -> None:
        """Pull the output towards the filter's state at the delayed horizon (its oldest history
        entry has the same time); store the filter's biases for the next samples."""
        self.bg[:] = bg
        self.ba[:] = ba
        self.dt_ekf_avg = dt_ekf if self.dt_ekf_avg == 0.0 else 0.8 * self.dt_ekf_avg + 0.2 * dt_ekf
        _, q_old, v_old, p_old = self._hist[0]
        # attitude: body-frame delta angle rotating the output towards the filter, spread over the delay
        w, x, y, z = quat_multiply(quat_conjugate(q_ekf), q_old)
        s = -2.0 if w >= 0.0 else 2.0
        delay = max((self.time_us - time_delayed_us) * 1e-6, self.dt_imu_avg)
        gain = 0.5 * self.dt_imu_avg / delay if delay > 0.0 else 0.0
        self._corr = (s * x * gain, s * y * gain, s * z * gain)
        # velocity and position: PI complementary filter, applied to the whole history
        dte = self.dt_ekf_avg
        kv = dte / min(max(self.tau_vel, dte), 10.0)
        kp = dte / min(max(self.tau_pos, dte), 10.0)
        cv, cp, vi, pi = self._cv, self._cp, self._vel_integ, self._pos_integ
        v, p = self.v, self.p
        ev2 = ep2 = 0.0
        for i in range(3):
            ev = v_ekf[i] - (v_old[i] + cv[i])
            ep = p_ekf[i] - (p_old[i] + cp[i])
            ev2 += ev * ev
            ep2 += ep * ep
            vi[i] += ev
            pi[i] += ep
            dv = ev * kv + vi[i] * kv * kv * 0.1
            dp = ep * kp + pi[i] * kp * kp * 0.1
            cv[i] += dv
            cp[i] += dp
            v[i] += dv
            p[i] += dp
        self.tracking_error = (2.0 * math.sqrt(x * x + y * y + z * z), math.sqrt(ev2), math.sqrt(ep2))

    # ---- state resets of the filter, carried into the output (PX4's resetXxxTo) -------------
    def shift(self, dv=None, dp=None) -> None:
        """Add a velocity and/or position step to the present and the whole history."""
        for delta, c, x in ((dv, self._cv, self.v), (dp, self._cp, self.p)):
            if delta is not None:
                for i in range(3):
                    c[i] += delta[i]
                    x[i] += delta[i]


__all__ = ["ImuEntry", "ImuDownSampler", "ObservationBuffer", "OutputPredictor", "rotation_error"]
