"""The land detector: is the vehicle on the ground?  PX4's MulticopterLandDetector, in our terms.

Pure: the state estimate, the thrust commanded and the reference are handed in with the time.
Three states, each entered only after its condition has held for a third of LNDMC_TRIG_TIME and
left at once (PX4's hysteresis), each implying the one before:

- **ground contact**: low thrust (below LND_LOW_THR of hover), a descent commanded or already
  maybe landed, no vertical movement (|v_z| below LNDMC_Z_VEL_MAX, 2.5 times that once landed,
  or else the rate of the estimated height below it: PX4's z_deriv test, for a vertical
  velocity estimate that an impact has biased while the height, held by its sensors, stays put),
  no horizontal movement (|v_xy| below LNDMC_XY_VEL_MAX);
- **maybe landed**: ground contact, minimum thrust (below LND_MIN_THR of hover), no rotation
  (roll/pitch rate below LNDMC_ROT_MAX, 2.5 times that once landed);
- **landed**: maybe landed, held.

Disarmed, the vehicle is landed (its motors are off). No height enters anywhere: a vehicle on
legs 5.5 cm above the ground, or on an uneven field, is landed when it rests, and in the air when
it flies, whatever its height.  The flight loop reads this for arming, takeoff, the end of a
landing (auto-disarm after COM_DISARM_LAND), a ground station's disarm, the freeze of adaptation
and the state-loss and signal decisions.

PX4 also detects free fall from the accelerometer and relaxes the thrust thresholds with its
hover-thrust estimate; ODOMETRY carries no specific force and our controllers know their hover
thrust (VEH_MASS g), so neither is modelled.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.constants import GRAVITY_MPS2
from flightctl.geometry import motor_curve_from_params

WIDEN_WHEN_LANDED = 2.5   # PX4: thresholds widen once landed, against a false take-off
DESCENT_FACTOR = 1.1      # PX4: a descent is commanded at 1.1 LNDMC_Z_VEL_MAX or faster
HEIGHT_RATE_TAU_S = 0.1   # s: the low-pass on the height's rate (EKF2 hands PX4's detector its z_deriv)
HEIGHT_RATE_GAP_S = 0.05  # s: a longer gap between low-thrust steps restarts the rate from v_z


class _Hysteresis:
    """False -> true after the condition held for ``delay_s``; true -> false at once (PX4's
    systemlib::Hysteresis with a rising delay only)."""

    def __init__(self, state: bool, delay_s: float):
        self.state, self.delay_s = state, delay_s
        self._since = None

    def update(self, condition: bool, t: float) -> bool:
        if not condition:
            self.state, self._since = False, None
        elif not self.state:
            if self._since is None:
                self._since = t
            if t - self._since >= self.delay_s:
                self.state = True
        return self.state


@dataclass(frozen=True, slots=True)
class LandState:
    ground_contact: bool
    maybe_landed: bool
    landed: bool


_IN_AIR = LandState(False, False, False)  # what update() returns while the thrust rules out contact


class LandDetector:
    """See the module docstring; ``params`` are flightctl's (LNDMC_, LND_, VEH_MASS, the MOT_ curve)."""

    def __init__(self, params, landed: bool = True):
        self.apply_params(params)
        self.reset(landed)

    def apply_params(self, params) -> None:
        self.z_vel_max = float(params["LNDMC_Z_VEL_MAX"])
        self.xy_vel_max = float(params["LNDMC_XY_VEL_MAX"])
        self.rot_max = math.radians(float(params["LNDMC_ROT_MAX"]))
        self.trig_time = float(params["LNDMC_TRIG_TIME"])
        self.motor = motor_curve_from_params(params)
        self.total_thrust = self.motor.total_thrust  # N: the rotors' commanded thrust (flightctl.geometry)
        hover_total = float(params["VEH_MASS"]) * GRAVITY_MPS2
        self.low_thrust = float(params["LND_LOW_THR"]) * hover_total   # N, total
        self.min_thrust = float(params["LND_MIN_THR"]) * hover_total
        for h in getattr(self, "_hysteresis", ()):
            h.delay_s = self.trig_time / 3.0

    def reset(self, landed: bool = True) -> None:
        """Start landed (a vehicle that boots on the ground) or in the air (an airborne start)."""
        delay = self.trig_time / 3.0
        self._contact = _Hysteresis(landed, delay)
        self._maybe = _Hysteresis(landed, delay)
        self._landed = _Hysteresis(landed, delay)
        self._hysteresis = (self._contact, self._maybe, self._landed)
        self.state = LandState(landed, landed, landed)
        self._height = self._height_t = None  # the last low-thrust step's height (m, up) and time
        self.height_rate = 0.0                # m/s, up: the estimated height's rate, low-passed

    def _update_height_rate(self, t: float, z: float, vz: float) -> float:
        """The rate of the estimated height (PX4's z_deriv), a first-order low-pass of its finite
        difference, tracked only on low-thrust steps (the in-flight fast path skips it): after a
        gap, or from a non-finite value, it restarts from the velocity estimate."""
        last_t = self._height_t
        if last_t is None or not 0.0 < t - last_t <= HEIGHT_RATE_GAP_S or not math.isfinite(self.height_rate):
            self.height_rate = vz
        else:
            dt = t - last_t
            self.height_rate += ((z - self._height) / dt - self.height_rate) * min(1.0, dt / HEIGHT_RATE_TAU_S)
        self._height, self._height_t = z, t
        return self.height_rate

    def update(self, t: float, armed: bool, measurement, thrust_n: float, reference_climb_mps: float) -> LandState:
        """One step at time ``t`` (s): the estimate (NWU velocity, FLU rates), the total thrust
        commanded (N) and the reference's vertical velocity (m/s, up)."""
        if armed and thrust_n > self.low_thrust:
            # no ground contact at this thrust: every stage falls at once (the common case in flight)
            if self.state is not _IN_AIR:
                for h in self._hysteresis:
                    h.update(False, t)
                self.state = _IN_AIR
            return _IN_AIR
        landed_now = self._landed.state
        if not armed:
            contact = maybe = True
        else:
            vx, vy, vz = measurement.velocity
            wx, wy, _ = measurement.rates
            widen = WIDEN_WHEN_LANDED if landed_now else 1.0
            descending = reference_climb_mps <= -DESCENT_FACTOR * self.z_vel_max
            z_vel_max = self.z_vel_max * widen
            height_rate = self._update_height_rate(t, measurement.position[2], vz)
            contact = (thrust_n <= self.low_thrust
                       and (descending or self._maybe.state or landed_now)
                       and (abs(vz) < z_vel_max or abs(height_rate) < z_vel_max)
                       and math.hypot(vx, vy) < self.xy_vel_max)
            maybe = (thrust_n <= self.min_thrust and math.hypot(wx, wy) < self.rot_max * widen)
        contact = self._contact.update(contact, t)
        maybe = self._maybe.update(maybe and contact, t)
        landed = self._landed.update(maybe, t)
        if not armed:  # disarmed: landed at once (PX4: !_armed makes every state true)
            self._contact.state = self._maybe.state = self._landed.state = True
            contact = maybe = landed = True
        self.state = LandState(contact, maybe, landed)
        return self.state
