"""Numerical guards and arming checks (flightctl.guards, flightctl.modes, the flight loop's use of
them).  The loop flies an in-process lockstep vehicle (sim_bridge's Simulation behind a fake link
that answers each command with the next sample's messages), so every sample and every command is
seen here; one test arms over MAVLink against the real programs.
"""
from __future__ import annotations

import copy
import math
import time

import pytest

from flightctl.control.quad import QuadController
from flightctl.control.types import Measurement
from flightctl.guards import SampleGuard, hover_commands, safe_commands
from flightctl.link import LinkClosedError, mavlink
from flightctl.loop import FlightLoop, LoopOptions
from flightctl.messages import StateSample
from flightctl.missions import Truncated
from flightctl.modes import FORCED_IN_AIR, Facts, Mode, ModeMachine, arming_refusal, level_and_still, parameter_problems, px4_mode
from flightctl.param_decls import default_params
from flightctl.rotations import euler_to_quat
from flightctl.trajectory import Hover, PaperTrajectory
from flightctl.vehicle_io import MavlinkVehicle
from sim_bridge.param_decls import default_sim_params
from sim_bridge.sim_messages import sample_messages
from sim_bridge.simulation import Simulation, trim_on_reference

pytestmark = pytest.mark.unit

RATE_HZ = 250.0
PERIOD_US = 4000


class FakeVehicle:
    """A lockstep vehicle in process: ``poll`` hands the loop the current sample's messages once;
    a HIL_ACTUATOR_CONTROLS for it steps the simulation to the next one.  ``corrupt(k, msgs)``
    may change sample k's messages (the truth is unchanged).  After ``n_samples`` samples the
    vehicle closes the link (the flight then ends "link_closed", wherever the mode machine is)."""

    def __init__(self, initial_state, corrupt=None, n_samples=200):
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
        self.sim = Simulation(default_sim_params().as_dict(), initial_state)
        self.corrupt, self.n_samples = corrupt, n_samples
        self.k, self.commands, self.dropped = 0, [], {}
        self.closed = False
        self._out = self._sample()

    def _sample(self):
        msgs = sample_messages(self.mav, self.k * PERIOD_US, self.sim, with_gps=False)
        return self.corrupt(self.k, msgs) if self.corrupt else msgs

    def poll(self, timeout=0.0, spin=0.0, max_reads=None):  # a sample per poll (one datagram)
        if self.closed and not self._out:
            raise LinkClosedError(f"the fake vehicle's {self.n_samples} samples are flown")
        out, self._out = self._out, []
        return [(m, time.monotonic_ns()) for m in out]

    def send(self, msg):
        return True

    def describe(self):
        return "the fake vehicle"

    def send_batch(self, msgs):
        for m in msgs:
            if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                self.commands.append((m.time_usec, list(m.controls[:4]), m.mode))
                if m.time_usec == self.k * PERIOD_US and not self.closed:
                    if self.k + 1 == self.n_samples:
                        self.closed = True
                        continue
                    controls = list(m.controls[:4]) if m.mode & 128 else [0.0] * 4
                    for _ in range(4):
                        self.sim.step(controls)
                    self.k += 1
                    self._out = self._sample()
        return True


class FakeGcs:
    """What the loop asks of a ground station: service, parameter changes and STATUSTEXT."""

    def __init__(self):
        self.texts: list[tuple[int, str]] = []
        self.param_changes = []

    def service(self, loop):
        pass

    def statustext(self, severity, text):
        self.texts.append((severity, text))

    def heartbeat_age(self, now):
        return None

    def watch(self, now, timeout_s):
        return None

    def farewell(self, loop):
        pass

    def counters(self):
        return {}


def paper_params(**overrides):
    """The paper's parameters, flying the fake vehicle's ODOMETRY (EST_SOURCE 1)."""
    p = default_params()
    p.load("params/paper.params")
    p.update({"EST_SOURCE": 1, **overrides})
    return p.as_dict()


def fly(corrupt=None, steps=100, params=None, mission=None, initial=None, hook=None, samples=None):
    """``steps`` control steps of ``mission`` (the paper's by default, cut to them: it then lands);
    the vehicle has ``samples`` samples (default: as many) and then closes the link."""
    mission = Truncated(mission or PaperTrajectory(), steps / RATE_HZ)
    vehicle = FakeVehicle(initial or trim_on_reference(PaperTrajectory().sample(0.0)), corrupt, samples or steps)
    gcs = FakeGcs()
    loop = FlightLoop(MavlinkVehicle(vehicle, lockstep=True), params or paper_params(), mission,
                      LoopOptions(lockstep=True, rate_hz=RATE_HZ, quiet=True), gcs=gcs)
    if hook is not None:
        hook_every_step(loop, hook)
    summary = loop.run()
    return loop, vehicle, gcs, summary


def hook_every_step(loop, hook):
    """Call ``hook(loop, sample)`` before the loop acts on each state sample."""
    original = loop._act

    def act(sample, received_ns):
        hook(loop, sample)
        original(sample, received_ns)
    loop._act = act


def odometry_of(msgs):
    return next(m for m in msgs if m.get_type() == "ODOMETRY")


# --- input guards ---------------------------------------------------------------------------------

BAD_SAMPLES = {  # sample index -> (field changes on its ODOMETRY, the reason counted)
    10: ({"x": math.nan}, "non_finite"),
    20: ({"vz": math.inf}, "non_finite"),
    30: ({"q": (0.9, 0.0, 0.0, 0.0)}, "quaternion"),
    40: ({"rollspeed": 50.0}, "rate_range"),
    50: ({"z": -3.0e6}, "position_range"),
    60: ({"vx": 1.0e4}, "velocity_range"),
    70: ({"x": 25.0}, "position_jump"),
    80: ({"frame_id": mavlink.MAV_FRAME_BODY_FRD}, "unsupported_frame"),
}


GOOD = dict(position=(1.0, 2.0, 3.0), velocity=(0.5, -0.5, 0.1), quaternion=(1.0, 0.0, 0.0, 0.0), rates=(0.1, 0.0, -0.1))


@pytest.mark.parametrize("changes, reason", [
    ({}, ""),
    ({"position": (math.nan, 2.0, 3.0), "rates": (99.0, 0.0, 0.0)}, "non_finite"),  # the validity rule first
    ({"rates": (0.1, 0.0)}, "non_finite"),                       # three numbers, not two
    ({"quaternion": (0.9, 0.0, 0.0, 0.0), "velocity": (1e4, 0.0, 0.0)}, "quaternion"),
    ({"rates": (0.0, -99.0, 0.0), "position": (3e6, 0.0, 0.0)}, "rate_range"),
    ({"position": (8.0e4, 8.0e4, 0.0)}, "position_range"),       # 113 km from the origin
    ({"velocity": (0.0, 80.0, 80.0)}, "velocity_range"),         # 113 m/s
    ({"quaternion": (1.0 + 5e-4, 0.0, 0.0, 0.0)}, ""),           # within FS_Q_TOL: accepted, normalised
])
def test_sample_guard_names_the_first_failed_check(changes, reason):
    """The guard's fast path accepts exactly what its ordered checks accept, and a rejected sample
    is named by the first check it fails (the validity rule, then the gyro, position and velocity
    ranges); distance and speed are limited, the rates per axis."""
    guard = SampleGuard(default_params().as_dict())
    sample = StateSample(1000, Measurement(**{**GOOD, **changes}), "odometry")
    assert guard.check(sample) == reason
    assert sum(guard.rejected.values()) == (1 if reason else 0)
    if not reason:
        assert math.fsum(c * c for c in sample.measurement.quaternion) == pytest.approx(1.0, abs=1e-15)


def test_absurd_samples_are_rejected_before_the_estimator_and_counted():
    """Sample k carries, after its good ODOMETRY, a newer copy with one absurd field: the copy is
    dropped before the estimator and counted by reason; the good one is acted on."""
    seen = []

    def corrupt(k, msgs):
        if k in BAD_SAMPLES:
            bad = copy.copy(odometry_of(msgs))
            bad.time_usec += 1
            for name, value in BAD_SAMPLES[k][0].items():
                setattr(bad, name, value)
            msgs = msgs + [bad]
        return msgs

    loop, vehicle, _, summary = fly(corrupt=corrupt, steps=100, hook=lambda loop, s: seen.append(s))
    expected = {reason: 0 for reason in summary["rejected_samples"]}
    for _, reason in BAD_SAMPLES.values():
        expected[reason] += 1
    assert summary["rejected_samples"] == expected
    assert summary["steps"] == 100 and len(seen) == 100
    assert all(s.time_usec % PERIOD_US == 0 for s in seen)
    for s in seen:  # the estimator saw only sane samples
        m = s.measurement
        assert all(math.isfinite(v) for v in (*m.position, *m.velocity, *m.quaternion, *m.rates))
        assert abs(math.fsum(c * c for c in m.quaternion) - 1.0) < 1e-6 and max(map(abs, m.rates)) < 34.9
    assert summary["rmse_position"] < 0.05
    assert all(0.0 <= u <= 1.0 for _, controls, _ in vehicle.commands for u in controls)


def sample(position=(0.0, 0.0, 1.0), velocity=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), t_us=0):
    return StateSample(t_us, Measurement(tuple(position), tuple(velocity), tuple(q), tuple(rates)), "odometry")


def test_sample_guard_reasons_normalisation_jump_allowance_and_reset():
    params = default_params().as_dict()
    guard = SampleGuard(params)
    assert guard.check(sample(q=(1.004, 0.0, 0.0, 0.0))) == ""          # within FS_Q_TOL: normalised
    s = sample(q=(0.0, 0.0, 1.004, 0.0), t_us=1000)
    assert guard.check(s) == "" and s.measurement.quaternion == pytest.approx((0.0, 0.0, 1.0, 0.0))
    assert guard.check(sample(q=(1.05, 0.0, 0.0, 0.0), t_us=2000)) == "quaternion"
    assert guard.check(sample(rates=(0.0, -35.0, 0.0), t_us=2000)) == "rate_range"
    assert guard.check(sample(position=(0.0, 0.0, 2.5), t_us=2000)) == "position_jump"  # 1.5 m in 1 ms
    moving = SampleGuard(params)
    assert moving.check(sample(velocity=(10.0, 0.0, 0.0))) == ""
    assert moving.check(sample(position=(5.5, 0.0, 1.0), t_us=500_000)) == ""  # 10 m/s for 0.5 s, +0.5 m
    assert moving.check(sample(position=(7.0, 0.0, 1.0), t_us=510_000)) == "position_jump"
    moving.reset()  # after a state loss the next sample starts afresh
    assert moving.check(sample(position=(7.0, 0.0, 1.0), t_us=520_000)) == ""
    assert guard.rejected["quaternion"] == 1 and guard.rejected["rate_range"] == 1
    assert guard.rejected["position_jump"] == 1 and moving.rejected["position_jump"] == 1


def test_the_guard_marks_what_it_accepts_and_a_controller_checks_every_other_measurement():
    """A sample the guard accepts is marked checked (the controller's own validity rule is the
    guard's first part, so the controller need not repeat it); a rejected or a hand-built
    measurement is not, and the controller refuses a bad one itself."""
    params = default_params().as_dict()
    guard = SampleGuard(params)
    good, bad = sample(q=(1.004, 0.0, 0.0, 0.0)), sample(q=(1.05, 0.0, 0.0, 0.0), t_us=1000)
    assert not good.measurement.checked
    assert guard.check(good) == "" and good.measurement.checked
    assert guard.check(bad) == "quaternion" and not bad.measurement.checked
    assert good.measurement == sample().measurement  # the mark is not part of the value
    ctrl = QuadController(params)
    reference = Hover((0.0, 0.0, 1.0)).sample(0.0)
    ctrl.step(good.measurement, reference, 0.004)
    nan = sample(position=(0.0, math.nan, 1.0)).measurement
    ctrl.step(nan, reference, 0.004)
    ctrl.step(bad.measurement, reference, 0.004)
    assert ctrl.status().rejected_measurements == 2


def test_commands_are_always_finite_and_in_range():
    assert safe_commands([math.nan, 1.5, -0.2, 0.5]) == ([0.0, 1.0, 0.0, 0.5], True)
    assert safe_commands([0.0, 1.0, 0.25, 0.75]) == ([0.0, 1.0, 0.25, 0.75], False)
    assert safe_commands([math.inf, -math.inf, 0.1, 0.2])[0] == [0.0, 0.0, 0.1, 0.2]
    u = hover_commands(default_params().as_dict())
    assert u == [pytest.approx(math.sqrt(0.58 * 9.81 / 4 / 4.0))] * 4


# --- the controller's state ---------------------------------------------------------------------

def test_non_finite_controller_state_resets_to_the_pid_baseline_with_an_alarm():
    poisoned = {}

    def hook(loop, s):
        k = (s.time_usec // PERIOD_US)
        if k == 60:
            loop.controller.inner.weights[3, 1] = math.nan
            loop.controller.inner.eta[0] = math.inf
            # the PID baseline: a fresh controller's first step on this sample (W = eta = 0)
            fresh = QuadController(loop.params)
            t = (s.time_usec - loop.t0_usec) * 1e-6
            poisoned["baseline"] = fresh.step(s.measurement, loop.trajectory.sample(t), 1.0 / RATE_HZ).rotor_commands
        if k == 61:
            poisoned["after"] = loop.last_output.rotor_commands
            poisoned["weights_finite"] = loop.controller.inner.state_is_finite()

    loop, vehicle, gcs, summary = fly(steps=150, hook=hook)
    assert summary["numeric_resets"] == 1
    assert poisoned["weights_finite"]
    assert poisoned["after"] == pytest.approx(poisoned["baseline"], abs=1e-12)
    alarms = [text for sev, text in gcs.texts if sev == mavlink.MAV_SEVERITY_CRITICAL and "controller" in text]
    assert alarms == ["controller state not finite: adaptive parts reset, PID fallback"]
    assert any(e["text"] == alarms[0] for e in summary["events"])
    assert all(math.isfinite(u) and 0.0 <= u <= 1.0 for _, controls, _ in vehicle.commands for u in controls)
    assert summary["rmse_position"] < 0.1 and summary["steps"] == 150


def test_adaptation_is_frozen_when_asked_landed_and_runs_otherwise():
    params = paper_params()
    hover = Hover((0.0, 0.0, 1.0), 10.0)
    m = Measurement((0.0, 0.0, 0.999), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    frozen, free = QuadController(params), QuadController(params)
    for i in range(20):
        assert not free.inner.status.saturated
        frozen.step(m, hover.sample(i / RATE_HZ), 1.0 / RATE_HZ, freeze=True)
        free.step(m, hover.sample(i / RATE_HZ), 1.0 / RATE_HZ)
    assert frozen.inner.weight_norm() == 0.0 and frozen.inner.eta == [0.0] * 4
    assert frozen.inner.error_integral == [0.0] * 4
    assert free.inner.weight_norm() > 0.0 and any(v != 0.0 for v in free.inner.eta)


def test_the_loop_freezes_adaptation_while_the_land_detector_says_maybe_landed():
    """A ground start: the controller runs from the first sample, but no step taken while the
    land detector says maybe landed (or while the motors idle) adapts anything (PX4 freezes its
    rate integrators on the same condition); from the take-off on it learns.  The land detector,
    not a height, decides."""
    from sim_bridge.physics.plant import trim_state
    steps = []  # (frozen this step, |W| before it)

    def hook(loop, s):
        if loop.controller is not None:
            steps.append((loop.land.state.maybe_landed or not loop.modes.flying, loop.controller.inner.weight_norm()))
    loop, vehicle, _, summary = fly(steps=1000, mission=Hover((0.0, 0.0, 1.0), 60.0),
                                    initial=trim_state((0.0, 0.0, 0.0), (0, 0, 0), (0, 0, 0)), hook=hook)
    frozen_after = [after for (frozen, before), (_, after) in zip(steps, steps[1:]) if frozen]
    assert len(frozen_after) >= 249 and max(frozen_after) == 0.0  # at least the 1 s spool-up (COM_SPOOLUP_TIME)
    assert steps[0][0] and not steps[-1][0] and max(w for _, w in steps) > 0.0  # once it takes off it learns
    assert [new for _, new, _ in loop.modes.history] == [Mode.GROUND, Mode.TAKEOFF]
    assert summary["end"] == "link_closed"


# --- arming checks ----------------------------------------------------------------------------------

def test_arming_refusals_and_the_disarm_in_flight_rule():
    params = default_params().as_dict()
    level = Measurement((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    tilted = Measurement((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), euler_to_quat(0.3, 0.0, 0.0), (0.0, 0.0, 0.0))
    spinning = Measurement((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.5))
    sliding = Measurement((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert level_and_still(level, params) == ""
    assert "not level" in level_and_still(tilted, params)
    assert "body rate" in level_and_still(spinning, params) and "speed" in level_and_still(sliding, params)
    ok = dict(has_state=True, state_age_s=0.01, landed=True)
    assert arming_refusal(Facts(**ok)) == ""
    assert arming_refusal(Facts()) == "no fresh vehicle state"
    assert arming_refusal(Facts(**{**ok, "state_age_s": 5.0})) == "no fresh vehicle state"
    assert "not landed" in arming_refusal(Facts(**{**ok, "landed": False}))
    assert "not level" in arming_refusal(Facts(**ok, not_level_or_still=level_and_still(tilted, params)))
    weak = {**params, "MOT_T_MAX": 1.5}
    assert any("thrust-to-weight" in p for p in parameter_problems(weak, 250.0))
    assert any("k1 dt" in p for p in parameter_problems({**params, "NDO_K1_Z": 400.0}, 250.0))
    assert any("out of range" in p for p in parameter_problems({**params, "VEH_MASS": -1.0}, 250.0))
    assert parameter_problems(params, 250.0) == []
    assert "parameters:" in arming_refusal(Facts(**ok, param_problems=parameter_problems(weak, 250.0)))

    changes = []
    machine = ModeMachine(lambda old, new, why: changes.append((old, new)))
    assert machine.request("arm", Facts(**ok, not_level_or_still="not level"))[0] is False
    assert machine.mode is Mode.DISARMED and changes == []
    assert machine.request("arm", Facts(**ok)) == (True, "armed") and machine.mode is Mode.GROUND
    assert machine.request("takeoff", Facts(**ok)) == (True, "taking off after the spool-up")
    spool = {"COM_SPOOLUP_TIME": 1.0, "COM_DISARM_PRFLT": 10.0, "COM_DISARM_LAND": 2.0}
    machine.on_step(False, False, False, False, 0.0, 0.99, spool)
    assert machine.mode is Mode.GROUND and machine.takeoff_pending  # the motors idle for the spool-up
    machine.on_step(False, False, False, False, 0.0, 1.0, spool)
    assert machine.mode is Mode.TAKEOFF
    flying = Facts(has_state=True, state_age_s=0.01, landed=False)
    accepted, why = machine.request("disarm", flying)
    assert not accepted and "21196" in why and machine.mode is Mode.TAKEOFF
    assert machine.request("force_disarm", flying)[0] and machine.mode is Mode.DISARMED
    assert machine.history[-1][2] == FORCED_IN_AIR  # said so: the motors were cut in the air


@pytest.mark.e2e
def test_arming_over_mavlink_refused_with_the_reason_then_accepted_and_disarm_in_flight(tmp_path):
    """A ground start without auto-arm: a PARAM_SET that would leave a set that cannot hover is
    refused (the old value echoed, a STATUSTEXT saying why: the preflight check at the parameter,
    not at arming); the vehicle arms (AUTO.READY), takes off after the spool-up; a plain disarm in
    flight is refused, a forced one (param2 21196) is not."""
    from test_failsafe import PAPER, SIM_PAPER, Gcs, free_port, process
    gcs_port = free_port()
    with process(["flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim", "--lockstep", "--no-auto-arm", "--quiet",
                  "--mission", "hover", "--duration", "300", "--gcs", str(gcs_port), "--params", str(PAPER),
                  "--sim-params", str(SIM_PAPER), "--", "--start", "ground"], tmp_path, "fc") as fc:
        gcs = Gcs(gcs_port)
        link = gcs.link

        backlog = []

        def wait(kind, predicate=lambda m: True, timeout=20.0):
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                link.send(link.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4))
                backlog.extend(m for m, _ in link.poll(0.02))
                while backlog:
                    m = backlog.pop(0)
                    if m.get_type() == "STATUSTEXT":
                        gcs.texts.append(m.text)
                    if m.get_type() == kind and predicate(m):
                        return m
            raise AssertionError(f"no {kind}; texts {gcs.texts}; {fc.stderr_text()}")

        def command(cmd, *p):
            p = list(p) + [0.0] * (7 - len(p))
            link.mav.command_long_send(1, 1, cmd, 0, *p)
            return wait("COMMAND_ACK", lambda m: m.command == cmd).result

        arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        wait("ATTITUDE")  # the vehicle was found (disarmed on the ground)
        link.mav.param_set_send(1, 1, b"MOT_T_MAX", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
        wait("PARAM_VALUE", lambda m: m.param_id == "MOT_T_MAX" and m.param_value == 4.0)  # kept
        wait("STATUSTEXT", lambda m: "VEH_MASS" in m.text)  # chunked: the end of the reason
        assert "MOT_T_MAX 1 refused: thrust-to-weight 0.70 < 1.2" in "".join(gcs.texts[-2:])
        # Lockstep runs several times faster than real time, and our HEARTBEAT is sent once a second
        # of wall clock: with PX4's 10 s COM_DISARM_PRFLT the armed-on-the-ground phase could be
        # over before one was sent. Never disarm for that here (0), so the phase waits for us.
        link.mav.param_set_send(1, 1, b"COM_DISARM_PRFLT", 0.0, mavlink.MAV_PARAM_TYPE_REAL32)
        wait("PARAM_VALUE", lambda m: m.param_id == "COM_DISARM_PRFLT" and m.param_value == 0.0)
        assert command(arm, 1) == mavlink.MAV_RESULT_ACCEPTED
        wait("HEARTBEAT", lambda m: m.base_mode & 128 and m.custom_mode == px4_mode(Mode.GROUND))
        assert command(mavlink.MAV_CMD_NAV_TAKEOFF) == mavlink.MAV_RESULT_ACCEPTED
        wait("LOCAL_POSITION_NED", lambda m: m.z < -0.2, timeout=60)  # climbing (NED z is down)
        assert command(arm, 0) == mavlink.MAV_RESULT_DENIED
        wait("STATUSTEXT", lambda m: "21196" in m.text)
        assert command(arm, 0, 21196) == mavlink.MAV_RESULT_ACCEPTED
        wait("HEARTBEAT", lambda m: not m.base_mode & 128)  # the last word: disarmed
        assert fc.wait(20) == 0, fc.stderr_text()  # a flight ended by a disarm on command
        assert "flight ended: disarmed (a forced disarm cut the motors in the air)" in fc.stderr_text()
        link.close()


# --- lost answers, hold and resume ----------------------------------------------------------------

def test_a_resent_lockstep_sample_is_answered_again_not_recomputed():
    """The fake loses the answer to sample 30 and, like sim_bridge, sends sample 30 again later:
    the loop sends the same datagram again (the vehicle goes on) and counts it; a copy that
    crosses the answer (too soon after it) is just stale."""
    vehicle_box = []

    class Lossy(FakeVehicle):
        def send_batch(self, msgs):
            if self.k == 30 and not hasattr(self, "lost"):
                self.lost = msgs
                vehicle_box.append(time.monotonic())
                return True  # lost on the way
            return super().send_batch(msgs)

        def poll(self, timeout=0.0, spin=0.0, max_reads=None):
            if self.k == 30 and hasattr(self, "lost") and not self._out and not hasattr(self, "resent"):
                self.resent = True
                time.sleep(0.03)  # well after the answer: a re-send
                self._out = self._sample()
            return super().poll(timeout)

    vehicle = Lossy(trim_on_reference(PaperTrajectory().sample(0.0)), n_samples=60)
    loop = FlightLoop(MavlinkVehicle(vehicle, lockstep=True), paper_params(), Truncated(PaperTrajectory(), 60 / RATE_HZ),
                      LoopOptions(lockstep=True, rate_hz=RATE_HZ, quiet=True), gcs=FakeGcs())
    summary = loop.run()
    assert summary["resent_answers"] == 1 and summary["steps"] == 60 and summary["end"] == "link_closed"
    answers_30 = [c for c in vehicle.commands if c[0] == 30 * PERIOD_US]
    assert len(answers_30) == 1 and answers_30[0][1] == list(vehicle.lost[-1].controls[:4])


def test_hold_stops_the_mission_where_it_is_and_resume_continues_it_from_there():
    refs = {}

    def hook(loop, s):
        k = s.time_usec // PERIOD_US
        if k == 100:
            assert loop.request("hold") == (True, "holding")
        if k == 200:
            assert loop.request("mission_start") == (True, "flying the mission")
        if loop.trajectory is not None:
            refs[k] = loop.trajectory.sample((s.time_usec - loop.t0_usec) * 1e-6)

    loop, vehicle, gcs, summary = fly(steps=300, hook=hook, samples=450)  # resumed: ends 100 steps later
    paper = PaperTrajectory()
    held = {refs[k].position for k in range(101, 200)}
    assert len(held) == 1  # one point, at rest
    assert refs[250].position == pytest.approx(paper.sample(150 / RATE_HZ).position)  # 100 steps held
    assert [new for _, new, _ in loop.modes.history] == [Mode.MISSION, Mode.HOLD, Mode.MISSION, Mode.LAND]
    assert summary["scored_steps"] == 300 and summary["steps"] == 450  # the hold and the landing are not scored
    assert any("mission -> hold" in text for _, text in gcs.texts)
    assert summary["rmse_position"] < 0.1


def test_reboot_required_changes_while_disarmed_rebuild_the_controller_and_the_flight_goes_on():
    """A ground station sets the network sizes and seeds (and the frame) while the vehicle waits
    disarmed on the ground: no exception leaves the loop (the audit's crash), the controller is
    rebuilt with them (an event says so), then it arms and flies with the new network."""
    from sim_bridge.physics.plant import trim_state
    changes = {"NN_HIDDEN": 30, "NN_SEED": 7, "TRN_HIDDEN": 12, "TRN_SEED": 9}
    seen = {}

    def hook(loop, s):
        k = s.time_usec // PERIOD_US
        if k == 10:
            assert loop.modes.mode is Mode.DISARMED
            seen["before"] = loop.controller
            loop.apply_param_changes({**loop.params, **changes})
            seen["after"] = loop.controller
        if k == 20:
            assert loop.request("arm") == (True, "armed")
            assert loop.request("takeoff") == (True, "taking off after the spool-up")
    vehicle = FakeVehicle(trim_state((0.0, 0.0, 0.0), (0, 0, 0), (0, 0, 0)), n_samples=800)
    gcs = FakeGcs()
    loop = FlightLoop(MavlinkVehicle(vehicle, lockstep=True), paper_params(), Hover((0.0, 0.0, 1.0), 60.0),
                      LoopOptions(lockstep=True, rate_hz=RATE_HZ, quiet=True, auto_arm=False), gcs=gcs)
    hook_every_step(loop, hook)
    summary = loop.run()
    assert seen["after"] is not seen["before"] and seen["after"] is loop.controller
    assert loop.controller.inner.weights.shape[0] == 30 and loop.controller.params["NN_SEED"] == 7
    assert any(text.startswith("controller rebuilt with the new parameters") for _, text in gcs.texts)
    assert [new for _, new, _ in loop.modes.history][:2] == [Mode.GROUND, Mode.TAKEOFF]
    assert summary["end"] == "link_closed" and summary["numeric_resets"] == 0


def test_the_land_detector_restarts_its_timers_after_flying_thrust():
    """A landing interrupted by flying thrust (the detector's in-flight fast path) starts its
    hysteresis over: landed comes a full LNDMC_TRIG_TIME after the thrust drops again, not the
    remainder of the first attempt."""
    from flightctl.land_detector import LandDetector
    params = default_params().as_dict()
    land = LandDetector(params, landed=False)
    hover_n = params["VEH_MASS"] * 9.80665
    still = Measurement((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    dt, t = 0.004, 0.0

    def run(seconds, thrust_n):
        nonlocal t
        states = []
        for _ in range(int(round(seconds / dt))):
            states.append(land.update(t, True, still, thrust_n, -1.0))
            t += dt
        return states

    idle = 0.05 * hover_n  # below LND_MIN_THR: contact, maybe, then landed
    first = run(0.8, idle)  # contact and maybe landed, not yet landed (1.0 s)
    assert first[-1].maybe_landed and not first[-1].landed
    assert run(0.004, hover_n)[-1] == (type(first[-1]))(False, False, False)
    again = run(1.2, idle)
    landed_at = next(i for i, s in enumerate(again) if s.landed) * dt
    assert landed_at == pytest.approx(params["LNDMC_TRIG_TIME"], abs=3 * dt)  # three stages, each a step late


def test_the_land_detector_trusts_a_still_height_over_a_biased_vertical_velocity():
    """PX4's z_deriv test: on the ground after an impact the velocity estimate can read 0.4 m/s
    while the height, held by its sensors, stays put; the vehicle is still landed a trigger time
    later (the height's rate falls below LNDMC_Z_VEL_MAX within 0.05 s of its restart from v_z).
    A height that really moves (a descent at 0.4 m/s, or 0.3 m/s beside a biased 0.4) is
    movement, and never ground contact."""
    from flightctl.land_detector import LandDetector
    params = default_params().as_dict()
    idle = 0.05 * params["VEH_MASS"] * 9.80665  # below LND_MIN_THR
    dt = 0.004

    def fly(height_rate, velocity, seconds=2.0):
        land, states = LandDetector(params, landed=False), []
        for k in range(int(round(seconds / dt))):
            t = k * dt
            m = Measurement((0.0, 0.0, 1.0 + height_rate * t), (0.0, 0.0, velocity), (1.0, 0.0, 0.0, 0.0),
                            (0.0, 0.0, 0.0))
            states.append(land.update(t, True, m, idle, -1.0))
        return land, states

    land, states = fly(0.0, 0.4)
    landed_at = next(k for k, s in enumerate(states) if s.landed) * dt
    assert landed_at == pytest.approx(params["LNDMC_TRIG_TIME"] + 0.048, abs=4 * dt)
    assert abs(land.height_rate) < 1e-6
    for height_rate, velocity in ((-0.4, -0.4), (-0.3, 0.4)):
        land, states = fly(height_rate, velocity)
        assert not any(s.ground_contact for s in states)
        assert land.height_rate == pytest.approx(height_rate, rel=1e-6)
    land.height_rate = math.nan  # a non-finite rate restarts from the velocity at the next step
    assert land._update_height_rate(2.0, 0.2, -0.3) == -0.3


def _refuse_rates(first: int, count: int):
    """A corrupt() for fly(): samples first .. first + count - 1 carry a body rate beyond the gyro
    range instead of their own (every state of the burst refused, as a tumbling or broken IMU)."""
    def corrupt(k, msgs):
        if first <= k < first + count:
            bad = copy.copy(odometry_of(msgs))
            bad.rollspeed = 50.0
            msgs = [bad if m.get_type() == "ODOMETRY" else m for m in msgs]
        return msgs
    return corrupt


def test_a_refused_sample_is_answered_with_the_last_command_so_lockstep_never_stalls():
    """Lockstep waits for the answer to every sample: a refused one gets the last command again
    (README, "Where we depart"), so the simulation steps on and the flight goes on as before."""
    loop, vehicle, _, summary = fly(corrupt=_refuse_rates(100, 50), steps=300)
    answers = {t: (controls, mode) for t, controls, mode in vehicle.commands}
    assert all(k * PERIOD_US in answers for k in range(300 - 1))  # every sample answered, the refused ones too
    before = answers[99 * PERIOD_US][0]
    assert all(answers[k * PERIOD_US][0] == before for k in range(100, 150))  # the last command, repeated
    assert summary["refused_answered"] == 50 and summary["rejected_samples"]["rate_range"] == 50
    assert Mode.FAILSAFE not in [new for _, new, _ in loop.modes.history]  # 0.2 s: no state loss
    assert summary["steps"] == 250


def test_refused_samples_for_fs_state_t_of_sample_time_start_the_failsafe_and_never_cut_the_motors():
    """1.5 s of refused samples in lockstep (far less on the wall clock): the state watchdog
    counts them on the samples' own clock, so the failsafe starts after FS_STATE_T (1 s) of them,
    each answered with equal rotor commands at hover thrust (the failsafe's), never zero while
    armed; when the state comes back the vehicle lands."""
    p = paper_params()
    loop, vehicle, _, summary = fly(corrupt=_refuse_rates(100, 375), steps=700)
    answers = {t: controls for t, controls, mode in vehicle.commands if mode & 128}
    history = [(old, new) for old, new, _ in loop.modes.history]
    assert (Mode.MISSION, Mode.FAILSAFE) in history and (Mode.FAILSAFE, Mode.LAND) in history
    lost_at = next(k for k in range(100, 475) if len(set(answers[k * PERIOD_US])) == 1)
    assert lost_at - 100 == pytest.approx(p["FS_STATE_T"] * RATE_HZ, abs=2)  # after FS_STATE_T of sample time
    hover = hover_commands(p)
    assert all(answers[k * PERIOD_US] == pytest.approx(hover, rel=1e-6) for k in range(lost_at, 475))
    assert all(max(controls) > 0.0 for controls in answers.values())  # armed: never all rotors at zero
    assert summary["end"] == "link_closed" and summary["refused_answered"] == 375


def test_a_ground_station_may_pause_a_commanded_landing_but_not_a_failsafes():
    """As in PX4, a landing a ground station (or the mission's end) asked for may be paused with
    hold and resumed; the landing after a state loss may not, nor the failsafe's descent, and the
    refusals say why (they read 'not in failsafe' and 'not flying' before 2026-12-24)."""
    machine = ModeMachine(lambda old, new, why: None)
    flying = Facts(has_state=True, state_age_s=0.01, landed=False)
    machine.start(True, flying, True)  # airborne start: mission
    assert machine.mode is Mode.MISSION
    assert machine.request("land", flying)[0] and machine.mode is Mode.LAND
    assert machine.request("hold", flying) == (True, "holding") and machine.mode is Mode.HOLD
    assert machine.request("mission_start", flying)[0] and machine.mode is Mode.LAND  # the landing resumes
    machine.on_state_lost(flying, 0)
    assert machine.mode is Mode.FAILSAFE
    accepted, why = machine.request("land", flying)
    assert not accepted and "failsafe's descent is landing already" in why
    accepted, why = machine.request("takeoff", flying)
    assert not accepted and why == "no mission from failsafe"
    assert machine.on_state_back(flying) is False and machine.mode is Mode.LAND  # a landing after the loss
    accepted, why = machine.request("hold", flying)
    assert not accepted and "the state was lost" in why
    machine.on_state_lost(flying, 0)  # lost again in that landing: the descent goes on to the ground
    assert machine.on_state_back(flying) is True and machine.mode is Mode.FAILSAFE
