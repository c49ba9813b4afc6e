"""Rest detection and the initial alignment at rest.

At rest the specific force is gravity seen in body axes, f = R^T (0, 0, -g) in FRD / NED, which gives
roll and pitch; the magnetometer, rotated level with that tilt, gives the heading once the
declination (EKF2_MAG_DECL, east positive) is added:

    roll  = atan2(-f_y, -f_z),   pitch = atan2(f_x, sqrt(f_y^2 + f_z^2)),
    yaw   = declination - atan2(m_E', m_N'),   m' = R_tilt m_body.

Everything is averaged over the rest window (at least EST_ALIGN_T and the delayed horizon).  What
alignment cannot know: a horizontal accelerometer bias b reads as a tilt error of b / g (at the
Gazebo iris turn-on sigma of 0.196 m/s^2, 1.1 deg per axis), and with a level vehicle at constant
heading no later measurement separates the two (a yaw rotation does); that tilt error enters the
tilt-compensated heading multiplied by tan(inclination) about the north axis.

The rest detector (once per filter period, on the interval's mean rate and specific force, plain
floats): low-passed (tau 0.5 s) squared body rate below
EST_REST_GYR^2, low-passed squared deviation of the specific force from its own low-pass below
EST_REST_ACC^2, its norm within EST_REST_ACC of g, and, when a GPS fix arrived within a second, a
GPS speed below EST_REST_VEL (a constant acceleration or velocity does not show in the IMU).
"""
from __future__ import annotations

import math

from flightctl.constants import GRAVITY_MPS2
from flightctl.rotations import euler_to_quat, rotate

REST_TAU_S = 0.5
GPS_RECENT_US = 1_000_000
MIN_MAG_SAMPLES = 5


class RestDetector:
    """Is the vehicle at rest?  ``update`` per down-sampled IMU interval; ``rest_us`` how long it has been."""

    def __init__(self, gyro_thr: float, accel_thr: float, vel_thr: float):
        self.gyro_thr2 = gyro_thr * gyro_thr
        self.accel_thr = accel_thr
        self.accel_thr2 = accel_thr * accel_thr
        self.vel_thr = vel_thr
        self.reset()

    def reset(self) -> None:
        self._w2 = None
        self._f = [0.0, 0.0, 0.0]
        self._dev2 = 0.0
        self.still = False
        self.rest_us = 0
        self._gps_time = None
        self._gps_slow = True

    def gps_speed(self, time_us: int, speed_3d: float) -> None:
        self._gps_time = time_us
        self._gps_slow = speed_3d < self.vel_thr

    def update(self, time_us: int, dt: float, gyro, accel) -> bool:
        gx, gy, gz = gyro
        fx, fy, fz = accel
        w2 = gx * gx + gy * gy + gz * gz
        f = self._f
        if self._w2 is None:  # first sample: start the filters on it, not at rest yet
            self._w2 = w2
            f[0], f[1], f[2] = fx, fy, fz
            self._dev2 = 0.0
            return False
        a = dt / (REST_TAU_S + dt)
        self._w2 += a * (w2 - self._w2)
        f[0] += a * (fx - f[0])
        f[1] += a * (fy - f[1])
        f[2] += a * (fz - f[2])
        ex, ey, ez = fx - f[0], fy - f[1], fz - f[2]
        self._dev2 += a * (ex * ex + ey * ey + ez * ez - self._dev2)
        norm = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        gps_ok = (self._gps_time is None or time_us - self._gps_time > GPS_RECENT_US or self._gps_slow)
        still = (self._w2 < self.gyro_thr2 and self._dev2 < self.accel_thr2
                 and abs(norm - GRAVITY_MPS2) < self.accel_thr and gps_ok)
        if still:
            self.rest_us = self.rest_us + int(round(dt * 1e6)) if self.still else 0
        else:
            self.rest_us = 0
        self.still = still
        return still


class Aligner:
    """Averages accelerometer, gyro, magnetometer and barometer over the current rest window."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self._f = [0.0, 0.0, 0.0]
        self._w = [0.0, 0.0, 0.0]
        self._n = 0
        self._m = [0.0, 0.0, 0.0]
        self._nm = 0
        self._h = 0.0
        self._nh = 0

    def add_imu(self, gyro, accel) -> None:
        for i in range(3):
            self._f[i] += accel[i]
            self._w[i] += gyro[i]
        self._n += 1

    def add_mag(self, field) -> None:
        for i in range(3):
            self._m[i] += field[i]
        self._nm += 1

    def add_baro(self, height_m: float) -> None:
        self._h += height_m
        self._nh += 1

    @property
    def has_heading(self) -> bool:
        return self._nm >= MIN_MAG_SAMPLES

    def mean_gyro(self):
        return tuple(w / self._n for w in self._w) if self._n else (0.0, 0.0, 0.0)

    def mean_baro(self):
        return self._h / self._nh if self._nh else None

    @property
    def imu_samples(self) -> int:
        return self._n

    def attitude(self, declination: float):
        """(q FRD -> NED, roll, pitch, yaw) from the averages."""
        n = self._n
        fx, fy, fz = (c / n for c in self._f)
        roll = math.atan2(-fy, -fz)
        pitch = math.atan2(fx, math.sqrt(fy * fy + fz * fz))
        yaw = 0.0
        if self._nm:
            m = tuple(c / self._nm for c in self._m)
            mh = rotate(euler_to_quat(roll, pitch, 0.0), m)
            yaw = wrap_pi(declination - math.atan2(mh[1], mh[0]))
        return euler_to_quat(roll, pitch, yaw), roll, pitch, yaw


def wrap_pi(a: float) -> float:
    """Angle in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
