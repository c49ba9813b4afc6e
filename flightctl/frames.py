"""The one place where the paper's frames meet MAVLink's, and SI units meet MAVLink's message units.

Frames (docs/frames.md).  The paper's model is written in an inertial **North-West-Up** frame
with a **Front-Left-Up** body frame; MAVLink uses **North-East-Down** and **Front-Right-Down**.  Both
pairs differ by the same rotation C = Rx(pi) = diag(1, -1, -1), which is its own inverse, so every
conversion below is the same formula in both directions:

=================================  =======================================================
quantity                           NWU/FLU  <->  NED/FRD
=================================  =======================================================
world vector (position, velocity,  (x, y, z) <-> (x, -y, -z)
acceleration), body vector
(specific force, body velocity)
ZYX Euler angles                   (phi, theta, psi) <-> (phi, -theta, -psi)
body rates                         (p, q, r) <-> (p, -q, -r)
quaternion body -> world           q_ned = q_x(pi) q_nwu q_x(pi)^-1 = (w, x, -y, -z)
rotation matrix body -> world      R_ned = C R_nwu C
=================================  =======================================================

Sign intuition (worked in ``tests/test_frames.py``): a roll to the right is positive in both
conventions; a nose-up pitch is *negative* theta in the paper's frame (a positive rotation about
+y = left dips the nose towards -z = down) and positive in NED; a yaw towards the west is positive
psi in NWU and negative in NED.

Quaternions are scalar first, ``q_body_to_world`` (v_world = R(q) v_body), as in
:mod:`flightctl.rotations`, whose arithmetic this module reuses.  Everything is plain floats on
tuples: these run in the 1 kHz loop, where numpy's per-call overhead would dominate.

Units of the MAVLink side are in the names: ``_degE7`` (degrees * 1e7), ``_mm``, ``_cmps`` (cm/s),
``_mg`` (milli-g), ``_hpa``, ``_gauss``.  Integer helpers round to nearest and saturate at the
range of the message field they feed, so a large value can never make pymavlink's pack fail.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.constants import GRAVITY_MPS2
from flightctl.rotations import Quat, Vec3, rotate, rotate_inverse

# --------------------------------------------------------------------------------------------
# Frames: NWU/FLU (paper) <-> NED/FRD (MAVLink).  Rotation by pi about x; self-inverse.
# --------------------------------------------------------------------------------------------


def vec_nwu_to_ned(v: Vec3) -> Vec3:
    """World vector (position m, velocity m/s, acceleration m/s^2) from NWU to NED."""
    return (v[0], -v[1], -v[2])


def vec_ned_to_nwu(v: Vec3) -> Vec3:
    """World vector from NED to NWU."""
    return (v[0], -v[1], -v[2])


def vec_flu_to_frd(v: Vec3) -> Vec3:
    """Body vector (specific force, body-axis velocity, force) from FLU to FRD."""
    return (v[0], -v[1], -v[2])


def vec_frd_to_flu(v: Vec3) -> Vec3:
    """Body vector from FRD to FLU."""
    return (v[0], -v[1], -v[2])


def rates_flu_to_frd(w: Vec3) -> Vec3:
    """Body rates (p, q, r) rad/s about FLU axes to rates about FRD axes: (p, -q, -r)."""
    return (w[0], -w[1], -w[2])


def rates_frd_to_flu(w: Vec3) -> Vec3:
    """Body rates about FRD axes to rates about FLU axes."""
    return (w[0], -w[1], -w[2])


def euler_nwu_to_ned(euler: Vec3) -> Vec3:
    """ZYX Euler angles (phi, theta, psi) rad of FLU-in-NWU to those of FRD-in-NED.

    C Rz(psi) Ry(theta) Rx(phi) C = Rz(-psi) Ry(-theta) Rx(phi), since conjugating by a half turn
    about x reverses the y and z axes.
    """
    return (euler[0], -euler[1], -euler[2])


def euler_ned_to_nwu(euler: Vec3) -> Vec3:
    """ZYX Euler angles of FRD-in-NED to those of FLU-in-NWU."""
    return (euler[0], -euler[1], -euler[2])


def quat_nwu_to_ned(q_body_to_nwu: Quat) -> Quat:
    """Quaternion FLU -> NWU to quaternion FRD -> NED: q_x(pi) q q_x(pi)^-1 = (w, x, -y, -z)."""
    return (q_body_to_nwu[0], q_body_to_nwu[1], -q_body_to_nwu[2], -q_body_to_nwu[3])


def quat_ned_to_nwu(q_body_to_ned: Quat) -> Quat:
    """Quaternion FRD -> NED to quaternion FLU -> NWU."""
    return (q_body_to_ned[0], q_body_to_ned[1], -q_body_to_ned[2], -q_body_to_ned[3])


def rotor_frd_to_flu(px_m: float, py_m: float, km: float) -> tuple[tuple[float, float], float]:
    """One rotor of PX4's control allocator to our body FLU: its hub (x, y) in m and its reaction
    torque about body +z (up) per N of thrust, in m.

    PX4 (ActuatorEffectivenessRotors::computeEffectivenessMatrix, v1.15.2) places rotor i at
    (CA_ROTORi_PX, CA_ROTORi_PY) in body FRD and gives it the moment ct (p x a) - ct KM a about the
    FRD axes with the thrust axis a = (0, 0, -1) (up): a yaw torque +KM T about FRD +z (down), so
    KM > 0 is a counter-clockwise rotor seen from above (module.yaml: "positive value for a rotor
    with CCW rotation"), whose reaction turns the body clockwise: -KM T about FLU +z."""
    x, y, _ = vec_frd_to_flu((px_m, py_m, 0.0))
    _, _, yaw_moment = vec_frd_to_flu((0.0, 0.0, km))
    return (x, y), yaw_moment


def body_frd_to_ned(q_body_to_ned: Quat, v_frd: Vec3) -> Vec3:
    """Rotate a body-FRD vector into NED, e.g. ODOMETRY's body-frame velocity (child frame FRD)."""
    return rotate(q_body_to_ned, v_frd)


def ned_to_body_frd(q_body_to_ned: Quat, v_ned: Vec3) -> Vec3:
    """Rotate an NED vector into body FRD axes (R^T v), e.g. ODOMETRY's velocity when sending."""
    return rotate_inverse(q_body_to_ned, v_ned)


# --------------------------------------------------------------------------------------------
# Position about a home: local NED metres <-> latitude/longitude/altitude.
# --------------------------------------------------------------------------------------------

EARTH_RADIUS_M = 6371000.0  # mean radius, as PX4's geo library (CONSTANTS_RADIUS_OF_EARTH)


@dataclass(frozen=True, slots=True)
class Home:
    """Origin of the local NED frame: WGS-84 latitude/longitude (deg) and altitude AMSL (m)."""
    lat_deg: float
    lon_deg: float
    alt_m: float


PX4_SITL_HOME = Home(47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)


def parse_home(text: str) -> Home:
    """'LAT,LON,ALT' (degrees, degrees, metres AMSL) -> Home; ValueError naming --home otherwise."""
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--home wants LAT,LON,ALT (degrees, degrees, metres AMSL), not {text!r}") from None
    if not (-89.0 <= lat <= 89.0 and -180.0 <= lon <= 180.0 and -500.0 <= alt <= 9000.0):
        raise ValueError(f"--home {text!r} is out of range (lat -89..89, lon -180..180, alt -500..9000 m)")
    return Home(lat, lon, alt)


def simulator_home(home_text: str | None, environ) -> Home:
    """The home a simulator flies about, as PX4 SITL reads it: ``home_text`` (sim_bridge's
    --home), else PX4_HOME_LAT / PX4_HOME_LON / PX4_HOME_ALT when set, else PX4_SITL_HOME.
    sim_bridge takes its home here, and flightctl the home of the sim_bridge it starts (the
    truth's origin).  ``environ``: the process environment (a mapping, handed in: no I/O here).
    ValueError naming the input."""
    if home_text is not None:
        return parse_home(home_text)
    env = environ
    if any(env.get(k) for k in ("PX4_HOME_LAT", "PX4_HOME_LON", "PX4_HOME_ALT")):
        d = PX4_SITL_HOME
        text = ",".join(env.get(k) or str(v) for k, v in (("PX4_HOME_LAT", d.lat_deg), ("PX4_HOME_LON", d.lon_deg),
                                                           ("PX4_HOME_ALT", d.alt_m)))
        try:
            return parse_home(text)
        except ValueError as exc:
            raise ValueError(f"PX4_HOME_LAT/LON/ALT: {exc}") from None
    return PX4_SITL_HOME


def ned_to_geodetic(pos_ned_m: Vec3, home: Home = PX4_SITL_HOME) -> Vec3:
    """Local NED position (m) to (lat deg, lon deg, alt m AMSL), flat earth about ``home``.

    Equirectangular (flat earth): north/R and east/(R cos lat_home) radians, altitude = home - down.
    It is exactly invertible by :func:`geodetic_to_ned`.  Against PX4's azimuthal-equidistant
    projection it differs by about 2e-4 of the offset per km (0.2 m at 1 km), far below GPS noise
    for flights that stay within a few hundred metres of home.  Not valid near the poles.
    """
    lat0 = math.radians(home.lat_deg)
    lat = home.lat_deg + math.degrees(pos_ned_m[0] / EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(pos_ned_m[1] / (EARTH_RADIUS_M * math.cos(lat0)))
    return (lat, math.remainder(lon, 360.0), home.alt_m - pos_ned_m[2])  # lon in [-180, 180]: across the antimeridian


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, home: Home = PX4_SITL_HOME) -> Vec3:
    """(lat deg, lon deg, alt m AMSL) to local NED metres about ``home`` (inverse of the above)."""
    lat0 = math.radians(home.lat_deg)
    north = math.radians(lat_deg - home.lat_deg) * EARTH_RADIUS_M
    east = math.radians(math.remainder(lon_deg - home.lon_deg, 360.0)) * EARTH_RADIUS_M * math.cos(lat0)  # the short way
    return (north, east, home.alt_m - alt_m)


def ned_to_global_int(pos_ned_m: Vec3, home: Home = PX4_SITL_HOME) -> tuple[int, int, int]:
    """Local NED (m) to MAVLink's (lat degE7, lon degE7, alt mm AMSL), as in HIL_STATE_QUATERNION."""
    lat, lon, alt = ned_to_geodetic(pos_ned_m, home)
    return (_to_int(lat * 1e7, -900_000_000, 900_000_000),
            _to_int(lon * 1e7, -1_800_000_000, 1_800_000_000),
            _to_int(alt * 1000.0, _INT32_MIN, _INT32_MAX))


def global_int_to_ned(lat_degE7: int, lon_degE7: int, alt_mm: int, home: Home = PX4_SITL_HOME) -> Vec3:
    """MAVLink's (lat degE7, lon degE7, alt mm AMSL) to local NED metres about ``home``."""
    return geodetic_to_ned(lat_degE7 * 1e-7, lon_degE7 * 1e-7, alt_mm * 1e-3, home)


# --------------------------------------------------------------------------------------------
# Scalar message units.
# --------------------------------------------------------------------------------------------

_INT16_MIN, _INT16_MAX = -32768, 32767
_UINT16_MAX = 65535
_INT32_MIN, _INT32_MAX = -2147483648, 2147483647


def _to_int(x: float, lo: int, hi: int) -> int:
    """Round to nearest and saturate to [lo, hi]; NaN is an error, +-inf saturates."""
    if x != x:
        raise ValueError("non-finite value cannot be encoded as an integer message field")
    if x <= lo:
        return lo
    if x >= hi:
        return hi
    return int(round(x))


def mps_to_cmps(v_mps: float) -> int:
    """Speed m/s to int16 cm/s (HIL_STATE_QUATERNION vx/vy/vz, HIL_GPS vn/ve/vd), saturated."""
    return _to_int(v_mps * 100.0, _INT16_MIN, _INT16_MAX)


def vec_mps_to_cmps(v_mps: Vec3) -> tuple[int, int, int]:
    """A velocity vector m/s to int16 cm/s per component."""
    return (mps_to_cmps(v_mps[0]), mps_to_cmps(v_mps[1]), mps_to_cmps(v_mps[2]))


def cmps_to_mps(v_cmps: float) -> float:
    return v_cmps * 0.01


def mps2_to_mg(a_mps2: float) -> int:
    """Acceleration m/s^2 to int16 milli-g (HIL_STATE_QUATERNION xacc/yacc/zacc), saturated.

    One g is the project's single GRAVITY_MPS2, so 1 g of specific force reads exactly 1000 mG
    (the 0.03 % difference from standard gravity is below half a count).
    """
    return _to_int(a_mps2 * (1000.0 / GRAVITY_MPS2), _INT16_MIN, _INT16_MAX)


def vec_mps2_to_mg(a_mps2: Vec3) -> tuple[int, int, int]:
    return (mps2_to_mg(a_mps2[0]), mps2_to_mg(a_mps2[1]), mps2_to_mg(a_mps2[2]))


def ground_speed_cmps(v_ned_mps: Vec3) -> int:
    """Horizontal speed as uint16 cm/s (HIL_GPS vel)."""
    return _to_int(math.hypot(v_ned_mps[0], v_ned_mps[1]) * 100.0, 0, _UINT16_MAX - 1)


def course_over_ground_cdeg(v_ned_mps: Vec3, min_speed_mps: float = 0.1) -> int:
    """Course over ground in centidegrees [0, 35999] (HIL_GPS cog); UINT16_MAX (unknown) when the
    horizontal speed is below ``min_speed_mps``, where the course is meaningless."""
    if math.hypot(v_ned_mps[0], v_ned_mps[1]) < min_speed_mps:
        return _UINT16_MAX
    cdeg = int(round(math.degrees(math.atan2(v_ned_mps[1], v_ned_mps[0])) * 100.0)) % 36000
    return cdeg


def degE7_to_deg(value: int) -> float:
    """MAVLink's degE7 (HIL_GPS, HIL_STATE_QUATERNION lat/lon) to degrees."""
    return value * 1e-7


def mm_to_m(value: int) -> float:
    """MAVLink's millimetres (altitudes) to metres."""
    return value * 1e-3


def cm_to_m(value: int) -> float:
    """MAVLink's centimetres (HIL_GPS eph / epv) to metres."""
    return value * 0.01
