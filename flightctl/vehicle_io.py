"""The flight loop's side of the simulator link: state samples in, commands out.

:class:`VehicleIO` dispatches each received batch by type (one reader, DESIGN.md 4), turns
ODOMETRY (or HIL_STATE_QUATERNION + HIL_SENSOR) into state samples, drops samples that are not
newer than the last one acted on (``stale_samples``) and passes the rest through the input
guards (flightctl.guards, counted by reason), then keeps the newest.  It sends one
POSITION_TARGET_LOCAL_NED + HIL_ACTUATOR_CONTROLS datagram per step and remembers it: a lockstep
sample that comes again well after the answer (the answer was lost, the simulator re-sent the
sample) is answered again with the same datagram (``resent_answers``), never re-computed.
"""
from __future__ import annotations

import time

from flightctl import messages
from flightctl.guards import SampleGuard

RESEND_MIN_S = 0.025        # a repeated sample this long after our answer: the answer was lost


class VehicleIO:
    def __init__(self, link, params, lockstep: bool, stats):
        self.link, self.lockstep, self.stats = link, lockstep, stats
        self.guard = SampleGuard(params)
        self.odometry_seen = False
        self.stale_samples = self.resent_answers = 0
        self._last_hil_state = None
        self._last_answer = None  # (time_usec, sent monotonic s, messages)

    # --- in -------------------------------------------------------------------------------------
    def newest_sample(self, received, last_time_usec):
        """Dispatch a batch; return the newest usable (sample, receipt_ns) or None."""
        newest = None
        for msg, t_ns in received:
            kind = msg.get_type()
            if kind == "ODOMETRY":
                self.odometry_seen = True
                sample = messages.sample_from_odometry(msg)
                if sample is None:
                    self.guard.reject("unsupported_frame" if msg.frame_id != messages.MAV_FRAME_LOCAL_NED
                                      else "non_finite")
                    continue
            elif kind == "HIL_STATE_QUATERNION":
                self._last_hil_state = msg
                continue
            elif kind == "HIL_SENSOR" and not self.odometry_seen and self._last_hil_state is not None:
                sample = messages.sample_from_hil(self._last_hil_state, msg)
                if sample is None:
                    self.guard.reject("non_finite")
                    continue
            else:
                continue
            if last_time_usec is not None and sample.time_usec <= last_time_usec:
                self._not_newer(sample, t_ns)
                continue
            if newest is not None and sample.time_usec <= newest[0].time_usec:
                self.stale_samples += 1
                continue
            if self.guard.check(sample):
                continue  # rejected before the estimator, counted by reason
            if newest is not None:
                self.stats.skipped_samples += 1
            newest = (sample, t_ns)
        return newest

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
    def send_step(self, time_usec: int, reference, commands, armed: bool) -> None:
        """The reference first, so a lockstep simulator scores the step against it, then the command."""
        position, velocity, acceleration = messages.target_fields(reference)
        target = self.link.mav.position_target_local_ned_encode(
            time_usec // 1000, messages.MAV_FRAME_LOCAL_NED, messages.TARGET_TYPE_MASK_PVA,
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

    def heartbeat(self, armed: bool, custom_mode: int) -> None:
        base_mode = messages.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (messages.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.link.send(self.link.mav.heartbeat_encode(2, 0, base_mode, custom_mode,
                                                      4 if armed else 3))  # QUADROTOR, GENERIC, ACTIVE/STANDBY
