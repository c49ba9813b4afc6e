"""The vehicle behind MAVLink: PX4's simulator protocol around the simulator core (docs/mavlink.md).

:class:`VehicleEndpoint` owns the clock (lockstep or real time), turns each state sample into
messages, applies HIL_ACTUATOR_CONTROLS and scores the flight against the truth.  The message
builders are small functions of the state in :mod:`sim_bridge.sim_messages`; every frame and unit
conversion goes through :mod:`flightctl.frames`.  The physics stays in
:class:`~sim_bridge.simulation.Simulation`.

One sample, sent in this order (HIL_SENSOR closes it, as PX4's lockstep uses it as the tick):
``HEARTBEAT`` (when due, 1 Hz), ``HIL_STATE_QUATERNION`` (plant truth), ``ODOMETRY`` (what the
sensors measure: the state the in-process runner's controller sees), ``HIL_GPS`` (10 Hz, measured),
``HIL_SENSOR`` (accelerometer from the true specific force, gyro and magnetometer from the measured
rates and attitude, barometer from the measured height).  time_usec is the sample's simulated time.

Failsafe (SIM_CMD_LOSS_T, wall clock): with no usable HIL_ACTUATOR_CONTROLS for that long after
the first one, the motors go to zero and the loss is reported (log, summary ``command_loss``,
STATUSTEXT on the parameter port when it is on).  Real time keeps stepping with the motors at
zero; lockstep, which steps only on a command, holds zero as the command.  A command that
arrives later is applied again.  ``--timeout`` later still ends the run (controller lost).
Lockstep re-sends the sample it waits for every LOCKSTEP_RESEND_S (sample 0 every
RESEND_INTERVAL_S), so one lost datagram delays a lockstep run instead of stalling it.

Scoring: at every simulated sample that has a target, the error is the true position at the sample
minus the latest POSITION_TARGET_LOCAL_NED received (a controller sends the target before the
command of the same sample; the whole received batch is read before the command is applied); a
target with its position ignored (flightctl's while landing) scores nothing until the next one.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

from flightctl.frames import vec_ned_to_nwu
from flightctl.link import LinkClosedError, MavLink, mavlink
from flightctl.loop_stats import RollingPercentiles

from .sim_messages import ARMED, decode_controls, heartbeat_msg, sample_messages  # noqa: F401
from .simulation import Simulation

RESEND_INTERVAL_S = 0.05     # sample 0 is re-sent this often until the first command
LOCKSTEP_RESEND_S = 0.5      # later samples this often while their command is awaited
POLL_S = 0.05                # longest select() wait: stop requests and timeouts are seen this fast
SLIP_LIMIT_S = 0.05          # real time: further behind the schedule than this, re-base it
HEARTBEAT_PERIOD_US = 1_000_000
GPS_PERIOD_US = 100_000
PROGRESS_PERIOD_US = 5_000_000

_ID_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_ID_TARGET = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
_POSITION_IGNORED = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                     | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)


# ---- the endpoint ------------------------------------------------------------------------------

@dataclass
class EndpointConfig:
    rate_hz: float            # sensor/command rate, divides the physics rate
    divider: int              # physics steps per sample
    duration_s: float
    lockstep: bool
    timeout_s: float = 5.0    # wall seconds without a command: controller lost
    cmd_loss_s: float = 0.5   # wall seconds without a command: motors to zero (SIM_CMD_LOSS_T)
    spin_s: float = 0.0       # busy-wait window (SIM_SPIN_US): after each send, before each tick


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
        self.n_samples = (int(round(config.duration_s * config.rate_hz)) if math.isfinite(config.duration_s)
                          else math.inf)  # no limit: the controller ends the run
        self.k = 0                        # index of the sample the vehicle is at
        self._sample_msgs: list = []
        self._next_gps_us = self._next_heartbeat_us = self._next_progress_us = 0
        self._last_send_wall = self._last_command_wall = self._last_heartbeat_wall = 0.0
        self._stop: Optional[str] = None
        # commands
        self.received = self.stale = self.duplicate = self.future = self.invalid = 0
        self._pending = None              # lockstep: decoded command for sample k
        self._latest = None               # real time: newest decoded command
        self._latest_us = -1
        self._fresh = False
        self._commanded = False           # a first command arrived (the loss watchdog is armed)
        self._motors_cut = False
        self.command_losses: list[dict] = []
        self.resent_samples = 0
        self.missed_deadlines = self.schedule_slips = 0
        # scoring
        self._target_nwu = None
        self.targets = self._scored = self.saturated = 0
        self._sum_sq_position = 0.0
        self.wall_s = 0.0

    def sample_us(self, k: int) -> int:
        return int(round(k * self._period_us))

    def request_stop(self, reason: str = "interrupted") -> None:
        """Safe from a signal handler: the loop ends at its next check (within POLL_S)."""
        self._stop = reason

    # ---- the loop ------------------------------------------------------------------------
    def run(self) -> str:
        t0 = time.monotonic()
        try:
            if not self._wait_for_peer():
                return "interrupted"
            self._log(f"controller at {self.link.peer[0]}:{self.link.peer[1]}; "
                      f"{'lockstep' if self.config.lockstep else 'real time'} at {self.config.rate_hz:g} Hz")
            self.link.send(heartbeat_msg(self.link.mav))
            self._last_heartbeat_wall = time.monotonic()
            self._next_heartbeat_us = HEARTBEAT_PERIOD_US
            self._build_sample()
            self._send_sample()
            self._last_command_wall = time.monotonic()
            return self._lockstep() if self.config.lockstep else self._realtime()
        except LinkClosedError as exc:
            if self.k >= self.n_samples:  # the controller left after the last command: done
                return "completed"
            self._log(f"link closed: {exc}")
            return "link_closed"
        finally:
            self.wall_s = time.monotonic() - t0

    def _wait_for_peer(self) -> bool:
        """UDP: until a valid message from the expected system; TCP: until a connection."""
        while self.link.peer is None:
            if self._stop:
                return False
            self._dispatch(self.link.poll(POLL_S))
        return True

    def _lockstep(self) -> str:
        link = self.link
        while True:
            if self._stop:
                return self._stop
            timeout = POLL_S
            now = time.monotonic()
            if self._commanded and not self._motors_cut:  # wake in time for the command-loss watchdog
                timeout = min(timeout, max(self._last_command_wall + self.config.cmd_loss_s - now, 0.001))
            spin = max(self._last_send_wall + self.config.spin_s - now, 0.0)  # the answer is due
            self._dispatch(link.poll(timeout, spin))
            self._service()
            if self._pending is not None:
                command, self._pending = self._pending, None
                self._advance(command)
                if self.k >= self.n_samples:
                    return "completed"
                continue
            now = time.monotonic()
            if now - self._last_send_wall >= (RESEND_INTERVAL_S if self.k == 0 else LOCKSTEP_RESEND_S):
                self.resent_samples += self.k > 0
                self._send_sample()
                if now - self._last_heartbeat_wall >= 1.0:
                    link.send(heartbeat_msg(link.mav))
                    self._last_heartbeat_wall = now
            self._check_command_loss(now)
            if now - self._last_command_wall > self.config.timeout_s:
                return self._lost()

    def _realtime(self) -> str:
        link = self.link
        period_s = self._period_us * 1e-6
        next_tick = time.monotonic() + period_s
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
            if self._latest is None:  # before the first command: held, time does not advance
                self._send_sample()
            else:
                if not self._fresh:
                    self.missed_deadlines += 1
                self._fresh = False
                self._advance(self._latest)
                if self.k >= self.n_samples:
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
            zero = ([0.0] * 4, False, False)
            if self._latest is not None:
                self._latest = zero  # real time steps on with this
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
        self.config.cmd_loss_s = float(params["SIM_CMD_LOSS_T"])
        self.config.spin_s = float(params["SIM_SPIN_US"]) * 1e-6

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
            if msg_id == _ID_CONTROLS:
                if msg.time_usec == self._sent_sample_us and self._sent_ns is not None:
                    self.roundtrip_us.add((t_ns - self._sent_ns) * 1e-3)  # first answer to what we sent
                    self._sent_ns = None
                self._on_command(msg)
            elif msg_id == _ID_TARGET:
                if msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED:
                    # a target whose position is ignored (a landing's push into the ground) is not scored
                    self._target_nwu = (None if msg.type_mask & _POSITION_IGNORED
                                        else vec_ned_to_nwu((msg.x, msg.y, msg.z)))
                    self.targets += 1

    def _on_command(self, msg) -> None:
        self.received += 1
        t_us = msg.time_usec
        if self.config.lockstep:
            current = self.sample_us(self.k)
            if t_us == current and self._pending is None:
                self._pending = self._decode(msg)
            elif t_us > current:
                self.future += 1
            else:  # a sample already simulated, or a second answer to this one
                self.stale += 1
                self.duplicate += t_us == current or (self.k > 0 and t_us == self.sample_us(self.k - 1))
            return
        if t_us < self._latest_us:  # real time: out of order, older than what we apply
            self.stale += 1
            return
        self.duplicate += t_us == self._latest_us
        self._latest_us = t_us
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
        decoded = decode_controls(msg)
        self.invalid += decoded[1]
        return decoded

    # ---- stepping and output -----------------------------------------------------------------
    def _advance(self, command) -> None:
        """Score sample k, simulate it with the command, then send sample k + 1."""
        rotor_commands, _, saturated = command
        plant = self.sim.plant
        if self._target_nwu is not None:
            self._sum_sq_position += math.dist(plant.position, self._target_nwu) ** 2
            self._scored += 1
        self.saturated += saturated
        step = self.sim.step
        for _ in range(self.config.divider):
            step(rotor_commands)
        self.k += 1
        self._build_sample()
        self._send_sample()

    def _build_sample(self) -> None:
        t_us = self.sample_us(self.k)
        with_gps = t_us >= self._next_gps_us
        if with_gps:
            self._next_gps_us += GPS_PERIOD_US
        self._sample_msgs = sample_messages(self.link.mav, t_us, self.sim, with_gps)
        if self.config.lockstep and t_us >= self._next_heartbeat_us:  # lockstep: simulated 1 Hz
            self._next_heartbeat_us += HEARTBEAT_PERIOD_US
            self._sample_msgs.insert(0, heartbeat_msg(self.link.mav))
            self._last_heartbeat_wall = time.monotonic()
        if self._progress is not None and t_us >= self._next_progress_us:
            self._next_progress_us += PROGRESS_PERIOD_US
            if t_us > 0:
                self._progress(f"t = {t_us * 1e-6:.1f} / {self.config.duration_s:g} s")

    def _send_sample(self) -> None:
        # stamped before the send: the peer may answer before sendto() even returns
        self._sent_ns = time.monotonic_ns()
        self._sent_sample_us = self.sample_us(self.k)
        self.link.send_batch(self._sample_msgs)  # one sample, one datagram
        self._last_send_wall = time.monotonic()

    # ---- result ----------------------------------------------------------------------------
    def summary(self, end: str) -> dict:
        plant = self.sim.plant
        td = plant.touchdown
        steps = self.k
        return {
            "end": end,
            "mode": "lockstep" if self.config.lockstep else "realtime",
            "rate_hz": self.config.rate_hz,
            "rmse_position": math.sqrt(self._sum_sq_position / self._scored) if self._scored else None,
            "scored_steps": self._scored,
            "steps": steps,
            "physics_steps": plant.steps,
            "duration_s": self.sample_us(steps) * 1e-6,
            "wall_s": self.wall_s,
            "touchdown": None if td is None else {"time_s": td.time, "vertical_speed_mps": td.vertical_speed,
                                                  "horizontal_speed_mps": td.horizontal_speed},
            "saturation_fraction": self.saturated / steps if steps else 0.0,
            "missed_deadlines": None if self.config.lockstep else self.missed_deadlines,
            "schedule_slips": None if self.config.lockstep else self.schedule_slips,
            "commands": {"received": self.received, "stale": self.stale, "duplicate": self.duplicate,
                         "future": self.future, "invalid": self.invalid},
            "targets_received": self.targets,
            "dropped_packets": dict(self.link.dropped),
            "send_failures": self.link.send_failures,
            "command_loss": {"events": list(self.command_losses), "motors_cut": self._motors_cut},
            "resent_samples": self.resent_samples,
            "gcs": None if self.gcs is None else self.gcs.counters(),
            "roundtrip_us": self.roundtrip_us.summary(),
        }
