"""The MAVLink vehicle transport: the flight loop's side of PX4's simulator link.

:class:`MavlinkVehicle` is the transport :class:`flightctl.loop.FlightLoop` flies over a
:class:`flightctl.link.MavLink` (flightctl.transport states the contract; the in-process harness
has the other one).  It dispatches each received batch by type (one reader, docs/mavlink.md),
reads every state message with :class:`flightctl.sensor_input.SimulatorMessages` (the reader the
in-process transport shares) and drops step items that are not newer than the newest one answered
(``stale_samples``); once the simulator's clock went back (restarted), every sample is answered
and none is flown again (``unusable.clock_back``: the flight loop's state-loss failsafe).  The
flight loop's state source and guard take the rest.  It
sends one POSITION_TARGET_LOCAL_NED + HIL_ACTUATOR_CONTROLS datagram per step and remembers it: a
lockstep sample that comes again well after the answer (the answer was lost, the simulator re-sent
the sample) is answered again with the same datagram (``resent_answers``), never re-computed.
Its clock is the wall clock (time.monotonic): in lockstep no state means no simulated time either,
so the samples' clock cannot time its own loss.
"""
from __future__ import annotations

import time
from typing import Callable, Optional

from flightctl import messages
from flightctl.messages import StateSample
from flightctl.sensor_input import SensorSample, SimulatorMessages, TruthSample, UnusableSample

RESEND_MIN_S = 0.025        # a repeated sample this long after our answer: the answer was lost
CLOCK_BACK_US = 500_000     # a step this far behind the newest answered: the simulator's clock went back


class MavlinkVehicle:
    """A vehicle (simulator) on ``link``; ``vehicle_alive()`` (optional) returns why the vehicle
    is gone (a bundled simulator exited) or None.  ``step_kind`` is what steps the flight: the
    :mod:`flightctl.sensor_input` item the state source flies on ("sensors": HIL_SENSOR for the
    estimator, "odometry": ODOMETRY, "truth": HIL_STATE_QUATERNION); truth items always come along
    (they score the flight)."""

    STEP_ITEMS = {"sensors": SensorSample, "odometry": StateSample, "truth": TruthSample}

    def __init__(self, link, lockstep: bool, vehicle_alive: Optional[Callable[[], Optional[str]]] = None,
                 step_kind: str = "odometry"):
        self.link, self.lockstep = link, lockstep
        self.realtime = not lockstep
        self._vehicle_alive = vehicle_alive
        self.set_step_kind(step_kind)
        self.input = SimulatorMessages()
        self.stale_samples = self.resent_answers = 0
        self._last_answer = None  # (time_usec, sent monotonic s, messages)
        self._newest_answer_us = None  # the newest time_usec answered
        self._clock_went_back = False  # for good: a restarted simulator is not flown again
        self._asked_truth = False

    def set_step_kind(self, step_kind: str) -> None:
        """What steps the flight (the flight loop says, from its state source)."""
        self.step_type = self.STEP_ITEMS[step_kind]

    @property
    def unusable(self) -> dict:
        return self.input.unusable

    # --- clocks ---------------------------------------------------------------------------------
    clock = staticmethod(time.monotonic)       # the watchdogs' clock, s
    now_ns = staticmethod(time.monotonic_ns)   # receipt and send stamps

    def describe(self) -> str:
        return self.link.describe()

    def vehicle_gone(self) -> Optional[str]:
        return self._vehicle_alive() if self._vehicle_alive is not None else None

    def arrivals(self) -> str:
        """What the simulator has sent so far (sensor_input.SimulatorMessages.report)."""
        return self.input.report()

    # --- in -------------------------------------------------------------------------------------
    def receive(self, timeout: float, spin: float, last_time_usec):
        """Poll the link; the items newer than the last one answered (step items) and every truth
        item, in arrival order, each with its receipt stamp (monotonic ns).  What cannot be read is
        counted by reason in ``unusable`` (the loop's guard counts what it rejects)."""
        # lockstep: one datagram at a time, so a sample's sensors are acted on before the truth
        # queued behind them is parsed (sim_bridge sends the two apart, docs/mavlink.md)
        received = self.link.poll(timeout, spin, 1) if self.lockstep else self.link.poll(timeout, spin)
        if not received:
            return ()
        if not self._asked_truth:
            self._ask_for_truth()
        feed, step_type = self.input.feed, self.step_type
        newest = self._newest_answer_us if self._newest_answer_us is not None else last_time_usec
        items = []
        for msg, t_ns in received:
            item = feed(msg)
            if item is None:
                continue
            kind = type(item)
            if kind is UnusableSample:  # a HIL_SENSOR step without a usable IMU sample: answered
                if step_type is not SensorSample:
                    continue
                kind = step_type
            if self._clock_went_back:
                if kind is step_type:
                    item = self._after_clock_back(item, t_ns)
                    if item is not None:
                        items.append((item, t_ns))
                continue  # nor its truth: its times no longer pair with ours
            if kind is step_type:
                if newest is not None and item.time_usec <= newest:
                    item = self._not_newer(item, t_ns, newest)
                    if item is None:
                        continue
                elif items and any(type(i) is not TruthSample and i.time_usec >= item.time_usec for i, _ in items):
                    self.stale_samples += 1
                    continue
            elif kind is not TruthSample:
                continue  # not what this flight steps on (ODOMETRY beside raw sensors, say)
            items.append((item, t_ns))
        return items

    def _ask_for_truth(self) -> None:
        """HIL_STATE_QUATERNION every sample, as PX4 asks for it (jMAVSim sends it only on request)."""
        self._asked_truth = True
        mav = self.link.mav
        self.link.send(mav.command_long_encode(0, 0, messages.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                               messages.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 0, 0, 0, 0, 0, 0))

    def _not_newer(self, sample, t_ns: int, newest: int):
        """A step sample not newer than the newest answered: a lockstep re-send of the last one
        (answered again, None), one from a clock that went back by CLOCK_BACK_US or more (a
        restarted simulator: an UnusableSample, answered but never flown, as the vehicle is not
        lost while it streams), else stale (None)."""
        t = sample.time_usec
        if self._repeat_of_last(t, t_ns):
            return None
        if t < newest - CLOCK_BACK_US:
            self._clock_went_back = True
            self.input.unusable["clock_back"] += 1
            return UnusableSample(t, "clock_back")
        self.stale_samples += 1
        return None

    def _repeat_of_last(self, t: int, t_ns: int) -> bool:
        """The sample last answered, again: a lockstep re-send well after the answer is answered
        again with it (``resent_answers``), a duplicate dropped (``stale_samples``)."""
        last = self._last_answer
        if last is None or t != last[0]:
            return False
        if self.lockstep and t_ns * 1e-9 - last[1] > RESEND_MIN_S:
            self.resent_answers += 1
            self.link.send_batch(last[2])
            self._last_answer = (last[0], t_ns * 1e-9, last[2])
        else:
            self.stale_samples += 1
        return True

    def _after_clock_back(self, sample, t_ns: int):
        """Once the simulator's clock went back, each new step sample is answered but never flown
        (an UnusableSample; the state-loss failsafe): its clock no longer says how old our estimate
        is.  A re-send of the last one answered is answered again, a duplicate dropped."""
        t = sample.time_usec
        if self._repeat_of_last(t, t_ns):
            return None
        self.input.unusable["clock_back"] += 1
        return UnusableSample(t, "clock_back")

    # --- out ------------------------------------------------------------------------------------
    def send_step(self, time_usec: int, reference, commands, armed: bool, scored: bool = True) -> None:
        """The command, then the reference in a datagram of its own (a simulator scores the step
        against it by its time_boot_ms; only a step of the planned flight, ``scored``: the others
        say z ignored): building and packing the target is off the critical path."""
        self.send_command(time_usec, commands, armed)
        position, velocity, acceleration = messages.target_fields(reference)
        mask = messages.TARGET_TYPE_MASK_PVA if scored else messages.TARGET_TYPE_MASK_UNSCORED
        self.link.send(self.link.mav.position_target_local_ned_encode(
            (time_usec // 1000) & 0xFFFFFFFF, messages.MAV_FRAME_LOCAL_NED, mask,  # uint32: wraps at 49.7 days
            *position, *velocity, *acceleration, 0.0, 0.0))

    def send_command(self, time_usec: int, commands, armed: bool) -> None:
        mav = self.link.mav
        controls = [float(u) for u in commands] + [0.0] * 12
        mode = (messages.MAV_MODE_FLAG_SAFETY_ARMED | messages.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                if armed else messages.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        flags = messages.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP if self.lockstep else 0
        batch = (mav.hil_actuator_controls_encode(time_usec, controls, mode, flags),)
        self.link.send_batch(batch)  # the simulator steps on it
        self._last_answer = (time_usec, time.monotonic(), batch)
        if self._newest_answer_us is None or time_usec > self._newest_answer_us:
            self._newest_answer_us = time_usec

    def heartbeat(self, mode, armed: bool) -> None:
        """Our HEARTBEAT (flightctl.messages.heartbeat_fields: PX4's mode encoding, CRITICAL in failsafe)."""
        self.link.send(self.link.mav.heartbeat_encode(*messages.heartbeat_fields(mode, armed)))

    def send_origin(self, origin) -> None:
        """GPS_GLOBAL_ORIGIN of the estimator's ``origin`` (PX4 sends it once its EKF has an
        origin): the frame our POSITION_TARGET_LOCAL_NED are in."""
        self.link.send(self.link.mav.gps_global_origin_encode(*messages.global_origin_fields(origin)))

    def counters(self) -> dict:
        return {"stale_samples": self.stale_samples, "resent_answers": self.resent_answers,
                "unusable": {k: v for k, v in self.unusable.items() if v or k in ("non_finite", "unsupported_frame")},
                "dropped_packets": dict(self.link.dropped), "arrivals": self.input.report()}
