"""The flight loop: one flight step for every way of flying, over a transport.

:class:`FlightLoop` flies a vehicle through a transport (flightctl.transport): over MAVLink
(:class:`flightctl.vehicle_io.MavlinkVehicle`, what ``flightctl`` flies) or in process
(``sim_bridge.harness``, what the reproduction, the campaigns and the realistic-sensor figures
fly).  Both go through the same code from "a state sample arrived" to "rotor commands leave":

1. the transport's items newer than the last one answered become state samples through the state
   source (flightctl.state_source, EST_SOURCE: our estimator on the raw sensors, an external
   ODOMETRY, or the truth); a sensor sample without a state yet (the estimator aligning) is
   answered at once, disarmed; truth items score the flight (flightctl.state_source.TruthScore);
   the input guard (flightctl.guards.SampleGuard) keeps the newest acceptable state sample;
2. ``dt`` from the samples' own clock, clamped; the setpoint sampled once from what the current
   mode flies (a Reference, handed to the controller);
3. the guarded controller step (flightctl.guards.guarded_step): adaptation frozen while the
   vehicle is on the ground or not flying, a non-finite state reset, the commands made finite and
   in [0, 1];
4. the mode machine (flightctl.modes) after the step: takeoff done, mission or landing ended;
   motors at zero unless flying;
5. one answer per sample (the transport); then what the answer did not need: the estimator's
   filter step for this sample (``state_source.after_command``: its correction reaches the next
   sample's output), statistics, the truth score, the log and the step observers.

The flight mode is the mode machine's; the loop gives it the facts, carries out each transition
(trajectory, controller reset, motors) and reports it: events log, STATUSTEXT, stderr.  Watchdogs
run on the transport's clock (wall clock over MAVLink, simulated time in process):

- state: no accepted sample for FS_STATE_T -> the mode machine's state-loss decision; in
  FAILSAFE the loop sends, at the control rate, equal rotor commands at hover thrust for FS_HOLD_T
  and then FS_DESC_THR of it (time_usec: the last sample's, so a real-time simulator applies them
  and still takes the answers to its next samples);
  no sample for FS_LOST_T (or the transport says the vehicle is gone) -> motors to zero, the
  loop ends with ``vehicle_lost``.
- ground station: no HEARTBEAT from the admitted GCS for FS_GCS_T -> FS_GCS_ACT.
- :meth:`FlightLoop.request_stop` (SIGINT/SIGTERM): FS_TERM_ACT.
"""
from __future__ import annotations

import math
import os
import re
import sys
import time
from dataclasses import dataclass
from typing import Callable, Optional

from flightctl.control.quad import QuadController
from flightctl import frames
from flightctl.constants import ACCEL_RANGE_MPS2, GRAVITY_MPS2
from flightctl.estimation.params import declination_warning
from flightctl.guards import SampleGuard, guarded_step, hover_commands
from flightctl.land_detector import LandDetector
from flightctl.link import LinkClosedError, mavlink
from flightctl.loop_stats import LoopStats
from flightctl.missions import (ENDS_ON_GROUND_M, HoldHere, LandHere, land_ramp_s, Shifted, Translated, Truncated,
                                resolve_at_start, takeoff_trajectory)
from flightctl.modes import (FORCED_IN_AIR, Facts, Mode, ModeMachine, arming_refusal, is_airborne_start,
                             level_and_still, parameter_problems)
from flightctl.sensor_input import SensorSample, TruthSample, UnusableSample
from flightctl.trajectory import Envelope
from flightctl.state_source import TruthScore, make_source

VEHICLE_WAIT_S = 15.0       # how long to wait for the vehicle at start
HEARTBEAT_PERIOD_S = 1.0
STOP_GRACE_S = 0.25         # after motors to zero on a signal: answer one more sample, or wait this long
ALARM_PERIOD_S = 1.0        # a repeating numerical alarm is sent at most this often
ALIVE_CHECK_S = 0.1
LIFTOFF_CLIMB_M = 0.1      # a ground start adapts nothing until the vehicle has climbed this far from its rest
AUTO_ARM_RETRY_S = 0.5      # a ground start whose arming is refused tries again this often ...
AUTO_ARM_WAIT_S = 60.0      # ... for this long (flight time), then gives up
# the failsafe's hover thrust, learned from the accelerometer (_failsafe_thrust): the fraction of the
# error taken per sample (about 0.2 s at 250 Hz), the specific force below which there is nothing to
# learn from (falling free), and the bounds of the correction to VEH_MASS's hover thrust
FAILSAFE_LEARN_GAIN = 0.02
FAILSAFE_MIN_FORCE_G = 0.2
FAILSAFE_SCALE_MIN, FAILSAFE_SCALE_MAX = 0.1, 2.0
# ... and at rest on the ground: specific force within this of 1 g, rates below this (COM_DISARM_LAND long)
FAILSAFE_REST_G, FAILSAFE_REST_RADPS = 0.05, 0.05
NOT_AT_REST_WARN_US = 2_000_000   # the estimator unaligned and the vehicle moving this long: said once
SEVERITY = {Mode.FAILSAFE: mavlink.MAV_SEVERITY_CRITICAL, Mode.LAND: mavlink.MAV_SEVERITY_WARNING,
            Mode.HOLD: mavlink.MAV_SEVERITY_WARNING}
ZERO4 = [0.0, 0.0, 0.0, 0.0]
_MISSION = Mode.MISSION  # a plain global on the per-step path (an Enum member's attribute costs 0.2 us)
LANDING_PHASE_M = 0.5  # a mission that ends on the ground is landing once its reference is this low (m, up from home)
STEP_KIND = {"ekf": "sensors", "odometry": "odometry", "truth": "truth"}


@dataclass
class LoopOptions:
    lockstep: bool = False
    rate_hz: float = 1000.0          # the control rate flown (dt of the first step, deadline)
    quiet: bool = False
    artificial_delay_s: float = 0.0  # test hook: extra compute time per step
    auto_arm: bool = True            # ground start: arm and take off at the first sample
    progress_period_s: float = 5.0   # stderr progress line every this many flight seconds
    then: str = "hold"               # a mission that ends in the air: "hold" at its last point, or "land"
    truth_origin: Optional[object] = None  # frames.Home: the simulator's home, when known (a bundled sim_bridge)


def default_controller(params):
    """The NN + DO controller of the parameters (flightctl.control.quad)."""
    return QuadController(params)


class _ForwardTime:
    """Seconds on the samples' clock since ``start``, summing its forward steps only: a
    simulator's clock may go back (restarted), and its samples must still age what they time."""

    __slots__ = ("start", "prev", "seconds")

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.start = self.prev = None
        self.seconds = 0.0

    def since(self, start_us: int, t_us: int) -> float:
        if self.start != start_us:  # a new start: counting begins again
            self.start = self.prev = start_us
            self.seconds = 0.0
        if t_us > self.prev:
            self.seconds += (t_us - self.prev) * 1e-6
        self.prev = t_us
        return self.seconds


def _say(text: str, options) -> None:
    """A line on stderr; a terminal that is gone (closed after a SIGHUP: EIO) silences the rest,
    the flight goes on (its landing above all)."""
    try:
        print(text, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        options.quiet = True
        sys.stderr = open(os.devnull, "w")  # nor the interpreter's last flush


def _without_figures(text: str) -> str:
    """``text`` with its numbers blanked: the same reason with a new figure is no news."""
    return re.sub(r"[-+]?\d[\d.]*", "#", text or "")


class FlightLoop:
    """Flies ``mission`` over ``transport`` with the controller ``controller_factory(params)``
    builds at the first sample (the NN + DO by default).  ``params`` is a mapping of flightctl's
    parameters; its ``LOOP_RATE_HZ`` is set to the rate flown (``options.rate_hz``), the rate the
    controller is told.  ``observers``: objects with ``write_step(t, sample, out, controller,
    commands, latency_us)``, called after every step (``log`` is one, with the events too)."""

    def __init__(self, transport, params, mission, options: LoopOptions, gcs=None, log=None,
                 observers=(), controller_factory: Optional[Callable] = None):
        self.transport, self.mission, self.options = transport, mission, options
        self.params = dict(params)
        self.params["LOOP_RATE_HZ"] = float(options.rate_hz)
        self.gcs, self.log = gcs, log
        if gcs is not None and hasattr(gcs, "param_service"):
            gcs.param_service.validator = self.param_refusal
        self.observers = ([log] if log is not None else []) + list(observers)
        self.controller_factory = controller_factory or default_controller
        self._clock = transport.clock
        self._nominal_dt = 1.0 / float(options.rate_hz)
        self._dt_range = (0.2 * self._nominal_dt, 5.0 * self._nominal_dt)  # a sample's dt, clamped (_act)
        self._delay_s = options.artificial_delay_s
        # the loop's own timing (latency, compute, deadlines): over a link, not in process
        self._timed = not getattr(transport, "synchronous", False)
        self.stats = LoopStats()
        self.modes = ModeMachine(self._on_mode, options.then)
        self.guard = SampleGuard(self.params)
        self.land = LandDetector(self.params)       # landed until the vehicle is seen flying
        self.state_source = make_source(self.params)  # EST_SOURCE: our EKF, ODOMETRY or the truth
        if self.state_source.name == "truth" and options.truth_origin is not None:
            self.state_source.origin = options.truth_origin  # the simulator's frame: heights above its ground
        if hasattr(transport, "set_step_kind"):  # what steps the flight: the source's input
            transport.set_step_kind(STEP_KIND[self.state_source.name])
        self.truth_score = TruthScore()
        for observer in self.observers:  # the log reports the estimation error beside each step
            if hasattr(observer, "truth_score"):
                observer.truth_score = self.truth_score
        self.unanswered_without_state = 0           # sensor samples answered before a state existed
        self.refused_answered = 0                   # refused state samples answered (last or failsafe command)
        self._moving_since_us = None                # the estimator unaligned and the vehicle not at rest
        self._warned_not_at_rest = False
        self._warned_no_mag = False
        self._first_unaligned_us = None
        self._mission_placed = self._start_relative = False
        self._mission_problem = ""
        self._origin_sent = None                    # the local origin last told the vehicle (GPS_GLOBAL_ORIGIN)
        self._landed_since: float | None = 0.0      # loop time since which the detector says landed
        self._ground_since = 0.0                    # loop time GROUND was entered
        self._mission_ends_on_ground = self._mission_truncated = False
        self._last_reference = None
        self.controller = None
        self.trajectory = None            # what the current mode flies (loop time)
        self.t0_usec: int | None = None
        self.last_time_usec: int | None = None
        self.sum_sq_position = self.sum_sq_xi = 0.0
        self.saturated_steps = 0                    # scored steps in the air (not grounded) with a rotor at its limit
        self.grounded = True                        # the last step was on the ground (the freeze rule of _act)
        self.scored_steps = 0            # steps of the planned flight (TAKEOFF, MISSION): the RMSE's
        self.max_position_error = 0.0
        self.numeric_resets = self.commands_clamped = self.failsafe_commands = 0
        self._next_sample_due: float | None = None  # transport clock s (LOOP_SPIN_US)
        self.source = None
        self.done = False
        self.end: str | None = None
        self.end_message = ""
        self.last_output = self.last_sample = None
        self.events: list[dict] = []
        self.failsafe_reaction_s: float | None = None
        self._start_clock = self._clock()
        self._last_state_clock: float | None = None
        self._last_sample_clock: float | None = None  # of any sample, usable or not (FS_LOST_T: the vehicle gone)
        self._last_commands = ZERO4       # the last rotor commands sent: repeated for a refused sample
        # the failsafe's time on the samples' clock while it answers unusable samples, and the state's age
        self._failsafe_time, self._state_age = _ForwardTime(), _ForwardTime()
        self._warned_clock_back = False
        self._failsafe_thrust_scale = 1.0  # the accelerometer's correction to VEH_MASS's hover thrust (a flight's)
        self._last_imu = None              # the newest raw IMU sample (estimation.types.ImuSample)
        self._said_final_failsafe = False
        self._failsafe_rest_since_us = None
        self._failsafe_at_rest = False     # the accelerometer: the failsafe's descent rests on the ground
        self._state_lost = False
        self._lost_since = 0.0
        self._failsafe_since = self._next_failsafe_s = None
        self._in_step = False
        self._flown = False
        self._takeoff_end = math.inf
        self._liftoff_z = None            # a ground start: nothing adapts until the vehicle climbed LIFTOFF_CLIMB_M (None: off)
        self._mission_trajectory = None
        self.home_z = 0.0                 # home's height in the local frame: where it last armed on the ground
        self._hold_start = 0.0
        self._last_alarm_s = -math.inf
        self._next_alive_s = 0.0
        self._next_progress_t = options.progress_period_s
        self._stop_requests, self._stop_handled, self.stop_signal = 0, 0, None
        self._stop_deadline: float | None = None
        self._auto_arm_pending, self._auto_arm_next_t, self._auto_arm_why = False, 0.0, ""

    @property
    def armed(self) -> bool:
        return self.modes.armed

    # --- facts and reports --------------------------------------------------------------------
    def _t(self) -> float:
        return 0.0 if self.last_time_usec is None else (self.last_time_usec - self.t0_usec) * 1e-6

    def _facts(self, sample=None, now: float | None = None, arming: bool = False) -> Facts:
        sample = sample or self.last_sample
        now = self._clock() if now is None else now
        facts = Facts(fresh_limit_s=float(self.params["FS_STATE_T"]))
        facts.landed = self.land.state.landed
        if sample is not None:
            facts.has_state = True
            facts.state_age_s = now - self._last_state_clock if self._last_state_clock is not None else 0.0
            if arming:
                facts.not_level_or_still = level_and_still(sample.measurement, self.params)
        if arming:
            facts.param_problems = parameter_problems(self.params, self.options.rate_hz)
            facts.mission_problem = self._mission_problem
            facts.estimator_problem = self._estimator_problem()
        return facts

    def _estimator_problem(self) -> str:
        """Why our estimate is not fit to arm on ('' if it is, or if the state is not ours): as
        PX4's preflight checks want EKF2 healthy with a GPS position."""
        estimate = self.state_source.estimate
        if self.state_source.name != "ekf":
            return ""
        if estimate is None or not estimate.flags.aligned:
            return "not aligned"
        flags = estimate.flags
        if not flags.healthy:
            return flags.reason or "not healthy"
        if flags.dead_reckoning or not flags.gps_pos:
            reader = getattr(self.transport, "input", None)
            if reader is not None and not reader.counts["HIL_GPS"]:
                return "no GPS position yet: no HIL_GPS has arrived"
            if reader is not None and reader.unusable["no_3d_fix"] == reader.counts["HIL_GPS"]:
                return f"no GPS position yet: every HIL_GPS so far ({reader.counts['HIL_GPS']}) without a 3D fix"
            failing = self.state_source.estimator.gps_check_failures(enabled_only=True)
            return ("no GPS position yet (EKF2_GPS_CHECK, EKF2_REQ_GPS_H)"
                    + (f": failing {', '.join(failing)}" if failing else ": checks passing, not yet for EKF2_REQ_GPS_H"))
        return ""

    def _event(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO, to_gcs: bool = True) -> None:
        """Every transition and failsafe: the events log, STATUSTEXT to the GCS, stderr."""
        t = self._t()
        self.events.append({"clock_s": round(self._clock() - self._start_clock, 6), "t": round(t, 6), "text": text})
        if self.log is not None:
            self.log.event(t, text)
        if self.gcs is not None and to_gcs:
            self.gcs.statustext(severity, text)
        if not self.options.quiet:
            _say(f"flightctl: {text}", self.options)

    def _alarm(self, text: str) -> None:
        now = self._clock()
        if now - self._last_alarm_s >= ALARM_PERIOD_S:
            self._last_alarm_s = now
            self._event(text, mavlink.MAV_SEVERITY_CRITICAL)

    # --- mode transitions: the machine decides, the loop carries them out ----------------------
    def _on_mode(self, old: Mode, new: Mode, reason: str) -> None:
        t = self._t()
        self._event(f"mode {old} -> {new}: {reason}", SEVERITY.get(new, mavlink.MAV_SEVERITY_NOTICE))
        here = self.last_sample.measurement.position if self.last_sample is not None else (0.0, 0.0, 0.0)
        yaw = self.trajectory.sample(t).yaw if self.trajectory is not None else 0.0
        if new is Mode.GROUND:
            self._ground_since = t
            if self.controller is not None:
                self.controller.reset()
        elif new in (Mode.TAKEOFF, Mode.MISSION):
            self._flown = True
            if old is Mode.HOLD:  # resume where the mission was when the hold began
                self._mission_trajectory = Shifted(self._mission_trajectory, t - self._hold_start)
            elif new is Mode.TAKEOFF:
                self.home_z = here[2]  # PX4's home: the mission's heights are up from it
                self._mission_trajectory, climb_s = takeoff_trajectory(self.mission, here, t,
                                                                       Envelope.from_params(self.params))
                self._takeoff_end = t + climb_s
                self._liftoff_z = here[2] + LIFTOFF_CLIMB_M  # adaptation waits until it is off the ground
            elif old is Mode.DISARMED:  # an airborne start
                self._mission_trajectory = self.mission
            self.trajectory = self._mission_trajectory
        elif new is Mode.HOLD:
            self._hold_start = t
            if self.modes.mission_completed and old is Mode.MISSION and self._last_reference is not None:
                here = self._last_reference.position  # PX4 loiters at the last waypoint
            self.trajectory = HoldHere(here, yaw)
        elif new is Mode.LAND:
            # descend where the landing began, on through the ground until the land detector
            # says landed (the reference below the ground winds the thrust down, as PX4's
            # velocity setpoint does)
            self.trajectory = LandHere(here, t, float(self.params["MPC_LAND_SPEED"]), yaw=yaw,
                                       ramp_s=land_ramp_s(self.params))
            if old is Mode.FAILSAFE and self.controller is not None:
                self.controller.reset()  # its observer is stale after the gap
        elif new is Mode.FAILSAFE:
            self._failsafe_since = self._next_failsafe_s = self._clock()
            self._failsafe_time.reset()
        elif new is Mode.DISARMED:
            if self.controller is not None:
                self.controller.reset()
            if not self._in_step and self.last_time_usec is not None:
                try:  # motors to zero now, not at the next sample
                    self.transport.send_command(self.last_time_usec, ZERO4, self.armed)
                except LinkClosedError:
                    pass

    # --- one control step -------------------------------------------------------------------
    def _states(self, items):
        """The transport's items as state samples (the state source); truth items to the score; a
        sensor sample the source makes no state of (the estimator aligning) answered at once."""
        source = self.state_source
        out = []
        for item, t_ns in items:
            kind = type(item)
            if kind is TruthSample:
                self.truth_score.truth(item, source)
                if source.name != "truth":
                    continue
            elif kind is UnusableSample:
                self._answer_unusable_sample(item)
                continue
            elif kind is SensorSample:
                self._last_imu = item.imu  # its accelerometer: the failsafe's thrust feedback
                problem = self.guard.imu_problem(item.imu)
                if problem:  # beyond the sensors' range: never reaches the estimator
                    self._answer_unusable_sample(UnusableSample(item.time_usec, problem))
                    continue
            state = source.accept(item)
            if state is not None:
                out.append((state, t_ns))
            elif kind is SensorSample:
                self._answer_without_state(item.time_usec)
        return out

    def _answer_without_state(self, time_usec: int) -> None:
        """A sensor sample, but no state (the estimator not aligned yet, or restarting): the
        simulator still gets its answer (lockstep waits for it): motors off when disarmed, equal
        rotor commands at hover (failsafe: its thrust) when armed."""
        self.unanswered_without_state += 1
        self._watch_alignment(time_usec)
        self._answer_unusable(time_usec, None)

    def _answer_refused(self, sample) -> None:
        """A state sample the guard refused (README "Guards") still gets its answer, as a sample
        without state does (lockstep waits for it): motors off when disarmed, the last command
        repeated when armed, the failsafe's commands once the state has been missing for
        FS_STATE_T.  That time is also counted on the samples' own clock: in lockstep a stream of
        refused samples runs far faster than the wall clock the watchdogs read."""
        last = self.last_time_usec
        if last is not None and sample.time_usec <= last:
            return  # not newer than the last one answered: stale, counted by the transport
        self.refused_answered += 1
        self._answer_unusable(sample.time_usec, self._last_commands)

    def _answer_unusable_sample(self, item) -> None:
        """A step sample that gives no state (sensor_input.UnusableSample): answered as a refused
        one is; a clock that went back (a restarted simulator) is said once."""
        if item.reason != "clock_back":
            self._answer_refused(item)
            return
        if not self._warned_clock_back:  # its times are older than ours: answered all the same
            self._warned_clock_back = True
            newest = self.last_time_usec if self.last_time_usec is not None else item.time_usec
            self._event(f"the simulator's clock went back from {newest * 1e-6:.3f} s to {item.time_usec * 1e-6:.3f} s"
                        " (restarted?): from now on its samples are answered but not flown (restart flightctl"
                        " with the simulator)", mavlink.MAV_SEVERITY_CRITICAL)
        self.refused_answered += 1
        self._answer_unusable(item.time_usec, self._last_commands)

    def _answer_unusable(self, time_usec: int, flying_commands) -> None:
        """The answer to a sample without a usable state: motors off when disarmed; armed, the
        failsafe's commands once the state is lost (on the samples' clock too), else
        ``flying_commands`` (None: equal rotor commands at hover thrust)."""
        self._last_sample_clock = self._clock()
        if not self.modes.armed:
            commands = ZERO4
        else:
            self._watch_state_age(time_usec)
            if self.modes.in_failsafe:
                clock = self._failsafe_time
                elapsed = clock.since(time_usec if clock.start is None else clock.start, time_usec)
                self._last_commands = commands = self._failsafe_thrust(elapsed, time_usec)
                if self._failsafe_at_rest:  # on the ground (the accelerometer says): disarmed, as landed
                    self.modes.on_failsafe_landed("the accelerometer reads 1 g at rest with the thrust wound down")
                    commands = ZERO4
            else:
                commands = flying_commands if flying_commands is not None else hover_commands(self.params, 1.0)
        self.transport.send_command(time_usec, commands, self.modes.armed)
        if self._failsafe_at_rest and self._flown and not self.modes.armed and not self.done:
            self._finish_flight()

    def _watch_state_age(self, time_usec: int) -> None:
        """The state watchdog (FS_STATE_T) on the samples' clock: the time since the last sample
        acted on, while samples without a usable state keep arriving (the clock's forward steps:
        after a simulator's clock went back its samples still age the state)."""
        last = self.last_time_usec
        if last is None or self._state_lost:
            return
        age = self._state_age.since(last, time_usec)  # from the last sample acted on
        if age > self.params["FS_STATE_T"]:
            self._lose_state(self._clock(), age)

    def _failsafe_thrust(self, in_failsafe_s: float, sample_usec: Optional[int] = None):
        """The state-loss failsafe's rotor commands ``in_failsafe_s`` into it: equal, at hover
        thrust for FS_HOLD_T (none with FS_STATE_ACT 1: descend at once), then FS_DESC_THR of it.
        The hover thrust is VEH_MASS's, corrected by the accelerometer where there is one (raw
        sensors: the IMU sample of ``sample_usec``, fresh though the state is not usable): the
        specific force's magnitude is the thrust over the true mass whatever the attitude, so a
        vehicle lighter than its parameters say descends too, and on the ground (the ground's
        reaction reads 1 g) the thrust winds down."""
        p = self.params
        hold_s = 0.0 if int(p["FS_STATE_ACT"]) == 1 else p["FS_HOLD_T"]
        fraction = 1.0 if in_failsafe_s < hold_s else float(p["FS_DESC_THR"])
        imu = self._last_imu
        if sample_usec is not None and imu is not None and imu.time_usec == sample_usec:
            fx, fy, fz = imu.accel
            magnitude = math.sqrt(fx * fx + fy * fy + fz * fz)
            if FAILSAFE_MIN_FORCE_G * GRAVITY_MPS2 < magnitude <= ACCEL_RANGE_MPS2:  # not falling free, not broken
                error = fraction * GRAVITY_MPS2 / magnitude - 1.0
                scale = self._failsafe_thrust_scale * (1.0 + FAILSAFE_LEARN_GAIN * error)
                self._failsafe_thrust_scale = min(max(scale, FAILSAFE_SCALE_MIN), FAILSAFE_SCALE_MAX)
            # at rest on the ground: the thrust wound down to its floor, yet 1 g and no rotation
            gx, gy, gz = imu.gyro
            resting = (self._failsafe_thrust_scale <= FAILSAFE_SCALE_MIN * 1.05
                       and abs(magnitude - GRAVITY_MPS2) < FAILSAFE_REST_G * GRAVITY_MPS2
                       and gx * gx + gy * gy + gz * gz < FAILSAFE_REST_RADPS ** 2)
            if not resting:
                self._failsafe_rest_since_us = None
            elif self._failsafe_rest_since_us is None:
                self._failsafe_rest_since_us = sample_usec
            elif sample_usec - self._failsafe_rest_since_us >= 1e6 * float(p["COM_DISARM_LAND"]):
                self._failsafe_at_rest = True
        return hover_commands(p, fraction * self._failsafe_thrust_scale)

    def _watch_alignment(self, time_usec: int) -> None:
        """Say once, loudly, when the estimator cannot align: the vehicle is not at rest (a
        simulator that starts in the air, or a vehicle moved), or HIL_SENSOR carries no
        magnetometer (the heading's reference); flightctl stays disarmed."""
        est = getattr(self.state_source, "estimator", None)
        if est is None or est.aligned:
            return
        if self._first_unaligned_us is None:
            self._first_unaligned_us = time_usec
        reader = getattr(self.transport, "input", None)
        if (not self._warned_no_mag and reader is not None and time_usec - self._first_unaligned_us > NOT_AT_REST_WARN_US
                and "mag" in reader.missing_for("ekf")):
            self._warned_no_mag = True
            self._event("estimator: HIL_SENSOR carries no magnetometer (no mag bits in fields_updated), so it cannot"
                        " align its heading and flightctl stays disarmed; fly on ODOMETRY (--est odometry) or on"
                        " the truth (--est truth) with such a simulator", mavlink.MAV_SEVERITY_WARNING)
        if self._warned_not_at_rest:
            return
        if est.flags.at_rest:
            self._moving_since_us = None
            return
        if self._moving_since_us is None:
            self._moving_since_us = time_usec
        elif time_usec - self._moving_since_us > NOT_AT_REST_WARN_US:
            self._warned_not_at_rest = True
            self._event("estimator: the vehicle is not at rest (started in the air, or moving), so it cannot"
                        " align and flightctl stays disarmed until it is at rest (a vehicle that falls to the ground, then aligns"
                        " there); start the simulator on the ground with raw sensors"
                        " (sim_bridge --sensors raw --start ground) or fly on its ODOMETRY (--est odometry)",
                        mavlink.MAV_SEVERITY_WARNING)

    def _newest_accepted(self, samples):
        """The newest sample the guard accepts (each is checked in order, as each is the
        'previous accepted' of the next); older accepted ones are skipped, and counted."""
        if len(samples) == 1:  # the common case
            if not self.guard.check(samples[0][0]):
                return samples[0]
            self._answer_refused(samples[0][0])
            return None
        newest = None
        for sample, t_ns in samples:
            if self.guard.check(sample):
                continue  # rejected before the controller, counted by reason
            if newest is not None:
                self.stats.skipped_samples += 1
            newest = (sample, t_ns)
        if newest is None:
            self._answer_refused(samples[-1][0])
        return newest

    def _act(self, sample, received_ns: int) -> None:
        clock_now = self._clock()
        self._last_state_clock = clock_now
        self.last_sample = sample
        time_usec = sample.time_usec
        if self.t0_usec is None:
            self.t0_usec = time_usec
            self._start(sample)
        last = self.last_time_usec
        if last is None:
            dt = self._nominal_dt
        else:  # the samples' own clock; clamped against a glitch (PX4 clamps dt the same way)
            dt = (time_usec - last) * 1e-6
            dt_min, dt_max = self._dt_range
            dt = dt_min if dt < dt_min else (dt_max if dt > dt_max else dt)
        self.last_time_usec = time_usec
        t = (time_usec - self.t0_usec) * 1e-6
        if self._state_lost:  # decided on this sample's state and time
            self._state_lost = False
            self._event(f"state back after {clock_now - self._lost_since:.3f} s")
            if self.modes.on_state_back(self._facts(sample)) and not self._said_final_failsafe:
                self._said_final_failsafe = True
                self._event("the state was lost again in the landing after a loss: the failsafe's descent goes on to"
                            " the ground",
                            mavlink.MAV_SEVERITY_CRITICAL)
        if self.modes.in_failsafe:  # the state is back, the failsafe goes on (a second loss)
            self._failsafe_step(sample, t)
            return
        measurement = sample.measurement
        modes = self.modes
        trajectory = self.trajectory
        reference = trajectory.sample(t)  # the setpoint, once per step, handed in
        land = self.land
        flown_mode, scored = modes.mode, modes.scored
        timed = self._timed
        if timed:
            compute_start = time.perf_counter_ns()
        liftoff_z = self._liftoff_z
        if liftoff_z is not None and measurement.position[2] >= liftoff_z:
            self._liftoff_z = liftoff_z = None  # off the ground: from here on the land detector decides
        # before the liftoff the ground holds the vehicle, in the takeoff or in a mission that climbs itself:
        # its reaction is no disturbance to learn
        freeze = land.state.maybe_landed or not modes.flying or liftoff_z is not None
        # and from the land detector's ground contact a rotor at its limit is no saturation: on the
        # ground the rotors wind down (the summary's and FLT_SAT_MAX's count is of steps in the air)
        self.grounded = grounded = freeze or land.state.ground_contact
        out, commands, flags = guarded_step(self.controller, measurement, reference, dt, freeze, self.params)
        if self._delay_s:
            end = time.perf_counter() + self._delay_s
            while time.perf_counter() < end:
                pass
        if flags is not None:  # a guard acted
            if flags.numeric_reset:
                self.numeric_resets += 1
                self._alarm("controller output not finite after a reset: hover thrust" if flags.hover_fallback
                            else "controller state not finite: adaptive parts reset, PID fallback")
            self.commands_clamped += flags.clamped
        if not modes.flying:
            commands = ZERO4
        # the land detector on this step's state and command (PX4 runs it on the thrust setpoint)
        was_landed = land.state.landed
        climb = reference.velocity[2]
        if (reference.position[2] - self.home_z <= LANDING_PHASE_M and self._mission_ends_on_ground
                and flown_mode is _MISSION and liftoff_z is None):  # the height first: false in flight
            # the plan's landing: its reference has reached the ground and comes to rest there, but a
            # vehicle on its legs, or on an estimate a few cm off, is still descending to it, as a
            # PX4 mission's NAV_LAND descends until the land detector says landed
            climb = min(climb, -float(self.params["MPC_LAND_SPEED"]))
        landed = land.update(t, modes.armed, measurement, land.total_thrust(commands), climb).landed
        if landed and not was_landed:
            self._landed_since = t
        elif not landed:
            self._landed_since = None
        if landed != was_landed:
            self.state_source.set_landed(landed)  # the estimator's zero-velocity updates (EKF2's in_air)
        self._last_reference = reference
        self._in_step = True
        modes.on_step(t + dt >= self._takeoff_end, t + dt > trajectory.duration - 1e-9, self._mission_ends_on_ground,
                      self._mission_truncated, (t - self._landed_since) if landed and self._landed_since is not None else 0.0,
                      t + dt - self._ground_since, self.params)
        self._in_step = False
        if not modes.flying:
            commands = ZERO4
        transport = self.transport
        if timed:
            compute_ns = time.perf_counter_ns() - compute_start
        origin = self.state_source.origin
        if origin is not self._origin_sent:  # a new local origin: told before this step's answer
            self._origin_sent = origin
            if origin is not None:
                transport.send_origin(origin)
                if self.state_source.name == "ekf":
                    warning = declination_warning(self.params, origin)
                    if warning:
                        self._event(f"estimator: {warning}", mavlink.MAV_SEVERITY_WARNING)
                    self._place_mission(origin)
        transport.send_step(time_usec, reference, commands, modes.armed, scored)
        self._last_commands = commands
        if timed:
            sent_ns = transport.now_ns()
            realtime = transport.realtime
            # when the next sample is due (LOOP_SPIN_US): lockstep answers at once, real time a period on
            self._next_sample_due = received_ns * 1e-9 + self._nominal_dt if realtime else sent_ns * 1e-9
            self.stats.record(received_ns, compute_ns, sent_ns, dt if realtime else None)
        else:
            sent_ns = received_ns
            self.stats.steps += 1
        self.state_source.after_command()  # the estimator's filter step for this sample, off the critical path
        # what only scores the step comes after its command left (the latency is the command's)
        if self.truth_score.truth_samples:
            self.truth_score.step(time_usec, measurement, reference, scored, self.state_source)
        p, r = measurement.position, reference.position
        if scored:  # the planned flight (SCORED modes): what the summary's figures score
            ex, ey, ez = p[0] - r[0], p[1] - r[1], p[2] - r[2]
            sq = ex * ex + ey * ey + ez * ez
            self.sum_sq_position += sq
            if sq > self.max_position_error:
                self.max_position_error = sq
            xi, xi_des = out.xi, out.attitude_reference.xi
            e0, e1, e2, e3 = xi[0] - xi_des[0], xi[1] - xi_des[1], xi[2] - xi_des[2], xi[3] - xi_des[3]
            self.sum_sq_xi += e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3
            self.scored_steps += 1
            if out.saturated and not grounded:
                self.saturated_steps += 1
        self.last_output = out
        if self.observers:
            latency_us = (sent_ns - received_ns) * 1e-3
            for observer in self.observers:
                observer.write_step(t, sample, out, self.controller, commands, latency_us, flown_mode)
        if self._auto_arm_pending and t >= self._auto_arm_next_t:
            self._retry_auto_arm(t, sample)
        if self._flown and not modes.armed:  # disarmed
            forced_in_air = bool(modes.history) and modes.history[-1][2] == FORCED_IN_AIR
            self._finish_flight("a forced disarm cut the motors in the air" if forced_in_air else "")
        elif self._stop_deadline is not None and not modes.armed:
            self._finish("signal")  # the sample after motors to zero answered: leave now
        if t >= self._next_progress_t:
            self._next_progress_t += self.options.progress_period_s
            if not self.options.quiet:
                error = f"position error {math.dist(p, r):.3f} m" if modes.flying else "motors off"
                _say(f"flightctl: t = {t:5.1f} s  {modes.mode}  {error}", self.options)

    def _failsafe_step(self, sample, t: float) -> None:
        """A state sample in the failsafe's final descent: answered with the failsafe's thrust, and
        the land detector run on it, which ends the descent (COM_DISARM_LAND after it says landed)."""
        self._answer_unusable(sample.time_usec, None)
        land = self.land
        was_landed = land.state.landed
        landed = land.update(t, True, sample.measurement, land.total_thrust(self._last_commands),
                             -float(self.params["MPC_LAND_SPEED"])).landed
        if landed and not was_landed:
            self._landed_since = t
        elif not landed:
            self._landed_since = None
        if landed and self._landed_since is not None and t - self._landed_since >= float(self.params["COM_DISARM_LAND"]):
            self.modes.on_failsafe_landed()
        if self._flown and not self.modes.armed:
            self._finish_flight()

    def _place_mission(self, origin) -> None:
        """The estimator's local origin is its first good GPS fix, where the vehicle stands, not
        the simulator's home that a mission's coordinates are about (LoopOptions.truth_origin:
        a bundled sim_bridge starts the vehicle below the mission's first point, not at home).
        Before arming, a mission not placed at the vehicle (hover, step) is moved horizontally by
        the home's place in the estimator's frame (heights: AboveHome at the takeoff)."""
        inner = self._inner_mission()
        # a bundled simulator's home; else a .plan's own (its plannedHomePosition): against a
        # simulator flightctl did not start, a CSV is about the first fix, where the vehicle stands
        home = self.options.truth_origin or getattr(inner, "geodetic_home", None)
        if home is None or self._mission_placed or self.modes.armed or self._flown or self._start_relative:
            return
        self._mission_placed = True
        north, west, _ = frames.vec_ned_to_nwu(frames.geodetic_to_ned(home.lat_deg, home.lon_deg, home.alt_m, origin))
        first = inner.sample(0.0).position
        here = self.last_sample.measurement.position if self.last_sample is not None else (0.0, 0.0, 0.0)
        far = math.hypot(first[0] + north - here[0], first[1] + west - here[1])
        limit = float(self.params["MIS_DIST_1WP"])
        if limit > 0.0 and far > limit:
            self._mission_problem = (f"its first point is {far:.0f} m from the vehicle, beyond MIS_DIST_1WP {limit:g} m"
                                     f" (its coordinates are about {home.lat_deg:.6f}, {home.lon_deg:.6f})")
            if self.options.auto_arm:  # nothing to wait for: it will not come nearer
                self._finish("arming_refused", f"mission refused: {self._mission_problem}")
            else:
                self._event(f"mission refused: {self._mission_problem}", mavlink.MAV_SEVERITY_CRITICAL)
            return
        self._move_mission((north, west, 0.0))

    def _inner_mission(self):
        """The mission inside a --duration limit (Truncated), or the mission."""
        return self.mission.mission if self._mission_truncated else self.mission

    def _move_mission(self, offset) -> None:
        """The mission (inside its --duration limit, if any) moved by ``offset`` (x, y, z, m); the
        trajectory flown follows when it was the mission."""
        old = self.mission
        moved = Translated(self._inner_mission(), offset)
        self.mission = Truncated(moved, old.duration) if self._mission_truncated else moved
        if self.trajectory is old:
            self.trajectory = self.mission

    def _fly_from_here(self, position) -> None:
        """An airborne start on the truth, whose local origin is the first sample (PX4's too):
        the vehicle reads (0, 0, 0) wherever the simulator put it, so the mission is moved to
        begin where it is, as an airborne start on ODOMETRY does in the simulator's frame."""
        start = self._inner_mission().sample(0.0).position
        offset = tuple(p - q for p, q in zip(position, start))
        self._move_mission(offset)
        self._event("airborne start on the truth (its origin is the first sample): the mission is flown from "
                    f"where the vehicle is, moved by ({offset[0]:.2f}, {offset[1]:.2f}, {offset[2]:.2f}) m",
                    mavlink.MAV_SEVERITY_NOTICE)

    def _start(self, sample) -> None:
        """First sample: an airborne start is armed in flight by design; a ground start arms (with
        the checks) and takes off unless LoopOptions.auto_arm is off."""
        self.source = sample.source
        position = sample.measurement.position
        resolved = resolve_at_start(self.mission, position)
        self._start_relative = resolved is not self.mission  # hover, step: placed where the vehicle is
        self.mission = resolved
        end = self.mission.sample(self.mission.duration).position
        self._mission_ends_on_ground = end[2] <= ENDS_ON_GROUND_M  # the plan lands: its end is a landing
        self._mission_truncated = isinstance(self.mission, Truncated)
        airborne = is_airborne_start(sample.measurement)
        if airborne and self.state_source.name == "truth" and self.options.truth_origin is None:
            self._fly_from_here(position)
        self.trajectory = self.mission
        self.controller = self.controller_factory(self.params)
        if airborne:
            self.land.reset(landed=False)
            self._landed_since = None
        facts = self._facts(sample, arming=True)
        if airborne and facts.param_problems:
            self._event("airborne start with parameter problems: " + "; ".join(facts.param_problems),
                        mavlink.MAV_SEVERITY_WARNING)
        self.modes.start(airborne, facts, self.options.auto_arm)
        if not airborne and self.options.auto_arm and not self.modes.armed:
            # refused (the estimator still needs its GPS checks, say): try again until it arms
            self._auto_arm_pending, self._auto_arm_next_t = True, AUTO_ARM_RETRY_S
            self._auto_arm_why = arming_refusal(facts)
            self._event(f"waiting to arm: {self._auto_arm_why}", mavlink.MAV_SEVERITY_NOTICE)
        reader = getattr(self.transport, "input", None)
        if reader is not None:
            self._event(f"state from {self.state_source.name}; the simulator sends {reader.report()}", to_gcs=False)
        if not self.options.quiet:
            where = ("in the air" if airborne else "on the ground: taking off" if self.modes.armed
                     else "on the ground, disarmed")
            _say(f"flightctl: vehicle found ({sample.source} state), {'armed ' if self.armed else ''}{where}",
                 self.options)

    def _what_arrived(self) -> str:
        """For a vehicle that never gave a state: what it sent, what the source needs, and the
        estimator's own word."""
        reader = getattr(self.transport, "input", None)
        if reader is None:
            return ""
        source = self.state_source.name
        text = f": the simulator sent {reader.report()}"
        missing = reader.missing_for(source)
        if missing:
            text += f"; EST_SOURCE {source} needs {missing}"
        estimate = self.state_source.estimate
        if estimate is not None and not estimate.flags.aligned:
            text += f"; estimator: {estimate.flags.reason} (it aligns at rest)"
        return text

    def _retry_auto_arm(self, t: float, sample) -> None:
        self._auto_arm_next_t = t + AUTO_ARM_RETRY_S
        if self.modes.mode is not Mode.DISARMED:
            self._auto_arm_pending = False  # armed meanwhile (a ground station did)
            return
        facts = self._facts(sample, arming=True)
        accepted, _ = self.modes.request("arm", facts)
        why = arming_refusal(facts)
        if accepted:
            self._auto_arm_pending = False
            self.modes.request("takeoff", facts)
        elif t >= AUTO_ARM_WAIT_S:
            self._auto_arm_pending = False
            self._finish("arming_refused", f"gave up arming after {AUTO_ARM_WAIT_S:.0f} s: {why}")
        elif _without_figures(why) != _without_figures(self._auto_arm_why):  # a new reason, not a new figure
            self._auto_arm_why = why
            self._event(f"waiting to arm: {why}", mavlink.MAV_SEVERITY_NOTICE)

    def _finish_flight(self, message: str = "") -> None:
        """The flight ended by a disarm: how it ended, and (in the summary, not said again) what a
        failsafe that acted in it did."""
        self._finish(self._end_of_flight(), message)
        if not self.end_message:
            self.end_message = self._failsafe_story()

    def _failsafe_story(self) -> str:
        """For a flight a failsafe acted in: what set it off and how the flight ended ('' if none)."""
        history = self.modes.history
        first = next((reason for _, new, reason in history if new is Mode.FAILSAFE or "lost" in reason), None)
        if first is None:
            return ""
        return f"a failsafe acted ({first}); the flight ended {history[-1][2]}"

    def _end_of_flight(self) -> str:
        """signal, failsafe (a failsafe acted), completed (the mission flown and landed within
        the FLT_ limits), out_of_limits (flown and landed, beyond them), landed (a landing on
        command) or disarmed (on command)."""
        if self.stop_signal is not None:
            return "signal"
        history = self.modes.history
        if any(new is Mode.FAILSAFE or "lost" in reason for _, new, reason in history):
            return "failsafe"
        last = history[-1][2] if history else ""
        if last == "landed" and self.modes.mission_completed:
            return "out_of_limits" if self.limit_problems() else "completed"
        return "landed" if last == "landed" else "disarmed"

    def limit_problems(self) -> list[str]:
        """Which FLT_ limit the planned flight passed (its measured error and saturation)."""
        p, n = self.params, self.scored_steps
        if not n:
            return []
        problems = []
        rmse, worst = math.sqrt(self.sum_sq_position / n), math.sqrt(self.max_position_error)
        if worst > p["FLT_ERR_MAX"]:
            problems.append(f"position error reached {worst:.3f} m > FLT_ERR_MAX {p['FLT_ERR_MAX']:g}")
        if rmse > p["FLT_RMSE_MAX"]:
            problems.append(f"position RMSE {rmse:.3f} m > FLT_RMSE_MAX {p['FLT_RMSE_MAX']:g}")
        if self.saturated_steps / n > p["FLT_SAT_MAX"]:
            problems.append(f"rotors saturated on {100 * self.saturated_steps / n:.1f} % of the steps > "
                            f"FLT_SAT_MAX {100 * p['FLT_SAT_MAX']:g} %")
        return problems

    # --- requests from the ground station and from signals ----------------------------------
    def request(self, command: str) -> tuple[bool, str]:
        """arm, disarm, force_disarm, takeoff, mission_start, hold, land: (accepted, reason)."""
        if self.last_sample is None and command != "force_disarm":
            return False, "no vehicle state yet"
        return self.modes.request(command, self._facts(arming=command == "arm"))

    def request_stop(self, signal_name: str = "SIGTERM") -> None:
        """Safe from a signal handler: acted on at the loop's next iteration (FS_TERM_ACT)."""
        self.stop_signal = signal_name
        self._stop_requests += 1

    def param_refusal(self, name: str, value) -> str:
        """Why a ground station may not set ``name`` to ``value`` now ('' if it may), beyond its
        declaration: the control rate is the one flown (set by --rate, not over MAVLink); a value
        that would make the set fail a preflight check it passes now is refused, naming it.
        Reboot-required parameters (network size and seed, frame) are refused while armed by the
        registry; while disarmed they are taken and the controller is rebuilt."""
        if name == "LOOP_RATE_HZ" and float(value) != float(self.options.rate_hz):
            return (f"LOOP_RATE_HZ: flightctl flies at {self.options.rate_hz:g} Hz, the rate it was started "
                    f"with (--rate); it cannot change over MAVLink")
        if name == "EST_SOURCE" and int(value) != int(self.params["EST_SOURCE"]):
            return (f"EST_SOURCE: flightctl flies on {self.state_source.name}, chosen at start (--est); "
                    "it cannot change over MAVLink")
        current = dict(self.params)
        prospective = {**current, name: value}
        rate = self.options.rate_hz
        before = set(parameter_problems(current, rate))
        new = [p for p in parameter_problems(prospective, rate) if p not in before]
        return f"{name} {value:g} refused: {new[0]}" if new else ""

    def apply_param_changes(self, values: dict) -> None:
        """The one point where a parameter changed in flight reaches the controller (and the guards).
        A change the built controller cannot take (the network's size or seed, the frame) while
        disarmed rebuilds it (nothing learned is lost that a disarm would not reset anyway)."""
        values = dict(values)
        values["LOOP_RATE_HZ"] = float(self.options.rate_hz)
        changed = {k for k, v in values.items() if self.params.get(k) != v}
        self.params = values
        estimation = {k for k in changed if k.startswith(("EKF2_", "EST_"))}
        if estimation:
            from flightctl.param_decls import default_params
            decls = default_params()
            rebuild = any(decls.decl(k).reboot_required for k in estimation)
            self.state_source.apply_params(values, rebuild=rebuild and not self.modes.armed)
            if rebuild and not self.modes.armed:
                self._event("estimator restarted with the new parameters (it aligns again)")
        self.guard.params = self.params
        self.land.apply_params(self.params)
        if self.controller is None:
            return
        try:
            self.controller.apply_params(self.params)
        except ValueError as exc:
            if self.modes.armed:  # the registry refuses these while armed: should not happen
                self._alarm(f"parameter change not applied: {exc}")
                return
            self.controller = self.controller_factory(self.params)
            self._event(f"controller rebuilt with the new parameters ({exc.args[0].split(':')[0]})")

    # --- watchdogs ----------------------------------------------------------------------------
    def _watchdogs(self, now: float) -> None:
        p = self.params
        if self._stop_requests > self._stop_handled:
            self._stop_handled = self._stop_requests
            if self.modes.mode is Mode.LAND and self._stop_handled > 1:
                # asked again while landing: leave now, without a last command (never zero in the
                # air): the vehicle's own command-loss failsafe takes over
                self._finish("signal", f"{self.stop_signal} again while landing: exit, no further commands")
                return
            action = int(p["FS_TERM_ACT"]) if self._stop_handled == 1 else 0  # a second one lands
            self.modes.on_terminate(self._facts(now=now), self.stop_signal, action)
            if not self.modes.armed:
                self._stop_deadline = now + STOP_GRACE_S
        if self._stop_deadline is not None and (now > self._stop_deadline or self.t0_usec is None):
            self._finish("signal")
        if self.t0_usec is None:
            gone = self.transport.vehicle_gone()
            if gone:
                self._finish("vehicle_lost", gone)
            elif now - self._start_clock > VEHICLE_WAIT_S:
                self._finish("vehicle_lost", f"no vehicle state on {self.transport.describe()} after "
                                             f"{VEHICLE_WAIT_S:.0f} s{self._what_arrived()}")
            return
        age = now - self._last_state_clock
        if age > p["FS_STATE_T"] and not self._state_lost:
            self._lose_state(now, age)
        if self.modes.in_failsafe:
            self._failsafe_tick(now)
        # lost: no sample at all (samples without a usable state keep the failsafe's descent going)
        silent = now - max(self._last_state_clock, self._last_sample_clock or -math.inf)
        if silent > p["FS_LOST_T"]:
            self._finish("vehicle_lost", f"no sample for {silent:.1f} s (FS_LOST_T): vehicle lost")
        elif now >= self._next_alive_s:
            self._next_alive_s = now + ALIVE_CHECK_S
            gone = self.transport.vehicle_gone()
            if gone:
                self._finish("vehicle_lost", gone)
        if self.gcs is not None:
            wall = time.monotonic()
            verdict = self.gcs.watch(wall, p["FS_GCS_T"])
            if verdict == "lost":
                self._event(f"ground station lost: no heartbeat for {self.gcs.heartbeat_age(wall):.1f} s",
                            mavlink.MAV_SEVERITY_WARNING, to_gcs=False)  # it would not hear it
                self.gcs.release()
                self.modes.on_gcs_lost(int(p["FS_GCS_ACT"]))
            elif verdict == "silent":
                self._event(f"ground station silent for {self.gcs.silence_age(wall):.1f} s and never a HEARTBEAT:"
                            " the port is free for another", to_gcs=False)
                self.gcs.release()

    def _lose_state(self, now: float, age_s: float) -> None:
        p = self.params
        self._state_lost, self._lost_since = True, self._last_state_clock
        estimate = self.state_source.estimate
        why = ("; the estimator has fused no GPS for EKF2_NOAID_TOUT (dead reckoning: its position is not valid)"
               if estimate is not None and estimate.flags.dead_reckoning and self.state_source.name == "ekf" else "")
        self._event(f"no usable state sample for {age_s:.3f} s (FS_STATE_T {p['FS_STATE_T']:g} s){why}",
                    mavlink.MAV_SEVERITY_CRITICAL)
        self.guard.reset()
        self.modes.on_state_lost(self._facts(now=now), int(p["FS_STATE_ACT"]))

    def _failsafe_tick(self, now: float) -> None:
        """Equal rotor commands at hover thrust for FS_HOLD_T, then the descent thrust."""
        if now < self._next_failsafe_s:
            return
        self._next_failsafe_s = max(self._next_failsafe_s + 1.0 / self.options.rate_hz, now)
        if self.failsafe_reaction_s is None:
            self.failsafe_reaction_s = now - self._last_state_clock
        # stamped with the last sample's time: a real-time simulator applies the newest command and
        # takes the next sample's answer after it; a lockstep one, waiting for that answer, ignores it
        self._last_commands = commands = self._failsafe_thrust(now - self._failsafe_since)
        self.transport.send_command(self.last_time_usec, commands, self.armed)
        self.failsafe_commands += 1

    def _finish(self, end: str, message: str = "") -> None:
        """The flight is over.  Armed and landed: disarmed.  The vehicle lost for good (FS_LOST_T,
        the simulator gone): motors to zero, the one cut in the air we allow.  Otherwise armed in
        the air (the link closed, a repeated signal): no last command."""
        if self.done:
            return
        self.end, self.end_message, self.done = end, message, True
        if message:
            self._event(message, mavlink.MAV_SEVERITY_CRITICAL if end == "vehicle_lost" else mavlink.MAV_SEVERITY_INFO)
        if not self.modes.armed:
            return
        if end == "vehicle_lost":
            self.modes.force_disarm("vehicle lost: motors to zero")
        elif self.land.state.landed or self.modes.mode is Mode.GROUND:
            self.modes.force_disarm("exit: disarmed on the ground")
        else:
            self._event(f"exit in {self.modes.mode}: no further commands (the vehicle's command-loss failsafe acts)",
                        mavlink.MAV_SEVERITY_CRITICAL)

    # --- the loop ---------------------------------------------------------------------------
    def run(self) -> dict:
        """Fly until the flight ends; the summary.  A transport that is ``synchronous`` (the
        in-process simulation: a sample is always there, nothing to wait for, no heartbeat, no
        ground station) is driven by the lean loop of :meth:`_run_synchronous`; both take each
        sample through the same step (guard, :meth:`_act`, watchdogs)."""
        if getattr(self.transport, "synchronous", False) and self.gcs is None:
            return self._run_synchronous()
        transport = self.transport
        clock = self._clock
        last_heartbeat = -math.inf
        base_timeout = min(0.05, 2.0 / self.options.rate_hz)
        try:
            while not self.done:
                now = clock()
                period = HEARTBEAT_PERIOD_S if self.t0_usec is not None else 0.2  # knock often until answered
                if now - last_heartbeat >= period:
                    transport.heartbeat(self.modes.mode, self.armed)
                    if self._origin_sent is not None:  # again with every HEARTBEAT, as PX4
                        transport.send_origin(self._origin_sent)
                    last_heartbeat = now
                timeout = base_timeout
                if self._last_state_clock is not None and not self._state_lost:  # wake for the state watchdog
                    timeout = min(timeout, max(self._last_state_clock + self.params["FS_STATE_T"] - now, 0.0))
                if self.modes.in_failsafe:
                    timeout = min(timeout, max(self._next_failsafe_s - now, 0.0))
                timeout, spin = self._wait_plan(now, timeout)
                items = transport.receive(timeout, spin, self.last_time_usec)
                if items:
                    samples = self._states(items)
                    if samples:
                        newest = self._newest_accepted(samples)
                        if newest is not None:
                            self._act(*newest)
                self._watchdogs(clock())
                if self.gcs is not None:
                    self._service_gcs()
        except LinkClosedError as exc:
            self._finish("link_closed", f"vehicle link closed: {exc}")
        if self.gcs is not None:
            self.gcs.farewell(self)
        return self.summary()

    def _run_synchronous(self) -> dict:
        receive, clock, watchdogs, states = self.transport.receive, self._clock, self._watchdogs, self._states
        try:
            while not self.done:
                items = receive(0.0, 0.0, self.last_time_usec)
                if items:
                    samples = states(items)
                    if samples:
                        newest = self._newest_accepted(samples)
                        if newest is not None:
                            self._act(*newest)
                watchdogs(clock())
        except LinkClosedError as exc:
            self._finish("link_closed", f"vehicle link closed: {exc}")
        return self.summary()

    def _wait_plan(self, now: float, timeout: float) -> tuple[float, float]:
        """(timeout, busy-poll window) of the next wait: sleep until LOOP_SPIN_US before the next
        sample is due, busy-poll from then until LOOP_SPIN_US after it (LOOP_SPIN_US docs)."""
        window = self.params["LOOP_SPIN_US"] * 1e-6
        if window <= 0.0 or self._next_sample_due is None:
            return timeout, 0.0
        opens, closes = self._next_sample_due - window, self._next_sample_due + window
        if now < opens:
            return min(timeout, opens - now), 0.0
        if now < closes:
            return timeout, closes - now
        return timeout, 0.0

    def _service_gcs(self) -> None:
        self.gcs.service(self)
        if self.gcs.param_changes:
            changes, self.gcs.param_changes = self.gcs.param_changes, []
            self.apply_param_changes(self.gcs.params.as_dict())
            if self.log is not None:  # in effect from the next sample after this one
                self.log.note(f"t={self._t():.6f} set by the ground station: {changes}")

    def _controller_summary(self) -> dict:
        status = self.controller.status()
        return {"kind": status.kind, "translational_updates": status.translational_updates,
                "rejected_measurements": status.rejected_measurements}

    def summary(self) -> dict:
        """What the flight did.  The RMSE, the largest error and the saturation are over the
        planned flight (TAKEOFF and MISSION: the steps the paper's Table 3 scores), None when
        it had no step; ``end`` says how it ended (README "exit status")."""
        n = self.scored_steps
        counters = self.transport.counters()
        rejected = dict(self.guard.rejected)
        for reason, count in counters.get("unusable", {}).items():
            rejected[reason] = rejected.get(reason, 0) + count
        truth = self.truth_score.summary()
        own_rmse = math.sqrt(self.sum_sq_position / n) if n else None
        estimated = self.state_source.name == "ekf"
        return {
            "end": self.end or "completed",
            "end_message": self.end_message,
            "mode": str(self.modes.mode),
            "mode_history": [[str(old), str(new), reason] for old, new, reason in self.modes.history],
            # against the truth when the state is our estimate and the simulator sends the truth;
            # else what the loop flew on (HIL_STATE_QUATERNION's 1e-7 deg is 1.1 cm: coarser than an
            # ODOMETRY flight's own float32 figure)
            "rmse_position": truth["rmse_position"] if estimated and truth and truth["scored_steps"] else own_rmse,
            "rmse_position_flown": own_rmse,
            "estimation_error": truth["estimation_error"] if truth else None,
            "truth": truth,
            "estimator": self.state_source.status() or None,
            "unanswered_without_state": self.unanswered_without_state,
            "refused_answered": self.refused_answered,
            "rmse_xi": math.sqrt(self.sum_sq_xi / n) if n else None,
            # on the same basis as rmse_position (FLT_ERR_MAX judges the flown one: all a vehicle knows)
            "max_position_error": (truth["max_position_error"] if estimated and truth and truth["scored_steps"]
                                   else (math.sqrt(self.max_position_error) if n else None)),
            "max_position_error_flown": math.sqrt(self.max_position_error) if n else None,
            "scored_steps": n,
            "limit_problems": self.limit_problems(),
            "duration_s": 0.0 if self.last_time_usec is None else (self.last_time_usec - self.t0_usec) * 1e-6,
            "steps": self.stats.steps,
            "state_source": self.source or self.state_source.name,
            "home_z_m": self.home_z,
            "saturation_fraction": self.saturated_steps / n if n else None,
            "loop": {"rate_hz": self.stats.rate_hz(), "control_rate_hz": self.options.rate_hz,
                     "lockstep": self.transport.lockstep,
                     "latency_us": self.stats.latency_us.summary(),
                     "compute_us": self.stats.compute_us.summary(),
                     "missed_deadlines": self.stats.missed_deadlines if self.transport.realtime else None,
                     "skipped_samples": self.stats.skipped_samples},
            "simulator_sends": counters.get("arrivals"),
            "stale_samples": counters.get("stale_samples", 0),
            "resent_answers": counters.get("resent_answers", 0),
            "rejected_samples": rejected,
            "controller": None if self.controller is None else self._controller_summary(),
            "numeric_resets": self.numeric_resets,
            "commands_clamped": self.commands_clamped,
            "failsafe": {"commands": self.failsafe_commands, "reaction_s": self.failsafe_reaction_s},
            "dropped_packets": counters.get("dropped_packets", {}),
            "gcs": None if self.gcs is None else self.gcs.counters(),
            "events": list(self.events),
        }
