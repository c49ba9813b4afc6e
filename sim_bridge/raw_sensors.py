"""Raw sensors as an autopilot's estimator reads them: IMU, barometer, magnetometer and GPS, each
at its own rate, with the noise models of Gazebo's sensor plugins.  Pure: seeded, no clock, no I/O.

What each sample of HIL_SENSOR carries is :meth:`RawSensors.sample`: the IMU (accelerometer and
gyro) in every sample, the magnetometer and the barometer only when they are due at their own
rates, with ``fields_updated`` naming exactly the groups that are new (PX4's SimulatorMavlink
takes a group only when all of its bits are set: accel 0x007, gyro 0x038, mag 0x1C0, baro 0x1A00,
i.e. bits 9 abs_pressure, 11 pressure_alt and 12 temperature).  GPS fixes are taken at
``SIM_GPS_RATE`` and handed out ``SIM_GPS_DELAY`` later (:meth:`RawSensors.gps_due`).

Models (the figures of the presets are in :data:`PRESETS` and docs/px4_sitl.md):

- IMU, per axis, Gazebo's ``gazebo_imu_plugin`` (after Maybeck 4-114): a bias b with
  b[k+1] = phi b[k] + sigma_b_d n, phi = exp(-dt / tau), sigma_b_d = sqrt(rw^2 tau / 2 (1 - exp(-2 dt / tau))),
  started from a turn-on bias ~ N(0, b0^2), plus white noise of std density / sqrt(dt), dt the
  IMU period (the sample period);
- magnetometer: the Earth field at the home (WMM strength, inclination, declination) rotated into
  the body, plus the same bias + white-noise model at its own rate (``gazebo_magnetometer_plugin``);
- barometer: ISA pressure at the true altitude plus white noise (Pa) and a drift (Pa/s) at its own
  rate (``gazebo_barometer_plugin``); pressure altitude from the noisy pressure;
- GPS: the true position plus a first-order Gauss-Markov error per axis (std ``h_sd`` / ``v_sd``,
  correlation time ``gps_tau``: stationary from the start), the true velocity plus white noise,
  eph / epv the model's own 1-sigma (honest), delayed by ``gps_delay``.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from flightctl.atmosphere import (earth_field_ned_gauss, isa_pressure_altitude_m, isa_pressure_hpa,
                                  isa_temperature_degc)
from flightctl.rotations import rotate_inverse

_CHUNK = 1024

FIELDS_ACCEL = 0x007
FIELDS_GYRO = 0x038
FIELDS_MAG = 0x1C0
FIELDS_BARO = 0x200 | 0x800 | 0x1000   # abs_pressure, pressure_alt, temperature (not 0x400 diff_pressure)


@dataclass(frozen=True)
class RawSpec:
    gyro_density: float = 0.0       # rad/s/sqrt(Hz)
    gyro_random_walk: float = 0.0   # rad/s^2/sqrt(Hz)
    gyro_tau: float = 1000.0        # s
    gyro_turn_on: float = 0.0       # rad/s
    accel_density: float = 0.0      # m/s^2/sqrt(Hz)
    accel_random_walk: float = 0.0  # m/s^3/sqrt(Hz)
    accel_tau: float = 300.0        # s
    accel_turn_on: float = 0.0      # m/s^2
    baro_rate: float = 50.0         # Hz
    baro_sd: float = 0.0            # Pa
    baro_drift: float = 0.0         # Pa/s
    mag_rate: float = 100.0         # Hz
    mag_density: float = 0.0        # gauss/sqrt(Hz)
    mag_random_walk: float = 0.0    # gauss*sqrt(Hz)
    mag_tau: float = 600.0          # s
    gps_rate: float = 5.0           # Hz
    gps_delay: float = 0.12         # s
    gps_h_sd: float = 0.0           # m
    gps_v_sd: float = 0.0           # m
    gps_tau: float = 60.0           # s
    gps_vh_sd: float = 0.0          # m/s
    gps_vv_sd: float = 0.0          # m/s

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"raw sensor {f.name} must be finite and >= 0, got {value!r}")
        for name in ("gyro_tau", "accel_tau", "mag_tau", "gps_tau", "baro_rate", "mag_rate", "gps_rate"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"raw sensor {name} must be > 0")


# The presets (docs/px4_sitl.md, "The sensor model", cites each figure):
#  raw: Gazebo's iris as PX4 v1.15's Gazebo Classic (sitl_gazebo-classic da7206e05) flies it:
#   iris.sdf.jinja's IMU (ADIS16448-derived: gyro 1.8665e-4 rad/s/sqrt(Hz), random walk 3.8785e-5,
#   tau 1000 s, turn-on 0.0087 rad/s; accel 1.86e-3 m/s^2/sqrt(Hz), random walk 6e-3, tau 300 s,
#   turn-on 0.196 m/s^2), magnetometer 100 Hz 4e-4 gauss/sqrt(Hz), random walk 6.4e-6, tau 600 s,
#   barometer 50 Hz with 1 Pa white noise and no drift, GPS 5 Hz delayed 120 ms.  Gazebo's GPS
#   plugin states a 2 m/s/sqrt(Hz) random walk with a 60 s correlation time, but as coded (the walk
#   scaled by dt^1.5, the decay bias/60 per 4 ms update) its bias is a Gauss-Markov error of
#   2.8 mm / 5.6 mm std with a 0.24 s correlation time; that is what PX4 has been tuned and tested
#   against, so raw keeps it, and reports it honestly (eph = epv = 1 cm, the field's resolution,
#   where Gazebo says 1 m).  Velocity noise as Gazebo's densities give at its 250 Hz update (0.2
#   and 0.4 (m/s)/sqrt(Hz) -> 0.013 / 0.025 m/s).  A receiver-like error (SIM_GPS_H_SD 0.2,
#   SIM_GPS_V_SD 0.35, SIM_GPS_TAU 60) is one parameter file away; docs/px4_sitl.md says what
#   PX4 made of it.
#  raw-light: a better IMU (ICM-42688-P datasheet: gyro 2.8 mdps/sqrt(Hz) = 4.9e-5 rad/s/sqrt(Hz),
#   accel 70 ug/sqrt(Hz) = 6.9e-4 m/s^2/sqrt(Hz); the random walks and turn-on biases a quarter of
#   the ADIS-derived ones) and the same GPS error at 10 Hz with a third of the velocity noise.
#  raw-gz: the IMU, barometer and magnetometer PX4 simulates since 2025 (PX4-gazebo-models' x500,
#   commits 1a73e1f and 23170a9 of 2025-02-25, the newer Gazebo's model; Gazebo Classic
#   dropped its biases too, sitl_gazebo-classic #1065 of 2025-03-06, "the random walk causes very
#   poor altitude hold"): white noise only, no turn-on bias and no random walk.  gz's figures are
#   per-sample standard deviations, so the densities here are those times sqrt(dt): IIM42653 gyro
#   0.05 deg/s and accelerometer 0.65 mg per 250 Hz sample (x and y; gz gives z 0.70 mg, one
#   figure per sensor here), IIS2MDC magnetometer 3 mgauss per 100 Hz sample, BMP390 barometer
#   3 Pa at 50 Hz; the GPS as raw (gz's navsat sensor has no error model).
PRESETS = {
    "raw": RawSpec(1.8665e-4, 3.8785e-5, 1000.0, 0.0087, 1.86e-3, 6.0e-3, 300.0, 0.196,
                   50.0, 1.0, 0.0, 100.0, 4.0e-4, 6.4e-6, 600.0,
                   5.0, 0.12, 0.0028, 0.0056, 0.24, 0.0126, 0.0253),
    "raw-light": RawSpec(4.9e-5, 9.7e-6, 1000.0, 0.0022, 6.9e-4, 1.5e-3, 300.0, 0.049,
                         50.0, 1.0, 0.0, 100.0, 4.0e-4, 6.4e-6, 600.0,
                         10.0, 0.12, 0.0028, 0.0056, 0.24, 0.0042, 0.0084),
    "raw-gz": RawSpec(0.0008726646 * math.sqrt(1.0 / 250.0), 0.0, 1000.0, 0.0,
                      0.65e-3 * 9.80665 * math.sqrt(1.0 / 250.0), 0.0, 300.0, 0.0,
                      50.0, 3.0, 0.0, 100.0, 3.0e-3 * math.sqrt(1.0 / 100.0), 0.0, 600.0,
                      5.0, 0.12, 0.0028, 0.0056, 0.24, 0.0126, 0.0253),
}


class _Normals:
    """Standard normal draws of one seeded generator, taken in chunks (cheap per draw)."""

    def __init__(self, seed: int, width: int):
        self._rng = np.random.default_rng(seed)
        self._width = width
        self._rows: list = []
        self._next = 0

    def row(self) -> list[float]:
        if self._next >= len(self._rows):
            self._rows = self._rng.standard_normal((_CHUNK, self._width)).tolist()
            self._next = 0
        row = self._rows[self._next]
        self._next += 1
        return row


class _BiasedNoise:
    """Gazebo's sensor noise per axis: a Gauss-Markov bias (random walk rw, correlation time tau,
    turn-on std b0) plus white noise of density nd, at a fixed update period dt."""

    def __init__(self, nd: float, rw: float, tau: float, b0: float, dt: float, start):
        self.phi = math.exp(-dt / tau)
        self.sigma_b = math.sqrt(rw * rw * tau / 2.0 * (1.0 - math.exp(-2.0 * dt / tau)))
        self.sigma_w = nd / math.sqrt(dt)
        self.bias = [b0 * s for s in start]

    def apply(self, value, n) -> tuple[float, float, float]:
        """value + bias + white; n: six standard normals (3 bias, 3 white)."""
        b, phi, sb, sw = self.bias, self.phi, self.sigma_b, self.sigma_w
        b[0] = phi * b[0] + sb * n[0]
        b[1] = phi * b[1] + sb * n[1]
        b[2] = phi * b[2] + sb * n[2]
        return (value[0] + b[0] + sw * n[3], value[1] + b[1] + sw * n[4], value[2] + b[2] + sw * n[5])


@dataclass
class GpsFix:
    """One GPS fix as measured at ``time_us`` (simulated): NED position about the home (m),
    velocity NED (m/s), eph / epv (m)."""

    time_us: int
    position_ned: tuple
    velocity_ned: tuple
    eph_m: float
    epv_m: float


class RawSensors:
    """Raw IMU, magnetometer, barometer and GPS; ``sample_period_s`` is the HIL_SENSOR period (the
    IMU's), ``home_alt_m`` the home's altitude AMSL (the barometer's), ``seed`` for every draw."""

    def __init__(self, spec: RawSpec, sample_period_s: float, seed: int, home_alt_m: float,
                 field_strength_gauss: float, inclination_deg: float, declination_deg: float):
        self.spec, self.dt = spec, sample_period_s
        imu_seed, mag_seed, baro_seed, gps_seed = np.random.SeedSequence(seed).generate_state(4)
        self._imu_rng = _Normals(int(imu_seed), 12)
        self._mag_rng = _Normals(int(mag_seed), 6)
        self._baro_rng = _Normals(int(baro_seed), 1)
        self._gps_rng = _Normals(int(gps_seed), 6)
        start = self._imu_rng.row()  # turn-on biases
        s = spec
        self._gyro = _BiasedNoise(s.gyro_density, s.gyro_random_walk, s.gyro_tau, s.gyro_turn_on,
                                  sample_period_s, start[0:3])
        self._accel = _BiasedNoise(s.accel_density, s.accel_random_walk, s.accel_tau, s.accel_turn_on,
                                   sample_period_s, start[3:6])
        self._mag = _BiasedNoise(s.mag_density, s.mag_random_walk, s.mag_tau, 0.0, 1.0 / s.mag_rate, (0.0,) * 3)
        self.home_alt_m = home_alt_m
        self.field_ned = earth_field_ned_gauss(field_strength_gauss, inclination_deg, declination_deg)
        self._mag_period_us = 1e6 / s.mag_rate
        self._baro_period_us = 1e6 / s.baro_rate
        self._gps_period_us = 1e6 / s.gps_rate
        self._next_mag_us = self._next_baro_us = self._next_gps_us = None
        self._baro_drift_pa = 0.0
        self.mag_fields = self.baro_fields = (0.0,) * 3  # the last reading of each
        g = self._gps_rng.row()  # a stationary start of the Gauss-Markov errors
        self._gps_error = [s.gps_h_sd * g[0], s.gps_h_sd * g[1], s.gps_v_sd * g[2]]
        self._gps_a = math.exp(-(1.0 / s.gps_rate) / s.gps_tau)
        self._gps_b = math.sqrt(1.0 - self._gps_a ** 2)
        self._gps_buffer: deque[GpsFix] = deque()
        self.delay_us = int(round(s.gps_delay * 1e6))

    # --- HIL_SENSOR ---------------------------------------------------------------------------
    def sample(self, time_us: int, specific_force_frd, rates_frd, q_body_to_ned, alt_amsl_m: float):
        """One HIL_SENSOR's readings at ``time_us``: (accel FRD m/s^2, gyro FRD rad/s, mag FRD
        gauss, (abs_pressure hPa, pressure_alt m, temperature degC), fields_updated).  The mag and
        baro tuples are the last readings when those sensors are not due (their bits not set)."""
        n = self._imu_rng.row()
        accel = self._accel.apply(specific_force_frd, n[0:6])
        gyro = self._gyro.apply(rates_frd, n[6:12])
        fields_updated = FIELDS_ACCEL | FIELDS_GYRO
        if self._next_mag_us is None or time_us >= self._next_mag_us - 0.5:
            self._next_mag_us = (time_us if self._next_mag_us is None else self._next_mag_us) + self._mag_period_us
            true_field = rotate_inverse(q_body_to_ned, self.field_ned)
            self.mag_fields = self._mag.apply(true_field, self._mag_rng.row())
            fields_updated |= FIELDS_MAG
        if self._next_baro_us is None or time_us >= self._next_baro_us - 0.5:
            first = self._next_baro_us is None
            self._next_baro_us = (time_us if first else self._next_baro_us) + self._baro_period_us
            if not first:
                self._baro_drift_pa += self.spec.baro_drift * self._baro_period_us * 1e-6
            noise_pa = self.spec.baro_sd * self._baro_rng.row()[0] + self._baro_drift_pa
            pressure_hpa = isa_pressure_hpa(alt_amsl_m) + 0.01 * noise_pa
            self.baro_fields = (pressure_hpa, isa_pressure_altitude_m(pressure_hpa), isa_temperature_degc(alt_amsl_m))
            fields_updated |= FIELDS_BARO
        return accel, gyro, self.mag_fields, self.baro_fields, fields_updated

    # --- HIL_GPS ------------------------------------------------------------------------------
    def gps_measure(self, time_us: int, position_ned, velocity_ned) -> None:
        """Take a fix now if one is due (at SIM_GPS_RATE); it is handed out SIM_GPS_DELAY later."""
        if self._next_gps_us is not None and time_us < self._next_gps_us - 0.5:
            return
        self._next_gps_us = (time_us if self._next_gps_us is None else self._next_gps_us) + self._gps_period_us
        s, e, a, b = self.spec, self._gps_error, self._gps_a, self._gps_b
        g = self._gps_rng.row()
        e[0] = a * e[0] + s.gps_h_sd * b * g[0]
        e[1] = a * e[1] + s.gps_h_sd * b * g[1]
        e[2] = a * e[2] + s.gps_v_sd * b * g[2]
        position = (position_ned[0] + e[0], position_ned[1] + e[1], position_ned[2] + e[2])
        velocity = (velocity_ned[0] + s.gps_vh_sd * g[3], velocity_ned[1] + s.gps_vh_sd * g[4],
                    velocity_ned[2] + s.gps_vv_sd * g[5])
        self._gps_buffer.append(GpsFix(time_us, position, velocity, s.gps_h_sd, s.gps_v_sd))

    def gps_due(self, time_us: int) -> list[GpsFix]:
        """The fixes whose delay has passed at ``time_us`` (oldest first)."""
        out = []
        buf = self._gps_buffer
        while buf and buf[0].time_us + self.delay_us <= time_us:
            out.append(buf.popleft())
        return out


RAW_PARAMS = {  # RawSpec field -> parameter
    "gyro_density": "SIM_IMU_G_ND", "gyro_random_walk": "SIM_IMU_G_RW", "gyro_tau": "SIM_IMU_G_TAU",
    "gyro_turn_on": "SIM_IMU_G_B0", "accel_density": "SIM_IMU_A_ND", "accel_random_walk": "SIM_IMU_A_RW",
    "accel_tau": "SIM_IMU_A_TAU", "accel_turn_on": "SIM_IMU_A_B0", "baro_rate": "SIM_BAR_RATE",
    "baro_sd": "SIM_BAR_SD", "baro_drift": "SIM_BAR_DRIFT", "mag_rate": "SIM_MAG_RATE",
    "mag_density": "SIM_MAG_ND", "mag_random_walk": "SIM_MAG_RW", "mag_tau": "SIM_MAG_TAU",
    "gps_rate": "SIM_GPS_RATE", "gps_delay": "SIM_GPS_DELAY", "gps_h_sd": "SIM_GPS_H_SD",
    "gps_v_sd": "SIM_GPS_V_SD", "gps_tau": "SIM_GPS_TAU", "gps_vh_sd": "SIM_GPS_VH_SD",
    "gps_vv_sd": "SIM_GPS_VV_SD",
}


def raw_spec_from_params(p) -> RawSpec:
    """The RawSpec of sim_bridge's SIM_ parameters (SIM_BAR_DRIFT may be negative: its sign is kept)."""
    values = {field: float(p[name]) for field, name in RAW_PARAMS.items()}
    drift = values.pop("baro_drift")
    spec = RawSpec(**values, baro_drift=abs(drift))
    if drift < 0.0:
        object.__setattr__(spec, "baro_drift", drift)
    return spec
