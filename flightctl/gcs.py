"""flightctl's ground-station port (docs/mavlink.md): the autopilot as a ground station sees it.

``GroundStation(link, params)`` answers the ground station that sends to ``link`` (a
``MavLink.udp_server``) from a system id the allow list admits (GCS_SYSID_ALLOW; by default any
but our own, ground stations default to 255), as system 1, component 1.  The flight
loop calls :meth:`GroundStation.service` every iteration; it returns at once unless
``SERVICE_PERIOD_S`` has passed, then reads the socket for at most ``SERVICE_BUDGET_S``, answers, sends due telemetry
and paces a parameter list.  It only reads the loop: arming, takeoff and the like go through
``loop.request(command) -> (accepted, reason)``; accepted PARAM_SETs are stored in the ParamSet
and listed in :attr:`GroundStation.param_changes` for the loop to apply at its one point.

Frames: NWU/FLU quantities reach the wire only through :mod:`flightctl.frames` and
:mod:`flightctl.messages`.  The controller internals (NAMED_VALUE_FLOAT ``DHAT_*``, ``NN_*``,
``ED_*``) are per channel of the paper's xi = (z, phi, theta, psi), not NED values.

The gate, the parameter protocol, STATUSTEXT and the ground station's heartbeat watch are the
shared :class:`flightctl.gcs_port.GcsPort` (sim_bridge's parameter port is one too): messages from
our own system id, from an id the allow list (GCS_SYSID_ALLOW) refuses, or for another target are
ignored and counted in :attr:`GroundStation.ignored`; refusals in :attr:`GroundStation.refused`;
malformed input by the link (``link.dropped``).  A command with an infinite parameter is denied
(NaN is MAVLink's "unset" and is left to each command's own checks).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

from flightctl import frames, messages
from flightctl.gcs_port import SERVICE_BUDGET_S, SERVICE_PERIOD_S, GcsPort
from flightctl.link import mavlink
from flightctl.modes import Mode, requested_mode
from flightctl.param_decls import CHANNEL_NAMES
from flightctl.rotations import euler_to_quat

FORCE_ARM_DISARM = 21196       # MAV_CMD_COMPONENT_ARM_DISARM param2 magic: force
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV  # 0.1.0 dev
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
CONTROL_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                   | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                   | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
ATTITUDE_TARGET_IGNORE_RATES = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                                | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                                | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
CHANNELS = tuple(CHANNEL_NAMES)  # ("Z", "PHI", "THE", "PSI"): the paper's xi, as the parameters name them

# Requests the loop decides on (loop.request); everything else is answered here.
LOOP_COMMANDS = {mavlink.MAV_CMD_NAV_TAKEOFF: "takeoff", mavlink.MAV_CMD_NAV_LAND: "land",
                 mavlink.MAV_CMD_MISSION_START: "mission_start"}

# Telemetry streams: name -> (message id, default interval s or None = only on request, what the
# builder needs from the loop: "" nothing, "sample" a state sample, "output" a sample and an output).
STREAMS = {
    "HEARTBEAT": (mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1.0, ""),
    "SYS_STATUS": (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1.0, ""),
    "ATTITUDE": (mavlink.MAVLINK_MSG_ID_ATTITUDE, 0.05, "sample"),
    "LOCAL_POSITION_NED": (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0.1, "sample"),
    "GLOBAL_POSITION_INT": (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0.2, "sample"),
    "EXTENDED_SYS_STATE": (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1.0, ""),
    "HOME_POSITION": (mavlink.MAVLINK_MSG_ID_HOME_POSITION, 5.0, ""),
    "POSITION_TARGET_LOCAL_NED": (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 0.1, "output"),
    "ATTITUDE_TARGET": (mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, 0.1, "output"),
    "SERVO_OUTPUT_RAW": (mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 0.1, "output"),
    "CONTROLLER": (mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, 0.2, "sample"),  # NN + DO internals
    "LATENCY": (mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, 1.0, "sample"),     # loop latency figures
    "AUTOPILOT_VERSION": (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, None, ""),
}

# Legacy REQUEST_DATA_STREAM groups (as ArduPilot groups them, for what we have); ALL is every group.
DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "EXTENDED_SYS_STATE"),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: ("SERVO_OUTPUT_RAW",),
    mavlink.MAV_DATA_STREAM_RAW_CONTROLLER: ("ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED"),
    mavlink.MAV_DATA_STREAM_POSITION: ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("CONTROLLER", "LATENCY"),
}
DATA_STREAMS[mavlink.MAV_DATA_STREAM_ALL] = tuple(n for group in DATA_STREAMS.values() for n in group)


@dataclass
class _Stream:
    msgid: int
    default_s: Optional[float]
    needs: str
    build: Callable
    interval_s: Optional[float] = None  # None: not sent periodically
    next_s: float = 0.0


def landed_state(armed: bool, landed: bool, mode) -> int:
    """MAV_LANDED_STATE from the land detector and the flight mode (as PX4's commander reports it):
    on the ground when disarmed or landed; taking off in TAKEOFF; landing in LAND and FAILSAFE."""
    if not armed or landed:
        return mavlink.MAV_LANDED_STATE_ON_GROUND
    if mode is Mode.TAKEOFF:
        return mavlink.MAV_LANDED_STATE_TAKEOFF
    if mode in (Mode.LAND, Mode.FAILSAFE):
        return mavlink.MAV_LANDED_STATE_LANDING
    return mavlink.MAV_LANDED_STATE_IN_AIR


def pwm_us(u: float) -> int:
    """Rotor command u in [0, 1] as a PWM pulse (us): 1000 + 1000 u (non-finite reads 1000)."""
    return 1000 + int(round(1000.0 * min(max(u, 0.0), 1.0))) if math.isfinite(u) else 1000


def heading_cdeg(yaw_ned_rad: float) -> int:
    """NED yaw (rad) as GLOBAL_POSITION_INT's heading in centidegrees, 0 .. 35999."""
    return int(round(math.degrees(yaw_ned_rad) * 100.0)) % 36000


class GroundStation(GcsPort):
    """The ground-station side of flightctl; see the module docstring.  ``home`` is the origin of
    the local frame (where the vehicle's NED positions are measured from)."""

    def __init__(self, link, params, home: frames.Home = frames.PX4_SITL_HOME):
        super().__init__(link, params)
        self.home = home
        self.telemetry_errors = 0         # messages that could not be encoded (non-finite integer fields)
        self._streams = {name: _Stream(msgid, default_s, needs, getattr(self, f"_build_{name.lower()}"), default_s)
                         for name, (msgid, default_s, needs) in STREAMS.items()}
        self._handlers = {kind: getattr(self, f"_on_{kind.lower()}") for kind in (
            "COMMAND_LONG", "COMMAND_INT", "REQUEST_DATA_STREAM", "MISSION_REQUEST_LIST", "MISSION_COUNT",
            "MISSION_CLEAR_ALL")}

    # --- the loop's entry point ---------------------------------------------------------------
    def service(self, loop) -> None:
        """Cheap unless SERVICE_PERIOD_S has passed: then poll, answer, send due telemetry."""
        now = time.monotonic()
        if not self.due(now):
            return
        # a time budget, one datagram at a time: a burst (1000 PARAM_SETs, each checked against the
        # preflight rules) waits in the socket rather than starve the control loop (it stalled 0.76 s
        # and the simulator cut the motors); what the socket cannot hold the station sends again
        deadline = now + SERVICE_BUDGET_S
        dropped = self.link.dropped
        while True:
            before = sum(dropped.values())
            received = self.link.poll(0.0, max_reads=1)
            for msg, _ in received:
                self._handle(msg, loop, now)
            if (not received and sum(dropped.values()) == before) or time.monotonic() >= deadline:
                break  # nothing was there (a datagram dropped, a bad signature, is something: read on)
        if self.gcs_system is None:
            return  # nobody to talk to yet
        self.param_service.pump()
        for stream in self._streams.values():
            if stream.interval_s is not None and now >= stream.next_s:
                stream.next_s += stream.interval_s
                if stream.next_s <= now:  # late (a stall): no burst to catch up
                    stream.next_s = now + stream.interval_s
                for msg in self._build(stream, loop):
                    self.link.send(msg)

    def farewell(self, loop) -> None:
        """The flight is over: one last HEARTBEAT (disarmed, or armed in its last mode) so the
        ground station sees the final state rather than a silence."""
        if self.gcs_system is not None:
            for msg in self._build(self._streams["HEARTBEAT"], loop):
                self.link.send(msg)

    # --- dispatch -----------------------------------------------------------------------------
    def _handle(self, msg, loop, now: float) -> None:
        first = self.gcs_system is None
        if not self.admit(msg):
            return
        if first:  # first word from a ground station: start the telemetry, one service call apart
            for i, stream in enumerate(self._streams.values()):
                stream.next_s = now + i * SERVICE_PERIOD_S
        if self.param_service.handle(msg, loop.armed):
            return
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(msg, loop)

    def _build(self, stream: _Stream, loop) -> list:
        """A stream's messages now (empty: no data yet)."""
        if (stream.needs and loop.last_sample is None) or (stream.needs == "output" and loop.last_output is None):
            return []
        try:
            return stream.build(loop)
        except ValueError:  # frames' integer helpers refuse NaN: skip this one, count it
            self.telemetry_errors += 1
            return []

    # --- commands -----------------------------------------------------------------------------
    def _on_command_long(self, msg, loop) -> None:
        self._command(msg, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7), loop)

    def _on_command_int(self, msg, loop) -> None:
        self._command(msg, (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z), loop)

    def _command(self, msg, p, loop) -> None:
        """Execute, then COMMAND_ACK to the sender, then any STATUSTEXT and reply messages."""
        if any(math.isinf(v) for v in p):
            result, reason, replies = mavlink.MAV_RESULT_DENIED, f"command {msg.command}: infinite parameter", []
        else:
            result, reason, replies = self._execute(msg.command, p, loop)
        if result == mavlink.MAV_RESULT_UNSUPPORTED:
            self.refused["command_unsupported"] += 1
        elif result != mavlink.MAV_RESULT_ACCEPTED:
            self.refused["command_denied"] += 1
        self.link.send(self.link.mav.command_ack_encode(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if reason:
            severity = mavlink.MAV_SEVERITY_ERROR if result == mavlink.MAV_RESULT_FAILED else mavlink.MAV_SEVERITY_WARNING
            self.statustext(severity, reason)
        for reply in replies:
            self.link.send(reply)

    def _execute(self, command: int, p, loop) -> tuple[int, str, list]:
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                return self._request(loop, "arm")  # no forced arming: the loop's checks always apply
            if p[0] == 0.0:
                return self._request(loop, "force_disarm" if p[1] == FORCE_ARM_DISARM else "disarm")
            return mavlink.MAV_RESULT_DENIED, f"arm/disarm: param1 {p[0]:g} is neither 1 nor 0", []
        if command == mavlink.MAV_CMD_NAV_TAKEOFF and math.isfinite(p[6]) and p[6] != 0.0:
            result, reason, replies = self._request(loop, LOOP_COMMANDS[command])
            if result == mavlink.MAV_RESULT_ACCEPTED:  # said, not silently dropped (docs/mavlink.md)
                reason = (f"takeoff: altitude {p[6]:g} m not used; the climb goes to the mission's first point")
            return result, reason, replies
        if command in LOOP_COMMANDS:
            return self._request(loop, LOOP_COMMANDS[command])
        if command == mavlink.MAV_CMD_DO_PAUSE_CONTINUE:  # param1 0: hold here, 1: continue the mission
            if p[0] in (0.0, 1.0):
                return self._request(loop, "hold" if p[0] == 0.0 else "mission_start")
            return mavlink.MAV_RESULT_DENIED, f"pause/continue: param1 {p[0]:g} is neither 0 nor 1", []
        if command == mavlink.MAV_CMD_DO_SET_MODE:  # PX4's: param2 main mode, param3 sub mode
            if not (math.isfinite(p[0]) and int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                # as PX4's commander: the custom modes are read only with this flag in param1
                return mavlink.MAV_RESULT_UNSUPPORTED, "set mode: only PX4 custom modes (param1 with " \
                    "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)", []
            wanted = requested_mode(p[1], p[2]) if all(math.isfinite(v) for v in p[1:3]) else None
            if wanted is None:
                return mavlink.MAV_RESULT_UNSUPPORTED, f"set mode: main {p[1]:g} sub {p[2]:g} is not one of " \
                    "AUTO.LOITER (hold), AUTO.MISSION, AUTO.LAND, AUTO.TAKEOFF", []
            return self._request(loop, wanted)
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(p[0], loop)
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, loop)
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(p[0], p[1])
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._get_message_interval(p[0])
        return mavlink.MAV_RESULT_UNSUPPORTED, "", []  # an ACK, so ground stations do not retry

    def _request(self, loop, command: str) -> tuple[int, str, list]:
        try:
            accepted, reason = loop.request(command)
        except Exception as exc:  # a failing request must not take the flight loop down with it
            return mavlink.MAV_RESULT_FAILED, f"{command} failed: {exc}", []
        if accepted:
            return mavlink.MAV_RESULT_ACCEPTED, "", []
        return mavlink.MAV_RESULT_DENIED, reason or f"{command} refused", []

    def _streams_of(self, msgid) -> list[_Stream]:
        return [s for s in self._streams.values() if float(s.msgid) == msgid]

    def _request_message(self, msgid, loop) -> tuple[int, str, list]:
        streams = self._streams_of(msgid)
        if not streams:
            return mavlink.MAV_RESULT_DENIED, "", []
        replies = [msg for stream in streams for msg in self._build(stream, loop)]
        if not replies:  # known, but no data yet (e.g. ATTITUDE before the first state sample)
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "", []
        return mavlink.MAV_RESULT_ACCEPTED, "", replies

    def _set_message_interval(self, msgid, interval_us) -> tuple[int, str, list]:
        """param2: interval in us, -1 disables, 0 restores the default; applies to every stream
        of that message id.  Intervals below SERVICE_PERIOD_S are raised to it."""
        streams = self._streams_of(msgid)
        if not streams or not (interval_us >= 0.0 or interval_us == -1.0):
            return mavlink.MAV_RESULT_DENIED, "", []
        now = time.monotonic()
        for s in streams:
            s.interval_s = (None if interval_us == -1.0 else s.default_s if interval_us == 0.0
                            else max(interval_us * 1e-6, SERVICE_PERIOD_S))
            if s.interval_s is not None:
                s.next_s = min(s.next_s, now + s.interval_s)  # a shorter interval starts at once
        return mavlink.MAV_RESULT_ACCEPTED, "", []

    def _get_message_interval(self, msgid) -> tuple[int, str, list]:
        """MESSAGE_INTERVAL: us, -1 disabled, 0 a message we never send."""
        if not (0 <= msgid <= 65535 and msgid == int(msgid)):
            return mavlink.MAV_RESULT_DENIED, "", []
        streams = self._streams_of(msgid)
        us = 0 if not streams else -1 if streams[0].interval_s is None else int(round(streams[0].interval_s * 1e6))
        return mavlink.MAV_RESULT_ACCEPTED, "", [self.link.mav.message_interval_encode(int(msgid), us)]

    def _on_request_data_stream(self, msg, loop) -> None:
        """Legacy stream rates (MAVProxy sends these): rate Hz; stop, or rate 0, disables."""
        now = time.monotonic()
        for name in DATA_STREAMS.get(msg.req_stream_id, ()):
            s = self._streams[name]
            if msg.start_stop and msg.req_message_rate > 0:
                s.interval_s = max(1.0 / msg.req_message_rate, SERVICE_PERIOD_S)
                s.next_s = now
            else:
                s.interval_s = None

    # --- missions: the loop flies a trajectory, not a MAVLink mission, so the mission is empty --
    def _on_mission_request_list(self, msg, loop) -> None:
        self.link.send(self.link.mav.mission_count_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type))

    def _on_mission_count(self, msg, loop) -> None:
        """An upload (MISSION_COUNT) is refused; clearing the empty mission succeeds."""
        result = mavlink.MAV_MISSION_ACCEPTED if msg.get_type() == "MISSION_CLEAR_ALL" else mavlink.MAV_MISSION_UNSUPPORTED
        self.link.send(self.link.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                        msg.mission_type))

    _on_mission_clear_all = _on_mission_count

    # --- telemetry builders: each returns the messages to send (empty: no data yet) -------------
    @staticmethod
    def _elapsed_us(loop) -> int:
        """Time of the newest state sample since the flight's first one (the samples' clock)."""
        t0 = loop.t0_usec if loop.t0_usec is not None else loop.last_sample.time_usec
        return max(loop.last_sample.time_usec - t0, 0)

    def _time_ms(self, loop) -> int:
        return (self._elapsed_us(loop) // 1000) & 0xFFFFFFFF

    def _build_heartbeat(self, loop) -> list:
        """PX4's custom-mode encoding of the flight mode; CRITICAL in failsafe (messages.heartbeat_fields)."""
        return [self.link.mav.heartbeat_encode(*messages.heartbeat_fields(loop.modes.mode, loop.armed))]

    def _build_sys_status(self, loop) -> list:
        """Control functions present; enabled while armed; unhealthy if the estimates went
        non-finite.  No battery model (unknown values); CPU load is not measured (0)."""
        healthy = CONTROL_SENSORS
        if loop.controller is not None and not loop.controller.state_is_finite():
            healthy = 0
        dropped = sum(self.link.dropped.values())
        total = dropped + self.received + sum(self.ignored.values())
        drop_rate = int(10000 * dropped / total) if total else 0
        return [self.link.mav.sys_status_encode(CONTROL_SENSORS, CONTROL_SENSORS if loop.armed else 0, healthy, 0,
                                                65535, -1, -1, drop_rate, min(dropped, 65535), 0, 0, 0, 0)]

    def _build_attitude(self, loop) -> list:
        m = loop.last_sample.measurement
        roll, pitch, yaw = messages.euler_ned(m.quaternion)
        return [self.link.mav.attitude_encode(self._time_ms(loop), roll, pitch, yaw, *frames.rates_flu_to_frd(m.rates))]

    def _build_local_position_ned(self, loop) -> list:
        m = loop.last_sample.measurement
        return [self.link.mav.local_position_ned_encode(self._time_ms(loop), *frames.vec_nwu_to_ned(m.position),
                                                        *frames.vec_nwu_to_ned(m.velocity))]

    def _build_global_position_int(self, loop) -> list:
        m = loop.last_sample.measurement
        lat, lon, alt_mm = frames.ned_to_global_int(frames.vec_nwu_to_ned(m.position), self.home)
        home_alt_mm = frames.ned_to_global_int(frames.vec_nwu_to_ned((0.0, 0.0, loop.home_z)), self.home)[2]
        velocity_cmps = frames.vec_mps_to_cmps(frames.vec_nwu_to_ned(m.velocity))
        hdg = heading_cdeg(messages.euler_ned(m.quaternion)[2])
        return [self.link.mav.global_position_int_encode(self._time_ms(loop), lat, lon, alt_mm, alt_mm - home_alt_mm,
                                                         *velocity_cmps, hdg)]

    def _build_extended_sys_state(self, loop) -> list:
        if loop.last_sample is None:
            state = mavlink.MAV_LANDED_STATE_UNDEFINED
        else:
            state = landed_state(loop.armed, loop.land.state.landed, loop.modes.mode)
        return [self.link.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, state)]

    def _build_home_position(self, loop) -> list:
        """Home is above the local frame's origin at the height where the vehicle last armed on
        the ground (the loop's home_z; the mission's heights are up from it); q (1, 0, 0, 0):
        level, facing north."""
        home_ned = frames.vec_nwu_to_ned((0.0, 0.0, loop.home_z))
        lat, lon, alt_mm = frames.ned_to_global_int(home_ned, self.home)
        t_us = self._elapsed_us(loop) if loop.last_sample is not None else 0
        return [self.link.mav.home_position_encode(lat, lon, alt_mm, *home_ned, (1.0, 0.0, 0.0, 0.0),
                                                   0.0, 0.0, 0.0, t_us)]

    def _build_position_target_local_ned(self, loop) -> list:
        position, velocity, acceleration = messages.target_fields(loop.last_output.reference)
        landing = loop.modes.mode is Mode.LAND
        return [self.link.mav.position_target_local_ned_encode(
            self._time_ms(loop), mavlink.MAV_FRAME_LOCAL_NED,
            messages.TARGET_TYPE_MASK_UNSCORED if landing else messages.TARGET_TYPE_MASK_PVA,
            *position, *velocity, *acceleration, 0.0, 0.0)]

    def _build_attitude_target(self, loop) -> list:
        """Desired attitude (xi's phi, theta, psi) as q FRD -> NED; thrust T/m * m / (n T_max)."""
        out = loop.last_output
        _, phi, theta, psi = out.attitude_reference.xi
        q = frames.quat_nwu_to_ned(euler_to_quat(phi, theta, psi))
        full = len(out.thrusts) * self.params["MOT_T_MAX"]
        thrust = out.attitude_reference.thrust_per_mass * self.params["VEH_MASS"] / full
        return [self.link.mav.attitude_target_encode(self._time_ms(loop), ATTITUDE_TARGET_IGNORE_RATES, q,
                                                     0.0, 0.0, 0.0, min(max(thrust, 0.0), 1.0))]

    def _build_servo_output_raw(self, loop) -> list:
        """PWM of the commands the rotors get: 1000 (stopped) for all while disarmed."""
        commands = loop.last_output.rotor_commands
        pwm = [pwm_us(u if loop.armed else 0.0) for u in commands][:8]
        return [self.link.mav.servo_output_raw_encode(self._elapsed_us(loop) & 0xFFFFFFFF, 0,
                                                      *(pwm + [0] * (8 - len(pwm))))]

    def _named(self, loop, name: str, value: float):
        return self.link.mav.named_value_float_encode(self._time_ms(loop), name.encode("ascii"), float(value))

    def _build_controller(self, loop) -> list:
        """The controller's status(): D_hat (DHAT_*), Delta_hat (NN_*), observer error e_D (ED_*)
        per channel and |W| (W_NORM) of the inner NN + DO; D_hat (TDHAT_X/Y) and |W| (TW_NORM) of
        the translational one while it flies; and when the simulator sends its truth, the
        estimate's error against it (EST_ERR_H / _V m, EST_ERR_T tilt / _Y heading deg)."""
        if loop.controller is None:
            return []
        status = loop.controller.status()
        out = []
        inner, trn = status.inner, status.translational
        if inner is not None:
            for prefix, values in (("DHAT", inner.disturbance_estimate), ("NN", inner.nn_estimate),
                                   ("ED", inner.observer_error)):
                out += [self._named(loop, f"{prefix}_{c}", v) for c, v in zip(CHANNELS, values)]
        if not out:
            return []  # before the controller's first step, or a controller without an NN + DO
        out.append(self._named(loop, "W_NORM", inner.weight_norm))
        if trn is not None and trn.disturbance_estimate:
            out += [self._named(loop, f"TDHAT_{a}", v) for a, v in zip("XY", trn.disturbance_estimate)]
            out.append(self._named(loop, "TW_NORM", trn.weight_norm))
        score = getattr(loop, "truth_score", None)
        if score is not None and score.last_errors is not None:  # the estimate against the simulator's truth
            out += [self._named(loop, name, v) for name, v in zip(("EST_ERR_H", "EST_ERR_V", "EST_ERR_T",
                                                                  "EST_ERR_Y"), score.last_errors)]
        return out

    def _build_latency(self, loop) -> list:
        """State-in to command-out latency (us) percentiles, and missed deadlines."""
        summary = loop.stats.latency_us.summary()
        if summary["p50"] is None:
            return []
        return [self._named(loop, "LAT_P50", summary["p50"]), self._named(loop, "LAT_P99", summary["p99"]),
                self._named(loop, "LAT_MAX", summary["max"]), self._named(loop, "MISSED", loop.stats.missed_deadlines)]

    def _build_autopilot_version(self, loop) -> list:
        zeros = [0] * 8
        return [self.link.mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, zeros, zeros, zeros,
                                                       0, 0, 0)]
