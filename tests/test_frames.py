"""Frames and units (flightctl.frames): round trips, hand-worked cases, and the matrix identity."""
from __future__ import annotations

import math
import random

import pytest

from flightctl import atmosphere as atm
from flightctl import frames as fr
from flightctl.constants import GRAVITY_MPS2
from flightctl.rotations import euler_to_quat, mat_t_vec, mat_vec, quat_multiply, quat_normalize, \
    quat_to_euler, quat_to_matrix, rotate, rotate_inverse

pytestmark = pytest.mark.unit

C = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))  # Rx(pi)


def approx(v, abs=1e-12):
    return pytest.approx(v, abs=abs)


def matmul(a, b):
    return tuple(tuple(sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)) for i in range(3))


def random_quats(n, seed=1):
    rng = random.Random(seed)
    return [quat_normalize(tuple(rng.gauss(0.0, 1.0) for _ in range(4))) for _ in range(n)]


def wrap(a):
    return math.atan2(math.sin(a), math.cos(a))


# ---- round trips ---------------------------------------------------------------------------

@pytest.mark.parametrize("there, back", [
    (fr.vec_nwu_to_ned, fr.vec_ned_to_nwu), (fr.vec_flu_to_frd, fr.vec_frd_to_flu),
    (fr.rates_flu_to_frd, fr.rates_frd_to_flu), (fr.euler_nwu_to_ned, fr.euler_ned_to_nwu),
])
def test_three_vector_conversions_round_trip(there, back):
    v = (0.3, -1.7, 2.9)
    assert back(there(v)) == v
    assert there(back(v)) == v


def test_quaternion_round_trip_and_unit_norm():
    for q in random_quats(20):
        assert fr.quat_ned_to_nwu(fr.quat_nwu_to_ned(q)) == q
        assert math.fsum(c * c for c in fr.quat_nwu_to_ned(q)) == pytest.approx(1.0)


def test_rotate_gives_the_bits_of_the_matrix_product():
    """rotate / rotate_inverse skip building R but must not change a bit of R v / R^T v: the
    in-process transport rotates ODOMETRY's velocity with them as flightctl decodes it."""
    rng = random.Random(7)
    for q in random_quats(2000):
        v = (rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-50, 50))
        assert rotate(q, v) == mat_vec(quat_to_matrix(q), v)
        assert rotate_inverse(q, v) == mat_t_vec(quat_to_matrix(q), v)


def test_body_rotation_round_trip():
    v = (1.0, -2.0, 0.5)
    for q in random_quats(10):
        assert fr.ned_to_body_frd(q, fr.body_frd_to_ned(q, v)) == approx(v)


# ---- the identity behind the table: R_ned = Rx(pi) R_nwu Rx(pi) -----------------------------

def test_quaternion_conversion_matches_matrix_conjugation():
    for q in random_quats(50):
        expected = matmul(matmul(C, quat_to_matrix(q)), C)
        got = quat_to_matrix(fr.quat_nwu_to_ned(q))
        for row_got, row_exp in zip(got, expected):
            assert row_got == approx(row_exp)


def test_quaternion_conversion_is_conjugation_by_a_half_turn_about_x():
    qx = (0.0, 1.0, 0.0, 0.0)
    qx_inv = (0.0, -1.0, 0.0, 0.0)
    for q in random_quats(20):
        assert quat_multiply(quat_multiply(qx, q), qx_inv) == approx(fr.quat_nwu_to_ned(q))


def test_euler_conversion_agrees_with_quaternion_conversion():
    rng = random.Random(2)
    for _ in range(50):
        e = (rng.uniform(-3.0, 3.0), rng.uniform(-1.5, 1.5), rng.uniform(-3.0, 3.0))
        via_quat = quat_to_euler(fr.quat_nwu_to_ned(euler_to_quat(*e)))
        direct = fr.euler_nwu_to_ned(e)
        assert [wrap(a - b) for a, b in zip(via_quat, direct)] == approx([0.0] * 3, abs=1e-9)


def test_rate_conversion_agrees_with_quaternion_kinematics():
    """q_dot = 0.5 q (0, w): stepping in the paper's frame and converting equals converting the
    attitude and the rates and stepping in MAVLink's frames."""
    dt = 1e-3
    w_flu = (0.4, -1.1, 0.7)
    for q in random_quats(10, seed=3):
        def step(qq, w):
            dq = quat_multiply(qq, (0.0, *w))
            return tuple(a + 0.5 * dt * b for a, b in zip(qq, dq))
        stepped_then_converted = fr.quat_nwu_to_ned(step(q, w_flu))
        converted_then_stepped = step(fr.quat_nwu_to_ned(q), fr.rates_flu_to_frd(w_flu))
        assert stepped_then_converted == approx(converted_then_stepped)


def test_world_and_body_vectors_convert_consistently_with_the_attitude():
    """R_ned (C v_flu) = C (R_nwu v_flu): converting a body vector then rotating it equals rotating
    it then converting the world vector (this is what ODOMETRY's body velocity relies on)."""
    v_flu = (2.0, -0.5, 0.3)
    for q in random_quats(10, seed=4):
        v_nwu = mat_vec(quat_to_matrix(q), v_flu)
        assert fr.body_frd_to_ned(fr.quat_nwu_to_ned(q), fr.vec_flu_to_frd(v_flu)) == \
            approx(fr.vec_nwu_to_ned(v_nwu))


# ---- hand-worked cases ---------------------------------------------------------------------

def test_nose_up_pitch_is_negative_theta_in_the_paper_and_positive_in_ned():
    """Nose up by 0.1 rad.  In FLU/NWU a positive rotation about +y (left) takes the nose x towards
    -z (down): Ry(theta) (1, 0, 0) = (cos theta, 0, -sin theta).  So nose-up is theta_nwu = -0.1.
    In NED +y is right and Ry(theta) also takes x to -z, which is *up*: nose-up is theta_ned = +0.1.
    Hence theta_ned = -theta_nwu, as the table says."""
    q_nwu = euler_to_quat(0.0, -0.1, 0.0)
    nose_nwu = mat_vec(quat_to_matrix(q_nwu), (1.0, 0.0, 0.0))
    assert nose_nwu == approx((math.cos(0.1), 0.0, math.sin(0.1)))  # z up: the nose is up
    assert fr.euler_nwu_to_ned((0.0, -0.1, 0.0)) == (0.0, 0.1, 0.0)
    q_ned = fr.quat_nwu_to_ned(q_nwu)
    assert quat_to_euler(q_ned) == approx((0.0, 0.1, 0.0))
    nose_ned = mat_vec(quat_to_matrix(q_ned), (1.0, 0.0, 0.0))
    assert nose_ned == approx((math.cos(0.1), 0.0, -math.sin(0.1)))  # z down: negative is up


def test_yaw_towards_west_is_positive_in_nwu_and_negative_in_ned():
    q_nwu = euler_to_quat(0.0, 0.0, 0.3)  # +z up: counter-clockwise from above, north to west
    assert mat_vec(quat_to_matrix(q_nwu), (1.0, 0.0, 0.0)) == approx((math.cos(0.3), math.sin(0.3), 0.0))
    q_ned = fr.quat_nwu_to_ned(q_nwu)
    assert quat_to_euler(q_ned) == approx((0.0, 0.0, -0.3))
    nose_ned = mat_vec(quat_to_matrix(q_ned), (1.0, 0.0, 0.0))
    assert nose_ned == approx((math.cos(0.3), -math.sin(0.3), 0.0))  # negative east: west


def test_right_wing_down_roll_is_positive_in_both():
    q_nwu = euler_to_quat(0.2, 0.0, 0.0)
    left_wing_nwu = mat_vec(quat_to_matrix(q_nwu), (0.0, 1.0, 0.0))
    assert left_wing_nwu[2] > 0.0  # left wing up, so right wing down
    q_ned = fr.quat_nwu_to_ned(q_nwu)
    assert quat_to_euler(q_ned) == approx((0.2, 0.0, 0.0))
    right_wing_ned = mat_vec(quat_to_matrix(q_ned), (0.0, 1.0, 0.0))
    assert right_wing_ned[2] > 0.0  # z down: the right wing is down


def test_nose_up_pitch_rate_flips_sign():
    """A nose-up pitch rate: the nose rotates towards +z in NWU, i.e. about -y (right) in FLU;
    in FRD it is positive q."""
    assert fr.rates_flu_to_frd((0.0, -0.5, 0.0)) == (0.0, 0.5, 0.0)


def test_accelerometer_at_rest_level_reads_minus_g_on_frd_z():
    assert fr.vec_flu_to_frd((0.0, 0.0, GRAVITY_MPS2)) == (0.0, 0.0, -GRAVITY_MPS2)


def test_accelerometer_at_rest_tilted_matches_ned_gravity():
    """At rest the specific force is -g seen in the body: R^T (0, 0, +g) in NWU, R^T (0, 0, -g) in
    NED.  Converting the paper's reading gives the NED one."""
    for q in random_quats(10, seed=5):
        f_flu = mat_t_vec(quat_to_matrix(q), (0.0, 0.0, GRAVITY_MPS2))
        f_frd = mat_t_vec(quat_to_matrix(fr.quat_nwu_to_ned(q)), (0.0, 0.0, -GRAVITY_MPS2))
        assert fr.vec_flu_to_frd(f_flu) == approx(f_frd)


def test_odometry_body_velocity_of_a_vehicle_heading_east():
    q_east = euler_to_quat(0.0, 0.0, math.pi / 2)  # NED yaw +90 deg: nose east
    assert fr.body_frd_to_ned(q_east, (1.0, 0.0, 0.0)) == approx((0.0, 1.0, 0.0))
    assert fr.body_frd_to_ned(q_east, (0.0, 1.0, 0.0)) == approx((-1.0, 0.0, 0.0))  # right = south
    assert fr.ned_to_body_frd(q_east, (0.0, 1.0, 0.0)) == approx((1.0, 0.0, 0.0))


def test_position_up_is_negative_down():
    assert fr.vec_nwu_to_ned((1.0, 2.0, 10.0)) == (1.0, -2.0, -10.0)  # 2 m west = -2 m east


# ---- geodetic ------------------------------------------------------------------------------

def test_home_is_px4_sitl_default_and_origin_maps_to_it():
    assert fr.ned_to_global_int((0.0, 0.0, 0.0)) == (473977420, 85455940, 488000)


def test_flat_earth_offsets():
    deg_m = fr.EARTH_RADIUS_M * math.pi / 180.0  # 111194.9 m per degree of latitude
    lat, lon, alt = fr.ned_to_geodetic((deg_m * 1e-3, 0.0, -10.0))
    assert lat == pytest.approx(47.398742, abs=1e-12)
    assert lon == pytest.approx(8.545594, abs=1e-12)
    assert alt == pytest.approx(498.0)
    _, lon_e, _ = fr.ned_to_geodetic((0.0, 100.0, 0.0))
    assert (lon_e - 8.545594) * deg_m * math.cos(math.radians(47.397742)) == pytest.approx(100.0)
    lat_e7, lon_e7, alt_mm = fr.ned_to_global_int((deg_m * 1e-3, 0.0, -10.0))
    assert (lat_e7, lon_e7, alt_mm) == (473987420, 85455940, 498000)


def test_geodetic_round_trips():
    home = fr.Home(-33.9, 151.2, 20.0)
    p = (123.4, -56.7, -8.9)
    assert fr.geodetic_to_ned(*fr.ned_to_geodetic(p, home), home) == approx(p, abs=1e-6)
    # degE7 quantum is about 1.1 cm in latitude, mm in altitude
    assert fr.global_int_to_ned(*fr.ned_to_global_int(p, home), home) == approx(p, abs=0.01)


# ---- units ---------------------------------------------------------------------------------

def test_velocity_cm_per_s_rounds_and_saturates():
    assert fr.vec_mps_to_cmps((1.234, -0.005, 0.456)) == (123, 0, 46)
    assert fr.mps_to_cmps(400.0) == 32767 and fr.mps_to_cmps(-math.inf) == -32768
    assert fr.cmps_to_mps(123) == pytest.approx(1.23)
    with pytest.raises(ValueError):
        fr.mps_to_cmps(math.nan)


def test_milli_g_reads_1000_at_one_g():
    assert fr.vec_mps2_to_mg((0.0, 0.0, -GRAVITY_MPS2)) == (0, 0, -1000)
    assert fr.mps2_to_mg(1000.0) == 32767


def test_gps_ground_speed_and_course():
    assert fr.ground_speed_cmps((3.0, 4.0, -1.0)) == 500
    assert fr.course_over_ground_cdeg((1.0, 0.0, 0.0)) == 0
    assert fr.course_over_ground_cdeg((0.0, 1.0, 0.0)) == 9000
    assert fr.course_over_ground_cdeg((0.0, -1.0, 0.0)) == 27000
    assert fr.course_over_ground_cdeg((0.0, 0.0, 1.0)) == 65535  # hovering: course unknown


def test_isa_pressure_table_values():
    assert atm.isa_pressure_hpa(0.0) == pytest.approx(1013.25)
    assert atm.isa_pressure_hpa(1000.0) == pytest.approx(898.75, abs=0.05)   # ISA table
    assert atm.isa_pressure_hpa(11000.0) == pytest.approx(226.32, abs=0.05)  # tropopause
    assert atm.isa_temperature_degc(0.0) == pytest.approx(15.0)
    assert atm.isa_temperature_degc(1000.0) == pytest.approx(8.5)


def test_isa_pressure_altitude_round_trip_and_resolution():
    for h in (0.0, 488.0, 500.5, 3000.0):
        assert atm.isa_pressure_altitude_m(atm.isa_pressure_hpa(h)) == pytest.approx(h, abs=1e-6)
    # about 0.113 hPa per metre near the PX4 home: a 1 m climb is visible to the barometer
    assert atm.isa_pressure_hpa(488.0) - atm.isa_pressure_hpa(489.0) == pytest.approx(0.113, abs=0.003)


# ---- magnetometer --------------------------------------------------------------------------

def test_earth_field_points_north_and_down_at_the_default_home():
    b = atm.EARTH_FIELD_NED_GAUSS
    assert math.sqrt(sum(c * c for c in b)) == pytest.approx(0.48)
    assert b[0] > 0.0 and b[2] > 0.0
    assert math.degrees(math.atan2(b[2], math.hypot(b[0], b[1]))) == pytest.approx(63.6)


def test_magnetometer_in_body_frd():
    b = (0.2, 0.01, 0.43)
    assert atm.mag_body_frd_gauss((1.0, 0.0, 0.0, 0.0), b) == approx(b)
    q_east = euler_to_quat(0.0, 0.0, math.pi / 2)  # nose east: front sees east, right sees south
    assert atm.mag_body_frd_gauss(q_east, b) == approx((0.01, -0.2, 0.43))
    for q in random_quats(5, seed=6):
        m = atm.mag_body_frd_gauss(q)
        assert math.sqrt(sum(c * c for c in m)) == pytest.approx(0.48)
