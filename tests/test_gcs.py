"""The ground-station port (flightctl.gcs, docs/mavlink.md) against a pymavlink fake GCS.

A GroundStation on a free 127.0.0.1 port is serviced in the test's own loop with a fake flight
loop whose state is known; the fake GCS is a MavLink UDP client (system 255, component 190).
Expected NED values are worked by hand from the fake's NWU/FLU state.  Timing bounds are loose.
"""
from __future__ import annotations

import math
import time
from collections import deque
from types import SimpleNamespace

import pytest
from pymavlink import mavutil

from flightctl import frames, messages
from flightctl.control.types import (AttitudeReference, ControllerStatus, ControlOutput, LearningLoopStatus,
                                     Measurement, Reference)
from flightctl.gcs import GroundStation, landed_state, pwm_us
from flightctl.link import LinkClosedError, MavLink, mavlink
from flightctl.loop_stats import LoopStats
from flightctl.messages import StateSample
from flightctl.modes import Mode
from flightctl.param_decls import DECLARATIONS
from flightctl.params import Param, ParamSet, int_to_wire, wire_to_int
from flightctl.rotations import euler_to_quat

pytestmark = pytest.mark.unit

WAIT_S = 2.0
GCS_SYS, GCS_COMP = 255, 190
NAME16 = "TEST_SIXTEEN_CHR"


class FakeLoop:
    """What GroundStation.service reads from a FlightLoop, with a known state, plus request()."""

    def __init__(self):
        self.modes = SimpleNamespace(mode=Mode.DISARMED)
        self.land = SimpleNamespace(state=SimpleNamespace(landed=True))
        self.t0_usec = 1_000_000
        quaternion = euler_to_quat(0.0, 0.0, 0.3)  # yawed 0.3 rad towards the west (NWU)
        self.last_sample = StateSample(3_500_000, Measurement((1.0, 2.0, 3.0), (0.4, 0.5, 0.6), quaternion,
                                                              (0.1, 0.2, 0.3)), "odometry")
        reference = Reference((1.5, 2.5, 3.5), (0.1, 0.2, 0.3), (0.01, 0.02, 0.03), (0, 0, 0), (0, 0, 0))
        attitude = AttitudeReference(xi=(3.5, 0.1, -0.2, 0.3), xi_dot=(0, 0, 0, 0), xi_ddot=(0, 0, 0, 0),
                                     acceleration=(0.0, 0.0, 0.0), thrust_per_mass=9.81, tilt_clamped=False)
        self.last_output = ControlOutput([1.0, 1.44, 1.96, 2.56], [0.5, 0.6, 0.7, 0.8], reference, attitude,
                                         (3.0, 0.0, 0.0, 0.3), (0.6, 0, 0, 0), False)
        inner = LearningLoopStatus(observer_error=(0.01, 0.02, 0.03, 0.04), filtered_error=(0.0,) * 4,
                                   filtered_observer_error=(0.0,) * 4, nn_estimate=(1.0, 2.0, 3.0, 4.0),
                                   disturbance_estimate=(-1.0, -2.0, -3.0, -4.0), weight_norm=1.5,
                                   saturated=False, frozen=False)
        status = ControllerStatus("ndo", inner=inner)
        self.controller = SimpleNamespace(status=lambda: status, state_is_finite=lambda: True)
        self.stats = LoopStats()
        for latency_us in (100, 200, 300):
            self.stats.record(0, 0, latency_us * 1000, None)
        self.mission = SimpleNamespace(duration=30.0)
        self.home_z = 0.25  # armed on the ground at 0.25 m up in the local frame
        self.truth_score = SimpleNamespace(last_errors=(0.01, 0.02, 0.3, 1.5))  # estimate vs the simulator's truth
        self.requests: list[str] = []
        self.answers: dict[str, tuple[bool, str]] = {}

    @property
    def armed(self) -> bool:
        return self.modes.mode is not Mode.DISARMED

    def fly(self, mode: Mode = Mode.MISSION) -> None:
        """Armed and in the air in ``mode``."""
        self.modes.mode, self.land.state.landed = mode, False

    def request(self, command: str) -> tuple[bool, str]:
        self.requests.append(command)
        return self.answers.get(command, (True, ""))


def make_params() -> ParamSet:
    """flightctl's parameters plus one with a 16-character name (no NUL on the wire)."""
    return ParamSet(DECLARATIONS + (Param(NAME16, "REAL32", 1.0, 0.0, 10.0, "-", "A 16-character name"),))


class Harness:
    """A GroundStation, a fake loop and a fake GCS; pump() services the one and reads the other."""

    def __init__(self):
        self.params = make_params()
        self.loop = FakeLoop()
        self.gs = GroundStation(MavLink.udp_server(0, source_system=1, source_component=1), self.params)
        self.gcs = MavLink.udp_client("127.0.0.1", self.gs.link.local_address[1],
                                      source_system=GCS_SYS, source_component=GCS_COMP)
        self.inbox: deque = deque()

    def close(self):
        self.gcs.close()
        self.gs.close()

    def send(self, msg):
        assert self.gcs.send(msg)

    def hello(self):
        """Introduce the GCS with a heartbeat and wait for the autopilot's."""
        self.send(self.gcs.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                mavlink.MAV_STATE_ACTIVE))
        return self.wait("HEARTBEAT")

    def _step(self) -> None:
        self.gs.service(self.loop)
        self.inbox.extend(m for m, _ in self.gcs.poll(0.001))

    def pump(self, seconds: float) -> list:
        """Everything received (or left over from a wait) during the next ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._step()
        out, self.inbox = list(self.inbox), deque()
        return out

    def wait(self, kind: str, predicate=lambda m: True, timeout: float = WAIT_S, seen: list | None = None):
        """The first ``kind`` message for which ``predicate`` holds; those before it go to
        ``seen``, those after it stay for the next wait or pump."""
        end = time.monotonic() + timeout
        while True:
            while self.inbox:
                m = self.inbox.popleft()
                if m.get_type() == kind and predicate(m):
                    return m
                if seen is not None:
                    seen.append(m)
            if time.monotonic() > end:
                raise AssertionError(f"no {kind} within {timeout} s")
            self._step()

    def command(self, command: int, *params: float, kind: str = "long"):
        p = list(params) + [0.0] * (7 - len(params))
        if kind == "long":
            self.send(self.gcs.mav.command_long_encode(1, 1, command, 0, *p))
        else:
            self.send(self.gcs.mav.command_int_encode(1, 1, mavlink.MAV_FRAME_GLOBAL, command, 0, 0,
                                                      *p[:4], int(p[4]), int(p[5]), p[6]))
        seen: list = []
        ack = self.wait("COMMAND_ACK", lambda m: m.command == command, seen=seen)
        return ack, seen

    def param_set(self, name: str, value: float, ptype=mavlink.MAV_PARAM_TYPE_REAL32):
        """PARAM_SET as QGroundControl sends it to PX4: an INT32 as its bytes (PARAM_ENCODE_BYTEWISE)."""
        wire = int_to_wire(int(value)) if ptype == mavlink.MAV_PARAM_TYPE_INT32 else value
        self.send(self.gcs.mav.param_set_encode(1, 1, name.encode("ascii"), wire, ptype))


@pytest.fixture
def h():
    harness = Harness()
    try:
        yield harness
    finally:
        harness.close()


def value_of(m) -> float:
    """A PARAM_VALUE's value: INT32 decoded from its bytes (PX4's PARAM_ENCODE_BYTEWISE)."""
    return wire_to_int(m.param_value) if m.param_type == mavlink.MAV_PARAM_TYPE_INT32 else m.param_value


def by_type(msgs, kind):
    return [m for m in msgs if m.get_type() == kind]


# --- heartbeat and telemetry ---------------------------------------------------------------------

def test_no_traffic_before_a_gcs_and_service_is_cheap(h):
    start = time.perf_counter()
    for _ in range(20000):
        h.gs.service(h.loop)
    assert time.perf_counter() - start < 1.0  # real work only every few ms
    assert h.gs.link.send_failures == 0       # nothing was sent to nobody
    assert h.gcs.poll(0.05) == []


def test_heartbeat_is_a_px4_autopilot_with_the_armed_flag_and_its_mode(h):
    hb = h.hello()
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.system_status == mavlink.MAV_STATE_STANDBY
    h.loop.fly(Mode.MISSION)
    hb = h.wait("HEARTBEAT", timeout=1.6)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert mavutil.mode_string_v10(hb) == "MISSION"  # pymavlink names it as it names PX4's
    h.loop.fly(Mode.FAILSAFE)
    hb = h.wait("HEARTBEAT", timeout=1.6)
    assert hb.system_status == mavlink.MAV_STATE_CRITICAL and mavutil.mode_string_v10(hb) == "LAND"


def test_telemetry_is_the_ned_view_of_the_paper_frame_state(h):
    h.loop.fly()
    h.hello()
    msgs = h.pump(0.6)
    att = by_type(msgs, "ATTITUDE")[-1]
    assert (att.roll, att.pitch, att.yaw) == pytest.approx((0.0, 0.0, -0.3), abs=1e-6)  # west: negative in NED
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == pytest.approx((0.1, -0.2, -0.3), abs=1e-6)
    assert att.time_boot_ms == 2500  # since the flight's first sample
    pos = by_type(msgs, "LOCAL_POSITION_NED")[-1]
    assert (pos.x, pos.y, pos.z) == pytest.approx((1.0, -2.0, -3.0), abs=1e-6)
    assert (pos.vx, pos.vy, pos.vz) == pytest.approx((0.4, -0.5, -0.6), abs=1e-6)
    glob = by_type(msgs, "GLOBAL_POSITION_INT")[-1]
    assert frames.global_int_to_ned(glob.lat, glob.lon, glob.alt) == pytest.approx((1.0, -2.0, -3.0), abs=0.02)
    assert glob.relative_alt == 2750 and (glob.vx, glob.vy, glob.vz) == (40, -50, -60)
    assert glob.hdg == round((360.0 - math.degrees(0.3)) * 100)
    target = by_type(msgs, "POSITION_TARGET_LOCAL_NED")[-1]
    assert (target.x, target.y, target.z, target.vx, target.vy, target.vz) == pytest.approx(
        (1.5, -2.5, -3.5, 0.1, -0.2, -0.3), abs=1e-6)
    assert (target.afx, target.afy, target.afz) == pytest.approx((0.01, -0.02, -0.03), abs=1e-6)
    at = by_type(msgs, "ATTITUDE_TARGET")[-1]
    # desired (phi, theta, psi) = (0.1, -0.2, 0.3) NWU is (0.1, 0.2, -0.3) NED: nose up, yawed west
    assert tuple(at.q) == pytest.approx(euler_to_quat(0.1, 0.2, -0.3), abs=1e-6)
    assert at.thrust == pytest.approx(9.81 * 0.58 / (4 * 4.0), abs=1e-6)
    servo = by_type(msgs, "SERVO_OUTPUT_RAW")[-1]
    assert (servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw) == (1500, 1600, 1700, 1800)
    assert by_type(msgs, "EXTENDED_SYS_STATE")[-1].landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    home = by_type(msgs, "HOME_POSITION")[-1]
    # home: above the origin at the height where the vehicle armed on the ground (the loop's home_z)
    assert frames.global_int_to_ned(home.latitude, home.longitude, home.altitude) == pytest.approx((0, 0, -0.25), abs=0.01)
    assert (home.x, home.y, home.z) == pytest.approx((0.0, 0.0, -0.25))
    status = by_type(msgs, "SYS_STATUS")[-1]
    assert status.onboard_control_sensors_health == status.onboard_control_sensors_present != 0
    named = {m.name: m.value for m in by_type(msgs, "NAMED_VALUE_FLOAT")}
    assert named["DHAT_Z"] == -1.0 and named["DHAT_PSI"] == -4.0 and named["NN_THE"] == 3.0
    assert named["ED_PHI"] == pytest.approx(0.02) and named["W_NORM"] == 1.5
    assert named["LAT_P99"] == pytest.approx(300.0, rel=0.05) and named["MISSED"] == 0
    assert (named["EST_ERR_H"], named["EST_ERR_V"], named["EST_ERR_T"], named["EST_ERR_Y"]) == pytest.approx(
        (0.01, 0.02, 0.3, 1.5))
    assert all(len(name) <= 10 for name in named)


def test_default_rates_are_roughly_right(h):
    h.hello()
    msgs = h.pump(1.2)  # the first heartbeat went to hello(); the second is due at 1.0 s
    assert 17 <= len(by_type(msgs, "ATTITUDE")) <= 28
    assert 8 <= len(by_type(msgs, "LOCAL_POSITION_NED")) <= 14
    assert 4 <= len(by_type(msgs, "GLOBAL_POSITION_INT")) <= 8
    assert len(by_type(msgs, "HEARTBEAT")) == 1


def test_disarmed_servo_outputs_and_landed_states(h):
    h.loop.last_sample.measurement.position = (0.0, 0.0, 0.0)
    h.hello()
    msgs = h.pump(0.3)
    servo = by_type(msgs, "SERVO_OUTPUT_RAW")[-1]
    assert (servo.servo1_raw, servo.servo4_raw, servo.servo5_raw) == (1000, 1000, 0)
    assert by_type(msgs, "EXTENDED_SYS_STATE")[-1].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert landed_state(True, False, Mode.TAKEOFF) == mavlink.MAV_LANDED_STATE_TAKEOFF
    assert landed_state(True, False, Mode.LAND) == mavlink.MAV_LANDED_STATE_LANDING
    assert landed_state(True, False, Mode.FAILSAFE) == mavlink.MAV_LANDED_STATE_LANDING
    assert landed_state(True, True, Mode.LAND) == mavlink.MAV_LANDED_STATE_ON_GROUND  # the detector says landed
    assert landed_state(True, True, Mode.GROUND) == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert landed_state(True, False, Mode.HOLD) == mavlink.MAV_LANDED_STATE_IN_AIR
    assert landed_state(False, False, Mode.DISARMED) == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert (pwm_us(0.0), pwm_us(0.25), pwm_us(1.5), pwm_us(float("nan"))) == (1000, 1250, 2000, 1000)


PX4_NAMES = {Mode.DISARMED: "LOITER", Mode.GROUND: "LOITER", Mode.TAKEOFF: "TAKEOFF", Mode.MISSION: "MISSION",
             Mode.HOLD: "LOITER", Mode.LAND: "LAND", Mode.FAILSAFE: "LAND"}  # QGroundControl: Hold, Mission, Land


@pytest.mark.parametrize("mode", list(Mode))
def test_pymavlink_names_every_mode_as_px4s(mode):
    """pymavlink's PX4 mode names (mavutil.mode_string_v10, which reads PX4's custom_mode as
    QGroundControl and MAVSDK do) of the HEARTBEAT each mode sends."""
    mav = mavlink.MAVLink(None)
    hb = mav.heartbeat_encode(*messages.heartbeat_fields(mode, mode is not Mode.DISARMED))
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and mavutil.mode_string_v10(hb) == PX4_NAMES[mode]


@pytest.mark.parametrize("name, wanted", [("LOITER", "hold"), ("MISSION", "mission_start"), ("LAND", "land"),
                                           ("TAKEOFF", "takeoff")])
def test_do_set_mode_with_pymavlinks_px4_mode_map(h, name, wanted):
    """MAV_CMD_DO_SET_MODE as pymavlink's set_mode sends it for PX4 (mavutil.px4_map)."""
    h.hello()
    base, main, sub = mavutil.px4_map[name]
    ack, _ = h.command(mavlink.MAV_CMD_DO_SET_MODE, base, main, sub)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and h.loop.requests == [wanted]
    ack, _ = h.command(mavlink.MAV_CMD_DO_SET_MODE, *mavutil.px4_map["POSCTL"])  # a mode we do not fly
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED and h.loop.requests == [wanted]
    ack, _ = h.command(mavlink.MAV_CMD_DO_SET_MODE, 0, main, sub)  # no custom-mode flag: not PX4's custom mode
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED and h.loop.requests == [wanted]


# --- message rates and requests ------------------------------------------------------------------

def test_set_message_interval_changes_the_attitude_rate(h):
    h.hello()
    attitude = mavlink.MAVLINK_MSG_ID_ATTITUDE
    ack, _ = h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 10_000)  # 100 Hz
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert len(by_type(h.pump(0.5), "ATTITUDE")) >= 30  # 50 expected, default would give 10
    h.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, attitude)
    interval = h.wait("MESSAGE_INTERVAL")  # after the ACK
    assert (interval.message_id, interval.interval_us) == (attitude, 10_000)
    h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, -1)
    assert by_type(h.pump(0.3), "ATTITUDE") == []
    h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 0)  # back to the default 20 Hz
    assert 4 <= len(by_type(h.pump(0.5), "ATTITUDE")) <= 14
    ack, _ = h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 10_000)
    assert ack.result == mavlink.MAV_RESULT_DENIED


def test_request_data_stream_sets_group_rates(h):
    h.hello()
    h.send(h.gcs.mav.request_data_stream_encode(1, 1, mavlink.MAV_DATA_STREAM_EXTRA1, 2, 1))
    h.pump(0.1)
    assert len(by_type(h.pump(1.0), "ATTITUDE")) <= 4  # 2 Hz instead of 20
    h.send(h.gcs.mav.request_data_stream_encode(1, 1, mavlink.MAV_DATA_STREAM_ALL, 0, 0))
    h.pump(0.1)
    msgs = h.pump(0.4)
    assert by_type(msgs, "ATTITUDE") == [] and by_type(msgs, "LOCAL_POSITION_NED") == []


def test_request_message_and_autopilot_version(h):
    h.hello()
    want = mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    ack, _ = h.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (GCS_SYS, GCS_COMP)
    assert h.wait("AUTOPILOT_VERSION", timeout=0.5).capabilities & want == want  # after the ACK
    ack, _ = h.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert h.wait("AUTOPILOT_VERSION").capabilities & want == want
    ack, _ = h.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    h.wait("HOME_POSITION", timeout=0.5)  # on request, well before its 5 s period
    ack, _ = h.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999)
    assert ack.result == mavlink.MAV_RESULT_DENIED


# --- commands ------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["long", "int"])
def test_commands_go_to_the_loop_and_are_acked(h, kind):
    h.hello()
    h.loop.answers["takeoff"] = (False, "takeoff refused: already flying")
    cases = [((mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1), "arm", mavlink.MAV_RESULT_ACCEPTED),
             ((mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0), "disarm", mavlink.MAV_RESULT_ACCEPTED),
             ((mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196), "force_disarm", mavlink.MAV_RESULT_ACCEPTED),
             ((mavlink.MAV_CMD_NAV_TAKEOFF,), "takeoff", mavlink.MAV_RESULT_DENIED),
             ((mavlink.MAV_CMD_NAV_LAND,), "land", mavlink.MAV_RESULT_ACCEPTED),
             ((mavlink.MAV_CMD_MISSION_START,), "mission_start", mavlink.MAV_RESULT_ACCEPTED)]
    for args, request, result in cases:
        ack, seen = h.command(*args, kind=kind)
        assert h.loop.requests[-1] == request
        assert ack.result == result
        assert (ack.target_system, ack.target_component) == (GCS_SYS, GCS_COMP)
        if result == mavlink.MAV_RESULT_DENIED:
            text = h.wait("STATUSTEXT", timeout=0.5)
            assert text.severity == mavlink.MAV_SEVERITY_WARNING and text.text == "takeoff refused: already flying"
    assert len(h.loop.requests) == len(cases)


def test_a_takeoff_altitude_is_said_to_be_unused_not_dropped_silently(h):
    """NAV_TAKEOFF's param7: the takeoff climbs to the mission's first point (docs/mavlink.md), and
    the ground station is told so when it asked for an altitude."""
    h.hello()
    ack, _ = h.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and h.loop.requests == ["takeoff"]
    text = h.wait("STATUSTEXT", timeout=0.5)
    assert text.text.startswith("takeoff: altitude 5 m not used")


def test_unknown_and_bad_commands(h):
    h.hello()
    ack, _ = h.command(mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    ack, _ = h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.5)
    assert ack.result == mavlink.MAV_RESULT_DENIED
    assert h.loop.requests == []

    def broken(command):
        raise RuntimeError("no request handler")
    h.loop.request = broken
    ack, _ = h.command(mavlink.MAV_CMD_NAV_LAND)
    assert ack.result == mavlink.MAV_RESULT_FAILED
    assert "no request handler" in h.wait("STATUSTEXT", timeout=0.5).text


def test_mission_request_list_answers_an_empty_mission(h):
    h.hello()
    h.send(h.gcs.mav.mission_request_list_encode(1, 1, mavlink.MAV_MISSION_TYPE_MISSION))
    count = h.wait("MISSION_COUNT")
    assert count.count == 0 and count.mission_type == mavlink.MAV_MISSION_TYPE_MISSION
    assert (count.target_system, count.target_component) == (GCS_SYS, GCS_COMP)


def test_own_system_id_and_wrong_targets_are_ignored(h):
    h.gcs.mav.srcSystem = 1  # pretend to be us
    h.send(h.gcs.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    h.gcs.mav.srcSystem = GCS_SYS
    h.send(h.gcs.mav.command_long_encode(7, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    h.send(h.gcs.mav.param_request_list_encode(1, 42))
    assert h.pump(0.3) == []  # no GCS yet: nothing was for us
    assert h.gs.ignored == {"own_sysid": 1, "not_allowed": 0, "wrong_target": 2, "other_gcs": 0}
    assert h.loop.requests == [] and h.gs.gcs_system is None
    h.hello()
    assert h.gs.gcs_system == GCS_SYS


def test_the_admitted_ground_station_keeps_the_port_until_it_is_lost(h):
    """A stranger on the same address (another system id) is ignored while the admitted ground
    station is there, its valid commands and parameter sets too; once that one is lost
    (release(), as FS_GCS_T does) the next one may take over."""
    h.hello()
    h.gcs.mav.srcSystem = 77
    h.send(h.gcs.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0))
    h.send(h.gcs.mav.command_long_encode(1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0))
    h.param_set("NDO_DO_EN", 0.0, mavlink.MAV_PARAM_TYPE_INT32)
    msgs = h.pump(0.3)
    assert by_type(msgs, "COMMAND_ACK") == [] and by_type(msgs, "PARAM_VALUE") == []
    assert h.loop.requests == [] and h.params["NDO_DO_EN"] == 1 and h.gs.ignored["other_gcs"] == 3
    assert h.gs.gcs_system == GCS_SYS
    h.gs.release()
    ack, _ = h.command(mavlink.MAV_CMD_NAV_LAND)  # still system 77: now the ground station
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and h.loop.requests == ["land"] and h.gs.gcs_system == 77


def test_a_station_admitted_without_heartbeats_frees_the_port_after_fs_gcs_t_of_silence(h):
    """The watchdog of FS_GCS_T: a station whose HEARTBEATs stop is lost (the failsafe acts); one
    admitted without any HEARTBEAT (after its loss, one stray PARAM_REQUEST_READ) is only silent,
    no failsafe, but after FS_GCS_T of silence the port is free: before, it held the port for
    good and every other ground station was ignored (audit, 2026-12-24)."""
    import time
    h.hello()
    now = time.monotonic()
    assert h.gs.watch(now, 5.0) is None and h.gs.watch(now + 6.0, 5.0) == "lost"
    h.gs.release()
    h.send(h.gcs.mav.param_request_read_encode(1, 1, b"VEH_MASS", -1))  # back, no HEARTBEAT
    h.wait("PARAM_VALUE")
    assert h.gs.gcs_system == GCS_SYS and h.gs.heartbeat_age(time.monotonic()) is None
    now = time.monotonic()
    assert h.gs.watch(now + 1.0, 5.0) is None and h.gs.watch(now + 6.0, 5.0) == "silent"
    h.gs.release()
    h.gcs.mav.srcSystem = 77  # another station takes the port
    ack, _ = h.command(mavlink.MAV_CMD_NAV_LAND)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and h.gs.gcs_system == 77


# --- parameters ----------------------------------------------------------------------------------

def test_param_request_list_sends_every_parameter_once(h):
    h.hello()
    h.send(h.gcs.mav.param_request_list_encode(1, 1))
    values = {}
    end = time.monotonic() + WAIT_S
    while len(values) < len(h.params) and time.monotonic() < end:
        for m in by_type(h.pump(0.02), "PARAM_VALUE"):
            assert m.param_index not in values, "a parameter was sent twice"
            values[m.param_index] = m
    h.pump(0.1)
    assert sorted(values) == list(range(len(h.params)))
    for i, m in values.items():
        p = h.params.by_index(i)
        assert (m.param_id, m.param_count, m.param_type) == (p.name, len(h.params), p.mav_type)
        assert m.param_value == h.params.to_wire(p.name)
    assert values[h.params.index(NAME16)].param_id == NAME16  # all 16 characters, no NUL


def test_param_request_read_by_name_and_by_index(h):
    h.hello()
    h.send(h.gcs.mav.param_request_read_encode(1, 1, b"VEH_MASS", -1))
    m = h.wait("PARAM_VALUE")
    assert (m.param_id, m.param_index) == ("VEH_MASS", h.params.index("VEH_MASS"))
    assert m.param_value == pytest.approx(0.58) and m.param_type == mavlink.MAV_PARAM_TYPE_REAL32
    index = h.params.index("NN_HIDDEN")
    h.send(h.gcs.mav.param_request_read_encode(1, 1, b"", index))
    m = h.wait("PARAM_VALUE")
    assert (m.param_id, value_of(m), m.param_type) == ("NN_HIDDEN", 20, mavlink.MAV_PARAM_TYPE_INT32)
    assert m.param_value == int_to_wire(20)  # the bytes of 20, as PX4 sends an INT32
    h.send(h.gcs.mav.param_request_read_encode(1, 1, NAME16.encode(), -1))
    assert h.wait("PARAM_VALUE").param_id == NAME16
    h.send(h.gcs.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    assert "NO_SUCH_PARAM" in h.wait("STATUSTEXT").text


def test_param_set_accepted_refused_and_unknown(h):
    h.hello()
    h.param_set("GDN_KP_XY", 5.5)
    m = h.wait("PARAM_VALUE")
    assert (m.param_id, m.param_value) == ("GDN_KP_XY", 5.5)
    assert h.params["GDN_KP_XY"] == 5.5 and h.gs.param_changes == [("GDN_KP_XY", 5.5)]

    h.param_set("VEH_MASS", 0.1 + 0.2)  # float32 of 0.3 is stored as the decimal 0.3
    assert h.wait("PARAM_VALUE").param_value == pytest.approx(0.3)
    assert h.params["VEH_MASS"] == 0.3 and h.gs.param_changes[-1] == ("VEH_MASS", 0.3)

    k1_z = h.params["NDO_K1_Z"]
    h.param_set("NDO_K1_Z", 5000.0)  # above its max of 2000: refused, the value it keeps echoed
    m = h.wait("PARAM_VALUE")
    assert (m.param_id, m.param_value) == ("NDO_K1_Z", pytest.approx(k1_z))
    text = h.wait("STATUSTEXT", timeout=0.5)  # after the PARAM_VALUE
    assert text.severity == mavlink.MAV_SEVERITY_WARNING and "NDO_K1_Z" in text.text
    assert h.params["NDO_K1_Z"] == k1_z and len(h.gs.param_changes) == 2

    seen: list = []
    h.param_set("NO_SUCH_PARAM", 1.0)
    text = h.wait("STATUSTEXT", seen=seen)
    assert "NO_SUCH_PARAM" in text.text
    assert by_type(seen + h.pump(0.1), "PARAM_VALUE") == []  # no value to echo


def test_param_set_int_sixteen_chars_and_armed(h):
    h.hello()
    h.param_set(NAME16, 2.5)
    m = h.wait("PARAM_VALUE")
    assert (m.param_id, m.param_value) == (NAME16, 2.5) and h.params[NAME16] == 2.5
    h.param_set("NDO_NN_EN", 0.0, mavlink.MAV_PARAM_TYPE_INT32)
    m = h.wait("PARAM_VALUE")
    assert (m.param_value, m.param_type) == (0.0, mavlink.MAV_PARAM_TYPE_INT32) and h.params["NDO_NN_EN"] == 0
    h.loop.fly()
    h.param_set("NN_HIDDEN", 30.0, mavlink.MAV_PARAM_TYPE_INT32)  # needs a reboot: refused while armed
    assert value_of(h.wait("PARAM_VALUE")) == 20
    assert "armed" in h.wait("STATUSTEXT").text
    assert h.gs.param_changes == [(NAME16, 2.5), ("NDO_NN_EN", 0)]


REBOOT_REQUIRED = [p.name for p in DECLARATIONS if p.reboot_required and p.name != "LOOP_RATE_HZ"]


def _other_value(p):
    """A legal value of ``p`` other than its default."""
    if p.mav_type == mavlink.MAV_PARAM_TYPE_REAL32:
        return round(p.default * 1.5, 6) if p.default != 0.0 else float(p.min + 0.6 * (p.max - p.min))
    return int(p.default + 1 if p.default + 1 <= p.max else p.default - 1)


@pytest.mark.parametrize("name", REBOOT_REQUIRED)
def test_a_reboot_required_parameter_is_refused_armed_and_taken_disarmed(h, name):
    """Armed: refused, the old value echoed and a STATUSTEXT naming it (no change reaches the
    loop); disarmed: taken (the loop then rebuilds its controller: tests/test_guards.py)."""
    p = next(d for d in DECLARATIONS if d.name == name)
    value = _other_value(p)
    h.hello()
    h.loop.fly()
    h.param_set(name, value, p.mav_type)
    assert value_of(h.wait("PARAM_VALUE", lambda m: m.param_id == name)) == pytest.approx(p.default)
    text = h.wait("STATUSTEXT").text
    assert name in text and "armed" in text and h.gs.param_changes == []
    h.loop.modes.mode = Mode.DISARMED
    h.param_set(name, value, p.mav_type)
    assert value_of(h.wait("PARAM_VALUE", lambda m: m.param_id == name)) == pytest.approx(value)
    assert h.gs.param_changes == [(name, pytest.approx(value))]


def test_long_statustext_is_chunked(h):
    h.hello()
    h.loop.answers["land"] = (False, "x" * 120)
    h.command(mavlink.MAV_CMD_NAV_LAND)
    chunks = [h.wait("STATUSTEXT") for _ in range(3)]
    assert [c.chunk_seq for c in chunks] == [0, 1, 2] and len({c.id for c in chunks}) == 1 and chunks[0].id
    assert "".join(c.text for c in chunks) == "x" * 120


def test_close_closes_the_link(h):
    h.gs.close()
    with pytest.raises(LinkClosedError):
        h.gs.link.poll(0.0)


def test_a_burst_of_parameter_sets_waits_in_the_socket_rather_than_stall_the_loop(h):
    """1000 PARAM_SETs at once (an audit's ground station): one service call handles what fits in
    SERVICE_BUDGET_S and leaves the rest for the next ones; every one is answered in the end.
    Before, one call read the whole socket: 0.76 s without a command, and the simulator cut the
    motors in the air."""
    from flightctl.gcs_port import SERVICE_BUDGET_S, SERVICE_PERIOD_S
    h.hello()
    h.pump(0.05)
    n = 300  # what a default socket buffer holds of them for certain
    for i in range(n):
        h.param_set("MPC_LAND_SPEED", 0.7 if i % 2 else 0.8)
    time.sleep(0.05)
    time.sleep(SERVICE_PERIOD_S)
    start = time.perf_counter()
    h.gs.service(h.loop)
    took = time.perf_counter() - start
    answered = 0
    end = time.monotonic() + 10.0
    while answered < n and time.monotonic() < end:
        answered += len(by_type(h.pump(0.02), "PARAM_VALUE"))
    print(f"\none service call over a burst of {n} PARAM_SETs: {took * 1e3:.2f} ms; all answered: {answered == n}")
    assert took < SERVICE_BUDGET_S + 0.004  # the budget, and the one message under way when it ran out
    assert answered == n


def test_a_param_set_of_the_wrong_type_is_refused_naming_both_types(h):
    """An INT32 parameter set as REAL32: refused, the STATUSTEXT naming the types as MAVLink does
    (it read 'of type 9, the parameter is 6')."""
    h.hello()
    h.param_set("EKF2_GPS_CTRL", 7.0, mavlink.MAV_PARAM_TYPE_REAL32)
    text = h.wait("STATUSTEXT").text + h.wait("STATUSTEXT").text  # 50-character chunks
    assert "PARAM_SET of type REAL32, the parameter is INT32" in text, text
