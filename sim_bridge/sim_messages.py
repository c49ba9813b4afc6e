"""The messages of PX4's simulator protocol as sim_bridge sends them: small functions of the
simulator's state, each frame and unit conversion through :mod:`flightctl.frames`
(docs/mavlink.md), the :class:`SampleComposer` that makes one sample's messages (sensor rates,
raw sensors, GPS delay and UTC time, the ground truth's interval), and the decoding of
HIL_ACTUATOR_CONTROLS."""
from __future__ import annotations

import math

import numpy as np

from flightctl.constants import GRAVITY_MPS2
from flightctl.atmosphere import (EARTH_FIELD_NED_GAUSS, isa_pressure_altitude_m, isa_pressure_hpa,
                                  isa_temperature_degc, mag_body_frd_gauss)
from flightctl.frames import (PX4_SITL_HOME, Home, course_over_ground_cdeg, ground_speed_cmps, mps_to_cmps,
                              ned_to_body_frd, ned_to_geodetic, ned_to_global_int, quat_nwu_to_ned,
                              rates_flu_to_frd, vec_flu_to_frd, vec_mps_to_cmps, vec_nwu_to_ned)
from flightctl.link import mavlink
from flightctl.rotations import rotate, rotate_inverse

from .raw_sensors import RawSensors, raw_spec_from_params

# HIL_STATE_QUATERNION's accelerations as PX4 reads them (SimulatorMavlink: acc / 1000 -> m/s^2)
# and Gazebo sends them (accel_true_ned * 1000): NED kinematic acceleration in mm/s^2.  MAVLink's
# text says mG; PX4 and Gazebo, the two ends of this link, agree on m/s^2 x 1000.
HSQ_ACCEL_SCALE = 1000.0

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
                   position_ned_m, home: Home = PX4_SITL_HOME):
    acc = vec_flu_to_frd(specific_force_flu_mps2)
    gyro = rates_flu_to_frd(rates_flu_radps)
    mag = mag_body_frd_gauss(q_body_to_ned, EARTH_FIELD_NED_GAUSS)
    alt_amsl_m = ned_to_geodetic(position_ned_m, home)[2]
    pressure_hpa = isa_pressure_hpa(alt_amsl_m)
    return mav.hil_sensor_encode(time_us, acc[0], acc[1], acc[2], gyro[0], gyro[1], gyro[2],
                                 mag[0], mag[1], mag[2], pressure_hpa, 0.0,
                                 isa_pressure_altitude_m(pressure_hpa), isa_temperature_degc(alt_amsl_m),
                                 SENSOR_FIELDS, 0)


def _int16(x: float) -> int:
    return max(-32768, min(32767, int(round(x))))


def hil_state_quaternion_msg(mav, time_us: int, plant, wind_nwu_mps, specific_force_flu_mps2,
                             home: Home = PX4_SITL_HOME):
    """Ground truth in PX4's units: quaternion body FRD -> NED, rates rad/s FRD, lat/lon degE7,
    alt mm AMSL, velocity cm/s NED, airspeeds cm/s, and the kinematic acceleration (gravity not
    included) in NED as PX4 and Gazebo use it (m/s^2 x 1000, HSQ_ACCEL_SCALE)."""
    q_ned = quat_nwu_to_ned(plant.quaternion)
    rates = rates_flu_to_frd(plant.rates)
    velocity_nwu = plant.velocity
    lat, lon, alt_mm = ned_to_global_int(vec_nwu_to_ned(plant.position), home)
    v_cmps = vec_mps_to_cmps(vec_nwu_to_ned(velocity_nwu))
    airspeed_cmps = max(0, mps_to_cmps(math.dist(velocity_nwu, wind_nwu_mps)))
    accel_world = rotate(plant.quaternion, specific_force_flu_mps2)
    acc = vec_nwu_to_ned((accel_world[0], accel_world[1], accel_world[2] - GRAVITY_MPS2))
    return mav.hil_state_quaternion_encode(time_us, q_ned, rates[0], rates[1], rates[2], lat, lon, alt_mm,
                                           v_cmps[0], v_cmps[1], v_cmps[2], airspeed_cmps, airspeed_cmps,
                                           _int16(acc[0] * HSQ_ACCEL_SCALE), _int16(acc[1] * HSQ_ACCEL_SCALE),
                                           _int16(acc[2] * HSQ_ACCEL_SCALE))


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


def hil_gps_msg(mav, time_us: int, position_ned_m, velocity_ned_mps, home: Home = PX4_SITL_HOME,
                eph_cm: int = 100, epv_cm: int = 100):
    """``time_us``: UTC microseconds (PX4 takes HIL_GPS time_usec as time_utc_usec).  eph / epv:
    the fix's 1-sigma horizontal / vertical error in cm, as PX4 reads them."""
    lat, lon, alt_mm = ned_to_global_int(position_ned_m, home)
    v = vec_mps_to_cmps(velocity_ned_mps)
    return mav.hil_gps_encode(time_us, 3, lat, lon, alt_mm, eph_cm, epv_cm, ground_speed_cmps(velocity_ned_mps),
                              v[0], v[1], v[2], course_over_ground_cdeg(velocity_ned_mps), 10, 0, 0)


def hil_sensor_raw_msg(mav, time_us: int, accel_frd, gyro_frd, mag_frd, baro, fields_updated: int):
    """HIL_SENSOR from the raw sensors' readings; ``fields_updated`` names the fresh groups."""
    return mav.hil_sensor_encode(time_us, accel_frd[0], accel_frd[1], accel_frd[2], gyro_frd[0], gyro_frd[1],
                                 gyro_frd[2], mag_frd[0], mag_frd[1], mag_frd[2], baro[0], 0.0, baro[1], baro[2],
                                 fields_updated, 0)


def measured_ned(sim):
    """What the sensors report (sim.measure(), which draws the sensor noise once) as MAVLink
    sends it: position (m) and velocity (m/s) in NED, q body FRD -> NED; the rates stay FLU."""
    position, velocity, q, rates = sim.measure()
    return vec_nwu_to_ned(position), vec_nwu_to_ned(velocity), quat_nwu_to_ned(q), rates


def sample_messages(mav, time_us: int, sim, with_gps: bool, home: Home = PX4_SITL_HOME,
                    gps_time_us: int | None = None, with_truth: bool = True, specific_force=None) -> list:
    """Every message of one state sample with the estimator-output sensors, in sending order (draws
    the sensor noise once): ODOMETRY, HIL_GPS (``with_gps``), HIL_SENSOR, then the ground truth
    HIL_STATE_QUATERNION (``with_truth``).  ``gps_time_us``: HIL_GPS's UTC time (default ``time_us``);
    ``specific_force``: the plant's (FLU, m/s^2), computed here when not given."""
    position_ned, velocity_ned, q_ned, rates = measured_ned(sim)
    if specific_force is None:
        specific_force = sim.plant.specific_force_body(sim.wind_now)
    msgs = [odometry_msg(mav, time_us, position_ned, velocity_ned, q_ned, rates_flu_to_frd(rates))]
    if with_gps:
        eph = max(1, int(round(100.0 * float(sim.params.get("SIM_EP_POS_SD", 0.01)))))
        msgs.append(hil_gps_msg(mav, time_us if gps_time_us is None else gps_time_us, position_ned, velocity_ned,
                                home, eph, eph))
    msgs.append(hil_sensor_msg(mav, time_us, specific_force, rates, q_ned, position_ned, home))
    if with_truth:
        msgs.append(hil_state_quaternion_msg(mav, time_us, sim.plant, sim.wind_now, specific_force, home))
    return msgs


class SampleComposer:
    """One sample's messages at a time, in sending order: the sensors first, ODOMETRY (the
    estimator-output model, when SIM_ODOM_EN), HIL_GPS (when a fix is due) and HIL_SENSOR, then
    the ground truth HIL_STATE_QUATERNION (at its interval: every sample unless a
    SET_MESSAGE_INTERVAL asked otherwise), as Gazebo's plugins send them (the truth after the IMU).
    :meth:`compose` keeps the two apart, so the endpoint sends the sensors, which the autopilot
    acts on, before it builds and sends the truth, which only scores (docs/mavlink.md).

    With SIM_RAW_EN 0 the sensors are the estimator-output model's (:func:`sample_messages`'s
    contents, GPS at SIM_GPS_RATE without delay); with SIM_RAW_EN 1 they are
    :class:`sim_bridge.raw_sensors.RawSensors`': the IMU every sample, magnetometer and barometer
    at their rates (``fields_updated`` exactly the fresh groups), GPS at its rate delayed by
    SIM_GPS_DELAY.  HIL_GPS time_usec is UTC: ``utc_start_us`` (the wall clock when the run
    started) plus the fix's simulated time."""

    def __init__(self, mav, sim, sample_period_us: float, home: Home = PX4_SITL_HOME, utc_start_us: int = 0):
        p = sim.params
        self.mav, self.sim, self.home, self.utc_start_us = mav, sim, home, int(utc_start_us)
        self.sample_period_us = float(sample_period_us)
        self.odometry = bool(int(p.get("SIM_ODOM_EN", 1)))
        self.gps_period_us = 1e6 / float(p.get("SIM_GPS_RATE", 10.0))
        self._next_gps_us = None
        self.hsq_interval_us = 0.0    # 0: every sample; < 0: off (SET_MESSAGE_INTERVAL -1)
        self._next_hsq_us = None
        self.raw = None
        if int(p.get("SIM_RAW_EN", 0)):
            self.raw = RawSensors(raw_spec_from_params(p), sample_period_us * 1e-6,
                                  int(np.random.SeedSequence([int(p["SIM_SEED"]), 15]).generate_state(1)[0]),
                                  home.alt_m, float(p["SIM_MAG_STR"]), float(p["SIM_MAG_INC"]), float(p["SIM_MAG_DEC"]))

    def set_interval(self, interval_us: float) -> None:
        """SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION: > 0 that interval, 0 default (every
        sample), -1 off."""
        self.hsq_interval_us = float(interval_us)
        self._next_hsq_us = None

    def _due(self, t_us: int, attr: str, period_us: float) -> bool:
        nxt = getattr(self, attr)
        if nxt is not None and t_us < nxt - 0.5:
            return False
        setattr(self, attr, (t_us if nxt is None else nxt) + period_us)
        return True

    def messages(self, t_us: int) -> list:
        """The sample's messages in sending order: :meth:`compose`'s sensors, then its truth."""
        sensors, truth = self.compose(t_us)
        return sensors + truth() if truth is not None else sensors

    def compose(self, t_us: int):
        """(the sample's sensor messages, None or a callable building its truth messages): the
        truth is built when it is called, so a caller sends the sensors before spending on it."""
        sim, mav, home = self.sim, self.mav, self.home
        hsq = self.hsq_interval_us
        with_hsq = hsq == 0.0 or (hsq > 0.0 and self._due(t_us, "_next_hsq_us", hsq))
        if self.raw is None:
            with_gps = self._due(t_us, "_next_gps_us", self.gps_period_us)
            specific_force = sim.plant.specific_force_body(sim.wind_now)
            msgs = sample_messages(mav, t_us, sim, with_gps, home, self.utc_start_us + t_us, with_truth=False,
                                   specific_force=specific_force)
            if not self.odometry:
                msgs = [m for m in msgs if m.id != mavlink.MAVLINK_MSG_ID_ODOMETRY]
            return msgs, (self._truth(t_us, specific_force) if with_hsq else None)
        plant = sim.plant
        specific_force = plant.specific_force_body(sim.wind_now)
        contact_dv = plant.take_contact_dv()
        if contact_dv != (0.0, 0.0, 0.0):  # a touchdown in this sample period: the IMU's spike
            impulse = rotate_inverse(plant.quaternion, contact_dv)
            period_s = self.sample_period_us * 1e-6
            specific_force = tuple(f + d / period_s for f, d in zip(specific_force, impulse))
        q_ned = quat_nwu_to_ned(plant.quaternion)
        position_ned = vec_nwu_to_ned(plant.position)
        velocity_ned = vec_nwu_to_ned(plant.velocity)
        msgs = []
        if self.odometry:
            m_pos, m_vel, m_q, m_rates = measured_ned(sim)
            msgs.append(odometry_msg(mav, t_us, m_pos, m_vel, m_q, rates_flu_to_frd(m_rates)))
        raw = self.raw
        raw.gps_measure(t_us, position_ned, velocity_ned)
        for fix in raw.gps_due(t_us):
            msgs.append(hil_gps_msg(mav, self.utc_start_us + fix.time_us, fix.position_ned, fix.velocity_ned, home,
                                    max(1, int(round(100.0 * fix.eph_m))), max(1, int(round(100.0 * fix.epv_m)))))
        accel, gyro, mag, baro, fields_updated = raw.sample(
            t_us, vec_flu_to_frd(specific_force), rates_flu_to_frd(plant.rates), q_ned, home.alt_m - position_ned[2])
        msgs.append(hil_sensor_raw_msg(mav, t_us, accel, gyro, mag, baro, fields_updated))
        return msgs, (self._truth(t_us, specific_force) if with_hsq else None)

    def _truth(self, t_us: int, specific_force):
        """The HIL_STATE_QUATERNION of this sample, built on call from the state as it is now (the
        caller calls it before the simulation steps on)."""
        sim, mav, home = self.sim, self.mav, self.home
        return lambda: [hil_state_quaternion_msg(mav, t_us, sim.plant, sim.wind_now, specific_force, home)]


def decode_controls(msg) -> tuple[list[float], bool, bool]:
    """(rotor commands in wire order, invalid, saturated).  Non-finite -> 0, outside [0, 1] ->
    clipped (both invalid); disarmed -> all 0.  Saturated: armed with a rotor at 0 or 1.
    Whether the message says armed is :func:`is_armed`."""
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


def is_armed(msg) -> bool:
    """HIL_ACTUATOR_CONTROLS' mode has the armed flag."""
    return bool(msg.mode & ARMED)
