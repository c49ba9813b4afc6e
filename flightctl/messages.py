"""MAVLink messages <-> the controller's quantities.  Every frame change goes through
:mod:`flightctl.frames`; nothing here flips a sign itself.

Inbound (docs/mavlink.md): ODOMETRY is preferred (floats, microsecond stamp); from a simulator
that sends only HIL_SENSOR and HIL_STATE_QUATERNION, attitude, position and velocity come from
HIL_STATE_QUATERNION and body rates from HIL_SENSOR's gyro, with HIL_SENSOR's time_usec as clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl import frames
from flightctl.control.types import Measurement

MAV_FRAME_LOCAL_NED = 1
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAVLINK_MSG_ID_HIL_STATE_QUATERNION = 115
MAV_FRAME_BODY_FRD = 12
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP = 1
# POSITION_TARGET_LOCAL_NED.type_mask: position, velocity and acceleration given (bit 9 clear:
# acceleration, not force); yaw and yaw rate ignored (bits 10, 11)
TARGET_TYPE_MASK_PVA = (1 << 10) | (1 << 11)
# a step outside the planned flight (on the ground, landing, holding, failsafe): z ignored (bit 2),
# so a simulator scores the steps flightctl scores (a landing's height is a push into the ground,
# not a place: PX4 sends it NaN)
TARGET_TYPE_MASK_UNSCORED = TARGET_TYPE_MASK_PVA | (1 << 2)
MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4 = 2, 12
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
# base_mode of PX4's auto modes: custom mode, auto, guided, stabilized (pymavlink's px4_map)
AUTO_MODE_FLAGS = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 4 | 8 | 16


@dataclass(slots=True)
class StateSample:
    time_usec: int
    measurement: Measurement
    source: str  # "odometry", "ekf" or "truth"


def _finite(values) -> bool:
    return math.isfinite(sum(values))  # a NaN or an inf anywhere makes the sum non-finite


def sample_from_odometry(msg) -> StateSample | None:
    """ODOMETRY (LOCAL_NED pose, BODY_FRD twist) -> paper-frame measurement; None if unusable."""
    if msg.frame_id != MAV_FRAME_LOCAL_NED:
        return None
    q_ned = tuple(msg.q)
    position_ned = (msg.x, msg.y, msg.z)
    twist = (msg.vx, msg.vy, msg.vz)
    rates_frd = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
    if not math.isfinite(sum(q_ned) + sum(position_ned) + sum(twist) + sum(rates_frd)):
        return None  # a NaN or an inf anywhere makes a sum non-finite
    velocity_ned = frames.body_frd_to_ned(q_ned, twist) if msg.child_frame_id == MAV_FRAME_BODY_FRD else twist
    return StateSample(msg.time_usec, Measurement(
        frames.vec_ned_to_nwu(position_ned), frames.vec_ned_to_nwu(velocity_ned),
        frames.quat_ned_to_nwu(q_ned), frames.rates_frd_to_flu(rates_frd)), "odometry")


def heartbeat_fields(mode, armed: bool) -> tuple[int, int, int, int, int]:
    """(type, autopilot, base_mode, custom_mode, system_status) of our HEARTBEAT, the same on the
    vehicle link and the ground-station port: PX4's custom-mode encoding of the flight mode
    (flightctl.modes.px4_mode), so QGroundControl, MAVSDK and pymavlink name it; CRITICAL in
    failsafe, ACTIVE armed, STANDBY disarmed."""
    from flightctl.modes import Mode, px4_mode
    base = AUTO_MODE_FLAGS | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    status = MAV_STATE_CRITICAL if mode is Mode.FAILSAFE else (MAV_STATE_ACTIVE if armed else MAV_STATE_STANDBY)
    return MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base, px4_mode(mode), status


def global_origin_fields(origin: frames.Home, time_usec: int = 0) -> tuple[int, int, int, int]:
    """GPS_GLOBAL_ORIGIN's (latitude degE7, longitude degE7, altitude mm AMSL, time_usec) of the
    local frame's origin."""
    lat, lon, alt = frames.ned_to_global_int((0.0, 0.0, 0.0), origin)
    return lat, lon, alt, time_usec


def target_fields(reference):
    """POSITION_TARGET_LOCAL_NED's position, velocity and acceleration (NED) of a reference."""
    return (frames.vec_nwu_to_ned(reference.position), frames.vec_nwu_to_ned(reference.velocity),
            frames.vec_nwu_to_ned(reference.acceleration))


def euler_ned(quaternion_nwu):
    """(roll, pitch, yaw) of the vehicle in NED/FRD, as ATTITUDE reports it."""
    from flightctl.rotations import quat_to_euler
    return frames.euler_nwu_to_ned(quat_to_euler(quaternion_nwu))
