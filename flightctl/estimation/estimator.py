"""The estimator: what a flight loop calls.  Raw sensors in, a current state with its uncertainty
and health out.  Pure: every sample carries its own time, nothing here reads a clock.

    est = Estimator(params)              # a ParamSet or mapping with EST_DECLARATIONS' names
    est.set_landed(True)                 # the vehicle is on the ground (disarmed / land detector)
    est.predict(imu, dt)                 # every HIL_SENSOR IMU sample (body FRD), dt s since the last
    est.fuse_gps(fix)                    # every HIL_GPS, as it arrives
    est.fuse_baro(sample)                # every barometer sample
    est.fuse_mag(sample)                 # every magnetometer sample
    e = est.output()                     # Estimate: Measurement in NWU/FLU + sd + biases + flags
    if e.flags.aligned and e.flags.healthy: fly on e.measurement

A flight loop that wants its command out first calls ``predict(imu, dt, defer_filter=True)``,
flies on ``output()`` and then ``catch_up()``: the filter step of that sample (at the delayed
horizon) runs after the command instead of before it, and its correction of the output predictor
reaches the next sample's output, one IMU period later.  PX4 gets the same by running EKF2 in a
thread of its own beside the rate controller.  Every other call catches up first, so the filter
sees the same inputs in the same order.

The ``fuse_*`` calls only check a sample and queue it with its time of validity (its receipt
time minus the sensor's delay and half a filter period, as EKF2); the fusion itself happens in
``predict``, when the filter at the delayed horizon reaches that time.  So samples may be handed
in in any order relative to the IMU, as long as each sensor's own samples come in time order.

What happens at each filter step (every EKF2_PREDICT_US of IMU samples), in order: covariance
and state prediction with the oldest buffered IMU interval; GPS (quality-checked on arrival:
origin from the first good fix, then velocity, horizontal position and height, each gated;
persistent rejections reset the state to GPS as PX4 does), barometer, magnetometer heading;
zero-velocity and zero-rate updates when landed and at rest; a fake position hold while nothing
aids horizontally; bias limits; the health checks; the output predictor's correction.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from flightctl.atmosphere import isa_pressure_altitude_m
from flightctl.control.types import Measurement
from flightctl.estimation.alignment import Aligner, RestDetector, wrap_pi
from flightctl.estimation.buffers import ImuDownSampler, ObservationBuffer, OutputPredictor
from flightctl.estimation.ekf import BA, BG, HB, N_STATES, POS, TH, VEL, ErrorStateEkf
from flightctl.estimation.gps import GpsChecks, local_ned, make_origin
from flightctl.estimation.params import (GPS_CTRL_HGT, GPS_CTRL_HPOS, GPS_CTRL_VEL, HGT_REF_BARO,
                                         EstimatorConfig)
from flightctl.estimation.types import Estimate, EstimatorCounters, EstimatorFlags, GpsFix
from flightctl.frames import quat_ned_to_nwu, rates_frd_to_flu, vec_frd_to_flu, vec_ned_to_nwu

NAN = math.nan
NAN3 = (NAN, NAN, NAN)
MAX_IMU_DT_S = 0.05              # a longer gap is integrated as this (and counted)
RESET_TIMEOUT_US = 7_000_000     # PX4's reset_timeout_max: dead reckoning before a reset to GPS
HGT_TIMEOUT_US = 5_000_000       # PX4's hgt_fusion_timeout_max
ZERO_UPDATE_US = 200_000         # zero-velocity / zero-rate / fake-position update period (PX4)
ZUPT_VAR = 0.2 ** 2              # PX4 ZeroVelocityUpdate after tilt alignment
FAKE_POS_GATE = 3.0
RATIO_SMOOTHING = 0.1            # low pass of the innovation test ratios (per fusion)
MAX_SPEED = 100.0                # m/s: beyond it the filter has diverged
MAG_MIN_HORIZONTAL_GAUSS = 0.02  # weaker horizontal field: no heading from it
MAG_INCLINATION_LP = 0.01        # per fused sample: the heading row's tan(inclination), low-passed
# variance limits of PX4's constrainStateVariances
VAR_LIMITS = ((TH, 3, 1e-9, 1.0), (VEL, 3, 1e-6, 1e6), (POS, 3, 1e-6, 1e6), (BG, 3, 1e-12, 1.0),
              (BA, 3, 1e-9, 1.0), (HB, 1, 1e-6, 1e6))
GPS_SPEED_LIMIT = 600.0          # m/s: a fix claiming more is garbage
VAR_LIMIT_EVERY = 4              # filter steps between variance-limit passes (a negative one: at once)


class Estimator:
    """The error-state EKF of :mod:`.ekf` behind EKF2's time handling (see the package docstring
    for the design and its comparison with EKF2).  Construct with the parameters; ``reset()``
    forgets everything but the counters."""

    def __init__(self, params=None) -> None:
        self.counters = EstimatorCounters()
        self.cfg = EstimatorConfig.from_params(params)
        self.ekf = ErrorStateEkf()
        self._landed = True
        self.reset()
        self.counters.resets.clear()

    # ---- configuration -------------------------------------------------------------------
    def apply_params(self, params) -> None:
        """Take new parameter values.  Noises, gates, time constants and checks act from the next
        filter step; the ones PX4 marks reboot-required (EKF2_PREDICT_US, the delays, the initial
        uncertainties, EKF2_REQ_GPS_H) at the next ``reset()``."""
        self.catch_up()
        self.cfg = EstimatorConfig.from_params(params)
        self._out.tau_vel, self._out.tau_pos = self.cfg.tau_vel, self.cfg.tau_pos
        self._gps_checks.cfg = self.cfg
        self._rest.gyro_thr2 = self.cfg.rest_gyro ** 2
        self._rest.accel_thr, self._rest.accel_thr2 = self.cfg.rest_accel, self.cfg.rest_accel ** 2
        self._rest.vel_thr = self.cfg.rest_vel

    def reset(self) -> None:
        """Back to unaligned: no state, no origin, empty buffers (the counters stay)."""
        cfg = self.cfg
        self._active = cfg  # the configuration the structure (buffers, delays) was built with
        self.ekf.reset_state()
        self.aligned = False
        self._filter_pending = False  # predict(defer_filter=True) left a filter step for catch_up()
        self._ds = None               # the down-sampler, configured from the first IMU sample's dt
        self._imu_buf: deque = deque()
        self._out = OutputPredictor(2, cfg.tau_vel, cfg.tau_pos)
        self._half_period_us = cfg.predict_us // 2
        self._gps_buf = ObservationBuffer()
        self._baro_buf = ObservationBuffer()
        self._mag_buf = ObservationBuffer()
        self._gps_checks = GpsChecks(cfg)
        self._rest = RestDetector(cfg.rest_gyro, cfg.rest_accel, cfg.rest_vel)
        self._aligner = Aligner()
        self._t_imu = None
        self._t_in = {"gps": None, "baro": None, "mag": None}
        self._prev_gyro = self._prev_accel = None
        self._gyro_latest = (0.0, 0.0, 0.0)
        self.origin = None
        self._baro_offset = None
        self._gps_fusing = False
        self._gps_hgt_started = False
        self._baro_started = False
        self._t_last = {"gps_pos": None, "gps_vel": None, "gps_hgt": None, "baro": None, "mag": None,
                        "gps_usable": None, "gps_data": None, "aiding": None}
        self._t_zero = 0
        self._zg_sum = [0.0, 0.0, 0.0]
        self._zg_dt = 0.0
        self._fake_pos = None
        self._t_fake = 0
        self._tan_inclination = None  # the field's, as measured, low-passed (_mag_heading_row)
        self._ratio = {"gps_pos": 0.0, "gps_vel": 0.0, "gps_hgt": 0.0, "baro": 0.0, "mag": 0.0}
        self.last_gps_fusion = None   # (validity time, filter time) of the last fused fix
        self._diag = [0.0] * N_STATES
        self._health_steps = 0
        self._stats = None
        self._flags_key = None
        self.flags = EstimatorFlags(landed=self._landed)
        self.counters.count_reset("explicit")

    def catch_up(self) -> None:
        """Run the filter step that ``predict(..., defer_filter=True)`` left pending, if any."""
        if self._filter_pending:
            self._filter_pending = False
            self._filter_step()

    def set_landed(self, landed: bool) -> None:
        """The vehicle is on the ground (PX4's !in_air: disarmed, or the land detector says so).
        While landed and at rest the filter fuses zero velocity, zero body rate and a held
        position (as EKF2 does with its land detector's at_rest) and runs the GPS drift checks.
        The default after construction is landed, as PX4 boots; tell it when it takes off."""
        self.catch_up()
        self._landed = bool(landed)

    # ---- inputs ----------------------------------------------------------------------------
    def predict(self, imu, dt: float, defer_filter: bool = False) -> None:
        """One IMU sample: ``imu.accel`` specific force m/s^2 and ``imu.gyro`` rad/s, body FRD,
        at ``imu.time_usec``; ``dt`` s since the previous sample.  Runs the output predictor and,
        every EKF2_PREDICT_US, the filter at the delayed horizon with every measurement due
        (``defer_filter``: that filter step waits for :meth:`catch_up`)."""
        if self._filter_pending:
            self.catch_up()
        t = imu.time_usec
        c = self.counters
        try:  # plain floats from here on (a numpy scalar would slow every operation after it)
            ax, ay, az = (float(x) for x in imu.accel)
            gx, gy, gz = (float(x) for x in imu.gyro)
            dt = float(dt)
        except (TypeError, ValueError):
            c.non_finite["imu"] += 1
            return
        if not math.isfinite(ax + ay + az + gx + gy + gz + dt):
            c.non_finite["imu"] += 1
            return
        if not dt > 0.0 or (self._t_imu is not None and t <= self._t_imu):
            c.out_of_order["imu"] += 1
            return
        if dt > MAX_IMU_DT_S:
            dt = MAX_IMU_DT_S
            c.count_reset("imu_gap")
        if self._ds is None:
            self._configure(dt)
        if self._prev_gyro is None:
            pgx, pgy, pgz, pax, pay, paz = gx, gy, gz, ax, ay, az
        else:
            (pgx, pgy, pgz), (pax, pay, paz) = self._prev_gyro, self._prev_accel
        h = 0.5 * dt  # trapezoidal delta angle and velocity of the interval ending at this sample
        dax, day, daz = (pgx + gx) * h, (pgy + gy) * h, (pgz + gz) * h
        dvx, dvy, dvz = (pax + ax) * h, (pay + ay) * h, (paz + az) * h
        self._prev_gyro, self._prev_accel = (gx, gy, gz), (ax, ay, az)
        self._gyro_latest = (gx, gy, gz)
        self._t_imu = t
        if self.aligned:
            self._out.update(t, dax, day, daz, dvx, dvy, dvz, dt)
        entry = self._ds.add(t, dax, day, daz, dvx, dvy, dvz, dt)
        if entry is None:
            return
        # rest detection and alignment on the interval means (once per filter period, not per sample)
        k = 1.0 / entry.dt
        (a0, a1, a2), (v0, v1, v2) = entry.dang, entry.dvel
        rate, force = (a0 * k, a1 * k, a2 * k), (v0 * k, v1 * k, v2 * k)
        still = entry.at_rest = self._rest.update(t, entry.dt, rate, force)
        if not self.aligned:
            if still:
                self._aligner.add_imu(rate, force)
            else:
                self._aligner.clear()
        self._imu_buf.append(entry)
        if self.aligned:
            self._out.push()
            if defer_filter:
                self._filter_pending = True
            else:
                self._filter_step()
        elif (still and self._rest.rest_us >= self._active.align_us and self._aligner.has_heading
              and len(self._imu_buf) == self._imu_buf.maxlen):
            self._align()

    def _configure(self, dt: float) -> None:
        """Size the down-sampler and the delayed horizon from the IMU period (as PX4 at init)."""
        cfg = self._active
        imu_us = dt * 1e6
        required = max(1, int(math.floor(cfg.predict_us / imu_us + 0.5)))
        period_us = required * imu_us
        length = int(math.ceil(cfg.horizon_us / period_us)) + 1
        self._ds = ImuDownSampler(required)
        self._imu_buf = deque(maxlen=max(2, length))
        self._out = OutputPredictor(self._imu_buf.maxlen, cfg.tau_vel, cfg.tau_pos)
        self._half_period_us = int(round(0.5 * period_us))
        self.filter_period_s = period_us * 1e-6

    def _queue(self, kind: str, time_usec: int, delay_us: int, buf: ObservationBuffer, item) -> bool:
        last = self._t_in[kind]
        if last is not None and time_usec < last:
            self.counters.out_of_order[kind] += 1
            return False
        self._t_in[kind] = time_usec
        if not buf.push(time_usec - delay_us - self._half_period_us, item):
            self.counters.out_of_order[kind] += 1
            return False
        return True

    def fuse_gps(self, fix) -> None:
        """Queue a GPS fix (:class:`~.types.GpsFix`) after its quality checks."""
        self.catch_up()
        try:  # a copy in plain floats: what is fused never holds a caller's numpy scalar
            vn, ve, vd = (float(x) for x in fix.vel_ned)
            fix = GpsFix(int(fix.time_usec), float(fix.lat_deg), float(fix.lon_deg), float(fix.alt_m), (vn, ve, vd),
                         float(fix.eph), float(fix.epv), float(fix.sacc), int(fix.satellites), int(fix.fix_type),
                         float(fix.pdop))
            values = (fix.lat_deg, fix.lon_deg, fix.alt_m, vn, ve, vd, fix.eph, fix.epv)
            finite = math.isfinite(sum(values)) and abs(fix.lat_deg) <= 90.0 and abs(fix.lon_deg) <= 180.0
        except (TypeError, ValueError, OverflowError):
            finite = False
        if not finite or not (fix.eph >= 0.0 and fix.epv >= 0.0) or math.isinf(fix.sacc) or math.isinf(fix.pdop):
            self.counters.non_finite["gps"] += 1
            return
        speed = math.sqrt(vn * vn + ve * ve + vd * vd)
        if speed > GPS_SPEED_LIMIT:
            self.counters.non_finite["gps"] += 1
            return
        self._rest.gps_speed(fix.time_usec, speed)
        at_rest = self._landed and self._rest.still
        usable = self._gps_checks.run(fix, at_rest, self._out.v[2] if self.aligned else 0.0)
        if self._gps_checks.last_failed:
            self.counters.quality += 1
        self._queue("gps", fix.time_usec, self._active.gps_delay_us, self._gps_buf, (fix, usable))

    def fuse_baro(self, sample) -> None:
        """Queue a barometer sample (:class:`~.types.BaroSample`): pressure hPa, else altitude m."""
        self.catch_up()
        try:
            p = float(sample.pressure_hpa)
            h = float(isa_pressure_altitude_m(p)) if (p == p and p > 0.0) else float(sample.altitude_m)
        except (TypeError, ValueError, ZeroDivisionError, OverflowError):
            p = h = NAN
        if not math.isfinite(h) or (p == p and not p > 0.0):
            self.counters.non_finite["baro"] += 1
            return
        if not self.aligned and self._rest.still:
            self._aligner.add_baro(h)
        self._queue("baro", sample.time_usec, self._active.baro_delay_us, self._baro_buf, h)

    def fuse_mag(self, sample) -> None:
        """Queue a magnetometer sample (:class:`~.types.MagSample`, gauss, body FRD)."""
        self.catch_up()
        try:
            mx, my, mz = (float(x) for x in sample.field)
            finite = math.isfinite(mx + my + mz)
        except (TypeError, ValueError):
            finite = False
        if not finite:
            self.counters.non_finite["mag"] += 1
            return
        if not self.aligned and self._rest.still:
            self._aligner.add_mag((mx, my, mz))
        self._queue("mag", sample.time_usec, self._active.mag_delay_us, self._mag_buf, (mx, my, mz))

    # ---- alignment -------------------------------------------------------------------------
    def _align(self) -> None:
        cfg = self._active
        ekf = self.ekf
        q, _, _, _ = self._aligner.attitude(self.cfg.declination)
        ekf.reset_state()
        ekf.set_attitude(q)
        ekf.time_us = self._imu_buf[0].time_us
        # gyro bias: the mean rate over the rest window (its standard error under EKF2_GYR_NOISE);
        # PX4 starts at zero and lets its zero-rate update converge
        rest_s = max(self._aligner.imu_samples * self._imu_buf[-1].dt, 1e-3)
        bg_sd = min(cfg.gyro_noise * math.sqrt(self.filter_period_s / rest_s), cfg.gyro_bias_init)
        ekf.bg = list(self._aligner.mean_gyro())
        tilt_var = max(cfg.tilt_init, 0.01) ** 2
        vel_var = max(cfg.gps_vel_noise, 0.01) ** 2
        ekf.set_variances(TH, (tilt_var, tilt_var, cfg.head_noise ** 2))
        ekf.set_variances(VEL, (vel_var, vel_var, 2.25 * vel_var))
        ekf.set_variances(POS, (cfg.gps_pos_noise ** 2, cfg.gps_pos_noise ** 2, cfg.baro_noise ** 2))
        ekf.set_variances(BG, (bg_sd ** 2,) * 3)
        ekf.set_variances(BA, (cfg.accel_bias_init ** 2,) * 3)
        ekf.set_variances(HB, (cfg.baro_noise ** 2,))
        self._baro_offset = self._aligner.mean_baro()
        self._out.reset(self._t_imu, ekf.q, ekf.v, ekf.p, [e.time_us for e in self._imu_buf])
        self._out.bg[:] = ekf.bg
        self._fake_pos = None
        self._t_zero = self._t_fake = ekf.time_us
        self.aligned = True
        self._aligner.clear()
        self._update_health(ekf.time_us)

    # ---- the filter step -------------------------------------------------------------------
    def _filter_step(self) -> None:
        cfg = self.cfg
        ekf = self.ekf
        e = self._imu_buf[0]
        dt = e.dt
        ekf.predict(e.dang, e.dvel, dt, (cfg.gyro_noise * dt) ** 2, (cfg.accel_noise * dt) ** 2,
                    (cfg.gyro_bias_noise * dt) ** 2, (cfg.accel_bias_noise * dt) ** 2,
                    cfg.hgt_bias_nsd ** 2 * dt, cfg.gyro_bias_lim, cfg.accel_bias_lim)
        td = ekf.time_us = e.time_us
        if len(self._gps_buf):
            item = self._gps_buf.pop(td)
            if item is not None:
                self._control_gps(td, item[0], *item[1])
        self._gps_timeouts(td)
        if len(self._baro_buf):
            item = self._baro_buf.pop(td)
            if item is not None:
                self._control_baro(td, item[1])
        if len(self._mag_buf):
            item = self._mag_buf.pop(td)
            if item is not None:
                self._control_mag(td, item[1])
        rest = self._landed and e.at_rest
        if rest or self._zg_dt:
            self._zero_updates(td, e, rest)
        if not self._gps_fusing:
            self._fake_position(td, rest)
        ekf.limit_biases(cfg.gyro_bias_lim, cfg.accel_bias_lim)
        self._update_health(td)
        if not self.aligned:  # a numerical failure reset the filter
            return
        self._out.correct(ekf.q, ekf.v, ekf.p, td, dt, ekf.bg, ekf.ba)
        self._stats = None

    # ---- GPS -------------------------------------------------------------------------------
    def _control_gps(self, td: int, t_valid: int, fix, usable: bool) -> None:
        cfg, ekf, last = self.cfg, self.ekf, self._t_last
        last["gps_data"] = td
        if not usable:
            if self._gps_fusing and last["gps_usable"] is not None and td - last["gps_usable"] > RESET_TIMEOUT_US:
                self._stop_gps()  # PX4: "GPS quality poor - stopping use"
            return
        last["gps_usable"] = td
        if self.origin is None:
            if not self._gps_checks.passed:
                return
            self.origin = make_origin(fix, ekf.p[2])
        n, e, d = local_ned(fix, self.origin)
        vel = fix.vel_ned
        ctrl = cfg.gps_ctrl
        vel_var = max(fix.sacc if fix.sacc == fix.sacc else 0.0, cfg.gps_vel_noise) ** 2
        pos_sd = max(fix.eph, cfg.gps_pos_noise)
        if pos_sd > cfg.noaid_noise:  # PX4: the only aiding source must keep constraining the attitude
            pos_sd = cfg.noaid_noise
        pos_var = pos_sd * pos_sd
        hgt_var = max(fix.epv, 1.5 * cfg.gps_pos_noise) ** 2
        if not self._gps_fusing:
            self._start_gps(td, n, e, d, vel, vel_var, pos_var, hgt_var)
            return
        c = self.counters
        if ctrl & GPS_CTRL_VEL:
            innov = [vel[0] - ekf.v[0], vel[1] - ekf.v[1], vel[2] - ekf.v[2]]
            var = [vel_var, vel_var, 2.25 * vel_var]
            s = ekf.innovation_variances(VEL, 3, var)
            g2 = cfg.gps_vel_gate ** 2
            r = [innov[i] * innov[i] / (g2 * s[i]) for i in range(3)]
            h_ok = r[0] <= 1.0 and r[1] <= 1.0
            v_ok = r[2] <= 1.0
            self._ratio_update("gps_vel", max(r))
            if h_ok and v_ok:
                fused = ekf.fuse_direct(VEL, 3, innov, var)
            elif h_ok:
                fused = ekf.fuse_direct(VEL, 2, innov[:2], var[:2])
            elif v_ok:
                fused = ekf.fuse_direct(VEL + 2, 1, innov[2:], var[2:])
            else:
                fused = False
            if not (h_ok and v_ok):
                c.rejected["gps_vel"] += 1
            if fused:
                c.fused["gps_vel"] += 1
                if h_ok:
                    last["gps_vel"] = td
        if ctrl & GPS_CTRL_HPOS:
            innov = [n - ekf.p[0], e - ekf.p[1]]
            s = ekf.innovation_variances(POS, 2, (pos_var, pos_var))
            g2 = cfg.gps_pos_gate ** 2
            r = max(innov[0] * innov[0] / (g2 * s[0]), innov[1] * innov[1] / (g2 * s[1]))
            self._ratio_update("gps_pos", r)
            if r <= 1.0 and ekf.fuse_direct(POS, 2, innov, (pos_var, pos_var)):
                c.fused["gps_pos"] += 1
                last["gps_pos"] = td
                self.last_gps_fusion = (t_valid, td)
            else:
                c.rejected["gps_pos"] += 1
        if ctrl & GPS_CTRL_HGT:
            self._fuse_height("gps_hgt", td, -d, hgt_var, cfg.baro_gate, reference=self._gps_is_height_ref())
        # persistent rejection: reset to GPS (PX4 shouldResetGpsFusion)
        t_pos, t_vel = last["gps_pos"], last["gps_vel"]
        pos_out = ctrl & GPS_CTRL_HPOS and (t_pos is None or td - t_pos > RESET_TIMEOUT_US)
        vel_out = not ctrl & GPS_CTRL_VEL or t_vel is None or td - t_vel > RESET_TIMEOUT_US
        pos_long = ctrl & GPS_CTRL_HPOS and (t_pos is None or td - t_pos > 2 * RESET_TIMEOUT_US)
        if (pos_out and vel_out) or pos_long:
            self._reset_horizontal_to_gps(td, n, e, vel, vel_var, pos_var)
            c.count_reset("gps_pos")

    def _start_gps(self, td, n, e, d, vel, vel_var, pos_var, hgt_var) -> None:
        """Start GPS fusion: velocity and horizontal position reset to the fix (PX4)."""
        ctrl = self.cfg.gps_ctrl
        if not ctrl & (GPS_CTRL_VEL | GPS_CTRL_HPOS):
            return
        self._reset_horizontal_to_gps(td, n, e, vel, vel_var, pos_var)
        if ctrl & GPS_CTRL_HGT:
            self._reset_height_source("gps_hgt", td, -d, hgt_var, reference=self._gps_is_height_ref())
        self._gps_fusing = True
        self._fake_pos = None

    def _reset_horizontal_to_gps(self, td, n, e, vel, vel_var, pos_var) -> None:
        ekf, ctrl, last = self.ekf, self.cfg.gps_ctrl, self._t_last
        dv = dp = None
        if ctrl & GPS_CTRL_VEL:
            dv = (vel[0] - ekf.v[0], vel[1] - ekf.v[1], vel[2] - ekf.v[2])
            ekf.v[:] = vel
            ekf.set_variances(VEL, (vel_var, vel_var, 2.25 * vel_var))
            last["gps_vel"] = td
        if ctrl & GPS_CTRL_HPOS:
            dp = (n - ekf.p[0], e - ekf.p[1], 0.0)
            ekf.p[0], ekf.p[1] = n, e
            ekf.set_variances(POS, (pos_var, pos_var))
            last["gps_pos"] = td
        self._out.shift(dv, dp)

    def _stop_gps(self) -> None:
        self._gps_fusing = False
        self._gps_hgt_started = False
        self._fake_pos = None

    def _gps_timeouts(self, td: int) -> None:
        last = self._t_last["gps_data"]
        if self._gps_fusing and last is not None and td - last > RESET_TIMEOUT_US:
            self._stop_gps()  # PX4: "GPS data stopped"

    # ---- height: barometer and GPS ---------------------------------------------------------
    def _gps_is_height_ref(self) -> bool:
        """GPS height is the reference when EKF2_HGT_REF says so, or when the barometer is off
        (EKF2_BARO_CTRL 0); the other height sensor is fused with the offset state."""
        return self._active.hgt_ref != HGT_REF_BARO or not self.cfg.baro_ctrl

    def _height_row(self, reference: bool):
        return ((POS + 2, -1.0),) if reference else ((POS + 2, -1.0), (HB, 1.0))

    def _reset_height_source(self, kind: str, td: int, height: float, var: float, reference: bool) -> None:
        """Start (or restart) a height source: the reference moves the height, the other one
        its offset state, so that its innovation is zero."""
        ekf = self.ekf
        if reference:
            dz = -height - ekf.p[2]
            ekf.p[2] = -height
            ekf.set_variances(POS + 2, (var,))
            self._out.shift(None, (0.0, 0.0, dz))
        else:
            ekf.hb = height + ekf.p[2]
            ekf.set_variances(HB, (var + float(ekf.P[POS + 2, POS + 2]),))
        self._t_last[kind] = td
        if kind == "gps_hgt":
            self._gps_hgt_started = True
        else:
            self._baro_started = True

    def _fuse_height(self, kind: str, td: int, height: float, var: float, gate: float, reference: bool) -> None:
        ekf, c = self.ekf, self.counters
        started = self._gps_hgt_started if kind == "gps_hgt" else self._baro_started
        if not started:
            self._reset_height_source(kind, td, height, var, reference)
            return
        if reference:  # a direct observation of the down position: -height
            innov = -height - ekf.p[2]
            s = float(ekf.P[POS + 2, POS + 2]) + var
            ratio = innov * innov / (gate * gate * s)
            fused = ratio <= 1.0 and ekf.fuse_direct(POS + 2, 1, (innov,), (var,))
        else:
            innov = height - (ekf.hb - ekf.p[2])
            row = self._height_row(reference)
            s = ekf.scalar_innovation_variance(row, var)
            ratio = innov * innov / (gate * gate * s)
            fused = ratio <= 1.0 and ekf.fuse_scalar(row, innov, var)
        self._ratio_update(kind, ratio)
        if fused:
            c.fused[kind] += 1
            self._t_last[kind] = td
            return
        c.rejected[kind] += 1
        t = self._t_last[kind]
        if t is not None and td - t > HGT_TIMEOUT_US:  # failing for too long: this sensor defines it now
            self._reset_height_source(kind, td, height, var, reference)
            c.count_reset(kind)

    def _control_baro(self, td: int, h: float) -> None:
        cfg = self.cfg
        if not cfg.baro_ctrl:
            return
        if self._baro_offset is None:
            self._baro_offset = h + self.ekf.p[2]
        self._fuse_height("baro", td, h - self._baro_offset, cfg.baro_noise ** 2, cfg.baro_gate,
                          reference=not self._gps_is_height_ref())

    # ---- magnetometer heading ----------------------------------------------------------------
    def _control_mag(self, td: int, m) -> None:
        ekf, cfg, c = self.ekf, self.cfg, self.counters
        row = self._mag_heading_row(m)
        if row is None:
            c.rejected["mag"] += 1
            return
        coeffs, heading = row
        innov = wrap_pi(cfg.declination - heading)
        var = cfg.head_noise ** 2
        pht, s = ekf.row3_innovation_variance(TH, coeffs, var)
        ratio = innov * innov / (cfg.hdg_gate ** 2 * s)
        self._ratio_update("mag", ratio)
        if ratio <= 1.0 and ekf.fuse_row3(pht, s, innov, frozen=2):
            c.fused["mag"] += 1
            self._t_last["mag"] = td
        else:
            c.rejected["mag"] += 1

    def _mag_heading_row(self, m):
        """The field's heading in the filter's NED frame, atan2(m_E, m_N) of R m, and the row H of
        the observed yaw error on (dtheta_N, dtheta_E, dtheta_D):

            d - heading = dtheta_D - tan(I) (cos(d) dtheta_N + sin(d) dtheta_E),

        with I the inclination: the estimated tilt projects the field, so a tilt error about the
        field's horizontal direction turns the heading by tan(I) times it (2.1 at 64 deg).  A
        yaw-only row would put that tilt error, which an accelerometer bias makes unobservable in
        level flight at constant heading, into the heading for good.  The tilt gains are zeroed
        (PX4's update_tilt = false): a magnetic disturbance or a wrong declination must not tilt the
        vehicle; the row still gives the heading its true uncertainty and its correlation with the
        tilt, through which GPS velocity corrects the heading in flight.  (Measured on the synthetic
        flight at constant heading, tests/test_estimation.py's realistic(), seeds 1-3: heading p95
        2.40 / 4.24 / 0.82 deg against 3.14 / 4.85 / 1.21 deg with a yaw-only row; tilt 1.51 /
        2.69 / 0.62 against 2.15 / 2.76 / 0.62 deg.)

        The row is the field's expected one: its horizontal direction the declination d, tan(I) the
        measured one low-passed, never this sample's own horizontal components.  Those carry the
        noise that makes the innovation, and a row that is built from them correlates with it: the
        update then has a mean, not zero.  The term -tan(I) sin(d) dtheta_E became
        -m_D m_E / |m_h|^2, with m_E noisy in the same way as the heading.  On white magnetometer
        noise alone, 3 mgauss (sim_bridge --sensors raw-gz), that bias walked the pitch-gyro
        bias to -1.3e-4 rad/s, and the x accelerometer bias to -0.07 m/s^2 in 60 s, with both of
        them zero in truth: a tilt error of 0.44 deg that grew as long as the flight lasted (EKF2
        0.04 deg on the same sensors)."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self.ekf.R
        mn = r00 * m[0] + r01 * m[1] + r02 * m[2]
        me = r10 * m[0] + r11 * m[1] + r12 * m[2]
        md = r20 * m[0] + r21 * m[1] + r22 * m[2]
        bh2 = mn * mn + me * me
        if bh2 < MAG_MIN_HORIZONTAL_GAUSS ** 2:
            return None
        tan_i = md / math.sqrt(bh2)
        lp = self._tan_inclination
        self._tan_inclination = lp = tan_i if lp is None else lp + MAG_INCLINATION_LP * (tan_i - lp)
        d = self.cfg.declination
        return (-lp * math.cos(d), -lp * math.sin(d), 1.0), math.atan2(me, mn)

    # ---- at rest and without aiding ----------------------------------------------------------
    def _zero_updates(self, td: int, e, rest: bool) -> None:
        """PX4's ZeroGyroUpdate and ZeroVelocityUpdate while landed and at rest (every 0.2 s)."""
        if not rest:
            self._zg_sum = [0.0, 0.0, 0.0]
            self._zg_dt = 0.0
            return
        s = self._zg_sum
        for i in range(3):
            s[i] += e.dang[i]
        self._zg_dt += e.dt
        if td - self._t_zero < ZERO_UPDATE_US:
            return
        self._t_zero = td
        ekf, cfg = self.ekf, self.cfg
        if self._zg_dt > 0.0:
            rate = [x / self._zg_dt for x in s]
            var = max(cfg.gyro_noise, 1e-4) ** 2
            ekf.fuse_direct(BG, 3, [rate[i] - ekf.bg[i] for i in range(3)], (var, var, var))
        self._zg_sum = [0.0, 0.0, 0.0]
        self._zg_dt = 0.0
        if not self._gps_fusing:
            ekf.fuse_direct(VEL, 3, [-ekf.v[0], -ekf.v[1], -ekf.v[2]], (ZUPT_VAR,) * 3)

    def _fake_position(self, td: int, rest: bool) -> None:
        """PX4's fake position fusion: hold the last known horizontal position while nothing aids."""
        if td - self._t_fake < ZERO_UPDATE_US:
            return
        self._t_fake = td
        ekf = self.ekf
        if self._fake_pos is None:
            self._fake_pos = (ekf.p[0], ekf.p[1])
        if rest:
            var = 0.01 ** 2
        elif not self._landed:
            var = max(self.cfg.noaid_noise, 1.0) ** 2
        else:
            var = 0.5 ** 2
        innov = [self._fake_pos[0] - ekf.p[0], self._fake_pos[1] - ekf.p[1]]
        s = ekf.innovation_variances(POS, 2, (var, var))
        g2 = FAKE_POS_GATE ** 2
        if max(innov[0] ** 2 / (g2 * s[0]), innov[1] ** 2 / (g2 * s[1])) < (100.0 / FAKE_POS_GATE) ** 2:
            ekf.fuse_direct(POS, 2, innov, (var, var))

    # ---- health ----------------------------------------------------------------------------
    def _ratio_update(self, kind: str, ratio: float) -> None:
        self._ratio[kind] += RATIO_SMOOTHING * (min(ratio, 100.0) - self._ratio[kind])

    def _update_health(self, td: int) -> None:
        ekf = self.ekf
        d = ekf.variances()
        state_sum = sum(ekf.q) + sum(ekf.v) + sum(ekf.p) + sum(ekf.bg) + sum(ekf.ba) + ekf.hb
        if not math.isfinite(sum(d) + state_sum):
            self._numerical_failure()
            return
        self._health_steps += 1
        if self._health_steps % VAR_LIMIT_EVERY == 0 or min(d) < 0.0:
            for start, n, lo, hi in VAR_LIMITS:  # PX4 constrainStateVariances, and a negative one reset
                for i in range(start, start + n):
                    if not lo <= d[i] <= hi:
                        if d[i] < 0.0:
                            self.counters.count_reset("covariance")
                            ekf.set_variances(i, (lo,))
                        else:
                            ekf.P[i, i] = min(max(d[i], lo), hi)
                        d[i] = float(ekf.P[i, i])
        self._diag = d
        last, cfg, ratio = self._t_last, self.cfg, self._ratio
        aiding = last["gps_pos"]
        if last["gps_vel"] is not None and (aiding is None or last["gps_vel"] > aiding):
            aiding = last["gps_vel"]
        dead_reckoning = aiding is None or td - aiding > cfg.noaid_timeout_us
        v = ekf.v
        gps_pos = self._gps_fusing and bool(cfg.gps_ctrl & GPS_CTRL_HPOS)
        gps_vel = self._gps_fusing and bool(cfg.gps_ctrl & GPS_CTRL_VEL)
        gps_hgt, baro, mag = self._gps_hgt_started, self._baro_started, last["mag"] is not None
        reason = ""
        if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > MAX_SPEED * MAX_SPEED or d[POS] > 1e5 or d[POS + 1] > 1e5:
            reason = "diverged"
        elif gps_pos and ratio["gps_pos"] > 1.0:
            reason = "innovations: gps_pos"
        elif gps_vel and ratio["gps_vel"] > 1.0:
            reason = "innovations: gps_vel"
        elif gps_hgt and ratio["gps_hgt"] > 1.0:
            reason = "innovations: gps_hgt"
        elif baro and ratio["baro"] > 1.0:
            reason = "innovations: baro"
        elif mag and ratio["mag"] > 1.0:
            reason = "innovations: mag"
        key = (True, self._rest.still, self._landed, self._gps_checks.passed, self.origin is not None,
               gps_pos, gps_vel, gps_hgt, baro, mag, dead_reckoning, not reason, reason)
        if key != self._flags_key:
            self._flags_key = key
            self.flags = EstimatorFlags(*key)

    def _numerical_failure(self) -> None:
        """A non-finite state or covariance (never from the inputs, which are checked): start over."""
        landed = self._landed
        self.reset()
        self._landed = landed
        self.counters.count_reset("numerical")
        self.flags = EstimatorFlags(landed=landed, healthy=False, reason="numerical failure: reset, not aligned")

    # ---- output ----------------------------------------------------------------------------
    def output(self) -> Estimate:
        """The state at the newest IMU sample (see :class:`~.types.Estimate`)."""
        ekf = self.ekf
        if not self.aligned:
            flags = self.flags
            if flags.aligned or flags.at_rest != self._rest.still or flags.landed != self._landed:
                flags = self.flags = EstimatorFlags(aligned=False, at_rest=self._rest.still, landed=self._landed,
                                                    gps_checks_passed=self._gps_checks.passed,
                                                    reason=flags.reason if not flags.aligned else "not aligned")
            t = self._t_imu or 0
            return Estimate(t, ekf.time_us, None, NAN3, NAN3, NAN3, NAN, NAN, NAN3, NAN3, NAN3, NAN3,
                            NAN, NAN, self.origin, flags)
        out = self._out
        bg = ekf.bg
        w = self._gyro_latest
        m = Measurement(vec_ned_to_nwu(out.p), vec_ned_to_nwu(out.v), quat_ned_to_nwu(out.q),
                        rates_frd_to_flu((w[0] - bg[0], w[1] - bg[1], w[2] - bg[2])))
        s = self._stats
        if s is None:
            s = self._stats = self._statistics()
        return Estimate(self._t_imu, ekf.time_us, m, s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8],
                        ekf.hb, s[9], self.origin, self.flags)

    def _statistics(self):
        d = [math.sqrt(x) if x > 0.0 else 0.0 for x in self._diag]
        ekf = self.ekf
        return ((d[6], d[7], d[8]), (d[3], d[4], d[5]), (d[0], d[1], d[2]), math.hypot(d[0], d[1]), d[2],
                rates_frd_to_flu(tuple(ekf.bg)), (d[9], d[10], d[11]), vec_frd_to_flu(tuple(ekf.ba)),
                (d[12], d[13], d[14]), d[15])

    # ---- diagnostics -----------------------------------------------------------------------
    def covariance(self) -> np.ndarray:
        """A copy of the error covariance at the delayed horizon (NED / FRD, ekf.STATE_NAMES order)."""
        return self.ekf.P.copy()

    def delayed_state_ned(self):
        """(time us, q FRD->NED, v NED, p NED) of the filter at the delayed horizon."""
        ekf = self.ekf
        return ekf.time_us, ekf.q, tuple(ekf.v), tuple(ekf.p)

    def output_state_ned(self):
        """(time us, q FRD->NED, v NED, p NED) of the output predictor (the present)."""
        out = self._out
        return out.time_us, out.q, tuple(out.v), tuple(out.p)

    def innovation_ratios(self) -> dict:
        """Low-passed innovation test ratios per sensor (1 = at the gate)."""
        return dict(self._ratio)

    @property
    def horizon_us(self) -> int:
        """Newest IMU sample time minus the filter's time (0 before aligned)."""
        return (self._t_imu - self.ekf.time_us) if self.aligned else 0

    def gps_check_failures(self, enabled_only: bool = False) -> list:
        """The GPS checks the last fix failed (``enabled_only``: those EKF2_GPS_CHECK enables)."""
        return self._gps_checks.failing_enabled() if enabled_only else self._gps_checks.failing()


__all__ = ["Estimator"]
