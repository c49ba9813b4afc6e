"""The raw sensors as PX4 checks them (src/modules/sensors/data_validator, SimulatorMavlink), with
no PX4 present: nothing stale at rest, fields_updated exactly the fresh groups at their rates,
HIL_GPS in UTC with its delay visible in the stream; and the iris profile's hover command against
Gazebo's motor model."""
from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightctl.constants import GRAVITY_MPS2
from flightctl.frames import global_int_to_ned
from flightctl.geometry import motor_curve_from_params
from flightctl.param_decls import default_params
from sim_bridge.param_decls import IRIS_PROFILE, default_sim_params, sensor_preset_params
from sim_bridge.raw_sensors import FIELDS_ACCEL, FIELDS_BARO, FIELDS_GYRO, FIELDS_MAG
from sim_bridge.sim_messages import SampleComposer
from sim_bridge.simulation import Simulation, initial_state
from types import SimpleNamespace
from pathlib import Path

pytestmark = pytest.mark.physics

ROOT = Path(__file__).resolve().parent.parent
PERIOD_US = 4000
AT_HOME = SimpleNamespace(position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), yaw=0.0)
UTC0 = 1_700_000_000_000_000


def iris_sim(preset="raw", seed=0, start="ground"):
    p = default_sim_params()
    p.update(IRIS_PROFILE)
    p.update(sensor_preset_params(preset))
    p.set("SIM_SEED", seed)
    return Simulation(p.as_dict(), initial_state(start, AT_HOME))


def stream(sim, n, commands=(0.0,) * 4, armed=False):
    """n samples at 250 Hz as sim_bridge sends them: decoded messages per sample."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    dec = mavlink.MAVLink(None)
    comp = SampleComposer(mav, sim, PERIOD_US, utc_start_us=UTC0)
    out = []
    for k in range(1, n + 1):
        for _ in range(4):
            sim.step(list(commands), armed)
        out.append([dec.decode(bytearray(m.pack(mav))) for m in comp.messages(k * PERIOD_US)])
    return out


def hil_sensor(sample):
    """The sample's one HIL_SENSOR; the sensors come before the truth (HIL_STATE_QUATERNION last)."""
    types = [m.get_type() for m in sample]
    assert types.count("HIL_SENSOR") == 1 and types[-1] == "HIL_STATE_QUATERNION", types
    assert types.index("HIL_SENSOR") < types.index("HIL_STATE_QUATERNION")
    return sample[types.index("HIL_SENSOR")]


class Validator:
    """PX4's DataValidator equality check: one counter over the axes, |delta| < 1e-6 counts."""

    def __init__(self):
        self.prev, self.count, self.worst = None, 0, 0

    def put(self, values):
        if self.prev is not None:
            for a, b in zip(self.prev, values):
                self.count = self.count + 1 if abs(a - b) < 1e-6 else 0
        self.worst = max(self.worst, self.count)
        self.prev = values


@pytest.mark.parametrize("preset", ["raw", "raw-light", "raw-gz"])
def test_no_two_hil_sensor_alike_and_nothing_goes_stale_at_rest(preset):
    samples = stream(iris_sim(preset), 751)
    sensors = [hil_sensor(m) for m in samples]
    tuples = {(s.xacc, s.yacc, s.zacc, s.xgyro, s.ygyro, s.zgyro, s.xmag, s.ymag, s.zmag, s.abs_pressure)
              for s in sensors}
    assert len(tuples) == len(sensors)  # no two alike
    checks = {"accel": (FIELDS_ACCEL, ("xacc", "yacc", "zacc"), 100), "gyro": (FIELDS_GYRO, ("xgyro", "ygyro", "zgyro"), 100),
              "mag": (FIELDS_MAG, ("xmag", "ymag", "zmag"), 100), "baro": (FIELDS_BARO, ("abs_pressure", "temperature", "pressure_alt"), 100)}
    for name, (bits, fields, threshold) in checks.items():
        v = Validator()
        for s in sensors:
            if s.fields_updated & bits == bits:  # PX4 takes (and validates) a group only when fresh
                v.put([getattr(s, f) for f in fields])
        assert v.worst < threshold, (name, v.worst)
    # and no field itself repeats over 100 samples in a row (fresh values of the moving fields)
    for field in ("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro"):
        run = best = 0
        for a, b in zip(sensors, sensors[1:]):
            run = run + 1 if getattr(a, field) == getattr(b, field) else 0
            best = max(best, run)
        assert best < 100, field
    at_rest = sum(s.zacc for s in sensors) / len(sensors)
    assert at_rest == pytest.approx(-GRAVITY_MPS2, abs=0.7)  # FRD: up is -z; plus a turn-on bias


def test_raw_gz_is_todays_gazebo_white_noise_of_the_stated_size_and_no_bias():
    """raw-gz: gz's x500 sensors (sim_bridge/raw_sensors.py cites them), per-sample standard
    deviations 0.05 deg/s (gyro), 0.65 mg (accelerometer), 3 Pa (barometer) and no bias at all: at
    rest every mean is the truth to within its standard error."""
    n = 2000
    sensors = [hil_sensor(m) for m in stream(iris_sim("raw-gz", seed=3), n)]
    gyro_sd, accel_sd = math.radians(0.05), 0.65e-3 * 9.80665
    for field, truth, sd in (("xgyro", 0.0, gyro_sd), ("ygyro", 0.0, gyro_sd), ("zgyro", 0.0, gyro_sd),
                             ("xacc", 0.0, accel_sd), ("yacc", 0.0, accel_sd), ("zacc", -GRAVITY_MPS2, accel_sd)):
        values = [getattr(s, field) for s in sensors]
        mean = sum(values) / n
        std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
        assert std == pytest.approx(sd, rel=0.06), field  # 2000 draws: 1.6 % standard error
        assert abs(mean - truth) < 4.0 * sd / math.sqrt(n), field
    pressures = [s.abs_pressure * 100.0 for s in sensors if s.fields_updated & FIELDS_BARO == FIELDS_BARO]
    mean = sum(pressures) / len(pressures)
    std = math.sqrt(sum((v - mean) ** 2 for v in pressures) / (len(pressures) - 1))
    assert len(pressures) == n // 5 and std == pytest.approx(3.0, rel=0.15)


def test_fields_updated_names_exactly_the_groups_updated_at_their_rates():
    sensors = [hil_sensor(m) for m in stream(iris_sim("raw"), 250)]  # one second
    counts = {name: sum(1 for s in sensors if s.fields_updated & bits == bits)
              for name, bits in (("imu", FIELDS_ACCEL | FIELDS_GYRO), ("mag", FIELDS_MAG), ("baro", FIELDS_BARO))}
    assert counts == {"imu": 250, "mag": 100, "baro": 50}
    prev = None
    for s in sensors:
        assert s.fields_updated & ~(FIELDS_ACCEL | FIELDS_GYRO | FIELDS_MAG | FIELDS_BARO) == 0
        assert s.fields_updated & 0x400 == 0  # no differential pressure on a multicopter
        for bits, fields in ((FIELDS_MAG, ("xmag", "ymag", "zmag")), (FIELDS_BARO, ("abs_pressure", "temperature"))):
            if prev is not None:
                same = all(getattr(s, f) == getattr(prev, f) for f in fields)
                fresh = s.fields_updated & bits == bits
                assert fresh != same  # a fresh group has new values, a stale one repeats the last
        prev = s


def test_hil_gps_is_utc_with_the_configured_delay_measured_in_the_stream():
    sim = iris_sim("raw", start="ground")
    samples = stream(sim, 1000, commands=(0.75,) * 4, armed=True)  # it climbs: the position moves
    truth, fixes = {}, []
    for k, msgs in enumerate(samples, start=1):
        t = k * PERIOD_US
        for m in msgs:
            if m.get_type() == "HIL_STATE_QUATERNION":
                truth[t] = global_int_to_ned(m.lat, m.lon, m.alt)
            elif m.get_type() == "HIL_GPS":
                fixes.append((t, m))
    assert len(fixes) == pytest.approx(1000 * PERIOD_US * 1e-6 * 5, abs=2)  # 5 Hz
    delays = set()
    for sent_at, m in fixes:
        measured_at = m.time_usec - UTC0  # UTC of the fix = the run's UTC start + its simulated time
        delays.add(sent_at - measured_at)
        pos = global_int_to_ned(m.lat, m.lon, m.alt)
        if measured_at in truth and sent_at in truth:
            then, now = truth[measured_at], truth[sent_at]
            assert math.dist(pos, then) < 0.05  # the fix is the position of 120 ms ago (mm errors)
            if math.dist(then, now) > 0.5:
                assert math.dist(pos, now) > 0.4
        assert m.eph == 1 and m.epv == 1 and m.fix_type == 3  # honest: 1-sigma in cm
    assert delays == {120_000}


def test_the_iris_hover_command_matches_gazebos_motor_model():
    """flightctl's MOT_CURVE 1 (params/iris.params) and sim_bridge's iris plant: u = (sqrt(T / k) -
    100) / 1000 at hover, Gazebo's omega = 1000 u + 100 rad/s, T = 5.84e-6 omega^2; the plant flown
    with it holds its height."""
    ctrl = default_params()
    ctrl.load(ROOT / "params" / "iris.params")
    curve = motor_curve_from_params(ctrl.as_dict())
    hover_thrust = 1.5 * GRAVITY_MPS2 / 4
    u = curve.command(hover_thrust)
    omega = 1000.0 * u + 100.0
    assert 5.84e-6 * omega ** 2 == pytest.approx(hover_thrust, rel=1e-12)
    assert u == pytest.approx(0.69366, abs=1e-4)
    assert curve.thrust_max == pytest.approx(5.84e-6 * 1100.0 ** 2)
    assert curve.command(0.0) == 0.0 and curve.command(100.0) == 1.0
    p = default_sim_params()
    p.update(IRIS_PROFILE)
    p.set("SIM_AERO_EN", 0)
    hovering = SimpleNamespace(position=(0.0, 0.0, 5.0), velocity=(0.0, 0.0, 0.0), acceleration=(0.0, 0.0, 0.0),
                               jerk=(0.0, 0.0, 0.0), snap=(0.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0)
    sim = Simulation(p.as_dict(), initial_state("air", hovering))
    for _ in range(2000):
        sim.step([u] * 4, True)
    assert sim.plant.position[2] == pytest.approx(5.0, abs=1e-6)
    assert sim.plant.thrusts() == pytest.approx((hover_thrust,) * 4, rel=1e-9)


def test_the_iris_motor_lags_12_5_ms_up_and_25_ms_down():
    sim = iris_sim("raw", start="ground")
    plant = sim.plant
    assert plant.rotor_speed == [0.0] * 4
    sim.step([1.0] * 4, True)
    up = plant.rotor_speed[0]
    assert up == pytest.approx(1100.0 * (1.0 - math.exp(-0.001 / 0.0125)), rel=1e-9)
    for _ in range(500):
        sim.step([1.0] * 4, True)
    top = plant.rotor_speed[0]
    sim.step([0.0] * 4, True)
    assert plant.rotor_speed[0] == pytest.approx(top + (100.0 - top) * (1.0 - math.exp(-0.001 / 0.025)), rel=1e-9)
    sim.step([0.5] * 4, False)  # disarmed: the rotors run down to 0, not to the armed idle
    assert plant.rotor_speed[0] < top


def test_params_sim_iris_is_the_iris_profile():
    p = default_sim_params()
    p.load(ROOT / "params" / "sim_iris.params")
    q = default_sim_params()
    q.update(IRIS_PROFILE)
    assert p.as_dict() == q.as_dict()
