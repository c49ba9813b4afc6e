"""The trajectories a flight mode flies, built from the mission: takeoff, hold, land, time shifts.

All of them have ``sample(t) -> Reference`` and ``duration``, with t the flight loop's time
(seconds since the flight's first state sample), so the loop can swap them on a mode change
without a jump in time.  Pure: no clock, no I/O.
"""
from __future__ import annotations

import math

from flightctl.control.types import Reference
from flightctl.trajectory import Hover, Step, Waypoints, leg_time

TAKEOFF_TIME_S = 8.0        # ground start: climb to the mission's first point in this time
OWN_TAKEOFF_M = 0.5         # a mission whose first point is at most this far above the vehicle takes off itself
ENDS_ON_GROUND_M = 0.05     # a mission whose last point is this low (m, up from home) ends in a landing
ZERO3 = (0.0, 0.0, 0.0)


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
        here = (position[0], position[1], max(position[2], 1.0))
        if self.kind == "hover":
            return Hover(here, self.duration)
        return Step(here, (here[0] + 1.0, here[1], here[2]), 1.0, self.duration)


class Translated:
    """``mission`` moved by ``offset`` (x, y, z, m).  An airborne start on a state whose local
    origin is the vehicle's first position (the truth of a simulator flightctl did not start: PX4
    too takes its first HIL_STATE_QUATERNION as the origin) flies the mission from where the
    vehicle is; :class:`AboveHome` raises it to home."""

    def __init__(self, mission, offset):
        self.mission, self.offset = mission, tuple(float(v) for v in offset)
        self.duration = mission.duration

    def sample(self, t: float):
        r = self.mission.sample(t)
        (x, y, z), (dx, dy, dz) = r.position, self.offset
        return Reference((x + dx, y + dy, z + dz), r.velocity, r.acceleration, r.jerk, r.snap, r.yaw,
                         r.yaw_rate, r.yaw_acceleration)


class AboveHome(Translated):
    """``mission`` flown up from home: every point raised by ``home_z``, the height of the local
    frame at which the vehicle armed on the ground (PX4 sets its home there, and a mission's
    altitudes are relative to it).  An estimator's local origin need not be the ground: EKF2's
    height is continuous through its GPS origin (initReference), so the ground a vehicle rests on
    reads whatever height the filter had reached by then.  Without this a mission that ends at
    0 m would end below (or above) the ground the vehicle took off from."""

    def __init__(self, mission, home_z: float):
        super().__init__(mission, (0.0, 0.0, home_z))
        self.home_z = float(home_z)


class Truncated:
    """A mission flown only for its first ``duration`` seconds (short test flights)."""

    def __init__(self, mission, duration: float):
        self.mission, self.duration = mission, min(duration, mission.duration)

    def sample(self, t: float):
        return self.mission.sample(t)


class Shifted:
    """``trajectory`` started ``offset`` seconds late: sample(t) = trajectory.sample(t - offset)."""

    def __init__(self, trajectory, offset: float):
        self.trajectory, self.offset = trajectory, offset
        self.duration = offset + trajectory.duration

    def sample(self, t: float):
        return self.trajectory.sample(t - self.offset)


class LandHere:
    """Land where the vehicle is: hold x, y and descend at ``descent_rate`` (MPC_LAND_SPEED) from
    loop time t0, on through the ground: the reference keeps sinking until the land detector says
    landed (the growing error winds the thrust down, as PX4's landing velocity setpoint does).
    The descent starts smoothly: its speed blends from 0 to the rate over ``ramp_s`` (a cubic
    smooth step, peak acceleration 1.5 rate / ramp_s), so a hover does not drop its thrust to
    zero at the first step.  No end of its own (``duration`` is infinite)."""

    duration = math.inf

    def __init__(self, position, t0: float, descent_rate: float, yaw: float = 0.0, ramp_s: float = 1.0):
        self.position, self.t0, self.rate, self.yaw = tuple(position), t0, descent_rate, yaw
        self.ramp_s = max(float(ramp_s), 1e-6)

    def sample(self, t: float):
        elapsed, ramp, rate = max(t - self.t0, 0.0), self.ramp_s, self.rate
        if elapsed < ramp:
            tau = elapsed / ramp
            sunk = rate * ramp * (tau ** 3 - 0.5 * tau ** 4)
            speed = rate * (3.0 * tau * tau - 2.0 * tau ** 3)
            accel = rate * (6.0 * tau - 6.0 * tau * tau) / ramp
        else:
            sunk, speed, accel = rate * (elapsed - 0.5 * ramp), rate, 0.0
        x, y, z = self.position
        return Reference((x, y, z - sunk), (0.0, 0.0, -speed), (0.0, 0.0, -accel), ZERO3, ZERO3, self.yaw, 0.0, 0.0)


def land_ramp_s(params) -> float:
    """The landing's speed-up time: MPC_LAND_SPEED reached at MPC_ACC_DOWN_MAX / 2 at most
    (half the mission envelope's downward acceleration), and never faster than in 1 s."""
    return max(1.5 * float(params["MPC_LAND_SPEED"]) / (0.5 * float(params["MPC_ACC_DOWN_MAX"])), 1.0)


class HoldHere:
    """Hover at rest where the hold began, with its yaw, for as long as the mode lasts."""

    duration = math.inf

    def __init__(self, position, yaw: float = 0.0):
        self._reference = Reference(tuple(position), ZERO3, ZERO3, ZERO3, ZERO3, yaw, 0.0, 0.0)

    def sample(self, t: float):
        return self._reference


def resolve_at_start(mission, position):
    """A start-relative mission (also inside Truncated) placed at ``position``."""
    if isinstance(mission, AtStart):
        return mission.resolve(position)
    if isinstance(mission, Truncated) and isinstance(mission.mission, AtStart):
        return Truncated(mission.mission.resolve(position), mission.duration)
    return mission


def takeoff_time(mission, ground_position, envelope=None) -> float:
    """How long the climb to the mission's first point takes from ``ground_position``: 0 when
    that point is on the ground (at most OWN_TAKEOFF_M above the vehicle: the mission climbs
    itself, as a CSV that starts at 0 m does; a climb 'to the ground' would hold the vehicle
    pressed on it with hover thrust, where nothing can follow the controller); else
    TAKEOFF_TIME_S, or longer for a first point that the climb could not reach in it within
    ``envelope`` (trajectory.Envelope: the MPC_ limits a mission's own legs are held to)."""
    first = mission.sample(0.0).position
    if first[2] - ground_position[2] <= OWN_TAKEOFF_M:
        return 0.0
    if envelope is None:
        return TAKEOFF_TIME_S
    return max(TAKEOFF_TIME_S, leg_time(tuple(ground_position), tuple(first), envelope.xy_vel_max, envelope))


def takeoff_trajectory(mission, ground_position, t_start: float, envelope=None):
    """(The climb from ``ground_position`` to the mission, then the mission, from loop time
    ``t_start``; the climb's duration).  The mission is flown up from home, the height of
    ``ground_position`` (:class:`AboveHome`).  A Truncated (--duration) limit counts the takeoff too."""
    inner = mission.mission if isinstance(mission, Truncated) else mission
    if ground_position[2] != 0.0:
        inner = AboveHome(inner, ground_position[2])
    climb_s = takeoff_time(inner, ground_position, envelope)
    flight = TakeoffThen(inner, ground_position, climb_s) if climb_s else inner
    if isinstance(mission, Truncated):
        flight = Truncated(flight, mission.duration)
    return (Shifted(flight, t_start) if t_start else flight), climb_s
