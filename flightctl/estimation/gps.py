"""GPS quality checks before use (PX4's runGnssChecks, EKF2_GPS_CHECK) and the local origin from
the first good fix (PX4's initReference).

A fix fails when its fix type is below 3-D, or any check enabled in EKF2_GPS_CHECK fails:
satellites < EKF2_REQ_NSATS, PDOP > EKF2_REQ_PDOP, eph > EKF2_REQ_EPH, epv > EKF2_REQ_EPV, speed
accuracy > EKF2_REQ_SACC, and at rest the low-passed (10 s) position drift rate and speed against
EKF2_REQ_HDRIFT / EKF2_REQ_VDRIFT; bit 8 compares the low-passed GPS and estimated vertical
velocities.  Unknown PDOP or speed accuracy (NaN) passes its check (HIL_GPS carries neither; PX4
SITL fills in 0 and 0.25 m/s).  The checks must pass continuously for EKF2_REQ_GPS_H before they
are latched as passed; from then on a fix is used when the last failure is at least half that old,
and a failing fix is skipped (PX4 gps_control.cpp).

The origin: horizontally the latitude and longitude of the first fix after the checks passed;
vertically the altitude AMSL of z = 0, the fix's altitude plus the filter's down position at that
fix's time (PX4's _gps_alt_ref = gps.alt + pos(2)).  Local positions come from
flightctl.frames.geodetic_to_ned about it.
"""
from __future__ import annotations

import math

from flightctl.estimation.params import (GPS_CHECK_HACC, GPS_CHECK_HDRIFT, GPS_CHECK_HSPD, GPS_CHECK_NSATS,
                                         GPS_CHECK_PDOP, GPS_CHECK_SACC, GPS_CHECK_VACC, GPS_CHECK_VDRIFT,
                                         GPS_CHECK_VSPD)
from flightctl.frames import Home, geodetic_to_ned

DRIFT_FILTER_TAU_S = 10.0
CHECK_NAMES = ("fix", "nsats", "pdop", "hacc", "vacc", "sacc", "hdrift", "vdrift", "hspeed", "vspeed")
_CHECK_BITS = (("nsats", GPS_CHECK_NSATS), ("pdop", GPS_CHECK_PDOP), ("hacc", GPS_CHECK_HACC),
               ("vacc", GPS_CHECK_VACC), ("sacc", GPS_CHECK_SACC), ("hdrift", GPS_CHECK_HDRIFT),
               ("vdrift", GPS_CHECK_VDRIFT), ("hspeed", GPS_CHECK_HSPD), ("vspeed", GPS_CHECK_VSPD))


class GpsChecks:
    """PX4's pre-flight and in-flight GPS checks, with their health timing."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.passed = False          # latched after EKF2_REQ_GPS_H of passing checks
        self.last_failed = False     # the last fix failed a check (not merely: not healthy long enough)
        self.last_fail_us = None
        self.last_pass_us = None
        self.failures: dict = dict.fromkeys(CHECK_NAMES, False)
        self._prev = None            # (time, lat, lon, alt) of the previous fix
        self._drift = [0.0, 0.0, 0.0]
        self._vel_filt = [0.0, 0.0]
        self._vd_diff = 0.0

    def run(self, fix, at_rest: bool, vd_estimate: float) -> bool:
        """Check one fix; True when it may be used (see the module text)."""
        cfg, fl = self.cfg, self.failures
        t = fix.time_usec
        fl["fix"] = fix.fix_type < 3
        fl["nsats"] = fix.satellites < cfg.req_nsats
        fl["pdop"] = fix.pdop > cfg.req_pdop          # NaN compares False: passes
        fl["hacc"] = not fix.eph <= cfg.req_eph
        fl["vacc"] = not fix.epv <= cfg.req_epv
        fl["sacc"] = fix.sacc > cfg.req_sacc           # NaN passes
        dt = 0.001 if self._prev is None else min(max((t - self._prev[0]) * 1e-6, 0.001), DRIFT_FILTER_TAU_S)
        k = dt / DRIFT_FILTER_TAU_S
        if at_rest:
            if self._prev is not None:
                n, e, d = geodetic_to_ned(fix.lat_deg, fix.lon_deg, fix.alt_m,
                                          Home(self._prev[1], self._prev[2], self._prev[3]))
                lim = (10.0 * cfg.req_hdrift, 10.0 * cfg.req_hdrift, 10.0 * cfg.req_vdrift)
                rate = (n / dt, e / dt, d / dt)
                for i in range(3):
                    r = min(max(rate[i], -lim[i]), lim[i])
                    self._drift[i] = r * k + self._drift[i] * (1.0 - k)
            fl["hdrift"] = math.hypot(self._drift[0], self._drift[1]) > cfg.req_hdrift
            fl["vdrift"] = abs(self._drift[2]) > cfg.req_vdrift
            hl = 10.0 * cfg.req_hdrift
            for i in range(2):
                vel = min(max(fix.vel_ned[i], -hl), hl)
                self._vel_filt[i] = vel * k + self._vel_filt[i] * (1.0 - k)
            fl["hspeed"] = math.hypot(*self._vel_filt) > cfg.req_hdrift
        else:  # moving or flying: these checks pass (PX4: in air), and their filters restart
            fl["hdrift"] = fl["vdrift"] = fl["hspeed"] = False
            self._drift = [0.0, 0.0, 0.0]
            self._vel_filt = [0.0, 0.0]
        self._prev = (t, fix.lat_deg, fix.lon_deg, fix.alt_m)
        vlim = 10.0 * cfg.req_vdrift
        diff = min(max(fix.vel_ned[2] - vd_estimate, -vlim), vlim)
        self._vd_diff = diff * k + self._vd_diff * (1.0 - k)
        fl["vspeed"] = abs(self._vd_diff) > cfg.req_vdrift

        failed = bool(self.failing_enabled())
        self.last_failed = failed
        if self.last_fail_us is None:  # PX4: assume failed the first time through
            self.last_fail_us = t
        if failed:
            self.last_fail_us = t
            return False
        self.last_pass_us = t
        healthy_for = t - self.last_fail_us
        if healthy_for >= cfg.req_gps_health_us:
            self.passed = True
        return healthy_for >= cfg.req_gps_health_us // 2

    def failing(self) -> list:
        """Names of the checks that failed on the last fix (enabled or not)."""
        return [name for name, bad in self.failures.items() if bad]

    def failing_enabled(self) -> list:
        """Names of the checks that failed on the last fix and that EKF2_GPS_CHECK enables (the
        fix type always)."""
        fl, mask = self.failures, self.cfg.gps_check
        return (["fix"] if fl["fix"] else []) + [name for name, bit in _CHECK_BITS if fl[name] and mask & bit]


def make_origin(fix, down_m: float) -> Home:
    """PX4's initReference: the fix's latitude and longitude, and the altitude AMSL of z = 0."""
    return Home(fix.lat_deg, fix.lon_deg, fix.alt_m + down_m)


def local_ned(fix, origin: Home):
    """The fix's position in the local NED frame about ``origin`` (m)."""
    return geodetic_to_ned(fix.lat_deg, fix.lon_deg, fix.alt_m, origin)
