"""Reference trajectories the controller tracks, in the paper's North-West-Up frame.

Every trajectory has ``sample(t) -> Reference`` (t in s since the mission start), ``duration``
(s, when the mission ends) and ``initial()`` (= ``sample(0)``).  The guidance (eq 31-33, with the
corrections of docs/paper_corrections.md) feeds forward the reference's acceleration, jerk and snap, so
all of them are analytic.  ``sample`` runs once per control step at 1 kHz: plain ``math`` on
floats; the numpy/scipy work (the minimum-snap solve) happens once, at construction.

Units: metres, seconds, radians; yaw about +z (up), 0 = north, counter-clockwise positive.
Pure: no clock, no I/O except the explicit file loaders.
"""
from __future__ import annotations

import bisect
import json
import math
from os import PathLike
from typing import Sequence

import numpy as np

from flightctl.control.types import Reference, Vec3
from flightctl.control.types import at_rest as _at_rest

EARTH_RADIUS_M = 6371000.0  # mean radius, the value of PX4's local projection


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


# --- minimum snap -----------------------------------------------------------------------------

_DEGREE = 7  # 7th-order segments: the minimum-snap optimum is piecewise of degree 2*4 - 1
_TERMS = _DEGREE + 1


def _derivative_row(order: int, s: float) -> np.ndarray:
    """d^order/ds^order of the monomials (1, s, ..., s^7), evaluated at s."""
    row = np.zeros(_TERMS)
    for j in range(order, _TERMS):
        row[j] = math.perm(j, order) * s ** (j - order)
    return row


def _snap_cost_matrix() -> np.ndarray:
    """Q with integral_0^1 (d^4 p / ds^4)^2 ds = a^T Q a for p(s) = sum_j a_j s^j."""
    q = np.zeros((_TERMS, _TERMS))
    for j in range(4, _TERMS):
        for k in range(4, _TERMS):
            q[j, k] = math.perm(j, 4) * math.perm(k, 4) / (j + k - 7)
    return q


def _solve_minimum_snap(times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Coefficients c[segment, j, axis] of p(tau) = sum_j c_j tau^j, tau = t - times[segment].

    Minimises sum over segments of integral (d^4 p / dt^4)^2 dt subject to: each segment passes
    through its two waypoints; velocity, acceleration, jerk zero at both ends; derivatives 1..4
    continuous at interior waypoints.  Solved through the sparse KKT system in normalised time
    s = tau / T (T the segment duration), one factorisation for all axes."""
    durations = np.diff(times)
    segments, axes = len(durations), values.shape[1]
    mean = durations.mean()
    import scipy.sparse  # lazily: only waypoint missions need it, and it costs start-up time
    import scipy.sparse.linalg

    cost = scipy.sparse.block_diag([_snap_cost_matrix() * (mean / T) ** 7 for T in durations])
    rows, cols, entries, targets = [], [], [], []

    def constrain(terms: list[tuple[int, np.ndarray]], target) -> None:
        for segment, row in terms:
            for j in np.flatnonzero(row):
                rows.append(len(targets))
                cols.append(_TERMS * segment + j)
                entries.append(row[j])
        targets.append(np.broadcast_to(target, (axes,)))

    for i in range(segments):
        constrain([(i, _derivative_row(0, 0.0))], values[i])
        constrain([(i, _derivative_row(0, 1.0))], values[i + 1])
    for order in (1, 2, 3):  # at rest at both ends
        constrain([(0, _derivative_row(order, 0.0))], 0.0)
        constrain([(segments - 1, _derivative_row(order, 1.0))], 0.0)
    for i in range(segments - 1):  # d^k/dtau^k = (d^k/ds^k) / T^k continuous, k = 1..4
        ratio = math.sqrt(durations[i + 1] / durations[i])
        for order in range(1, 5):
            constrain([(i, _derivative_row(order, 1.0) * ratio ** order),
                       (i + 1, -_derivative_row(order, 0.0) / ratio ** order)], 0.0)

    unknowns = _TERMS * segments
    a = scipy.sparse.csr_matrix((entries, (rows, cols)), shape=(len(targets), unknowns))
    b = np.array(targets)
    kkt = scipy.sparse.bmat([[cost, a.T], [a, None]], format="csc")
    rhs = np.vstack([np.zeros((unknowns, axes)), b])
    try:
        normalised = scipy.sparse.linalg.splu(kkt).solve(rhs)[:unknowns]
    except RuntimeError as error:
        raise ValueError(f"minimum-snap system is singular: {error}") from None
    residual = np.abs(a @ normalised - b).max()
    if not (np.all(np.isfinite(normalised)) and residual <= 1e-6 * (1.0 + np.abs(b).max())):
        raise ValueError("minimum-snap system is ill-conditioned (segment durations too uneven?)")
    normalised = normalised.reshape(segments, _TERMS, axes)
    powers = durations[:, None] ** np.arange(_TERMS)[None, :]  # a_j s^j = (a_j / T^j) tau^j
    return normalised / powers[:, :, None]


def _horner(coefficients: tuple[float, ...], tau: float) -> float:
    """Polynomial with coefficients highest power first, at tau."""
    value = 0.0
    for c in coefficients:
        value = value * tau + c
    return value


class Waypoints(_Trajectory):
    """Minimum-snap path through positions (NWU m) at times (s), from rest to rest.

    Each segment and axis (x, y, z, yaw) is a 7th-order polynomial of the segment's local time,
    continuous up to snap at interior waypoints (the optimum is in fact continuous to the 6th
    derivative, the problem's natural conditions); velocity, acceleration and jerk are zero at
    the ends.  Before the first and after the last time the reference rests at the end points.
    The path rounds corners: it is smooth, not stop-and-go.  yaws (rad, optional) are unwrapped
    so each leg turns the short way; ``sample`` returns yaw wrapped to [-pi, pi].
    """

    def __init__(self, times: Sequence[float], positions: Sequence[Sequence[float]],
                 yaws: Sequence[float] | None = None) -> None:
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
        points = [_vec3(f"positions[{i}]", p) for i, p in enumerate(positions)]
        yaw_rad = np.unwrap([_finite(f"yaws[{i}]", y) for i, y in enumerate(yaws)]
                            if yaws is not None else np.zeros(len(times_s)))
        values = np.column_stack([np.array(points), yaw_rad])
        coefficients = _solve_minimum_snap(np.array(times_s), values)
        self.times: tuple[float, ...] = tuple(times_s)
        self.duration = times_s[-1]
        # polynomials[segment][axis]: ascending coefficients in local time (s); for tools, tests
        self.polynomials = tuple(tuple(tuple(float(c) for c in coefficients[i, :, axis])
                                       for axis in range(4)) for i in range(len(points) - 1))
        # _derivatives[segment][axis][order]: order-th derivative, highest power first (Horner)
        self._derivatives = tuple(
            tuple(tuple(tuple(float(c) * math.perm(j, order) for j, c in enumerate(poly)
                              if j >= order)[::-1] for order in range(5)) for poly in segment)
            for segment in self.polynomials)
        self._first = _at_rest(points[0], math.remainder(yaw_rad[0], math.tau))
        self._last = _at_rest(points[-1], math.remainder(yaw_rad[-1], math.tau))

    def sample(self, t: float) -> Reference:
        times = self.times
        if t < times[0]:
            return self._first
        if t > times[-1]:
            return self._last
        i = min(bisect.bisect_right(times, t) - 1, len(self._derivatives) - 1)
        tau = t - times[i]
        x, y, z, yaw = self._derivatives[i]
        h = _horner
        return Reference((h(x[0], tau), h(y[0], tau), h(z[0], tau)),
                         (h(x[1], tau), h(y[1], tau), h(z[1], tau)),
                         (h(x[2], tau), h(y[2], tau), h(z[2], tau)),
                         (h(x[3], tau), h(y[3], tau), h(z[3], tau)),
                         (h(x[4], tau), h(y[4], tau), h(z[4], tau)),
                         math.remainder(h(yaw[0], tau), math.tau), h(yaw[1], tau), h(yaw[2], tau))


# --- loaders ----------------------------------------------------------------------------------

def load_waypoint_csv(path: str | PathLike) -> Waypoints:
    """CSV with header ``t,x,y,z`` or ``t,x,y,z,yaw`` (s, NWU m, rad); blank and ``#`` lines
    are skipped.  Errors raise ValueError as ``file:line: reason``."""
    name, header = str(path), None
    times, positions, yaws = [], [], []
    with open(path, encoding="utf-8") as file:
        for line_number, line in enumerate(file, 1):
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
                values = [float(field) for field in fields]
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
    if header is None:
        raise ValueError(f"{name}: empty file, expected a header t,x,y,z[,yaw]")
    try:
        return Waypoints(times, positions, yaws if len(header) == 5 else None)
    except ValueError as error:
        raise ValueError(f"{name}: {error}") from None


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


def load_qgc_plan(path: str | PathLike, cruise_speed: float = 1.0) -> Waypoints:
    """QGroundControl ``.plan`` mission as Waypoints, starting on the ground at home at t = 0.

    Items: SimpleItem with command 16 NAV_WAYPOINT, 22 NAV_TAKEOFF (climb vertically, then go to
    its lat/lon if given) or 21 NAV_LAND (go to its lat/lon at the current height, then descend to
    z = 0); params[4..6] = lat, lon (deg; null = stay), alt (m above home; frame 0 = AMSL, minus
    home's altitude).  Lat/lon become north/west metres about plannedHomePosition (flat earth,
    see north_west_m).  Each leg takes distance / cruise_speed (m/s), at least 1 s."""
    name = str(path)
    cruise_speed = _finite("cruise_speed", cruise_speed)
    if cruise_speed <= 0.0:
        raise ValueError(f"{name}: cruise_speed must be > 0 m/s, got {cruise_speed}")
    try:
        with open(path, encoding="utf-8") as file:
            plan = json.load(file)
    except json.JSONDecodeError as error:
        raise ValueError(f"{name}: not JSON ({error})") from None
    try:
        items = plan["mission"]["items"]
        home_lat, home_lon, home_alt = (float(v) for v in plan["mission"]["plannedHomePosition"][:3])
        if not isinstance(items, list):
            raise TypeError("mission.items is not a list")
    except (KeyError, TypeError, ValueError, IndexError) as error:
        raise ValueError(f"{name}: missing or malformed mission.items / "
                         f"mission.plannedHomePosition ({error!r})") from None
    times, points = [0.0], [(0.0, 0.0, 0.0)]

    def go_to(point: Vec3) -> None:
        distance = math.dist(points[-1], point)
        if distance > 1e-6:
            times.append(times[-1] + max(1.0, distance / cruise_speed))
            points.append(point)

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
    try:
        return Waypoints(times, points)
    except ValueError as error:
        raise ValueError(f"{name}: {error}") from None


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
