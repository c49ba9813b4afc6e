"""The vehicle behind MAVLink: PX4's simulator protocol around the simulator core (DESIGN.md 4).

:class:`VehicleEndpoint` owns the clock (lockstep or real time), turns each state sample into
messages, applies HIL_ACTUATOR_CONTROLS and scores the flight against the truth.  The message
builders below are small functions of the state; every frame and unit conversion goes through
:mod:`flightctl.frames`.  The physics stays in :class:`~sim_bridge.simulation.Simulation`.

One sample, sent in this order (HIL_SENSOR closes it, as PX4's lockstep uses it as the tick):
``HEARTBEAT`` (when due, 1 Hz), ``HIL_STATE_QUATERNION`` (plant truth), ``ODOMETRY`` (what the
sensors measure: the state the in-process runner's controller sees), ``HIL_GPS`` (10 Hz, measured),
``HIL_SENSOR`` (accelerometer from the true specific force, gyro and magnetometer from the measured
rates and attitude, barometer from the measured height).  time_usec is the sample's simulated time.

Scoring: at every simulated sample that has a target, the error is the true position at the sample
minus the latest POSITION_TARGET_LOCAL_NED received (a controller sends the target before the
command of the same sample; the whole received batch is read before the command is applied).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

from flightctl.constants import GRAVITY_MPS2
from flightctl.frames import (EARTH_FIELD_NED_GAUSS, course_over_ground_cdeg, ground_speed_cmps,
                              isa_pressure_altitude_m, isa_pressure_hpa, isa_temperature_degc,
                              mag_body_frd_gauss, mps_to_cmps, ned_to_body_frd, ned_to_geodetic,
                              ned_to_global_int, quat_nwu_to_ned, rates_flu_to_frd, vec_flu_to_frd,
                              vec_mps2_to_mg, vec_mps_to_cmps, vec_ned_to_nwu, vec_nwu_to_ned)
from flightctl.link import LinkClosedError, MavLink, mavlink
from flightctl.loop_stats import RollingPercentiles
from flightctl.rotations import mat_t_vec, quat_to_matrix

from .physics.plant import trim_state
from .simulation import Simulation, trim_on_reference

RESEND_INTERVAL_S = 0.05     # sample 0 is re-sent this often until the first command
POLL_S = 0.05                # longest select() wait: stop requests and timeouts are seen this fast
SLIP_LIMIT_S = 0.05          # real time: further behind the schedule than this, re-base it
HEARTBEAT_PERIOD_US = 1_000_000
GPS_PERIOD_US = 100_000
PROGRESS_PERIOD_US = 5_000_000

SENSOR_FIELDS = (mavlink.HIL_SENSOR_UPDATED_XACC | mavlink.HIL_SENSOR_UPDATED_YACC
                 | mavlink.HIL_SENSOR_UPDATED_ZACC | mavlink.HIL_SENSOR_UPDATED_XGYRO
                 | mavlink.HIL_SENSOR_UPDATED_YGYRO | mavlink.HIL_SENSOR_UPDATED_ZGYRO
                 | mavlink.HIL_SENSOR_UPDATED_XMAG | mavlink.HIL_SENSOR_UPDATED_YMAG
                 | mavlink.HIL_SENSOR_UPDATED_ZMAG | mavlink.HIL_SENSOR_UPDATED_ABS_PRESSURE
                 | mavlink.HIL_SENSOR_UPDATED_PRESSURE_ALT | mavlink.HIL_SENSOR_UPDATED_TEMPERATURE)
UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20  # MAVLink: NaN first element = covariance unknown
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_ID_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_ID_TARGET = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
_POSITION_IGNORED = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                     | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
STARTS = ("air", "ground")


def initial_state(start: str, trajectory) -> list[float]:
    """air: in trim on the reference at t = 0 (DESIGN.md 3); ground: resting level at z = 0 below
    the reference's x, y, with its yaw."""
    ref = trajectory.sample(0.0)
    if start == "air":
        return trim_on_reference(ref)
    if start == "ground":
        return trim_state((ref.position[0], ref.position[1], 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, ref.yaw))
    raise ValueError(f"start must be one of {STARTS}, not {start!r}")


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


def odometry_msg(mav, time_us: int, position_ned_m, velocity_ned_mps, q_body_to_ned, rates_frd_radps):
    """Position and attitude in LOCAL_NED, velocity and rates in the child frame BODY_FRD."""
    v_frd = ned_to_body_frd(q_body_to_ned, velocity_ned_mps)
    return mav.odometry_encode(time_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                               position_ned_m[0], position_ned_m[1], position_ned_m[2], q_body_to_ned,
                               v_frd[0], v_frd[1], v_frd[2],
                               rates_frd_radps[0], rates_frd_radps[1], rates_frd_radps[2],
                               UNKNOWN_COVARIANCE, UNKNOWN_COVARIANCE, 0,
                               mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100)


def hil_gps_msg(mav, time_us: int, position_ned_m, velocity_ned_mps):
    lat, lon, alt_mm = ned_to_global_int(position_ned_m)
    v = vec_mps_to_cmps(velocity_ned_mps)
    return mav.hil_gps_encode(time_us, 3, lat, lon, alt_mm, 100, 100, ground_speed_cmps(velocity_ned_mps),
                              v[0], v[1], v[2], course_over_ground_cdeg(velocity_ned_mps), 10, 0, 0)


def sample_messages(mav, time_us: int, sim: Simulation, with_gps: bool) -> list:
    """Every message of one state sample, in sending order (draws the sensor noise once)."""
    position, velocity, q, rates = sim.measure()
    position_ned = vec_nwu_to_ned(position)
    velocity_ned = vec_nwu_to_ned(velocity)
    q_ned = quat_nwu_to_ned(q)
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


# ---- the endpoint ------------------------------------------------------------------------------

@dataclass
class EndpointConfig:
    rate_hz: float            # sensor/command rate, divides the physics rate
    divider: int              # physics steps per sample
    duration_s: float
    lockstep: bool
    timeout_s: float = 5.0    # wall seconds without a command: controller lost


class VehicleEndpoint:
    """One vehicle on one link.  ``run()`` returns the end reason: ``completed``,
    ``controller_lost``, ``interrupted`` or ``link_closed``; :meth:`summary` scores the run."""

    def __init__(self, link: MavLink, sim: Simulation, config: EndpointConfig,
                 log: Optional[Callable[[str], None]] = None,
                 progress: Optional[Callable[[str], None]] = None):
        self.link, self.sim, self.config = link, sim, config
        self.roundtrip_us = RollingPercentiles()  # sample sent -> its command received
        self._sent_ns: int | None = None
        self._sent_sample_us = -1
        self._log = log or (lambda text: None)
        self._progress = progress
        physics_hz = 1.0 / sim.dt
        self._period_us = config.divider * 1_000_000 / physics_hz
        self.n_samples = int(round(config.duration_s * config.rate_hz))
        self.k = 0                        # index of the sample the vehicle is at
        self._sample_msgs: list = []
        self._next_gps_us = self._next_heartbeat_us = self._next_progress_us = 0
        self._last_send_wall = self._last_command_wall = self._last_heartbeat_wall = 0.0
        self._stop: Optional[str] = None
        # commands
        self.received = self.stale = self.duplicate = self.future = self.invalid = 0
        self._pending = None              # lockstep: decoded command for sample k
        self._latest = None               # real time: newest decoded command
        self._latest_us = -1
        self._fresh = False
        self.missed_deadlines = self.schedule_slips = 0
        # scoring
        self._target_nwu = None
        self.targets = self._scored = self.saturated = 0
        self._sum_sq_position = 0.0
        self.wall_s = 0.0

    def sample_us(self, k: int) -> int:
        return int(round(k * self._period_us))

    def request_stop(self, reason: str = "interrupted") -> None:
        """Safe from a signal handler: the loop ends at its next check (within POLL_S)."""
        self._stop = reason

    # ---- the loop ------------------------------------------------------------------------
    def run(self) -> str:
        t0 = time.monotonic()
        try:
            if not self._wait_for_peer():
                return "interrupted"
            self._log(f"controller at {self.link.peer[0]}:{self.link.peer[1]}; "
                      f"{'lockstep' if self.config.lockstep else 'real time'} at {self.config.rate_hz:g} Hz")
            self.link.send(heartbeat_msg(self.link.mav))
            self._last_heartbeat_wall = time.monotonic()
            self._next_heartbeat_us = HEARTBEAT_PERIOD_US
            self._build_sample()
            self._send_sample()
            self._last_command_wall = time.monotonic()
            return self._lockstep() if self.config.lockstep else self._realtime()
        except LinkClosedError as exc:
            if self.k >= self.n_samples:  # the controller left after the last command: done
                return "completed"
            self._log(f"link closed: {exc}")
            return "link_closed"
        finally:
            self.wall_s = time.monotonic() - t0

    def _wait_for_peer(self) -> bool:
        """UDP: until a valid message from the expected system; TCP: until a connection."""
        while self.link.peer is None:
            if self._stop:
                return False
            self._dispatch(self.link.poll(POLL_S))
        return True

    def _lockstep(self) -> str:
        link = self.link
        while True:
            if self._stop:
                return self._stop
            self._dispatch(link.poll(POLL_S))
            if self._pending is not None:
                command, self._pending = self._pending, None
                self._advance(command)
                if self.k >= self.n_samples:
                    return "completed"
                continue
            now = time.monotonic()
            if self.k == 0 and now - self._last_send_wall >= RESEND_INTERVAL_S:
                self._send_sample()
                if now - self._last_heartbeat_wall >= 1.0:
                    link.send(heartbeat_msg(link.mav))
                    self._last_heartbeat_wall = now
            if now - self._last_command_wall > self.config.timeout_s:
                return self._lost()

    def _realtime(self) -> str:
        link = self.link
        period_s = self._period_us * 1e-6
        next_tick = time.monotonic() + period_s
        while True:
            if self._stop:
                return self._stop
            now = time.monotonic()
            if now < next_tick:
                self._dispatch(link.poll(min(next_tick - now, POLL_S)))
                continue
            if now - next_tick > SLIP_LIMIT_S:  # the process was held up: do not race to catch up
                self.schedule_slips += 1
                next_tick = now
            next_tick += period_s
            if self._latest is None:  # before the first command: held, time does not advance
                self._send_sample()
            else:
                if not self._fresh:
                    self.missed_deadlines += 1
                self._fresh = False
                self._advance(self._latest)
                if self.k >= self.n_samples:
                    return "completed"
            if now - self._last_heartbeat_wall >= 1.0:
                link.send(heartbeat_msg(link.mav))
                self._last_heartbeat_wall = now
            if now - self._last_command_wall > self.config.timeout_s:
                return self._lost()

    def _lost(self) -> str:
        ignored = f"; ignored: {self.stale} stale, {self.future} future" if self.stale or self.future else ""
        self._log(f"controller lost: no usable HIL_ACTUATOR_CONTROLS for {self.config.timeout_s:g} s "
                  f"(waiting for the command of sample {self.k}, time_usec {self.sample_us(self.k)}"
                  f"{ignored})")
        return "controller_lost"

    # ---- input -----------------------------------------------------------------------------
    def _dispatch(self, batch) -> None:
        for msg, t_ns in batch:
            msg_id = msg.id
            if msg_id == _ID_CONTROLS:
                if msg.time_usec == self._sent_sample_us and self._sent_ns is not None:
                    self.roundtrip_us.add((t_ns - self._sent_ns) * 1e-3)  # first answer to what we sent
                    self._sent_ns = None
                self._on_command(msg)
            elif msg_id == _ID_TARGET:
                if (msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
                        and not msg.type_mask & _POSITION_IGNORED):
                    self._target_nwu = vec_ned_to_nwu((msg.x, msg.y, msg.z))
                    self.targets += 1

    def _on_command(self, msg) -> None:
        self.received += 1
        t_us = msg.time_usec
        if self.config.lockstep:
            current = self.sample_us(self.k)
            if t_us == current and self._pending is None:
                self._pending = self._decode(msg)
            elif t_us > current:
                self.future += 1
            else:  # a sample already simulated, or a second answer to this one
                self.stale += 1
                self.duplicate += t_us == current or (self.k > 0 and t_us == self.sample_us(self.k - 1))
            return
        if t_us < self._latest_us:  # real time: out of order, older than what we apply
            self.stale += 1
            return
        self.duplicate += t_us == self._latest_us
        self._latest_us = t_us
        self._latest = self._decode(msg)
        self._fresh = True

    def _decode(self, msg):
        self._last_command_wall = time.monotonic()
        decoded = decode_controls(msg)
        self.invalid += decoded[1]
        return decoded

    # ---- stepping and output -----------------------------------------------------------------
    def _advance(self, command) -> None:
        """Score sample k, simulate it with the command, then send sample k + 1."""
        rotor_commands, _, saturated = command
        plant = self.sim.plant
        if self._target_nwu is not None:
            self._sum_sq_position += math.dist(plant.position, self._target_nwu) ** 2
            self._scored += 1
        self.saturated += saturated
        step = self.sim.step
        for _ in range(self.config.divider):
            step(rotor_commands)
        self.k += 1
        self._build_sample()
        self._send_sample()

    def _build_sample(self) -> None:
        t_us = self.sample_us(self.k)
        with_gps = t_us >= self._next_gps_us
        if with_gps:
            self._next_gps_us += GPS_PERIOD_US
        self._sample_msgs = sample_messages(self.link.mav, t_us, self.sim, with_gps)
        if self.config.lockstep and t_us >= self._next_heartbeat_us:  # lockstep: simulated 1 Hz
            self._next_heartbeat_us += HEARTBEAT_PERIOD_US
            self._sample_msgs.insert(0, heartbeat_msg(self.link.mav))
            self._last_heartbeat_wall = time.monotonic()
        if self._progress is not None and t_us >= self._next_progress_us:
            self._next_progress_us += PROGRESS_PERIOD_US
            if t_us > 0:
                self._progress(f"t = {t_us * 1e-6:.1f} / {self.config.duration_s:g} s")

    def _send_sample(self) -> None:
        # stamped before the send: the peer may answer before sendto() even returns
        self._sent_ns = time.monotonic_ns()
        self._sent_sample_us = self.sample_us(self.k)
        self.link.send_batch(self._sample_msgs)  # one sample, one datagram
        self._last_send_wall = time.monotonic()

    # ---- result ----------------------------------------------------------------------------
    def summary(self, end: str) -> dict:
        plant = self.sim.plant
        td = plant.touchdown
        steps = self.k
        return {
            "end": end,
            "mode": "lockstep" if self.config.lockstep else "realtime",
            "rate_hz": self.config.rate_hz,
            "rmse_position": math.sqrt(self._sum_sq_position / self._scored) if self._scored else None,
            "scored_steps": self._scored,
            "steps": steps,
            "physics_steps": plant.steps,
            "duration_s": self.sample_us(steps) * 1e-6,
            "wall_s": self.wall_s,
            "touchdown": None if td is None else {"time_s": td.time, "vertical_speed_mps": td.vertical_speed,
                                                  "horizontal_speed_mps": td.horizontal_speed},
            "saturation_fraction": self.saturated / steps if steps else 0.0,
            "missed_deadlines": None if self.config.lockstep else self.missed_deadlines,
            "schedule_slips": None if self.config.lockstep else self.schedule_slips,
            "commands": {"received": self.received, "stale": self.stale, "duplicate": self.duplicate,
                         "future": self.future, "invalid": self.invalid},
            "targets_received": self.targets,
            "dropped_packets": dict(self.link.dropped),
            "send_failures": self.link.send_failures,
            "roundtrip_us": self.roundtrip_us.summary(),
        }
