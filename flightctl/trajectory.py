"""Reference trajectories the controller tracks, in the paper's North-West-Up frame.

Every trajectory has ``sample(t) -> Reference`` (t in s since the mission start), ``duration``
(s, when the mission ends) and ``initial()`` (= ``sample(0)``).  The guidance (eq 31-33, with the
corrections of docs/paper_corrections.md) feeds forward the reference's acceleration, jerk and snap, so
all of them are analytic.  ``sample`` runs once per control step at 1 kHz: plain ``math`` on
floats.

Units: metres, seconds, radians; yaw about +z (up), 0 = north, counter-clockwise positive.
Pure: no clock, no I/O except the explicit file loaders.
"""
from __future__ import annotations

import bisect
import json
import math
from dataclasses import dataclass
from os import PathLike
from typing import Sequence

from flightctl.constants import GRAVITY_MPS2, POSITION_LIMIT_M
from flightctl.frames import Home
from flightctl.control.types import Reference, Vec3
from flightctl.control.types import at_rest as _at_rest

EARTH_RADIUS_M = 6371000.0  # mean radius, the value of PX4's local projection
MISSION_TIME_LIMIT_S = 1.0e6  # about 11.6 days: longer than any flight of this vehicle
MIN_LEG_S = 1.0e-3            # a waypoint leg's shortest duration: one control step at 1 kHz
GROUND_LEG_M = 0.05           # a leg with both ends this low (m, up from home) is on the ground: no sideways


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def _vec3(name: str, value: Sequence[float]) -> Vec3:
    if len(value) != 3:
        raise ValueError(f"{name} must have 3 components (x, y, z), got {len(value)}")
    return (_finite(f"{name}.x", value[0]), _finite(f"{name}.y", value[1]),
            _finite(f"{name}.z", value[2]))


class _Trajectory:
    """What every trajectory shares: ``initial()``, the reference at t = 0 (an airborne start
    puts the vehicle in trim there, docs/paper_corrections.md)."""

    def initial(self) -> Reference:
        return self.sample(0.0)  # type: ignore[attr-defined]


class PaperTrajectory(_Trajectory):
    """The paper's mission (section 4): x, y sinusoids of period 10 s (eq 34-35) at height z0
    (m), then from descent_start (s) a descent at descent_rate (m/s) down to z = 0 (docs/paper_corrections.md:
    touchdown and end at t = duration = 50 s).  Defined for every t; z stays 0 after touchdown.
    The vertical velocity steps at the start of the descent and at touchdown, as in the paper."""

    OMEGA_RADPS = math.pi / 5.0  # eq 34-35: pi t / 5

    def __init__(self, z0: float = 8.0, descent_start: float = 10.0,
                 descent_rate: float = 0.2, duration: float = 50.0) -> None:
        self.z0 = _finite("z0", z0)
        self.descent_start = _finite("descent_start", descent_start)
        self.descent_rate = _finite("descent_rate", descent_rate)
        self.duration = _finite("duration", duration)
        if self.z0 < 0.0 or self.descent_rate < 0.0 or self.duration <= 0.0:
            raise ValueError("need z0 >= 0, descent_rate >= 0 and duration > 0")

    def sample(self, t: float) -> Reference:
        w = self.OMEGA_RADPS
        sin_x, cos_x = math.sin(w * t + math.pi / 4.0), math.cos(w * t + math.pi / 4.0)  # eq 34
        sin_y, cos_y = math.sin(w * t + math.pi), math.cos(w * t + math.pi)  # eq 35
        z, vz = self.z0, 0.0
        if t > self.descent_start:
            z, vz = self.z0 - self.descent_rate * (t - self.descent_start), -self.descent_rate
            if z <= 0.0:
                z, vz = 0.0, 0.0
        w2 = w * w
        w3 = w2 * w
        w4 = w3 * w
        return Reference((sin_x + math.sqrt(2.0) / 2.0, sin_y, z),
                         (w * cos_x, w * cos_y, vz),
                         (-w2 * sin_x, -w2 * sin_y, 0.0),
                         (-w3 * cos_x, -w3 * cos_y, 0.0),
                         (w4 * sin_x, w4 * sin_y, 0.0))


class Hover(_Trajectory):
    """Hold position (NWU m) and yaw (rad) for duration (s)."""

    def __init__(self, position: Sequence[float] = (0.0, 0.0, 1.0), duration: float = 10.0,
                 yaw: float = 0.0) -> None:
        self.duration = _finite("duration", duration)
        self._reference = _at_rest(_vec3("position", position), _finite("yaw", yaw))

    def sample(self, t: float) -> Reference:
        return self._reference


class Step(_Trajectory):
    """Position start until step_time (s), end from then on (NWU m); derivatives zero.  The
    guidance's PD handles the jump."""

    def __init__(self, start: Sequence[float] = (0.0, 0.0, 1.0),
                 end: Sequence[float] = (1.0, 0.0, 1.0), step_time: float = 1.0,
                 duration: float = 10.0, yaw: float = 0.0) -> None:
        self.step_time = _finite("step_time", step_time)
        self.duration = _finite("duration", duration)
        yaw = _finite("yaw", yaw)
        self._before = _at_rest(_vec3("start", start), yaw)
        self._after = _at_rest(_vec3("end", end), yaw)

    def sample(self, t: float) -> Reference:
        return self._after if t >= self.step_time else self._before


# --- waypoints: straight legs, rest to rest ------------------------------------------------------

# the 7th-order smooth step sigma(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7 on [0, 1] and its
# derivatives, highest power first (Horner); its peaks bound a leg's speed, acceleration, jerk, snap
_SIGMA = ((-20.0, 70.0, -84.0, 35.0, 0.0, 0.0, 0.0, 0.0),
          (-140.0, 420.0, -420.0, 140.0, 0.0, 0.0, 0.0),
          (-840.0, 2100.0, -1680.0, 420.0, 0.0, 0.0),
          (-4200.0, 8400.0, -5040.0, 840.0, 0.0),
          (-16800.0, 25200.0, -10080.0, 840.0))
SIGMA_PEAKS = (1.0, 2.1875, 7.513188404, 52.5, 840.0)  # max |sigma^(k)| on [0, 1], k = 0..4


def _horner(coefficients: tuple[float, ...], tau: float) -> float:
    """Polynomial with coefficients highest power first, at tau."""
    value = 0.0
    for c in coefficients:
        value = value * tau + c
    return value


class Waypoints(_Trajectory):
    """Waypoint to waypoint along straight legs (NWU m, at the given times s), resting at each.

    Leg i runs p(t) = p_i + (p_(i+1) - p_i) sigma(tau), tau = (t - t_i) / T_i, with the 7th-order
    smooth step sigma (zero velocity, acceleration and jerk at both ends, monotone from 0 to 1):
    the reference never leaves the segment between two consecutive waypoints, so never the box
    they span; a waypoint repeated in position is a hold; the acceleration fed forward is
    continuous (the snap steps at the waypoints).  This is the minimum-snap path of each leg taken
    alone, which through unevenly timed waypoints of a whole mission swings far outside them
    (a climb to 2.5 m held for 32 s flew to 10 m); stopping at each waypoint, as PX4's mission
    does at a waypoint with no acceptance overshoot, cannot.  Each leg's peak speed is
    2.1875 |dp| / T_i, acceleration 7.51 |dp| / T_i^2, jerk 52.5 |dp| / T_i^3
    (:data:`SIGMA_PEAKS`); :func:`check_envelope` refuses a mission beyond the vehicle's.
    ``yaws`` (rad, optional) turn the short way on each leg, with the same smooth step;
    ``labels`` name each waypoint in messages (e.g. a file's line).
    """

    def __init__(self, times: Sequence[float], positions: Sequence[Sequence[float]],
                 yaws: Sequence[float] | None = None, labels: Sequence[str] | None = None) -> None:
        if len(times) < 2 or len(positions) != len(times):
            raise ValueError(f"need at least 2 waypoints and one position per time, got "
                             f"{len(times)} times and {len(positions)} positions")
        if yaws is not None and len(yaws) != len(times):
            raise ValueError(f"need one yaw per time, got {len(yaws)} for {len(times)} times")
        times_s = [_finite(f"times[{i}]", t) for i, t in enumerate(times)]
        for i in range(1, len(times_s)):
            if not times_s[i] > times_s[i - 1]:
                raise ValueError(f"times must be strictly increasing: times[{i}] = "
                                 f"{times_s[i]} after {times_s[i - 1]}")
        self.points: tuple[Vec3, ...] = tuple(_vec3(f"positions[{i}]", p) for i, p in enumerate(positions))
        self.labels = tuple(labels) if labels is not None else tuple(f"waypoint {i + 1}" for i in range(len(times_s)))
        # times a flight can have, legs a controller step can follow (and whose powers stay finite)
        if not 0.0 <= times_s[0] or times_s[-1] > MISSION_TIME_LIMIT_S:
            bad = 0 if times_s[0] < 0.0 else len(times_s) - 1
            raise ValueError(f"{self.labels[bad]}: time {times_s[bad]:g} s is outside 0 .. {MISSION_TIME_LIMIT_S:g} s")
        for i in range(1, len(times_s)):
            if times_s[i] - times_s[i - 1] < MIN_LEG_S:
                raise ValueError(f"{self.labels[i]}: {times_s[i] - times_s[i - 1]:g} s after the previous waypoint:"
                                 f" a leg lasts at least {MIN_LEG_S:g} s")
        for label, p in zip(self.labels, self.points):  # what the state guard would refuse (flightctl.guards)
            if max(map(abs, p)) > POSITION_LIMIT_M:
                raise ValueError(f"{label}: position {p} is farther than {POSITION_LIMIT_M / 1e3:g} km from home")
        yaw_rad = [0.0] * len(times_s) if yaws is None else [_finite(f"yaws[{i}]", y) for i, y in enumerate(yaws)]
        for i in range(1, len(yaw_rad)):  # unwrapped: each leg turns the short way
            yaw_rad[i] = yaw_rad[i - 1] + math.remainder(yaw_rad[i] - yaw_rad[i - 1], math.tau)
        self.times: tuple[float, ...] = tuple(times_s)
        self.yaws = tuple(yaw_rad)
        self.duration = times_s[-1]
        self._first = _at_rest(self.points[0], math.remainder(yaw_rad[0], math.tau))
        self._last = _at_rest(self.points[-1], math.remainder(yaw_rad[-1], math.tau))

    def leg_peaks(self, i: int) -> tuple[float, float, float, float, float]:
        """Leg i's peak horizontal speed, climb rate, descent rate (m/s), horizontal and vertical
        acceleration (m/s^2), and the largest jerk (m/s^3): from :data:`SIGMA_PEAKS`."""
        (x0, y0, z0), (x1, y1, z1) = self.points[i], self.points[i + 1]
        T = self.times[i + 1] - self.times[i]
        h, dz = math.hypot(x1 - x0, y1 - y0), z1 - z0
        v, a, j = SIGMA_PEAKS[1] / T, SIGMA_PEAKS[2] / T ** 2, SIGMA_PEAKS[3] / T ** 3
        return (h * v, max(dz, 0.0) * v, max(-dz, 0.0) * v, h * a, abs(dz) * a, math.hypot(h, dz) * j)

    def sample(self, t: float) -> Reference:
        times = self.times
        if t <= times[0]:
            return self._first
        if t >= times[-1]:
            return self._last
        i = min(bisect.bisect_right(times, t) - 1, len(times) - 2)
        T = times[i + 1] - times[i]
        tau = (t - times[i]) / T
        s0, s1, s2, s3, s4 = (_horner(c, tau) for c in _SIGMA)
        s1, s2, s3, s4 = s1 / T, s2 / T ** 2, s3 / T ** 3, s4 / T ** 4
        (x0, y0, z0), (x1, y1, z1) = self.points[i], self.points[i + 1]
        dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
        psi0, dpsi = self.yaws[i], self.yaws[i + 1] - self.yaws[i]
        return Reference((x0 + dx * s0, y0 + dy * s0, z0 + dz * s0),
                         (dx * s1, dy * s1, dz * s1),
                         (dx * s2, dy * s2, dz * s2),
                         (dx * s3, dy * s3, dz * s3),
                         (dx * s4, dy * s4, dz * s4),
                         math.remainder(psi0 + dpsi * s0, math.tau), dpsi * s1, dpsi * s2)

    def leg_at(self, t: float) -> str:
        """The leg flown at t, named by its waypoints' labels."""
        i = min(max(bisect.bisect_right(self.times, t) - 1, 0), len(self.times) - 2)
        return f"{self.labels[i]} to {self.labels[i + 1]}"


# --- the vehicle's envelope ------------------------------------------------------------------------

@dataclass(frozen=True)
class Envelope:
    """What a mission may ask of the vehicle (m/s, m/s^2, m/s^3; z >= floor_m, m up from home)."""

    xy_vel_max: float = 12.0      # MPC_XY_VEL_MAX
    z_vel_max_up: float = 3.0     # MPC_Z_VEL_MAX_UP
    z_vel_max_dn: float = 1.5     # MPC_Z_VEL_MAX_DN
    acc_hor_max: float = 3.0      # MPC_ACC_HOR (and the tilt limit: g tan(GDN_TILT_MAX))
    acc_up_max: float = 4.0       # MPC_ACC_UP_MAX
    acc_down_max: float = 3.0     # MPC_ACC_DOWN_MAX
    jerk_max: float = 4.0         # MPC_JERK_AUTO
    floor_m: float = 0.0          # home's height: a mission below it flies into the ground
    yaw_rate_max: float = math.radians(45.0)  # rad/s: MPC_YAWRAUTO_MAX (deg/s)

    @classmethod
    def from_params(cls, params) -> "Envelope":
        """flightctl's mission limits (the MPC_ parameters, PX4's names and defaults), the
        horizontal acceleration also within the tilt limit GDN_TILT_MAX."""
        tilt = math.tan(float(params["GDN_TILT_MAX"])) * GRAVITY_MPS2
        return cls(float(params["MPC_XY_VEL_MAX"]), float(params["MPC_Z_VEL_MAX_UP"]),
                   float(params["MPC_Z_VEL_MAX_DN"]), min(float(params["MPC_ACC_HOR"]), tilt),
                   float(params["MPC_ACC_UP_MAX"]), float(params["MPC_ACC_DOWN_MAX"]),
                   float(params["MPC_JERK_AUTO"]), yaw_rate_max=math.radians(float(params["MPC_YAWRAUTO_MAX"])))


def check_envelope(trajectory, envelope: Envelope, step_s: float = 0.01) -> None:
    """ValueError naming where ``trajectory`` leaves ``envelope``: for waypoints the leg (by its
    waypoints' labels) from the analytic peaks, for any other trajectory the time of the first
    sample beyond (sampled every ``step_s``)."""
    e = envelope
    if isinstance(trajectory, Waypoints):
        for i, p in enumerate(trajectory.points):
            if p[2] < e.floor_m - 1e-9:
                raise ValueError(f"{trajectory.labels[i]}: z = {p[2]:g} m is below home (z = {e.floor_m:g})")
        for i in range(len(trajectory.points) - 1):
            v_xy, v_up, v_dn, a_xy, a_z, jerk = trajectory.leg_peaks(i)
            where = f"{trajectory.labels[i]} to {trajectory.labels[i + 1]}"
            for value, limit, what, name in (
                    (v_xy, e.xy_vel_max, "horizontal speed", "MPC_XY_VEL_MAX"),
                    (v_up, e.z_vel_max_up, "climb rate", "MPC_Z_VEL_MAX_UP"),
                    (v_dn, e.z_vel_max_dn, "descent rate", "MPC_Z_VEL_MAX_DN"),
                    (a_xy, e.acc_hor_max, "horizontal acceleration", "MPC_ACC_HOR (or the tilt limit)"),
                    (a_z, min(e.acc_up_max, e.acc_down_max), "vertical acceleration", "MPC_ACC_UP_MAX/DOWN_MAX"),
                    (jerk, e.jerk_max, "jerk", "MPC_JERK_AUTO")):
                if value > limit * (1.0 + 1e-9):
                    raise ValueError(f"{where}: peak {what} {value:.3g} exceeds {name} {limit:g} "
                                     f"(give the leg more time)")
            turn = abs(trajectory.yaws[i + 1] - trajectory.yaws[i])  # unwrapped: the short way
            yaw_rate = turn * SIGMA_PEAKS[1] / (trajectory.times[i + 1] - trajectory.times[i])
            if yaw_rate > e.yaw_rate_max * (1.0 + 1e-9):
                raise ValueError(f"{where}: peak yaw rate {math.degrees(yaw_rate):.3g} deg/s exceeds "
                                 f"MPC_YAWRAUTO_MAX {math.degrees(e.yaw_rate_max):g} (give the leg more time)")
        return
    n = int(math.ceil(trajectory.duration / step_s))
    for k in range(n + 1):
        t = min(k * step_s, trajectory.duration)
        r = trajectory.sample(t)
        (vx, vy, vz), (ax, ay, az) = r.velocity, r.acceleration
        problems = ((r.position[2] < e.floor_m - 1e-9, f"z = {r.position[2]:.3g} m is below home"),
                    (math.hypot(vx, vy) > e.xy_vel_max, f"horizontal speed {math.hypot(vx, vy):.3g} m/s exceeds MPC_XY_VEL_MAX {e.xy_vel_max:g}"),
                    (vz > e.z_vel_max_up, f"climb rate {vz:.3g} m/s exceeds MPC_Z_VEL_MAX_UP {e.z_vel_max_up:g}"),
                    (-vz > e.z_vel_max_dn, f"descent rate {-vz:.3g} m/s exceeds MPC_Z_VEL_MAX_DN {e.z_vel_max_dn:g}"),
                    (math.hypot(ax, ay) > e.acc_hor_max, f"horizontal acceleration {math.hypot(ax, ay):.3g} m/s^2 exceeds MPC_ACC_HOR (or the tilt limit) {e.acc_hor_max:.3g}"),
                    (az > e.acc_up_max or -az > e.acc_down_max, f"vertical acceleration {az:.3g} m/s^2 beyond MPC_ACC_UP_MAX/DOWN_MAX"),
                    (abs(r.yaw_rate) > e.yaw_rate_max * (1.0 + 1e-9), f"yaw rate {math.degrees(abs(r.yaw_rate)):.3g} deg/s exceeds MPC_YAWRAUTO_MAX {math.degrees(e.yaw_rate_max):g}"))
        for bad, text in problems:
            if bad:
                raise ValueError(f"at t = {t:.2f} s: {text}")


# --- loaders ----------------------------------------------------------------------------------

def load_waypoint_csv(path: str | PathLike) -> Waypoints:
    """CSV with header ``t,x,y,z`` or ``t,x,y,z,yaw`` (s, NWU m, rad); blank and ``#`` lines
    are skipped.  Errors raise ValueError as ``file:line: reason``."""
    name, header = str(path), None
    times, positions, yaws, labels = [], [], [], []
    with open(path, encoding="utf-8-sig") as file:
        try:
            lines = list(file)
        except UnicodeDecodeError:
            raise ValueError(f"{name}: not a text file (UTF-8 expected)") from None
        for line_number, line in enumerate(lines, 1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            fields = [field.strip() for field in text.split(",")]
            if header is None:
                header = [field.lower() for field in fields]
                if header not in (["t", "x", "y", "z"], ["t", "x", "y", "z", "yaw"]):
                    raise ValueError(f"{name}:{line_number}: header must be t,x,y,z[,yaw], "
                                     f"got {text!r}")
                continue
            if len(fields) != len(header):
                raise ValueError(f"{name}:{line_number}: expected {len(header)} values "
                                 f"({','.join(header)}), got {len(fields)}")
            try:
                values = [float(field) for field in fields if "_" not in field]  # Python's 1_0 is no number here
                if len(values) != len(fields):
                    raise ValueError(text)
            except ValueError:
                raise ValueError(f"{name}:{line_number}: not a number in {text!r}") from None
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"{name}:{line_number}: non-finite value in {text!r}")
            if times and values[0] <= times[-1]:
                raise ValueError(f"{name}:{line_number}: time {values[0]} s is not after the "
                                 f"previous {times[-1]} s")
            times.append(values[0])
            positions.append(values[1:4])
            yaws.append(values[4] if len(values) == 5 else 0.0)
            labels.append(f"{name}:{line_number}")
    if header is None:
        raise ValueError(f"{name}: empty file, expected a header t,x,y,z[,yaw]")
    if len(times) < 2:
        raise ValueError(f"{name}: needs at least 2 waypoints, got {len(times)}")
    try:
        return refuse_ground_legs(Waypoints(times, positions, yaws if len(header) == 5 else None, labels=labels))
    except ValueError as error:  # named by its line already, or by the file
        raise ValueError(str(error) if str(error).startswith(name) else f"{name}: {error}") from None


def refuse_ground_legs(path: Waypoints) -> Waypoints:
    """A mission's waypoints, refused (ValueError naming the waypoint) when a leg moves sideways
    along the ground, both ends at most GROUND_LEG_M up: it would be flown as a skid."""
    for i in range(1, len(path.points)):
        (x0, y0, z0), (x1, y1, z1) = path.points[i - 1], path.points[i]
        if z0 <= GROUND_LEG_M and z1 <= GROUND_LEG_M and math.hypot(x1 - x0, y1 - y0) > GROUND_LEG_M:
            raise ValueError(f"{path.labels[i]}: the leg to it moves {math.hypot(x1 - x0, y1 - y0):.2f} m along the"
                             f" ground (both ends at most {GROUND_LEG_M:g} m up): climb first, then move")
    return path


def north_west_m(lat_deg: float, lon_deg: float, home_lat_deg: float,
                 home_lon_deg: float) -> tuple[float, float]:
    """Metres north and west of home, flat-earth (equirectangular) approximation on a sphere of
    radius EARTH_RADIUS_M: good to well under 1 m within a few km of home, away from the poles."""
    north = math.radians(lat_deg - home_lat_deg) * EARTH_RADIUS_M
    east_deg = (lon_deg - home_lon_deg + 180.0) % 360.0 - 180.0
    west = -math.radians(east_deg) * EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg))
    return north, west


_NAV_WAYPOINT, _NAV_LAND, _NAV_TAKEOFF = 16, 21, 22
_FRAME_GLOBAL, _FRAME_GLOBAL_RELATIVE_ALT = 0, 3


def leg_time(start: Vec3, end: Vec3, speed: float, envelope: "Envelope") -> float:
    """The shortest time (s, at least 1) of a rest-to-rest leg from ``start`` to ``end`` whose
    peaks (:data:`SIGMA_PEAKS`) stay within the horizontal ``speed`` (m/s) and the envelope's
    climb and descent rates, accelerations and jerk."""
    e = envelope
    h = math.hypot(end[0] - start[0], end[1] - start[1])
    dz = end[2] - start[2]
    v, a, j = SIGMA_PEAKS[1], SIGMA_PEAKS[2], SIGMA_PEAKS[3]
    return max(1.0, v * h / min(speed, e.xy_vel_max), v * max(dz, 0.0) / e.z_vel_max_up,
               v * max(-dz, 0.0) / e.z_vel_max_dn, math.sqrt(a * h / e.acc_hor_max),
               math.sqrt(a * abs(dz) / min(e.acc_up_max, e.acc_down_max)),
               (j * math.hypot(h, dz) / e.jerk_max) ** (1.0 / 3.0))


def load_qgc_plan(path: str | PathLike, cruise_speed: float = 1.0,
                  envelope: "Envelope | None" = None) -> Waypoints:
    """QGroundControl ``.plan`` mission as Waypoints, starting on the ground at home at t = 0.

    Items: SimpleItem with command 16 NAV_WAYPOINT, 22 NAV_TAKEOFF (climb vertically, then go to
    its lat/lon if given) or 21 NAV_LAND (go to its lat/lon at the current height, then descend to
    z = 0); params[4..6] = lat, lon (deg; null = stay), alt (m above home; frame 0 = AMSL, minus
    home's altitude).  Lat/lon become north/west metres about plannedHomePosition (flat earth,
    see north_west_m).  Each leg is a straight rest-to-rest leg (:class:`Waypoints`) whose peak
    speed is cruise_speed (m/s), slower where the envelope's acceleration or jerk asks for it,
    and at least 1 s long (:func:`leg_time`)."""
    name = str(path)
    cruise_speed = _finite("cruise_speed", cruise_speed)
    if cruise_speed <= 0.0:
        raise ValueError(f"{name}: cruise_speed must be > 0 m/s, got {cruise_speed}")
    try:
        with open(path, encoding="utf-8-sig") as file:
            plan = json.load(file)
    except json.JSONDecodeError as error:
        raise ValueError(f"{name}: not JSON ({error})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{name}: not a text file (UTF-8 expected)") from None
    except RecursionError:
        raise ValueError(f"{name}: not a QGC plan (JSON nested too deeply)") from None
    try:
        items = plan["mission"]["items"]
        home_lat, home_lon, home_alt = (float(v) for v in plan["mission"]["plannedHomePosition"][:3])
        if not isinstance(items, list):
            raise TypeError("mission.items is not a list")
    except (KeyError, TypeError, ValueError, IndexError) as error:
        raise ValueError(f"{name}: missing or malformed mission.items / "
                         f"mission.plannedHomePosition ({error!r})") from None
    if not (-90.0 <= home_lat <= 90.0 and -180.0 <= home_lon <= 180.0 and math.isfinite(home_alt)):
        raise ValueError(f"{name}: mission.plannedHomePosition {home_lat:g}, {home_lon:g}, {home_alt:g} is not a place"
                         " (latitude -90..90, longitude -180..180 deg, a finite altitude)")
    times, points, labels = [0.0], [(0.0, 0.0, 0.0)], [f"{name}: home"]
    envelope = envelope or Envelope()
    where = ""

    def go_to(point: Vec3) -> None:
        distance = math.dist(points[-1], point)
        if distance > 1e-6:
            times.append(times[-1] + leg_time(points[-1], point, cruise_speed, envelope))
            points.append(point)
            labels.append(where)

    for number, item in enumerate(items, 1):
        where = f"{name}: mission item {number}"
        if not isinstance(item, dict) or item.get("type") != "SimpleItem":
            kind = item.get("type") if isinstance(item, dict) else type(item).__name__
            raise ValueError(f"{where}: only SimpleItem is supported, got {kind!r}")
        command, params = item.get("command"), item.get("params")
        if command not in (_NAV_WAYPOINT, _NAV_LAND, _NAV_TAKEOFF):
            raise ValueError(f"{where}: unsupported command {command!r} (supported: 16 "
                             f"NAV_WAYPOINT, 21 NAV_LAND, 22 NAV_TAKEOFF)")
        frame = item.get("frame", _FRAME_GLOBAL_RELATIVE_ALT)
        if frame not in (_FRAME_GLOBAL, _FRAME_GLOBAL_RELATIVE_ALT):
            raise ValueError(f"{where}: unsupported frame {frame!r} (supported: 0, 3)")
        try:
            lat, lon, alt = params[4], params[5], params[6]
            alt = float(alt) - (home_alt if frame == _FRAME_GLOBAL else 0.0)
            here = points[-1]
            north, west = (here[0], here[1]) if lat is None or lon is None else \
                north_west_m(float(lat), float(lon), home_lat, home_lon)
            if not all(math.isfinite(v) for v in (north, west, alt)):
                raise ValueError("non-finite coordinate")
        except (TypeError, ValueError, IndexError) as error:
            raise ValueError(f"{where}: params must be 7 numbers with lat, lon, alt at "
                             f"4..6 ({error})") from None
        if command == _NAV_TAKEOFF:
            go_to((here[0], here[1], alt))
            go_to((north, west, alt))
        elif command == _NAV_LAND:
            go_to((north, west, here[2]))
            go_to((north, west, 0.0))
        else:
            go_to((north, west, alt))
    if len(points) < 2:
        raise ValueError(f"{name}: the mission goes nowhere from home")
    path = refuse_ground_legs(Waypoints(times, points, labels=labels))
    path.geodetic_home = Home(home_lat, home_lon, home_alt)  # where its metres are about (flightctl.loop places it)
    return path


TRAJECTORIES = ("paper", "hover", "step")  # plus any path ending in .csv or .plan


def make_trajectory(name: str, **options):
    """A trajectory by name (TRAJECTORIES) or from a file (.csv, .plan), with its options."""
    builders = {"paper": PaperTrajectory, "hover": Hover, "step": Step}
    lower = str(name).lower()
    if lower in builders:
        builder = builders[lower]
    elif lower.endswith(".csv"):
        builder = lambda: load_waypoint_csv(name)  # noqa: E731 (no options)
    elif lower.endswith(".plan"):
        builder = lambda **kw: load_qgc_plan(name, **kw)  # noqa: E731
    else:
        raise ValueError(f"unknown trajectory {name!r}: expected one of {', '.join(TRAJECTORIES)}"
                         f" or a .csv / .plan file")
    try:
        return builder(**options)
    except TypeError as error:
        raise ValueError(f"trajectory {name!r}: bad options {sorted(options)} ({error})") from None
