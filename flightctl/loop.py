"""The flight loop: the edge between MAVLink and the pure controller.

One reader drains the link every iteration, stamps every message on receipt (the link does),
dispatches by type and keeps the newest state sample; the controller acts on each new sample
exactly once and answers it with one HIL_ACTUATOR_CONTROLS echoing its time_usec (DESIGN.md 4).
In lockstep the simulator waits for that answer; in real time it steps on its own clock and the
loop measures how late the answer was.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

from flightctl import messages
from flightctl.control.quad import QuadController
from flightctl.loop_stats import LoopStats
from flightctl.trajectory import Waypoints

VEHICLE_WAIT_S = 15.0       # how long to wait for the vehicle at start
STATE_LOSS_S = 2.0          # no state sample for this long (wall clock): vehicle lost
HEARTBEAT_PERIOD_S = 1.0
TAKEOFF_TIME_S = 8.0        # ground start: climb to the mission's first point in this time
AIRBORNE_HEIGHT_M = 0.05    # above this at the first sample the vehicle is flying (air start)


class VehicleLost(RuntimeError):
    pass


class TakeoffThen:
    """Ground start: a smooth climb from where the vehicle rests to the mission's first point,
    then the mission, with mission time shifted by the takeoff time."""

    def __init__(self, mission, ground_position, takeoff_time: float = TAKEOFF_TIME_S):
        first = mission.sample(0.0).position
        self.mission = mission
        self.takeoff_time = takeoff_time
        self.climb = Waypoints([0.0, takeoff_time], [tuple(ground_position), tuple(first)])
        self.duration = takeoff_time + mission.duration

    def sample(self, t: float):
        if t < self.takeoff_time:
            return self.climb.sample(t)
        return self.mission.sample(t - self.takeoff_time)


class AtStart:
    """A mission placed where the vehicle is when it is found: ``hover`` holds that point (1 m
    up from a ground start), ``step`` steps 1 m north from it.  Resolved at the first sample."""

    def __init__(self, kind: str, duration: float = 10.0):
        if kind not in ("hover", "step"):
            raise ValueError(f"no start-relative mission {kind!r}")
        self.kind, self.duration = kind, duration

    def resolve(self, position):
        from flightctl.trajectory import Hover, Step
        here = (position[0], position[1], max(position[2], 1.0))
        if self.kind == "hover":
            return Hover(here, self.duration)
        return Step(here, (here[0] + 1.0, here[1], here[2]), 1.0, self.duration)


class Truncated:
    """A mission flown only for its first ``duration`` seconds (short test flights)."""

    def __init__(self, mission, duration: float):
        self.mission, self.duration = mission, min(duration, mission.duration)

    def sample(self, t: float):
        return self.mission.sample(t)


class LandHere:
    """Land where the vehicle is: hold x, y and descend at a constant rate from mission time t0."""

    def __init__(self, position, t0: float, descent_rate: float = 0.5):
        from flightctl.trajectory import Reference
        self._reference = Reference
        self.position, self.t0, self.rate = tuple(position), t0, descent_rate
        self.duration = t0 + max(position[2], 0.0) / descent_rate + 1.0

    def sample(self, t: float):
        z = max(self.position[2] - self.rate * max(t - self.t0, 0.0), 0.0)
        vz = -self.rate if 0.0 < z < self.position[2] else 0.0
        zero = (0.0, 0.0, 0.0)
        return self._reference((self.position[0], self.position[1], z), (0.0, 0.0, vz), zero, zero, zero,
                               0.0, 0.0, 0.0)


@dataclass
class LoopOptions:
    lockstep: bool = False
    rate_hz: float = 1000.0          # nominal sample rate (dt of the first step, deadline)
    quiet: bool = False
    artificial_delay_s: float = 0.0  # test hook: extra compute time per step


class FlightLoop:
    def __init__(self, link, params, mission, options: LoopOptions, gcs=None, log=None):
        self.link = link
        self.params = params
        self.mission = mission
        self.options = options
        self.gcs = gcs
        self.log = log
        self.stats = LoopStats()
        self.controller: QuadController | None = None
        self.armed = False
        self.t0_usec: int | None = None
        self.last_time_usec: int | None = None
        self.odometry_seen = False
        self._last_hil_state = None
        self.sum_sq_position = 0.0
        self.sum_sq_xi = 0.0
        self.saturated_steps = 0
        self.stale_samples = 0
        self.source = None
        self.done = False
        self.last_output = None
        self.last_sample = None

    # --- messages in ------------------------------------------------------------------------
    def _newest_sample(self, received):
        """Dispatch a batch; return the newest usable (sample, receipt_ns) or None."""
        newest = None
        for msg, t_ns in received:
            kind = msg.get_type()
            sample = None
            if kind == "ODOMETRY":
                self.odometry_seen = True
                sample = messages.sample_from_odometry(msg)
            elif kind == "HIL_STATE_QUATERNION":
                self._last_hil_state = msg
            elif kind == "HIL_SENSOR" and not self.odometry_seen and self._last_hil_state is not None:
                sample = messages.sample_from_hil(self._last_hil_state, msg)
            if sample is None:
                continue
            if self.last_time_usec is not None and sample.time_usec <= self.last_time_usec:
                self.stale_samples += 1  # not newer than what we acted on: drop and count
                continue
            if newest is not None:
                if sample.time_usec <= newest[0].time_usec:
                    self.stale_samples += 1
                    continue
                self.stats.skipped_samples += 1
            newest = (sample, t_ns)
        return newest

    # --- one control step -------------------------------------------------------------------
    def _act(self, sample, received_ns: int) -> None:
        if self.t0_usec is None:
            self.t0_usec = sample.time_usec
            self._start(sample)
        nominal_dt = 1.0 / self.options.rate_hz
        if self.last_time_usec is None:
            dt = nominal_dt
        else:  # the samples' own clock; clamped against a glitch (PX4 clamps dt the same way)
            dt = min(max((sample.time_usec - self.last_time_usec) * 1e-6, 0.2 * nominal_dt), 5.0 * nominal_dt)
        self.last_time_usec = sample.time_usec
        t = (sample.time_usec - self.t0_usec) * 1e-6
        compute_start = time.perf_counter_ns()
        out = self.controller.step(sample.measurement, t, dt)
        if self.options.artificial_delay_s:
            end = time.perf_counter() + self.options.artificial_delay_s
            while time.perf_counter() < end:
                pass
        compute_ns = time.perf_counter_ns() - compute_start
        commands = out.rotor_commands if self.armed else [0.0, 0.0, 0.0, 0.0]
        if not all(0.0 <= u <= 1.0 for u in commands):  # a NaN never reaches the motors
            commands = [u if 0.0 <= u <= 1.0 else 0.0 for u in commands]
        final = t + dt > self.mission.duration - 1e-9
        if final:
            self.armed = False
            commands = [0.0, 0.0, 0.0, 0.0]
        self._send_step(sample.time_usec, out.reference, commands)
        sent_ns = time.monotonic_ns()
        self.stats.record(received_ns, compute_ns, sent_ns, None if self.options.lockstep else dt)
        p, r = sample.measurement.position, out.reference.position
        self.sum_sq_position += (p[0] - r[0]) ** 2 + (p[1] - r[1]) ** 2 + (p[2] - r[2]) ** 2
        self.sum_sq_xi += sum((a - b) ** 2 for a, b in zip(out.xi, out.attitude_reference.xi))
        self.saturated_steps += out.saturated
        self.last_output, self.last_sample = out, sample
        if self.log is not None:
            self.log.write_step(t, sample, out, self.controller, commands, (sent_ns - received_ns) * 1e-3)
        if final:
            self.done = True
        if not self.options.quiet and self.stats.steps % int(5 * self.options.rate_hz) == 0:
            print(f"flightctl: t = {t:5.1f} s  position error {math.sqrt((p[0]-r[0])**2 + (p[1]-r[1])**2 + (p[2]-r[2])**2):.3f} m",
                  file=sys.stderr, flush=True)

    def _start(self, sample) -> None:
        """First sample: arm (an airborne start is armed in flight by design), take off if on the ground."""
        self.source = sample.source
        position = sample.measurement.position
        if isinstance(self.mission, AtStart):
            self.mission = self.mission.resolve(position)
        elif isinstance(self.mission, Truncated) and isinstance(self.mission.mission, AtStart):
            self.mission = Truncated(self.mission.mission.resolve(position), self.mission.duration)
        if position[2] <= AIRBORNE_HEIGHT_M:  # a --duration limit counts the takeoff too
            if isinstance(self.mission, Truncated):
                self.mission = Truncated(TakeoffThen(self.mission.mission, position), self.mission.duration)
            else:
                self.mission = TakeoffThen(self.mission, position)
        self.controller = QuadController(self.params, self.mission)
        self.armed = True
        if not self.options.quiet:
            start = "in the air" if position[2] > AIRBORNE_HEIGHT_M else "on the ground: taking off"
            print(f"flightctl: vehicle found ({sample.source} state), armed {start}", file=sys.stderr, flush=True)

    def _send_step(self, time_usec: int, reference, commands) -> None:
        mav = self.link.mav
        position, velocity, acceleration = messages.target_fields(reference)
        # the reference first, so a lockstep simulator scores the step against it
        target = mav.position_target_local_ned_encode(
            time_usec // 1000, messages.MAV_FRAME_LOCAL_NED, messages.TARGET_TYPE_MASK_PVA,
            *position, *velocity, *acceleration, 0.0, 0.0)
        controls = [float(u) for u in commands] + [0.0] * 12
        mode = (messages.MAV_MODE_FLAG_SAFETY_ARMED | messages.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                if self.armed else messages.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        flags = messages.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP if self.options.lockstep else 0
        command = mav.hil_actuator_controls_encode(time_usec, controls, mode, flags)
        self.link.send_batch((target, command))  # one datagram; the target first, as scored

    def _heartbeat(self) -> None:
        mav = self.link.mav
        base_mode = messages.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (messages.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.link.send(mav.heartbeat_encode(2, 0, base_mode, 0, 4 if self.armed else 3))  # QUADROTOR, GENERIC, ACTIVE/STANDBY

    # --- requests from the ground station ----------------------------------------------------
    def request(self, command: str) -> tuple[bool, str]:
        """arm, disarm, force_disarm, takeoff, land, mission_start: (accepted, reason)."""
        flying = self.armed and self.last_sample is not None and \
            self.last_sample.measurement.position[2] > AIRBORNE_HEIGHT_M
        if command == "arm":
            if self.last_sample is None:
                return False, "no vehicle state yet"
            self.armed = True
            return True, "armed"
        if command == "disarm":
            if flying:
                return False, "refusing to disarm in flight (force with param2 = 21196)"
            self.armed = False
            return True, "disarmed"
        if command == "force_disarm":
            self.armed = False
            return True, "disarmed (forced)"
        if command in ("takeoff", "mission_start"):
            return (True, "flying the mission") if self.armed else (False, "not armed")
        if command == "land":
            if not flying or self.controller is None:
                return False, "not flying"
            t = (self.last_sample.time_usec - self.t0_usec) * 1e-6
            self.mission = LandHere(self.last_sample.measurement.position, t)
            self.controller.trajectory = self.mission
            return True, "landing"
        return False, f"unknown request {command!r}"

    def apply_param_changes(self, values: dict) -> None:
        """The one point where a parameter changed in flight reaches the controller."""
        self.params = dict(values)
        if self.controller is not None:
            self.controller.apply_params(self.params)

    # --- the loop ---------------------------------------------------------------------------
    def run(self) -> dict:
        start = time.monotonic()
        last_heartbeat = -1.0
        last_state = time.monotonic()
        poll_timeout = min(0.05, 2.0 / self.options.rate_hz)
        while not self.done:
            now = time.monotonic()
            period = HEARTBEAT_PERIOD_S if self.t0_usec is not None else 0.2  # knock often until answered
            if now - last_heartbeat >= period:
                self._heartbeat()
                last_heartbeat = now
            received = self.link.poll(poll_timeout)
            newest = self._newest_sample(received) if received else None
            if newest is not None:
                self._act(*newest)
                last_state = time.monotonic()
            elif self.t0_usec is None:
                if time.monotonic() - start > VEHICLE_WAIT_S:
                    raise VehicleLost(f"no vehicle state on {self.link!r} after {VEHICLE_WAIT_S:.0f} s")
            elif time.monotonic() - last_state > STATE_LOSS_S:
                raise VehicleLost(f"no state sample for {STATE_LOSS_S:.0f} s: vehicle lost")
            if self.gcs is not None:
                self.gcs.service(self)
                if self.gcs.param_changes:
                    changes, self.gcs.param_changes = self.gcs.param_changes, []
                    self.apply_param_changes(self.gcs.params.as_dict())
                    if self.log is not None:  # in effect from the next sample after this one
                        t = 0.0 if self.last_sample is None else (self.last_sample.time_usec - self.t0_usec) * 1e-6
                        self.log.note(f"t={t:.6f} set by the ground station: {changes}")
        return self.summary()

    def summary(self) -> dict:
        steps = max(self.stats.steps, 1)
        return {
            "rmse_position": math.sqrt(self.sum_sq_position / steps),
            "rmse_xi": math.sqrt(self.sum_sq_xi / steps),
            "duration_s": 0.0 if self.last_time_usec is None else (self.last_time_usec - self.t0_usec) * 1e-6,
            "steps": self.stats.steps,
            "state_source": self.source,
            "saturation_fraction": self.saturated_steps / steps,
            "loop": {"rate_hz": self.stats.rate_hz(), "lockstep": self.options.lockstep,
                     "latency_us": self.stats.latency_us.summary(),
                     "compute_us": self.stats.compute_us.summary(),
                     "missed_deadlines": None if self.options.lockstep else self.stats.missed_deadlines,
                     "skipped_samples": self.stats.skipped_samples},
            "stale_samples": self.stale_samples,
            "dropped_packets": dict(self.link.dropped),
        }
