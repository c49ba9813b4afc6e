"""Synthetic raw sensors for the estimator's tests: a known motion, and the IMU, GPS, barometer and
magnetometer readings a vehicle flying it would produce, in the frames and units of PX4's
simulator protocol (body FRD, NED, degrees, hPa, gauss).  Seeded; nothing else random.

The motion (a :class:`Motion`) gives, at any time, position, velocity and acceleration in NED and the
attitude FRD -> NED; body rates come from the attitude by central differences of the quaternion
(h = 0.5 ms, error O(h^2) ~ 1e-8 rad/s here).  :class:`Flight` is the realistic case: at rest on the
ground, a smooth take-off to 8 m, then x, y sinusoids of period 10 s and 1 m amplitude (the paper's
eq 34-35) with a gentle vertical oscillation, the attitude a quadrotor needs for that acceleration
(thrust along body -z) and a chosen yaw profile.

Sensor models (the defaults are the issue's figures, Gazebo's iris IMU):

- IMU at 250 Hz: gyro white noise density 3.394e-4 rad/s/sqrt(Hz) (sigma = density / sqrt(dt) per
  sample, Gazebo's convention), bias random walk 3.88e-5 rad/s^2/sqrt(Hz), turn-on bias sigma
  0.0087 rad/s; accelerometer 0.004 m/s^2/sqrt(Hz), 6e-3 m/s^3/sqrt(Hz), turn-on 0.196 m/s^2
  (Gazebo's gazebo_imu_plugin ADIS16448 defaults as the iris model uses them).
- GPS at 10 Hz, delivered ``delay`` (120 ms, Gazebo's) after the instant it describes: a first-order
  Gauss-Markov position error (stationary sigma, correlation time tau, started stationary) plus white
  noise, white velocity noise; it reports eph / epv equal to its true 1-sigma per axis.
- Barometer at 50 Hz: white noise 0.1 m and a random-walk drift, as pressure through the ISA.
- Magnetometer at 100 Hz: the Earth field (intensity, inclination, declination) in body axes plus
  white noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from flightctl.atmosphere import earth_field_ned_gauss, isa_pressure_hpa
from flightctl.constants import GRAVITY_MPS2
from flightctl.estimation.types import BaroSample, GpsFix, ImuSample, MagSample
from flightctl.frames import Home, geodetic_to_ned, ned_to_geodetic
from flightctl.rotations import euler_to_quat, mat_t_vec, quat_multiply, quat_to_euler, quat_to_matrix

HOME = Home(-33.8568, 151.2153, 30.0)  # not Zurich: Sydney harbour, 30 m AMSL
FIELD = (0.575, -64.5, 12.8)           # approximate WMM at HOME: gauss, inclination deg, declination deg E


# ---- motions -------------------------------------------------------------------------------

def _septic(s: float):
    """C3 smooth step 0 -> 1 on [0, 1] and its first two derivatives."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    s2, s3 = s * s, s * s * s
    v = s3 * s * (35.0 - 84.0 * s + 70.0 * s2 - 20.0 * s3)
    d1 = 140.0 * s3 * (1.0 - s) ** 3
    d2 = 420.0 * s2 * (1.0 - s) ** 2 * (1.0 - 2.0 * s)
    return v, d1, d2


def attitude_for(acc_ned, yaw: float):
    """Quaternion FRD -> NED of a quadrotor producing ``acc_ned`` (thrust along body -z) at ``yaw``."""
    fx, fy, fz = acc_ned[0], acc_ned[1], acc_ned[2] - GRAVITY_MPS2  # specific force, NED
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    zb = (-fx / n, -fy / n, -fz / n)
    xc = (math.cos(yaw), math.sin(yaw), 0.0)
    yb = (zb[1] * xc[2] - zb[2] * xc[1], zb[2] * xc[0] - zb[0] * xc[2], zb[0] * xc[1] - zb[1] * xc[0])
    ny = math.sqrt(sum(c * c for c in yb))
    yb = tuple(c / ny for c in yb)
    xb = (yb[1] * zb[2] - yb[2] * zb[1], yb[2] * zb[0] - yb[0] * zb[2], yb[0] * zb[1] - yb[1] * zb[0])
    return matrix_to_quat(((xb[0], yb[0], zb[0]), (xb[1], yb[1], zb[1]), (xb[2], yb[2], zb[2])))


def matrix_to_quat(R):
    tr = R[0][0] + R[1][1] + R[2][2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (R[2][1] - R[1][2]) / s, (R[0][2] - R[2][0]) / s, (R[1][0] - R[0][1]) / s)
    elif R[0][0] > R[1][1] and R[0][0] > R[2][2]:
        s = 2.0 * math.sqrt(1.0 + R[0][0] - R[1][1] - R[2][2])
        q = ((R[2][1] - R[1][2]) / s, 0.25 * s, (R[0][1] + R[1][0]) / s, (R[0][2] + R[2][0]) / s)
    elif R[1][1] > R[2][2]:
        s = 2.0 * math.sqrt(1.0 + R[1][1] - R[0][0] - R[2][2])
        q = ((R[0][2] - R[2][0]) / s, (R[0][1] + R[1][0]) / s, 0.25 * s, (R[1][2] + R[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + R[2][2] - R[0][0] - R[1][1])
        q = ((R[1][0] - R[0][1]) / s, (R[0][2] + R[2][0]) / s, (R[1][2] + R[2][1]) / s, 0.25 * s)
    if q[0] < 0.0:
        q = tuple(-c for c in q)
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q)


class Motion:
    """``kinematics(t) -> (p, v, a)`` NED and ``attitude(t) -> q`` FRD -> NED; ``rates(t)`` body
    FRD by differencing the attitude."""

    H = 5e-4

    def rates(self, t: float):
        q0, q1 = self.attitude(t - self.H), self.attitude(t + self.H)
        w, x, y, z = quat_multiply((q0[0], -q0[1], -q0[2], -q0[3]), q1)
        if w < 0.0:
            w, x, y, z = -w, -x, -y, -z
        s = math.sqrt(x * x + y * y + z * z)
        angle = 2.0 * math.atan2(s, w)
        k = angle / s / (2.0 * self.H) if s > 0.0 else 1.0 / self.H
        return (x * k, y * k, z * k)


@dataclass(frozen=True)
class Static(Motion):
    """At rest at ``position`` with attitude (roll, pitch, yaw) rad."""

    position: tuple = (0.0, 0.0, 0.0)
    euler: tuple = (0.0, 0.0, 0.0)

    def kinematics(self, t):
        return self.position, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)

    def attitude(self, t):
        return euler_to_quat(*self.euler)

    def rates(self, t):
        return (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Turntable(Motion):
    """At a fixed position, still for ``start`` s, then rotating at the constant body rate
    ``rate`` (rad/s, FRD) after a ``ramp`` s smooth spin-up."""

    rate: tuple = (0.0, 0.0, 0.5)
    start: float = 15.0
    ramp: float = 2.0
    euler0: tuple = (0.0, 0.0, 0.0)

    def kinematics(self, t):
        return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)

    def _angle(self, t):
        """Integral of the rate profile's scale (s): ramp up smoothly, then constant."""
        if t <= self.start:
            return 0.0
        tr = t - self.start
        if tr >= self.ramp:
            return self.ramp * 0.5 + (tr - self.ramp)  # the septic step integrates to ramp / 2
        # integral of the septic step over [0, s] * ramp (numerically exact enough: Simpson, 64)
        n = 64
        s_end = tr / self.ramp
        acc = 0.0
        for i in range(n + 1):
            w = 1.0 if i in (0, n) else (4.0 if i % 2 else 2.0)
            acc += w * _septic(s_end * i / n)[0]
        return acc * s_end / (3.0 * n) * self.ramp

    def attitude(self, t):
        k = self._angle(t)
        rx, ry, rz = (c * k for c in self.rate)
        a = math.sqrt(rx * rx + ry * ry + rz * rz)
        dq = (1.0, 0.0, 0.0, 0.0) if a == 0.0 else (math.cos(a / 2), *(math.sin(a / 2) / a * c for c in (rx, ry, rz)))
        return quat_multiply(euler_to_quat(*self.euler0), dq)


@dataclass(frozen=True)
class LinearAcceleration(Motion):
    """Level at heading ``yaw``, still until ``start``, then a constant NED acceleration ``accel``
    (reached over a ``ramp`` s smooth step), like a vehicle on a sled."""

    accel: tuple = (1.0, 0.0, 0.0)
    start: float = 15.0
    ramp: float = 1.0
    yaw: float = 0.0

    def kinematics(self, t):
        if t <= self.start:
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        tr = t - self.start
        # a(t) = A S(tr / ramp): v and p by integrating the step's closed form numerically (cheap)
        if tr < self.ramp:
            k, kv, kp = _step_integrals(tr / self.ramp, self.ramp)
        else:
            k = 1.0
            kv = self.ramp * 0.5 + (tr - self.ramp)
            kp = _step_integrals(1.0, self.ramp)[2] + self.ramp * 0.5 * (tr - self.ramp) + 0.5 * (tr - self.ramp) ** 2
        a = tuple(c * k for c in self.accel)
        return tuple(c * kp for c in self.accel), tuple(c * kv for c in self.accel), a

    def attitude(self, t):
        return euler_to_quat(0.0, 0.0, self.yaw)

    def rates(self, t):
        return (0.0, 0.0, 0.0)


def _step_integrals(s_end: float, ramp: float, n: int = 64):
    """S(s_end), its integral over time and its double integral, for a ramp of ``ramp`` s."""
    T = s_end * ramp
    if T <= 0.0:
        return 0.0, 0.0, 0.0
    ts = np.linspace(0.0, T, n + 1)
    S = np.array([_septic(t / ramp)[0] for t in ts])
    iv = np.concatenate(([0.0], np.cumsum(0.5 * (S[1:] + S[:-1]) * np.diff(ts))))
    ip = float(np.sum(0.5 * (iv[1:] + iv[:-1]) * np.diff(ts)))
    return float(S[-1]), float(iv[-1]), ip


@dataclass(frozen=True)
class Flight(Motion):
    """On the ground until ``takeoff`` s, up to ``height`` m in ``climb`` s, then the paper's x, y
    sinusoids (period ``period`` s, amplitude ``radius`` m, faded in over ``fade`` s) plus a vertical
    sinusoid of ``z_amp`` m and period ``z_period`` s.  Yaw: ``yaw0`` (rad, NED: clockwise from
    north) plus ``yaw_amp`` sin(2 pi t' / ``yaw_period``) once the circle starts."""

    takeoff: float = 14.0
    climb: float = 6.0
    height: float = 8.0
    radius: float = 1.0
    period: float = 10.0
    fade: float = 4.0
    z_amp: float = 0.5
    z_period: float = 15.0
    yaw0: float = 0.0
    yaw_amp: float = 0.0
    yaw_period: float = 20.0

    @property
    def circle_start(self) -> float:
        return self.takeoff + self.climb

    def kinematics(self, t):
        s, s1, s2 = _septic((t - self.takeoff) / self.climb)
        z, vz, az = -self.height * s, -self.height * s1 / self.climb, -self.height * s2 / self.climb ** 2
        tc = t - self.circle_start
        if tc <= 0.0:
            return (0.0, 0.0, z), (0.0, 0.0, vz), (0.0, 0.0, az)
        A, A1, A2 = _septic(tc / self.fade)
        A1, A2 = A1 / self.fade, A2 / self.fade ** 2
        w = 2.0 * math.pi / self.period
        c4 = math.sqrt(0.5)
        # paper eq 34-35, shifted so they start at 0: x = sin(w t + pi/4) - sin(pi/4), y = sin(w t + pi)
        fx, dfx, ddfx = (math.sin(w * tc + math.pi / 4) - c4, w * math.cos(w * tc + math.pi / 4),
                         -w * w * math.sin(w * tc + math.pi / 4))
        fy, dfy, ddfy = math.sin(w * tc + math.pi), w * math.cos(w * tc + math.pi), -w * w * math.sin(w * tc + math.pi)
        wz = 2.0 * math.pi / self.z_period
        fz, dfz, ddfz = math.sin(wz * tc), wz * math.cos(wz * tc), -wz * wz * math.sin(wz * tc)
        r, za = self.radius, -self.z_amp

        def prod(f, df, ddf, k):
            return (k * A * f, k * (A1 * f + A * df), k * (A2 * f + 2.0 * A1 * df + A * ddf))

        x = prod(fx, dfx, ddfx, r)
        y = prod(fy, dfy, ddfy, r)
        zz = prod(fz, dfz, ddfz, za)
        return ((x[0], y[0], z + zz[0]), (x[1], y[1], vz + zz[1]), (x[2], y[2], az + zz[2]))

    def yaw(self, t):
        tc = t - self.circle_start
        if tc <= 0.0 or self.yaw_amp == 0.0:
            return self.yaw0
        A = _septic(tc / self.fade)[0]
        return self.yaw0 + A * self.yaw_amp * math.sin(2.0 * math.pi * tc / self.yaw_period)

    def attitude(self, t):
        return attitude_for(self.kinematics(t)[2], self.yaw(t))


# ---- sensor models ---------------------------------------------------------------------------

@dataclass(frozen=True)
class ImuSpec:
    rate_hz: float = 250.0
    gyro_density: float = 3.394e-4      # rad/s/sqrt(Hz)
    accel_density: float = 4.0e-3       # m/s^2/sqrt(Hz)
    gyro_walk: float = 3.88e-5          # rad/s^2/sqrt(Hz)
    accel_walk: float = 6.0e-3          # m/s^3/sqrt(Hz)
    gyro_turn_on: float = 0.0087        # rad/s, sigma per axis
    accel_turn_on: float = 0.196        # m/s^2, sigma per axis
    gyro_bias: tuple | None = None      # fixed turn-on biases instead of drawn ones
    accel_bias: tuple | None = None
    accel_bias_ramp: tuple | None = None  # (start s, (x, y, z) m/s^3): a steady bias drift from then on


@dataclass(frozen=True)
class GpsSpec:
    rate_hz: float = 10.0
    delay: float = 0.12                 # s, Gazebo's
    pos_sd: float = 0.5                 # m, Gauss-Markov stationary sigma, horizontal per axis
    pos_tau: float = 10.0               # s, its correlation time
    vert_sd: float = 0.75               # m, vertical
    white_sd: float = 0.05              # m, white part per axis
    vel_sd: float = 0.05                # m/s, white, per axis
    satellites: int = 12
    fix_type: int = 3
    sacc: float = 0.25                  # m/s, as PX4 SITL fills it in
    start: float = 0.0                  # s: first fix
    eph: float | None = None            # reported; default the true 1-sigma
    epv: float | None = None


@dataclass(frozen=True)
class BaroSpec:
    rate_hz: float = 50.0
    noise_sd: float = 0.1               # m
    drift: float = 0.005                # m/sqrt(s), random walk


@dataclass(frozen=True)
class MagSpec:
    rate_hz: float = 100.0
    noise_sd: float = 0.005             # gauss per axis
    field_ned: tuple = field(default_factory=lambda: earth_field_ned_gauss(*FIELD))


@dataclass(frozen=True)
class Scenario:
    motion: Motion
    duration: float
    imu: ImuSpec = ImuSpec()
    gps: GpsSpec | None = GpsSpec()
    baro: BaroSpec | None = BaroSpec()
    mag: MagSpec | None = MagSpec()
    home: Home = HOME
    seed: int = 0
    # GPS events: (t0, t1, (dn, de, dd)) offsets added to the reported position in [t0, t1)
    gps_offsets: tuple = ()
    gps_overrides: tuple = ()   # (t0, t1, ((field, value), ...)) applied to fixes received in [t0, t1)


@dataclass
class Sample:
    """One IMU instant: its time, the truth, and the sensor messages received at it (before the
    IMU sample in the order they are handed to the estimator)."""

    time_usec: int
    dt: float
    imu: ImuSample
    position: tuple        # NED m
    velocity: tuple        # NED m/s
    quaternion: tuple      # FRD -> NED
    rates: tuple           # FRD rad/s
    gyro_bias: tuple       # FRD, the true bias of this sample
    accel_bias: tuple
    baro_drift: float
    gps_error: tuple       # NED m, the error of the position the last fix reported (GM + white + offsets)
    messages: list


def generate(sc: Scenario) -> list[Sample]:
    """Every IMU instant of the scenario, with the truth and the messages received at it."""
    rng = np.random.default_rng(sc.seed)
    dt = 1.0 / sc.imu.rate_hz
    dt_us = int(round(dt * 1e6))
    n = int(round(sc.duration / dt))
    imu = sc.imu
    gb = np.array(imu.gyro_bias) if imu.gyro_bias is not None else imu.gyro_turn_on * rng.standard_normal(3)
    ab = np.array(imu.accel_bias) if imu.accel_bias is not None else imu.accel_turn_on * rng.standard_normal(3)
    draws = rng.standard_normal((n, 12))  # gyro, accel noise; gyro, accel bias walk
    g_sd, a_sd = imu.gyro_density / math.sqrt(dt), imu.accel_density / math.sqrt(dt)
    gw_sd, aw_sd = imu.gyro_walk * math.sqrt(dt), imu.accel_walk * math.sqrt(dt)

    gps = sc.gps
    gps_every = int(round(sc.imu.rate_hz / gps.rate_hz)) if gps else 0
    gps_delay = int(round(gps.delay / dt)) if gps else 0
    gps_rng = np.random.default_rng([sc.seed, 1])
    gm = None
    if gps:
        sds = np.array([gps.pos_sd, gps.pos_sd, gps.vert_sd])
        gm = sds * gps_rng.standard_normal(3)
        a_gm = math.exp(-1.0 / (gps.rate_hz * gps.pos_tau)) if gps.pos_tau > 0 else 0.0
        b_gm = sds * math.sqrt(1.0 - a_gm * a_gm)
    baro, mag = sc.baro, sc.mag
    baro_every = int(round(sc.imu.rate_hz / baro.rate_hz)) if baro else 0
    mag_every = int(round(sc.imu.rate_hz / mag.rate_hz)) if mag else 0
    baro_rng = np.random.default_rng([sc.seed, 2])
    mag_rng = np.random.default_rng([sc.seed, 3])
    drift = 0.0
    gps_error = (0.0, 0.0, 0.0)

    truth = []  # (p, v) per sample, for the delayed GPS
    out = []
    for k in range(n):
        t = k * dt
        t_us = k * dt_us + 1000  # PX4: time 0 means unset
        p, v, a = sc.motion.kinematics(t)
        q = sc.motion.attitude(t)
        w = sc.motion.rates(t)
        R = quat_to_matrix(q)
        f = mat_t_vec(R, (a[0], a[1], a[2] - GRAVITY_MPS2))
        d = draws[k]
        if k:
            gb = gb + gw_sd * d[6:9]
            ab = ab + aw_sd * d[9:12]
            if imu.accel_bias_ramp is not None and t > imu.accel_bias_ramp[0]:
                ab = ab + dt * np.asarray(imu.accel_bias_ramp[1])
        gyro = tuple(float(w[i] + gb[i] + g_sd * d[i]) for i in range(3))
        accel = tuple(float(f[i] + ab[i] + a_sd * d[3 + i]) for i in range(3))
        truth.append((p, v))
        msgs = []
        if gps and k % gps_every == 0 and t >= gps.start and k >= gps_delay:
            if k:
                gm = a_gm * gm + b_gm * gps_rng.standard_normal(3)
            white = gps_rng.standard_normal(3) * gps.white_sd
            vn = gps_rng.standard_normal(3) * gps.vel_sd
            pd, vd = truth[k - gps_delay]
            err = [float(gm[0] + white[0]), float(gm[1] + white[1]), float(gm[2] + 1.5 * white[2])]
            for t0, t1, off in sc.gps_offsets:
                if t0 <= t < t1:
                    err = [err[i] + off[i] for i in range(3)]
            gps_error = tuple(err)
            pos = (pd[0] + err[0], pd[1] + err[1], pd[2] + err[2])
            lat, lon, alt = ned_to_geodetic(pos, sc.home)
            eph = gps.eph if gps.eph is not None else math.hypot(gps.pos_sd, gps.white_sd)
            epv = gps.epv if gps.epv is not None else math.hypot(gps.vert_sd, 1.5 * gps.white_sd)
            fix = GpsFix(t_us, lat, lon, alt, tuple(float(vd[i] + vn[i]) for i in range(3)), eph, epv,
                         gps.sacc, gps.satellites, gps.fix_type)
            for t0, t1, changes in sc.gps_overrides:
                if t0 <= t < t1:
                    fix = replace(fix, **dict(changes))
            msgs.append(fix)
        if baro and k % baro_every == 0:
            if k:
                drift += baro.drift * math.sqrt(baro_every * dt) * float(baro_rng.standard_normal())
            h = sc.home.alt_m - p[2] + drift + baro.noise_sd * float(baro_rng.standard_normal())
            msgs.append(BaroSample(t_us, isa_pressure_hpa(h)))
        if mag and k % mag_every == 0:
            m = mat_t_vec(R, mag.field_ned)
            nz = mag_rng.standard_normal(3) * mag.noise_sd
            msgs.append(MagSample(t_us, tuple(float(m[i] + nz[i]) for i in range(3))))
        out.append(Sample(t_us, dt, ImuSample(t_us, accel, gyro), tuple(p), tuple(v), tuple(q), tuple(w),
                          tuple(float(x) for x in gb), tuple(float(x) for x in ab), drift, gps_error, msgs))
    return out


def feed(est, sample: Sample, landed: bool | None = None) -> None:
    """Hand one instant to an estimator: its messages, then the IMU sample."""
    if landed is not None:
        est.set_landed(landed)
    for m in sample.messages:
        if isinstance(m, GpsFix):
            est.fuse_gps(m)
        elif isinstance(m, BaroSample):
            est.fuse_baro(m)
        else:
            est.fuse_mag(m)
    est.predict(sample.imu, sample.dt)


# ---- scoring ---------------------------------------------------------------------------------

def yaw_of(q) -> float:
    return quat_to_euler(q)[2]


def tilt_between(q_a, q_b) -> float:
    """Tilt error (rad): the angle between the vertical as the two attitudes see it in body axes
    (the third rows of R), which a heading difference leaves alone."""
    ra = quat_to_matrix(q_a)
    rb = quat_to_matrix(q_b)
    c = ra[2][0] * rb[2][0] + ra[2][1] * rb[2][1] + ra[2][2] * rb[2][2]
    return math.acos(max(-1.0, min(1.0, c)))


def heading_between(q_a, q_b) -> float:
    """Difference of the horizontal headings of the body x axes (rad, wrapped)."""
    ra, rb = quat_to_matrix(q_a), quat_to_matrix(q_b)
    ha = math.atan2(ra[1][0], ra[0][0])
    hb = math.atan2(rb[1][0], rb[0][0])
    return (ha - hb + math.pi) % (2.0 * math.pi) - math.pi


def truth_in_origin_frame(sc: Scenario, position_ned, origin: Home):
    """The true position (NED about the scenario's home) in the estimator's local frame."""
    lat, lon, alt = ned_to_geodetic(position_ned, sc.home)
    return geodetic_to_ned(lat, lon, alt, origin)


def gauss_markov_floor(pos_sd: float, tau: float, gps_rate: float, white_sd: float, vel_sd: float,
                       accel_density: float, accel_walk: float) -> float:
    """Steady-state 1-sigma error (m, one horizontal axis) of the optimal linear filter for
    position with these sensors: states p, v, accelerometer bias b and the GPS error e
    (Gauss-Markov, sigma ``pos_sd``, time constant ``tau``), the accelerometer as a known input with
    white noise ``accel_density`` and bias random walk ``accel_walk``, GPS position p + e + white
    (``white_sd``) and velocity v + white (``vel_sd``) at ``gps_rate``.  No causal filter of these
    measurements does better (Kalman filter optimality for a linear-Gaussian model); the filter
    under test also has tilt errors and untuned noises."""
    from scipy.linalg import solve_discrete_are
    T = 1.0 / gps_rate
    a = math.exp(-T / tau) if tau > 0 else 0.0
    F = np.array([[1.0, T, -0.5 * T * T, 0.0], [0.0, 1.0, -T, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, a]])
    qa, qb = accel_density ** 2, accel_walk ** 2
    Q = np.array([[qa * T ** 3 / 3 + qb * T ** 5 / 20, qa * T ** 2 / 2 + qb * T ** 4 / 8, -qb * T ** 3 / 6, 0.0],
                  [qa * T ** 2 / 2 + qb * T ** 4 / 8, qa * T + qb * T ** 3 / 3, -qb * T ** 2 / 2, 0.0],
                  [-qb * T ** 3 / 6, -qb * T ** 2 / 2, qb * T, 0.0],
                  [0.0, 0.0, 0.0, pos_sd ** 2 * (1.0 - a * a)]])
    H = np.array([[1.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 0.0]])
    Rm = np.diag([max(white_sd, 1e-6) ** 2, max(vel_sd, 1e-6) ** 2])
    P = solve_discrete_are(F.T, H.T, Q, Rm)  # the predicted (a priori) covariance
    S = H @ P @ H.T + Rm
    Pp = P - P @ H.T @ np.linalg.solve(S, H @ P)  # after the update
    return float(math.sqrt(max(Pp[0, 0], 0.0)))


# ---- flying a scenario through an estimator ---------------------------------------------------

@dataclass
class Record:
    """What the estimator said at every IMU instant after it aligned (arrays over those instants).

    ``position`` / ``velocity``: the output in NED (converted back from the Measurement's NWU by
    flightctl.frames); ``truth_origin``: the true position in the estimator's local frame
    (through geodetic coordinates, so the origin's own GPS error counts: the *absolute* error);
    ``truth_local``: the true position in the scenario's frame (the vehicle starts at its
    origin), against which the estimator's local frame is compared as a flight log would (the
    *local* error, where the origin fix's error cancels what it shares with later fixes)."""

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    truth_origin: np.ndarray
    truth_local: np.ndarray
    truth_velocity: np.ndarray
    tilt: np.ndarray
    heading: np.ndarray
    healthy: np.ndarray
    gps_error: np.ndarray

    def window(self, t0: float, t1: float = math.inf) -> "Record":
        k = (self.t >= t0) & (self.t < t1)
        return Record(*(getattr(self, f)[k] for f in self.__dataclass_fields__))

    def horizontal_error(self) -> np.ndarray:
        """Absolute horizontal error (m) at every instant."""
        d = self.position - self.truth_origin
        return np.hypot(d[:, 0], d[:, 1])

    def p95(self) -> dict:
        """p95 of the horizontal and vertical errors (absolute and local, m), tilt and heading (deg)."""
        d_abs = self.position - self.truth_origin
        d_loc = self.position - self.truth_local
        return {"horizontal_abs": float(np.percentile(np.hypot(d_abs[:, 0], d_abs[:, 1]), 95)),
                "vertical_abs": float(np.percentile(np.abs(d_abs[:, 2]), 95)),
                "horizontal": float(np.percentile(np.hypot(d_loc[:, 0], d_loc[:, 1]), 95)),
                "vertical": float(np.percentile(np.abs(d_loc[:, 2]), 95)),
                "tilt_deg": float(np.degrees(np.percentile(self.tilt, 95))),
                "heading_deg": float(np.degrees(np.percentile(np.abs(self.heading), 95))),
                "gps_horizontal": float(np.percentile(np.hypot(self.gps_error[:, 0], self.gps_error[:, 1]), 95))}


def fly(est, sc: Scenario, samples=None, landed_until: float | None = None) -> Record:
    """Hand the scenario to ``est`` (landed until ``landed_until`` s, default the motion's
    ``takeoff`` or always) and record its output against the truth."""
    from flightctl.frames import quat_nwu_to_ned, vec_nwu_to_ned
    samples = samples if samples is not None else generate(sc)
    if landed_until is None:
        landed_until = getattr(sc.motion, "takeoff", math.inf)
    rows = []
    for s in samples:
        t = (s.time_usec - 1000) * 1e-6
        feed(est, s, landed=t < landed_until)
        e = est.output()
        if e.measurement is None or e.origin is None:
            continue
        m = e.measurement
        q = quat_nwu_to_ned(m.quaternion)
        p = vec_nwu_to_ned(m.position)
        v = vec_nwu_to_ned(m.velocity)
        rows.append((t, *p, *v, *truth_in_origin_frame(sc, s.position, e.origin), *s.position, *s.velocity,
                     tilt_between(q, s.quaternion), heading_between(q, s.quaternion), e.flags.healthy, *s.gps_error))
    if not rows:
        raise AssertionError("the estimator never produced a position with an origin")
    a = np.array(rows, dtype=float)
    return Record(a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7:10], a[:, 10:13], a[:, 13:16], a[:, 16], a[:, 17],
                  a[:, 18].astype(bool), a[:, 19:22])
