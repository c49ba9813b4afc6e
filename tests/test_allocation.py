"""Control allocation: PX4's per-rotor layout (CA_ROTORn_PX / PY / KM, MOT_FRAME 2) and PX4's
sequential desaturation (MOT_DESAT 1), against hand-worked cases.

Frames: PX4's rotor positions are body FRD, ours FLU (docs/frames.md); the conversion is
flightctl.frames.rotor_frd_to_flu.
"""
import math

import numpy as np
import pytest

from flightctl.control.model import (AttitudeAltitudeModel, NominalVehicle, SequentialDesaturation,
                                     nominal_vehicle_from_params)
from flightctl.frames import rotor_frd_to_flu
from flightctl.geometry import allocation_matrix, rotor_geometry, rotor_geometry_from_px4
from flightctl.param_decls import default_params

pytestmark = pytest.mark.unit

# PX4 v1.15.2 airframe 10016_none_iris (and 10015_gazebo-classic_iris): CA_ROTORn_PX, _PY, _KM
IRIS_CA = ((0.1515, 0.245, 0.05), (-0.1515, -0.1875, 0.05), (0.1515, -0.245, -0.05),
           (-0.1515, 0.1875, -0.05))


def ca_params(rotors, **extra):
    p = default_params().as_dict()
    p["MOT_FRAME"] = 2
    for i, (px, py, km) in enumerate(rotors):
        p[f"CA_ROTOR{i}_PX"], p[f"CA_ROTOR{i}_PY"], p[f"CA_ROTOR{i}_KM"] = px, py, km
    p.update(extra)
    return p


def test_rotor_frd_to_flu_hand_worked():
    # a front-right hub (FRD +y is right) is at FLU -y; a CCW rotor (KM > 0) turns the body
    # clockwise seen from above, which is negative about FLU +z (up)
    assert rotor_frd_to_flu(0.2, 0.3, 0.05) == ((0.2, -0.3), -0.05)
    assert rotor_frd_to_flu(-0.1, -0.4, -0.02) == ((-0.1, 0.4), 0.02)


def test_square_ca_rotors_allocate_as_the_x_frame():
    """The quad-X of docs/frames.md written as PX4 CA_ROTOR parameters (M1 front-right CCW, M2
    rear-left CCW, M3 front-left CW, M4 rear-right CW) allocates exactly as MOT_FRAME 1."""
    arm, k_m = 0.25, 0.6059
    a = arm / math.sqrt(2.0)
    square = ((a, a, k_m), (-a, -a, k_m), (a, -a, -k_m), (-a, a, -k_m))
    x = AttitudeAltitudeModel(nominal_vehicle_from_params(
        dict(default_params().as_dict(), MOT_FRAME=1, VEH_ARM=arm, VEH_KM=k_m)))
    ca = AttitudeAltitudeModel(nominal_vehicle_from_params(ca_params(square)))
    assert np.array_equal(np.array(ca.allocation), np.array(x.allocation))
    assert np.array_equal(np.array(ca.allocation_inverse), np.array(x.allocation_inverse))
    assert ca.geometry.yaw_sign == x.geometry.yaw_sign


def test_forward_offset_layout_torques_hand_worked():
    """Rotors pushed 5 cm forward of the CoG (x +0.05 m on all four), unequal moment ratios: each
    rotor's torque worked by hand in FLU."""
    rotors = ((0.25, 0.2, 0.03), (-0.15, -0.2, 0.02), (0.25, -0.2, -0.03), (-0.15, 0.2, -0.02))
    model = AttitudeAltitudeModel(nominal_vehicle_from_params(ca_params(rotors)))
    a = np.array(model.allocation)
    # rows: thrust, tau_x = y_FLU T = -PY T, tau_y = -x T (front lifts the nose: negative about
    # FLU +y), tau_z = -KM T
    expected = np.array([[1.0, 1.0, 1.0, 1.0],
                         [-0.2, 0.2, 0.2, -0.2],
                         [-0.25, 0.15, -0.25, 0.15],
                         [-0.03, -0.02, 0.03, 0.02]])
    assert np.array_equal(a, expected)
    # 1 N more on rotor 0 (front right, CCW): roll left (-0.2 N m), nose up (-0.25 N m about FLU
    # y), yaw clockwise (-0.03 N m)
    hover = [3.0, 3.0, 3.0, 3.0]
    base = model.apply_input((0.0, 0.0, 0.0, 0.0), hover)
    more = model.apply_input((0.0, 0.0, 0.0, 0.0), [4.0, 3.0, 3.0, 3.0])
    ixx, iyy, izz = model.ixx, model.iyy, model.izz
    assert (more[1] - base[1]) * ixx == pytest.approx(-0.2, abs=1e-12)
    assert (more[2] - base[2]) * iyy == pytest.approx(-0.25, abs=1e-12)
    assert (more[3] - base[3]) * izz == pytest.approx(-0.03, abs=1e-12)
    # trim of the offset layout: equal thrusts pitch the nose up by 4 x 0.05 m x T; the inverse
    # puts more thrust on the rear rotors to hold zero torque
    u = model.solve_input((0.0, 0.0, 0.0, 0.0), [4 * 3.0 / model.mass, 0.0, 0.0, 0.0])
    wrench = a @ np.array(u)
    assert np.allclose(wrench, [12.0, 0.0, 0.0, 0.0], atol=1e-12)
    assert u[1] > u[0] and u[3] > u[2]
    # pitch balance by hand: 0.25 (T0 + T2) = 0.15 (T1 + T3), T0 + ... + T3 = 12 -> front pair 4.5 N
    assert u[0] + u[2] == pytest.approx(4.5, rel=1e-12)


def test_px4_spin_signs_against_the_yaw_row():
    """PX4's convention (module.yaml: KM > 0 for a counter-clockwise rotor; effectiveness
    moment = ct p x a - ct KM a, a = (0, 0, -1) FRD): the iris airframe's KM signs give the yaw row
    of docs/frames.md's quad-X (M1, M2 counter-clockwise: -k_m about FLU +z)."""
    geometry = rotor_geometry_from_px4(IRIS_CA)
    yaw_row = allocation_matrix(geometry, 0.0)[3]
    assert yaw_row == (-0.05, -0.05, 0.05, 0.05)
    assert geometry.yaw_sign == rotor_geometry("x", 0.25).yaw_sign
    # PX4's own formula, in FRD, then through the frame conversion: torque about FRD +z (down) is
    # +KM T; the same torque about FLU +z (up) is -KM T
    for (px, py, km), yaw in zip(IRIS_CA, yaw_row):
        moment_frd = np.cross([px, py, 0.0], [0.0, 0.0, -1.0]) - km * np.array([0.0, 0.0, -1.0])
        assert moment_frd[2] == km
        assert yaw == -moment_frd[2]
        # and the roll / pitch rows: FRD roll -PY T, pitch +PX T; FLU roll the same, pitch negated
    a = allocation_matrix(geometry, 0.0)
    for i, (px, py, _) in enumerate(IRIS_CA):
        moment_frd = np.cross([px, py, 0.0], [0.0, 0.0, -1.0])
        assert a[1][i] == moment_frd[0] and a[2][i] == -moment_frd[1]


def test_iris_params_file_uses_px4_rotors():
    p = default_params()
    p.load("params/iris.params")
    v = nominal_vehicle_from_params(p.as_dict())
    assert v.frame == "rotors" and v.rotors == IRIS_CA


def test_px4_default_rotors_are_refused():
    """PX4's defaults (every rotor at the centre, KM 0.05) give no roll, pitch or yaw: refused."""
    with pytest.raises(ValueError, match="singular allocation"):
        AttitudeAltitudeModel(nominal_vehicle_from_params(dict(default_params().as_dict(), MOT_FRAME=2)))


# --- sequential desaturation (PX4's ControlAllocationSequentialDesaturation, MC_AIRMODE 0) -----

def x_model(desaturate=True, k_m=0.05, t_max=4.0):
    return AttitudeAltitudeModel(NominalVehicle(mass=1.0, frame="x", arm_length=0.25,
                                                yaw_moment_coeff=k_m, thrust_max=t_max,
                                                desaturate=desaturate))


def test_within_range_is_untouched():
    m = x_model()
    u = m.solve_input((0.0, 0.0, 0.0, 0.0), [9.0, 5.0, -3.0, 0.5])
    assert m.saturate(u) == (u, False)


def test_yaw_is_given_up_before_roll():
    """Hover thrust 2 N per rotor, a roll torque within reach and a yaw torque far beyond: the
    roll torque and the collective thrust are kept exactly, the yaw reduced to what is left."""
    m = x_model()
    a = np.array(m.allocation)
    arm = 0.25 / math.sqrt(2.0)
    roll = 4 * arm * 1.5      # 1.5 N up on the left pair, down on the right
    yaw = 4 * 0.05 * 1.5      # 1.5 N more on every rotor than is left once roll is given
    u_req = np.linalg.solve(a, [8.0, roll, 0.0, yaw])
    assert u_req.min() < 0.0
    u, saturated = m.saturate(list(u_req))
    w = a @ np.array(u)
    assert saturated
    assert w[0] == pytest.approx(8.0, abs=1e-12) and w[1] == pytest.approx(roll, abs=1e-12)
    assert w[2] == pytest.approx(0.0, abs=1e-12)
    # what is left: the rotors at 0.5 / 3.5 N take 0.5 N of yaw each, a third of the ask
    assert w[3] == pytest.approx(4 * 0.05 * 0.5, rel=1e-9)
    assert min(u) == pytest.approx(0.0, abs=1e-12)
    # plain clipping instead keeps none of the roll exactly
    u_clip, _ = x_model(desaturate=False).saturate(list(u_req))
    assert (a @ np.array(u_clip))[1] != pytest.approx(roll, rel=1e-3)


def test_thrust_lowered_never_raised_roll_kept():
    """At full collective the roll torque is made room for by lowering the thrust (PX4's "only
    reduce thrust"); on a rotor below zero the thrust is not raised: the roll torque is reduced."""
    m = x_model()
    a = np.array(m.allocation)
    arm = 0.25 / math.sqrt(2.0)
    high = np.linalg.solve(a, [15.0, 4 * arm * 1.0, 0.0, 0.0])  # 3.75 +- 1 N: 4.75 > 4
    u, sat = m.saturate(list(high))
    w = a @ np.array(u)
    assert sat and max(u) == pytest.approx(4.0, abs=1e-9)
    assert w[1] == pytest.approx(4 * arm * 1.0, rel=1e-9) and w[0] < 15.0
    low = np.linalg.solve(a, [1.0, 4 * arm * 1.0, 0.0, 0.0])  # 0.25 +- 1 N: -0.75 < 0
    u, sat = m.saturate(list(low))
    w = a @ np.array(u)
    assert sat and min(u) == pytest.approx(0.0, abs=1e-9)
    assert w[0] == pytest.approx(1.0, rel=1e-9) and w[1] < 4 * arm * 1.0


def test_desaturation_directions_normalised_as_px4():
    ai = x_model().allocation_inverse
    d = SequentialDesaturation(ai, 0.0, 4.0).directions
    assert np.allclose(np.abs(d[0]), 1.0)                   # thrust: mean entry 1
    assert np.allclose(np.abs(d[1]), 1.0 / math.sqrt(2.0))  # roll, pitch: PX4's rpy scale
    assert np.allclose(np.abs(d[3]), 1.0)                   # yaw: largest entry 1
