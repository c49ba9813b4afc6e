"""The messages of PX4's simulator protocol as sim_bridge sends them: small functions of the
simulator's state, each frame and unit conversion through :mod:`flightctl.frames`
(docs/mavlink.md), and the decoding of HIL_ACTUATOR_CONTROLS."""
from __future__ import annotations

import math

from flightctl.constants import GRAVITY_MPS2
from flightctl.atmosphere import (EARTH_FIELD_NED_GAUSS, isa_pressure_altitude_m, isa_pressure_hpa,
                                  isa_temperature_degc, mag_body_frd_gauss)
from flightctl.frames import (course_over_ground_cdeg, ground_speed_cmps, mps_to_cmps, ned_to_body_frd,
                              ned_to_geodetic, ned_to_global_int, quat_nwu_to_ned, rates_flu_to_frd,
                              vec_flu_to_frd, vec_mps2_to_mg, vec_mps_to_cmps, vec_nwu_to_ned)
from flightctl.link import mavlink
from flightctl.rotations import mat_t_vec, quat_to_matrix

SENSOR_FIELDS = (mavlink.HIL_SENSOR_UPDATED_XACC | mavlink.HIL_SENSOR_UPDATED_YACC
                 | mavlink.HIL_SENSOR_UPDATED_ZACC | mavlink.HIL_SENSOR_UPDATED_XGYRO
                 | mavlink.HIL_SENSOR_UPDATED_YGYRO | mavlink.HIL_SENSOR_UPDATED_ZGYRO
                 | mavlink.HIL_SENSOR_UPDATED_XMAG | mavlink.HIL_SENSOR_UPDATED_YMAG
                 | mavlink.HIL_SENSOR_UPDATED_ZMAG | mavlink.HIL_SENSOR_UPDATED_ABS_PRESSURE
                 | mavlink.HIL_SENSOR_UPDATED_PRESSURE_ALT | mavlink.HIL_SENSOR_UPDATED_TEMPERATURE)
UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20  # MAVLink: NaN first element = covariance unknown
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


# ---- messages: state in, pymavlink message out ---------------------------------------------

def heartbeat_msg(mav):
    """We are a simulator component (1/200), not an autopilot."""
    return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                mavlink.MAV_STATE_ACTIVE)


def hil_sensor_msg(mav, time_us: int, specific_force_flu_mps2, rates_flu_radps, q_body_to_ned,
                   position_ned_m):
    acc = vec_flu_to_frd(specific_force_flu_mps2)
    gyro = rates_flu_to_frd(rates_flu_radps)
    mag = mag_body_frd_gauss(q_body_to_ned, EARTH_FIELD_NED_GAUSS)
    alt_amsl_m = ned_to_geodetic(position_ned_m)[2]
    pressure_hpa = isa_pressure_hpa(alt_amsl_m)
    return mav.hil_sensor_encode(time_us, acc[0], acc[1], acc[2], gyro[0], gyro[1], gyro[2],
                                 mag[0], mag[1], mag[2], pressure_hpa, 0.0,
                                 isa_pressure_altitude_m(pressure_hpa), isa_temperature_degc(alt_amsl_m),
                                 SENSOR_FIELDS, 0)


def hil_state_quaternion_msg(mav, time_us: int, plant, wind_nwu_mps, specific_force_flu_mps2):
    """Ground truth in PX4's units.  Accelerations: body-FRD kinematic acceleration (gravity not
    included), as Gazebo's accel_true_b, scaled to mG as MAVLink defines the field."""
    q_ned = quat_nwu_to_ned(plant.quaternion)
    rates = rates_flu_to_frd(plant.rates)
    velocity_nwu = plant.velocity
    lat, lon, alt_mm = ned_to_global_int(vec_nwu_to_ned(plant.position))
    v_cmps = vec_mps_to_cmps(vec_nwu_to_ned(velocity_nwu))
    airspeed_cmps = max(0, mps_to_cmps(math.dist(velocity_nwu, wind_nwu_mps)))
    gravity_flu = mat_t_vec(quat_to_matrix(plant.quaternion), (0.0, 0.0, GRAVITY_MPS2))
    accel_flu = tuple(f - g for f, g in zip(specific_force_flu_mps2, gravity_flu))
    acc_mg = vec_mps2_to_mg(vec_flu_to_frd(accel_flu))
    return mav.hil_state_quaternion_encode(time_us, q_ned, rates[0], rates[1], rates[2], lat, lon, alt_mm,
                                           v_cmps[0], v_cmps[1], v_cmps[2], airspeed_cmps, airspeed_cmps,
                                           acc_mg[0], acc_mg[1], acc_mg[2])


def odometry_fields(position_ned_m, velocity_ned_mps, q_body_to_ned, rates_frd_radps) -> tuple:
    """ODOMETRY's float fields in wire order: x, y, z (LOCAL_NED), q (4), vx, vy, vz and the
    rates in the child frame BODY_FRD."""
    v_frd = ned_to_body_frd(q_body_to_ned, velocity_ned_mps)
    return (position_ned_m[0], position_ned_m[1], position_ned_m[2], *q_body_to_ned,
            v_frd[0], v_frd[1], v_frd[2], rates_frd_radps[0], rates_frd_radps[1], rates_frd_radps[2])


def odometry_msg(mav, time_us: int, position_ned_m, velocity_ned_mps, q_body_to_ned, rates_frd_radps):
    """Position and attitude in LOCAL_NED, velocity and rates in the child frame BODY_FRD."""
    f = odometry_fields(position_ned_m, velocity_ned_mps, q_body_to_ned, rates_frd_radps)
    return mav.odometry_encode(time_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                               f[0], f[1], f[2], f[3:7], f[7], f[8], f[9], f[10], f[11], f[12],
                               UNKNOWN_COVARIANCE, UNKNOWN_COVARIANCE, 0,
                               mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100)


def hil_gps_msg(mav, time_us: int, position_ned_m, velocity_ned_mps):
    lat, lon, alt_mm = ned_to_global_int(position_ned_m)
    v = vec_mps_to_cmps(velocity_ned_mps)
    return mav.hil_gps_encode(time_us, 3, lat, lon, alt_mm, 100, 100, ground_speed_cmps(velocity_ned_mps),
                              v[0], v[1], v[2], course_over_ground_cdeg(velocity_ned_mps), 10, 0, 0)


def measured_ned(sim):
    """What the sensors report (sim.measure(), which draws the sensor noise once) as MAVLink
    sends it: position (m) and velocity (m/s) in NED, q body FRD -> NED; the rates stay FLU."""
    position, velocity, q, rates = sim.measure()
    return vec_nwu_to_ned(position), vec_nwu_to_ned(velocity), quat_nwu_to_ned(q), rates


def sample_messages(mav, time_us: int, sim, with_gps: bool) -> list:
    """Every message of one state sample, in sending order (draws the sensor noise once)."""
    position_ned, velocity_ned, q_ned, rates = measured_ned(sim)
    specific_force = sim.plant.specific_force_body(sim.wind_now)
    msgs = [hil_state_quaternion_msg(mav, time_us, sim.plant, sim.wind_now, specific_force),
            odometry_msg(mav, time_us, position_ned, velocity_ned, q_ned, rates_flu_to_frd(rates))]
    if with_gps:
        msgs.append(hil_gps_msg(mav, time_us, position_ned, velocity_ned))
    msgs.append(hil_sensor_msg(mav, time_us, specific_force, rates, q_ned, position_ned))
    return msgs


def decode_controls(msg) -> tuple[list[float], bool, bool]:
    """(rotor commands in wire order, invalid, saturated).  Non-finite -> 0, outside [0, 1] ->
    clipped (both invalid); disarmed -> all 0.  Saturated: armed with a rotor at 0 or 1."""
    out, invalid = [], False
    for u in msg.controls[:4]:
        if not math.isfinite(u):
            u, invalid = 0.0, True
        elif u < 0.0 or u > 1.0:
            u, invalid = min(max(u, 0.0), 1.0), True
        out.append(u)
    if not msg.mode & ARMED:
        return [0.0] * 4, invalid, False
    return out, invalid, any(u <= 0.0 or u >= 1.0 for u in out)
