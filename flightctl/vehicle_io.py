"""The MAVLink vehicle transport: the flight loop's side of PX4's simulator link.

:class:`MavlinkVehicle` is the transport :class:`flightctl.loop.FlightLoop` flies over a
:class:`flightctl.link.MavLink` (flightctl.transport states the contract; the in-process harness
has the other one).  It dispatches each received batch by type (one reader, docs/mavlink.md),
turns ODOMETRY (or HIL_STATE_QUATERNION + HIL_SENSOR) into state samples and drops samples that
are not newer than the last one acted on (``stale_samples``); the flight loop guards the rest.  It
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

RESEND_MIN_S = 0.025        # a repeated sample this long after our answer: the answer was lost


class MavlinkVehicle:
    """A vehicle (simulator) on ``link``; ``vehicle_alive()`` (optional) returns why the vehicle
    is gone (a bundled simulator exited) or None."""

    def __init__(self, link, lockstep: bool, vehicle_alive: Optional[Callable[[], Optional[str]]] = None):
        self.link, self.lockstep = link, lockstep
        self.realtime = not lockstep
        self._vehicle_alive = vehicle_alive
        self.odometry_seen = False
        self.stale_samples = self.resent_answers = 0
        self.unusable = {"unsupported_frame": 0, "non_finite": 0}  # samples that could not be read
        self._last_hil_state = None
        self._last_answer = None  # (time_usec, sent monotonic s, messages)

    # --- clocks ---------------------------------------------------------------------------------
    clock = staticmethod(time.monotonic)       # the watchdogs' clock, s
    now_ns = staticmethod(time.monotonic_ns)   # receipt and send stamps

    def describe(self) -> str:
        return self.link.describe()

    def vehicle_gone(self) -> Optional[str]:
        return self._vehicle_alive() if self._vehicle_alive is not None else None

    # --- in -------------------------------------------------------------------------------------
    def receive(self, timeout: float, spin: float, last_time_usec):
        """Poll the link; the state samples newer than ``last_time_usec``, in arrival order, each
        with its receipt stamp (monotonic ns).  Samples that cannot be read are counted by reason in
        ``unusable`` (the loop's guard counts what it rejects)."""
        received = self.link.poll(timeout, spin)
        if not received:
            return ()
        samples = []
        for msg, t_ns in received:
            kind = msg.get_type()
            if kind == "ODOMETRY":
                self.odometry_seen = True
                sample = messages.sample_from_odometry(msg)
            elif kind == "HIL_STATE_QUATERNION":
                self._last_hil_state = msg
                continue
            elif kind == "HIL_SENSOR" and not self.odometry_seen and self._last_hil_state is not None:
                sample = messages.sample_from_hil(self._last_hil_state, msg)
            else:
                continue
            if sample is None:
                self.unusable["unsupported_frame" if kind == "ODOMETRY" and msg.frame_id != messages.MAV_FRAME_LOCAL_NED
                              else "non_finite"] += 1
                continue
            if last_time_usec is not None and sample.time_usec <= last_time_usec:
                self._not_newer(sample, t_ns)
                continue
            if samples and sample.time_usec <= samples[-1][0].time_usec:
                self.stale_samples += 1
                continue
            samples.append((sample, t_ns))
        return samples

    def _not_newer(self, sample, t_ns: int) -> None:
        """A sample not newer than the last acted on: stale, or a lockstep re-send of it."""
        last = self._last_answer
        if (self.lockstep and last is not None and sample.time_usec == last[0]
                and t_ns * 1e-9 - last[1] > RESEND_MIN_S):
            self.resent_answers += 1
            self.link.send_batch(last[2])
            self._last_answer = (last[0], t_ns * 1e-9, last[2])
        else:
            self.stale_samples += 1

    # --- out ------------------------------------------------------------------------------------
    def send_step(self, time_usec: int, reference, commands, armed: bool, landing: bool = False) -> None:
        """The reference first, so a lockstep simulator scores the step against it (not while
        landing: its z is then a push into the ground), then the command."""
        position, velocity, acceleration = messages.target_fields(reference)
        mask = messages.TARGET_TYPE_MASK_LANDING if landing else messages.TARGET_TYPE_MASK_PVA
        target = self.link.mav.position_target_local_ned_encode(
            time_usec // 1000, messages.MAV_FRAME_LOCAL_NED, mask,
            *position, *velocity, *acceleration, 0.0, 0.0)
        self.send_command(time_usec, commands, armed, target)

    def send_command(self, time_usec: int, commands, armed: bool, target=None) -> None:
        mav = self.link.mav
        controls = [float(u) for u in commands] + [0.0] * 12
        mode = (messages.MAV_MODE_FLAG_SAFETY_ARMED | messages.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                if armed else messages.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        flags = messages.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP if self.lockstep else 0
        batch = ((target,) if target is not None else ()) + (mav.hil_actuator_controls_encode(time_usec, controls, mode, flags),)
        self.link.send_batch(batch)  # one datagram
        self._last_answer = (time_usec, time.monotonic(), batch)

    def heartbeat(self, mode, armed: bool) -> None:
        """Our HEARTBEAT (flightctl.messages.heartbeat_fields: PX4's mode encoding, CRITICAL in failsafe)."""
        self.link.send(self.link.mav.heartbeat_encode(*messages.heartbeat_fields(mode, armed)))

    def counters(self) -> dict:
        return {"stale_samples": self.stale_samples, "resent_answers": self.resent_answers,
                "unusable": dict(self.unusable), "dropped_packets": dict(self.link.dropped)}
