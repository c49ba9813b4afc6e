"""The vehicle behind MAVLink: PX4's simulator protocol around the simulator core (docs/mavlink.md).

:class:`VehicleEndpoint` owns the clock (lockstep or real time), turns each state sample into
messages (:class:`~sim_bridge.sim_messages.SampleComposer`), applies HIL_ACTUATOR_CONTROLS and
scores the flight against the truth.  Every frame and unit conversion goes through
:mod:`flightctl.frames`.  The physics stays in :class:`~sim_bridge.simulation.Simulation`.

One sample, two datagrams: the sensors, in this order (HIL_SENSOR closes them, as PX4's lockstep
uses it as the tick), ``HEARTBEAT`` (when due, 1 Hz), ``ODOMETRY`` (the estimator-output model:
the state the in-process runner's controller sees; off with the raw sensors), ``HIL_GPS`` (when a
fix is due), ``HIL_SENSOR``; then ``HIL_STATE_QUATERNION`` (plant truth), built once the sensors
have left, so the autopilot works on them meanwhile.  time_usec is the sample's simulated
time: sample k is at k periods, and the first sample sent is k = 1 (time_usec never 0: PX4's
lockstep reads 0 as unset).

Start (freewheeling, as Gazebo and jMAVSim): from the first valid message (UDP) or the TCP
accept, the simulation runs with zero commands (at rest on the ground, or an airborne start held
at its initial state) and sends samples paced in real time at the sample rate, until the first
HIL_ACTUATOR_CONTROLS.  Lockstep (``--lockstep``) begins with the first command that carries the
lockstep flag: the newest command whose time_usec is at or after the current sample's simulates
that sample; a command for a sample already passed is stale.  A sample whose command does not
come within SIM_LOCKSTEP_T (wall clock, default 1 s like Gazebo's lockstep poll) is simulated with
the last command received and counted (``lockstep_timeouts``); no timestamp is ever sent twice.
Real time steps on the wall clock and applies the newest command.

Failsafe (SIM_CMD_LOSS_T, wall clock): with no usable HIL_ACTUATOR_CONTROLS for that long after
the first one, the motors go to zero and the loss is reported (log, summary ``command_loss``,
STATUSTEXT on the parameter port when it is on).  A command that arrives later is applied
again.  ``--timeout`` later still ends the run (controller lost); before the first command it
counts from the start of the freewheeling.

Identity: any autopilot system id is accepted (PX4 instance n is system 1 + n); the link locks
onto the system of the first valid message.  COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL for
HIL_STATE_QUATERNION (PX4 asks for 5000 us on connect) is applied and acknowledged.

Scoring: each POSITION_TARGET_LOCAL_NED is scored once, against the true position at the sample
it answers (its ``time_boot_ms``, the sample's time_usec // 1000): the sample not simulated yet
when the target comes before its command, one of the last few simulated when it comes after (as
flightctl sends it: the command first, so the target is off the critical path); a target with its
position ignored (flightctl's while landing) is not scored.  time_boot_ms counts milliseconds:
above a 1 kHz sample rate two samples share one, and a target may be scored against its
neighbour (0.5 ms of motion at 2 kHz).
The targets are in the autopilot's local frame: about the origin of its GPS_GLOBAL_ORIGIN once
one arrived (PX4 and flightctl on its estimator send it: their origin is their first good GPS
fix), about the home until then.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

from flightctl.frames import (PX4_SITL_HOME, Home, global_int_to_ned, quat_nwu_to_ned, vec_ned_to_nwu,
                              vec_nwu_to_ned)
from flightctl.rotations import quat_to_euler
from flightctl.link import LinkClosedError, MavLink, mavlink
from flightctl.loop_stats import RollingPercentiles

from .sim_messages import ARMED, SampleComposer, decode_controls, heartbeat_msg, is_armed, sample_messages  # noqa: F401
from .simulation import Simulation

POLL_S = 0.05                # longest select() wait: stop requests and timeouts are seen this fast
# Lockstep only: sample 1 waits this long (wall) for its answer before the freewheeling goes on at
# the sample rate.  A lockstep controller answers every sample at once, but its first step builds
# its controller (flightctl: 5-10 ms, more than a 4 ms period); without the grace the race with
# sample 2 would decide where lockstep starts, and a flight would not be the same flight twice.
# PX4, which sends nothing for seconds, just starts this much later.
FIRST_ANSWER_WAIT_S = 0.25
MAX_SILENT_PEER_S = 2.0      # ... counted from the peer's first message, or this long after a silent TCP accept
SLIP_LIMIT_S = 0.05          # real time: further behind the schedule than this, re-base it
CLOCK_BACK_US = 1_000_000    # real time: a command this much older than the newest: the autopilot restarted
HEARTBEAT_PERIOD_US = 1_000_000
PROGRESS_PERIOD_US = 5_000_000

_ID_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_ID_TARGET = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
_SCORE_WINDOW = 16  # simulated samples whose true position waits for a late target
_ID_COMMAND_LONG = mavlink.MAVLINK_MSG_ID_COMMAND_LONG
_ID_HSQ = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
_ID_ORIGIN = mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
_POSITION_IGNORED = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                     | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_ZERO_COMMAND = ([0.0] * 4, False, False, False)


# ---- the endpoint ------------------------------------------------------------------------------

@dataclass
class EndpointConfig:
    rate_hz: float            # sensor/command rate, divides the physics rate
    divider: int              # physics steps per sample
    duration_s: float         # simulated seconds to fly (math.inf: no limit)
    lockstep: bool
    timeout_s: float = 5.0    # wall seconds without a command: controller lost
    cmd_loss_s: float = 0.5   # wall seconds without a command: motors to zero (SIM_CMD_LOSS_T)
    spin_s: float = 0.0       # busy-wait window (SIM_SPIN_US): after each send, before each tick
    lockstep_wait_s: float = 1.0  # SIM_LOCKSTEP_T: the longest wait for a sample's command
    home: Home = PX4_SITL_HOME


class VehicleEndpoint:
    """One vehicle on one link.  ``run()`` returns the end reason: ``completed``,
    ``controller_lost``, ``interrupted`` or ``link_closed``; :meth:`summary` scores the run."""

    def __init__(self, link: MavLink, sim: Simulation, config: EndpointConfig,
                 log: Optional[Callable[[str], None]] = None,
                 progress: Optional[Callable[[str], None]] = None, gcs=None):
        self.link, self.sim, self.config, self.gcs = link, sim, config, gcs
        self.roundtrip_us = RollingPercentiles()  # sample sent -> its command received
        self._sent_ns: int | None = None
        self._sent_sample_us = -1
        self._log = log or (lambda text: None)
        self._progress = progress
        physics_hz = 1.0 / sim.dt
        self._period_us = config.divider * 1_000_000 / physics_hz
        self.n_samples = (math.inf if not math.isfinite(config.duration_s)
                          else int(round(config.duration_s * config.rate_hz)))
        self.k = 0                        # index of the sample the vehicle is at
        self.composer: SampleComposer | None = None
        self._sample_msgs: list = []
        self._sample_truth = None  # None or a callable: the sample's HIL_STATE_QUATERNION (SampleComposer.compose)
        self._next_heartbeat_us = self._next_progress_us = 0
        self._last_send_wall = self._last_command_wall = self._last_heartbeat_wall = 0.0
        self._stop: Optional[str] = None
        self.phase = "waiting"            # waiting, freewheel, lockstep, realtime
        self.freewheel_samples = 0
        self._k0 = 0                      # the sample the first command found (end of the freewheeling)
        # commands
        self.received = self.stale = self.duplicate = self.future = self.invalid = 0
        self.dropped_nonfinite = self.clock_backs = 0  # armed commands with a NaN rotor; autopilot clock restarts
        self.bad_targets = self.bad_origins = 0       # non-finite targets, GPS_GLOBAL_ORIGIN that is no place
        self._pending = None              # lockstep: decoded command for sample k
        self._pending_us = -1
        self._latest = None               # newest decoded command (real time applies it)
        self._latest_us = -1
        self._fresh = False
        self._first_command = None        # the message that ended the freewheeling
        self._first_message_wall = None   # when the peer's first valid message arrived
        self._commanded = False           # a first command arrived (the loss watchdog is armed)
        self._motors_cut = False
        self.command_losses: list[dict] = []
        self.lockstep_timeouts = 0
        self.missed_deadlines = self.schedule_slips = 0
        self.autopilot: dict | None = None
        self.message_intervals = 0
        self._hsq_interval_us = None
        # scoring
        self._positions: dict = {}  # sample time_usec // 1000 -> true position, the last few simulated
        self._scored_ms = None      # the sample whose target was scored before it was simulated
        self.origin_nwu = None  # the controller's local origin (GPS_GLOBAL_ORIGIN) about the home, once sent
        self.targets = self._scored = self.saturated = 0
        self.commanded_in_air = 0  # commanded steps with the vehicle off the ground (what saturation is over)
        self._sum_sq_position = 0.0
        self.truth_rows: list | None = None   # set to a list to record the truth per sample (--truth-log)
        self.wall_s = 0.0

    def sample_us(self, k: int) -> int:
        return int(round(k * self._period_us))

    def request_stop(self, reason: str = "interrupted") -> None:
        """Safe from a signal handler: the loop ends at its next check (within POLL_S)."""
        self._stop = reason

    def _done(self) -> bool:
        """The flight's duration is commanded time: it counts from the first command."""
        return self.phase in ("lockstep", "realtime") and self.k - self._k0 >= self.n_samples

    # ---- the loop ------------------------------------------------------------------------
    def run(self) -> str:
        t0 = time.monotonic()
        try:
            if not self._wait_for_peer():
                return "interrupted"
            self._log(f"controller at {self.link.peer[0]}:{self.link.peer[1]}; "
                      f"{'lockstep' if self.config.lockstep else 'real time'} at {self.config.rate_hz:g} Hz; "
                      f"freewheeling until its first command")
            self.composer = SampleComposer(self.link.mav, self.sim, self._period_us, self.config.home,
                                           int(time.time() * 1e6))
            if self._hsq_interval_us is not None:  # asked for before the first sample (PX4 asks on connect)
                self.composer.set_interval(self._hsq_interval_us)
            self.link.send(heartbeat_msg(self.link.mav))
            self._last_heartbeat_wall = time.monotonic()
            self._next_heartbeat_us = HEARTBEAT_PERIOD_US
            self._last_command_wall = time.monotonic()  # --timeout counts from here until the first command
            end = self._freewheel()
            if end is not None:
                return end
            return self._lockstep() if self.phase == "lockstep" else self._realtime()
        except LinkClosedError as exc:
            if self._done():  # the controller left after the last command: done
                return "completed"
            self._log(f"link closed: {exc}")
            return "link_closed"
        finally:
            self.wall_s = time.monotonic() - t0

    def _wait_for_peer(self) -> bool:
        """UDP: until a valid message; TCP: until a connection.  Any system id: the link then
        accepts only the system of the first valid message."""
        link = self.link
        while link.peer is None:
            if self._stop:
                return False
            self._dispatch(link.poll(POLL_S))
        return True

    def _lock_sysid(self, msg) -> None:
        if self.autopilot is None:
            self.autopilot = {"sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent()}
            if self.link.expected_sysid is None:
                self.link.expected_sysid = msg.get_srcSystem()
                self._log(f"autopilot: system {msg.get_srcSystem()} component {msg.get_srcComponent()}")

    def _freewheel(self) -> Optional[str]:
        """Step with zero commands (at rest / held), one sample per period of the wall clock, until
        the first command; then decide lockstep or real time.  None when flying goes on."""
        link = self.link
        period_s = self._period_us * 1e-6
        self.phase = "freewheel"
        next_tick = time.monotonic()
        grace = FIRST_ANSWER_WAIT_S if self.config.lockstep else 0.0
        while True:
            if self._stop:
                return self._stop
            now = time.monotonic()
            if now >= next_tick:
                if now - next_tick > SLIP_LIMIT_S:
                    next_tick = now
                next_tick += period_s
                self._freewheel_step()
                if self.k == 1 and grace > 0.0:  # a lockstep answer to sample 1: its grace from the
                    # peer's first message (over TCP the connection comes before the controller speaks)
                    accepted = time.monotonic()
                    while self._first_command is None and not self._stop:
                        now = time.monotonic()
                        heard = self._first_message_wall
                        if now >= (accepted + MAX_SILENT_PEER_S if heard is None else max(heard, accepted) + grace):
                            break
                        self._dispatch(link.poll(0.005))
                    next_tick = time.monotonic()
                if now - self._last_heartbeat_wall >= 1.0:
                    link.send(heartbeat_msg(link.mav))
                    self._last_heartbeat_wall = now
                if now - self._last_command_wall > self.config.timeout_s:
                    return self._lost()
            self._dispatch(link.poll(max(min(next_tick - time.monotonic(), POLL_S), 0.0)))
            self._service()
            first = self._first_command
            if first is not None:
                flagged = bool(first.flags & mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP)
                if self.config.lockstep and not flagged:
                    self._log("lockstep asked, but the first command has no lockstep flag: real time")
                self.phase = "lockstep" if self.config.lockstep and flagged else "realtime"
                self._k0 = self.k
                self._log(f"first command at sample {self.k} (t = {self.sample_us(self.k) * 1e-6:.3f} s, "
                          f"answering time_usec {first.time_usec}); {self.phase} from here")
                return None

    def _record_truth(self, rotor_commands, armed) -> None:
        """One row of --truth-log: sample k's truth (NED, FRD) and the command it is flown with."""
        plant = self.sim.plant
        x, y, z = vec_nwu_to_ned(plant.position)
        vx, vy, vz = vec_nwu_to_ned(plant.velocity)
        roll, pitch, yaw = quat_to_euler(quat_nwu_to_ned(plant.quaternion))
        self.truth_rows.append((self.sample_us(self.k), self.phase, x, y, z, vx, vy, vz, roll, pitch, yaw,
                                *rotor_commands, int(bool(armed)), *self.sim.wind_now))

    def _freewheel_step(self) -> None:
        if self.truth_rows is not None:
            self._record_truth((0.0, 0.0, 0.0, 0.0), False)
        step = self.sim.freewheel_step
        for _ in range(self.config.divider):
            step()
        self.k += 1
        self.freewheel_samples += 1
        self._build_sample()
        self._send_sample()

    def _lockstep(self) -> str:
        link = self.link
        wait_since = time.monotonic()
        while True:
            if self._stop:
                return self._stop
            if self._pending is not None:
                command, self._pending = self._pending, None
                self._advance(command)
                if self._done():
                    return "completed"
                wait_since = time.monotonic()
                continue
            timeout = POLL_S
            now = time.monotonic()
            if self._commanded and not self._motors_cut:  # wake in time for the command-loss watchdog
                timeout = min(timeout, max(self._last_command_wall + self.config.cmd_loss_s - now, 0.001))
            timeout = min(timeout, max(wait_since + self.config.lockstep_wait_s - now, 0.0))
            spin = max(self._last_send_wall + self.config.spin_s - now, 0.0)  # the answer is due
            self._dispatch(link.poll(timeout, spin))
            self._service()
            if self._pending is not None:
                continue
            now = time.monotonic()
            self._check_command_loss(now)
            if now - self._last_command_wall > self.config.timeout_s:
                return self._lost()
            if now - wait_since >= self.config.lockstep_wait_s:  # bounded wait: step on, counted
                self.lockstep_timeouts += 1
                if self.lockstep_timeouts <= 5 or self.lockstep_timeouts % 100 == 0:
                    latest = self._latest_us
                    why = (f"; the newest command was for time_usec {latest} (a command is taken at or after its sample's"
                           " time_usec)") if self._commanded and latest < self.sample_us(self.k) - self._period_us else ""
                    with_what = "motors at zero (SIM_CMD_LOSS_T ran out first)" if self._motors_cut else "the last command"
                    self._log(f"no command for sample {self.k} (time_usec {self.sample_us(self.k)}) within "
                              f"{self.config.lockstep_wait_s:g} s: stepping on with {with_what} "
                              f"({self.lockstep_timeouts} so far){why}")
                self._advance(self._latest if self._latest is not None else _ZERO_COMMAND)
                if self._done():
                    return "completed"
                wait_since = time.monotonic()
                if now - self._last_heartbeat_wall >= 1.0:
                    link.send(heartbeat_msg(link.mav))
                    self._last_heartbeat_wall = now

    def _realtime(self) -> str:
        link = self.link
        period_s = self._period_us * 1e-6
        next_tick = time.monotonic()
        self._fresh = True  # the first command is fresh for the first real-time step
        while True:
            if self._stop:
                return self._stop
            now = time.monotonic()
            if now < next_tick:
                self._dispatch(link.poll(*self._realtime_wait(now, next_tick)))
                self._service()
                continue
            self._check_command_loss(now)
            if now - next_tick > SLIP_LIMIT_S:  # the process was held up: do not race to catch up
                self.schedule_slips += 1
                next_tick = now
            next_tick += period_s
            if not self._fresh:
                self.missed_deadlines += 1
            self._fresh = False
            self._advance(self._latest)
            if self._done():
                return "completed"
            if now - self._last_heartbeat_wall >= 1.0:
                link.send(heartbeat_msg(link.mav))
                self._last_heartbeat_wall = now
            if now - self._last_command_wall > self.config.timeout_s:
                return self._lost()

    def _realtime_wait(self, now: float, next_tick: float) -> tuple[float, float]:
        """(timeout, busy-poll window) until the next tick: awake while the answer to the last
        sample is due and in the last SIM_SPIN_US before the tick, asleep in between."""
        window = self.config.spin_s
        until_tick = next_tick - now
        if window <= 0.0:
            return min(until_tick, POLL_S), 0.0
        answer_due = self._last_send_wall + window - now
        if answer_due > 0.0 and not self._fresh:
            return min(until_tick, POLL_S), min(answer_due, until_tick)
        if until_tick <= window:
            return until_tick, until_tick
        return min(until_tick - window, POLL_S), 0.0

    def _check_command_loss(self, now: float, force: bool = False) -> None:
        """SIM_CMD_LOSS_T: no usable command for that long after the first one -> motors to zero."""
        if not self._commanded or self._motors_cut:
            return
        gap = now - self._last_command_wall
        if gap > self.config.cmd_loss_s or force:
            self._motors_cut = True
            self._latest = _ZERO_COMMAND  # real time, and a lockstep wait that runs out, step on with this
            self.command_losses.append({"sim_time_s": self.sample_us(self.k) * 1e-6, "after_s": gap, "resumed_after_s": None})
            self._report(f"no actuator command for {gap:.3f} s (SIM_CMD_LOSS_T {self.config.cmd_loss_s:g} s): "
                         f"motors to zero at t = {self.sample_us(self.k) * 1e-6:.3f} s")

    def _report(self, text: str) -> None:
        self._log(text)
        if self.gcs is not None:
            self.gcs.statustext(mavlink.MAV_SEVERITY_CRITICAL, text)

    def _service(self) -> None:
        """The parameter port, between steps; accepted changes are applied here (a step boundary)."""
        if self.gcs is None:
            return
        self.gcs.service()
        if self.gcs.param_changes:
            changes, self.gcs.param_changes = self.gcs.param_changes, []
            self.apply_params(self.gcs.params.as_dict())
            self._log(f"parameters set over the ground-station port: {changes}")

    def apply_params(self, params) -> None:
        """Rebuild the simulator's models from ``params`` around the current true state: the plant
        (state, time, rotor speeds, touchdown) carries on; wind, noise and the sensor model restart
        from their seeds at the current time."""
        old = self.sim
        fresh = Simulation(params, initial_state=old.plant.state)
        fresh.plant = old.plant
        fresh.plant.vehicle = fresh.vehicle
        fresh.plant.aero_on = bool(int(params["SIM_AERO_EN"]))
        fresh.wind_now = old.wind_now
        self.sim = fresh
        if self.composer is not None:
            old_composer = self.composer
            self.composer = SampleComposer(self.link.mav, fresh, self._period_us, self.config.home,
                                           old_composer.utc_start_us)
            self.composer.set_interval(old_composer.hsq_interval_us)
        self.config.cmd_loss_s = float(params["SIM_CMD_LOSS_T"])
        self.config.spin_s = float(params["SIM_SPIN_US"]) * 1e-6
        self.config.lockstep_wait_s = float(params["SIM_LOCKSTEP_T"])

    def _lost(self) -> str:
        if self._commanded and not self._motors_cut:
            self._check_command_loss(time.monotonic(), force=True)  # zero and report, whatever SIM_CMD_LOSS_T is
        ignored = f"; ignored: {self.stale} stale, {self.future} future" if self.stale or self.future else ""
        self._log(f"controller lost: no usable HIL_ACTUATOR_CONTROLS for {self.config.timeout_s:g} s "
                  f"(waiting for the command of sample {self.k}, time_usec {self.sample_us(self.k)}"
                  f"{ignored})")
        return "controller_lost"

    # ---- input -----------------------------------------------------------------------------
    def _dispatch(self, batch) -> None:
        for msg, t_ns in batch:
            msg_id = msg.id
            if self.autopilot is None:
                self._lock_sysid(msg)
                self._first_message_wall = time.monotonic()
            if msg_id == _ID_CONTROLS:
                if msg.time_usec == self._sent_sample_us and self._sent_ns is not None:
                    self.roundtrip_us.add((t_ns - self._sent_ns) * 1e-3)  # first answer to what we sent
                    self._sent_ns = None
                self._on_command(msg)
            elif msg_id == _ID_TARGET:
                if msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED:
                    self.targets += 1
                    # a target whose position is ignored (a landing's push into the ground) is not scored
                    if not msg.type_mask & _POSITION_IGNORED:
                        self._score_target(msg.time_boot_ms, vec_ned_to_nwu((msg.x, msg.y, msg.z)))
            elif msg_id == _ID_ORIGIN:  # the frame of the targets: the autopilot's EKF origin
                if abs(msg.latitude) <= 900_000_000 and abs(msg.longitude) <= 1_800_000_000:
                    self.origin_nwu = vec_ned_to_nwu(global_int_to_ned(msg.latitude, msg.longitude, msg.altitude,
                                                                       self.config.home))
                else:
                    self.bad_origins += 1
                    if self.bad_origins == 1:
                        self._log(f"GPS_GLOBAL_ORIGIN {msg.latitude}, {msg.longitude} (degE7) is no place: ignored")
            elif msg_id == _ID_COMMAND_LONG:
                self._on_command_long(msg)

    def _on_command_long(self, msg) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION (PX4 asks for it on connect):
        applied and ACCEPTED; other message ids and commands UNSUPPORTED."""
        if msg.target_system not in (0, self.link.source_system):
            return
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            message_id, interval = msg.param1, msg.param2
            if not (math.isfinite(message_id) and math.isfinite(interval)):
                result = mavlink.MAV_RESULT_DENIED  # a NaN or an inf names no message and no interval
            elif int(message_id) == _ID_HSQ:
                if interval < 0.0 and interval != -1.0:  # MAVLink: -1 off, 0 the default, else us
                    result = mavlink.MAV_RESULT_DENIED
                else:
                    self.message_intervals += 1
                    self._hsq_interval_us = interval
                    if self.composer is not None:
                        self.composer.set_interval(interval)
                    result = mavlink.MAV_RESULT_ACCEPTED
        self.link.send(self.link.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                        msg.get_srcComponent()))

    def _on_command(self, msg) -> None:
        self.received += 1
        t_us = msg.time_usec
        if self._first_command is None:
            self._first_command = msg
        if self.phase in ("lockstep", "freewheel") and self.config.lockstep:
            current = self.sample_us(self.k)
            if t_us >= current:  # the newest command at or after the current sample
                if t_us > current:
                    self.future += 1
                if self._pending is not None:
                    self.duplicate += t_us == self._pending_us
                decoded = self._decode(msg)
                self._latest, self._latest_us = decoded, t_us
                if self.phase == "lockstep" or msg.flags & mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP:
                    self._pending, self._pending_us = decoded, t_us
                return
            # a sample already simulated (or, freewheeling, passed): stale, but it is the last command
            self.stale += 1
            self.duplicate += self.k > 0 and t_us == self.sample_us(self.k - 1)
            if t_us >= self._latest_us:
                self._latest, self._latest_us = self._decode(msg), t_us
            return
        if t_us < self._latest_us:  # real time: out of order, older than what we apply
            if self._latest_us - t_us <= CLOCK_BACK_US:
                self.stale += 1
                return
            self.clock_backs += 1  # far older: the autopilot's clock went back (it restarted): follow it
            if self.clock_backs == 1:
                self._log(f"the autopilot's clock went back from time_usec {self._latest_us} to {t_us}: following it")
        self.duplicate += t_us == self._latest_us
        # the newest stamp, but never beyond the sample now simulated: one command stamped in the
        # future must not make every later, rightly stamped one stale
        self._latest_us = min(t_us, self.sample_us(self.k))
        self._latest = self._decode(msg)
        self._fresh = True

    def _decode(self, msg):
        now = time.monotonic()
        if self._motors_cut:
            self._motors_cut = False
            self.command_losses[-1]["resumed_after_s"] = now - self._last_command_wall
            self._log(f"actuator commands back after {now - self._last_command_wall:.3f} s")
        self._commanded = True
        self._last_command_wall = now
        commands, invalid, saturated = decode_controls(msg)
        self.invalid += invalid
        armed = is_armed(msg)
        if armed and not all(math.isfinite(u) for u in msg.controls[:4]):
            # a rotor command that is not a number: the command is dropped, the last valid one
            # applies (counted invalid), not three rotors and one at zero
            self.dropped_nonfinite += 1
            return self._latest if self._latest is not None else _ZERO_COMMAND
        return commands, invalid, saturated, armed

    # ---- stepping and output -----------------------------------------------------------------
    def _score_target(self, t_ms: int, target_nwu) -> None:
        """The module docstring's scoring: ``target_nwu`` against the true position of the sample
        whose time_usec // 1000 is ``t_ms`` (not scored when that sample is unknown or scored)."""
        if t_ms == self.sample_us(self.k) // 1000 and self._scored_ms != t_ms:
            position = self.sim.plant.position  # before its command: the sample as it was sent
            self._scored_ms = t_ms
        else:
            position = self._positions.pop(t_ms, None)
            if position is None:
                return
        o = self.origin_nwu
        if o is not None:
            target_nwu = (target_nwu[0] + o[0], target_nwu[1] + o[1], target_nwu[2] + o[2])
        error = math.dist(position, target_nwu)
        if not math.isfinite(error):  # a NaN or an inf target scores nothing (counted)
            self.bad_targets += 1
            return
        self._sum_sq_position += error * error
        self._scored += 1

    def _advance(self, command) -> None:
        """Simulate sample k with the command (its true position kept for its target), then send
        sample k + 1."""
        rotor_commands, _, saturated, armed = command
        plant = self.sim.plant
        t_ms = self.sample_us(self.k) // 1000
        if self._scored_ms != t_ms:  # its target is still to come
            positions = self._positions
            positions[t_ms] = plant.position
            if len(positions) > _SCORE_WINDOW:
                del positions[next(iter(positions))]
        if self.truth_rows is not None:
            self._record_truth(rotor_commands, armed)
        if not plant.on_ground:  # in the air: on the ground, rotors at zero are no saturation
            self.commanded_in_air += 1
            self.saturated += saturated
        step = self.sim.step
        for _ in range(self.config.divider):
            step(rotor_commands, armed)
        self.k += 1
        self._build_sample()
        self._send_sample()

    def _build_sample(self) -> None:
        t_us = self.sample_us(self.k)
        self._sample_msgs, self._sample_truth = self.composer.compose(t_us)
        if self.config.lockstep and t_us >= self._next_heartbeat_us:  # lockstep: simulated 1 Hz
            self._next_heartbeat_us += HEARTBEAT_PERIOD_US
            self._sample_msgs.insert(0, heartbeat_msg(self.link.mav))
            self._last_heartbeat_wall = time.monotonic()
        if self._progress is not None and t_us >= self._next_progress_us:
            self._next_progress_us += PROGRESS_PERIOD_US
            if t_us > 0:
                limit = "" if not math.isfinite(self.config.duration_s) else f" / {self.config.duration_s:g}"
                self._progress(f"t = {t_us * 1e-6:.1f}{limit} s ({self.phase})")

    def _send_sample(self) -> None:
        # stamped before the send: the peer may answer before sendto() even returns
        self._sent_ns = time.monotonic_ns()
        self._sent_sample_us = self.sample_us(self.k)
        self.link.send_batch(self._sample_msgs)  # the sample's sensors, one datagram
        self._last_send_wall = time.monotonic()
        if self._sample_truth is not None:  # then its truth, built while the autopilot works on the sensors
            self.link.send_batch(self._sample_truth())

    # ---- result ----------------------------------------------------------------------------
    def summary(self, end: str) -> dict:
        plant = self.sim.plant
        td = plant.touchdown
        steps = self.k
        flown = steps - self.freewheel_samples
        return {
            "end": end,
            "mode": "lockstep" if self.config.lockstep else "realtime",
            "rate_hz": self.config.rate_hz,
            "rmse_position": math.sqrt(self._sum_sq_position / self._scored) if self._scored else None,
            "scored_steps": self._scored,
            "steps": steps,
            "freewheel_samples": self.freewheel_samples,
            "commanded_steps": flown,
            "physics_steps": plant.steps,
            "duration_s": self.sample_us(steps) * 1e-6,
            "wall_s": self.wall_s,
            "touchdown": None if td is None else {"time_s": td.time, "vertical_speed_mps": td.vertical_speed,
                                                  "horizontal_speed_mps": td.horizontal_speed},
            # over the commanded steps in the air: armed with a rotor at 0 or 1 off the ground
            "saturation_fraction": self.saturated / self.commanded_in_air if self.commanded_in_air else 0.0,
            "missed_deadlines": None if self.config.lockstep else self.missed_deadlines,
            "schedule_slips": None if self.config.lockstep else self.schedule_slips,
            "lockstep_timeouts": self.lockstep_timeouts if self.config.lockstep else None,
            "commands": {"received": self.received, "stale": self.stale, "duplicate": self.duplicate,
                         "future": self.future, "invalid": self.invalid, "not_finite_dropped": self.dropped_nonfinite,
                         "clock_back": self.clock_backs},
            "bad_targets": self.bad_targets, "bad_origins": self.bad_origins,
            "autopilot": self.autopilot,
            "message_interval_requests": self.message_intervals,
            "targets_received": self.targets,
            "target_origin_nwu_m": None if self.origin_nwu is None else [round(c, 4) for c in self.origin_nwu],
            "dropped_packets": dict(self.link.dropped),
            "send_failures": self.link.send_failures,
            "command_loss": {"events": list(self.command_losses), "motors_cut": self._motors_cut},
            "gcs": None if self.gcs is None else self.gcs.counters(),
            "roundtrip_us": self.roundtrip_us.summary(),
        }


TRUTH_COLUMNS = ("time_us", "phase", "x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw",
                 "u0", "u1", "u2", "u3", "armed", "wind_n", "wind_w", "wind_u")


def write_truth_csv(path, rows) -> None:
    """--truth-log: one row per sample: time_usec, phase, the true position (m) and velocity (m/s)
    in NED about the home, roll / pitch / yaw (rad, NED/FRD), the rotor commands the sample was
    flown with, armed, the wind (m/s, NWU)."""
    import csv
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(TRUTH_COLUMNS)
        for row in rows:
            w.writerow(row[:2] + tuple(f"{v:.6g}" if isinstance(v, float) else v for v in row[2:]))
