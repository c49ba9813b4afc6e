"""One flight step for every way of flying: the in-process harness flies exactly what
``flightctl --with-sim --lockstep`` flies (flightctl.loop.FlightLoop over
sim_bridge.harness.transport.InProcessVehicle), number for number."""
from __future__ import annotations

import copy
import csv
import json
import random
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightctl import messages
from flightctl.frames import rates_flu_to_frd
from flightctl.param_decls import default_params
from flightctl.trajectory import PaperTrajectory
from sim_bridge.harness.runner import run_flight
from sim_bridge.harness.transport import InProcessVehicle
from sim_bridge.param_decls import default_sim_params, sensor_preset_params
from sim_bridge.sim_messages import measured_ned, odometry_msg
from sim_bridge.simulation import Simulation, trim_on_reference

from ports import free_port

pytestmark = pytest.mark.closed_loop

ROOT = Path(__file__).resolve().parent.parent
RATE_HZ = 250.0


def test_an_in_process_sample_is_bit_for_bit_what_flightctl_reads_from_odometry():
    """The transport's float32 rounding in NWU/FLU equals the ODOMETRY sim_bridge packs (NED, body
    FRD velocity) as flightctl's message code reads it back, on noisy states of many kinds."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
    decoder = mavlink.MAVLink(None)
    rng = random.Random(5)
    sim_params = default_sim_params()
    sim_params.update(sensor_preset_params("typical"))
    values = sim_params.as_dict()
    for seed in range(60):
        values["SIM_SEED"] = seed
        sim = Simulation(values, trim_on_reference(PaperTrajectory().sample(rng.uniform(0.0, 50.0))))
        for _ in range(rng.randrange(1, 30)):
            sim.step([rng.uniform(0.4, 0.8) for _ in range(4)])
        twin = copy.deepcopy(sim)  # the same measurement noise is drawn once on each side
        ours = InProcessVehicle(sim, 1)._sample  # after its one freewheeling step (docs/mavlink.md)
        twin.freewheel_step()
        position, velocity, q, rates = measured_ned(twin)
        wire = decoder.decode(bytearray(odometry_msg(mav, 0, position, velocity, q, rates_flu_to_frd(rates)).pack(mav)))
        theirs = messages.sample_from_odometry(wire)
        a, b = ours.measurement, theirs.measurement
        assert (a.position, a.velocity, a.quaternion, a.rates) == (b.position, b.velocity, b.quaternion, b.rates)


def _params(kind: str):
    ctrl, sim = default_params(), default_sim_params()
    if kind == "paper":
        ctrl.load(ROOT / "params" / "paper.params")
        sim.load(ROOT / "params" / "sim_paper.params")
    return ctrl.as_dict(), sim.as_dict()


@pytest.mark.e2e
@pytest.mark.parametrize("kind", ["paper", "default"])
def test_in_process_and_mavlink_lockstep_flights_are_the_same_flight(tmp_path, kind):
    """The paper's scenario with the paper's parameters, and the declared defaults (the README's
    first command), at 250 Hz: the same mode history, step count and flightctl RMSE, to the last
    bit; sim_bridge's truth RMSE (against the float32 POSITION_TARGET) equals the harness's truth
    RMSE (against the reference itself) to 1e-6."""
    ctrl, sim = _params(kind)
    inproc = run_flight(ctrl, sim, PaperTrajectory(), control_rate_hz=RATE_HZ)
    files = (["--params", "params/paper.params", "--sim-params", "params/sim_paper.params"] if kind == "paper" else [])
    fc_json, sim_json = tmp_path / "fc.json", tmp_path / "sim.json"
    proc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim", "--lockstep",
                           "--quiet", "--gcs", "0", *files, "--summary-json", str(fc_json), "--",
                           "--summary-json", str(sim_json)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    fc, truth = json.loads(fc_json.read_text()), json.loads(sim_json.read_text())
    assert fc["mode_history"] == inproc.mode_history
    assert fc["scored_steps"] == inproc.steps == 12500  # the mission (its landing leg too); the LAND mode after it is not scored
    assert fc["steps"] == inproc.loop_summary["steps"] and fc["end"] == inproc.end == "completed"
    assert fc["rmse_position"] == inproc.loop_summary["rmse_position"]
    assert fc["rmse_xi"] == inproc.loop_summary["rmse_xi"]
    assert truth["rmse_position"] == pytest.approx(inproc.rmse_position, rel=1e-6)
    # and the figures themselves (deterministic): pinned to 1 %
    expected = {"paper": 0.051631, "default": 0.0015593}[kind]
    assert inproc.rmse_position == pytest.approx(expected, rel=0.01)
    # the rate flown is the rate the controller is told: the translational loop (defaults:
    # TRN_EN 1, TRN_RATE_HZ 250) takes one update per 250 Hz step, over MAVLink too
    trn_updates = fc["controller"]["translational_updates"]
    assert trn_updates == (fc["steps"] if kind == "default" else 0)


class _Freeze:
    """Step observer: (mode flown, weight norm of the inner NN after the step) per step."""

    def __init__(self):
        self.rows = []

    def write_step(self, t, sample, out, controller, commands, latency_us, mode):
        self.rows.append((str(mode), controller.status().inner.weight_norm))


def _assert_frozen_until_takeoff(rows):
    """Nothing adapts while the motors idle on the ground (the 1 s spool-up, COM_SPOOLUP_TIME,
    250 steps at 250 Hz); from the take-off on, it learns."""
    on_ground = [w for mode, w in rows if mode == "ground"]
    flying = [w for mode, w in rows if mode == "mission"]
    assert len(on_ground) == 250 and len(flying) > 100
    assert max(on_ground) == 0.0
    assert max(flying) > 0.0


def test_a_ground_start_freezes_adaptation_until_takeoff_in_process():
    ctrl, sim = _params("default")
    watch = _Freeze()
    result = run_flight(ctrl, sim, PaperTrajectory(), control_rate_hz=RATE_HZ, start="ground", duration=12.0,
                        observers=[watch])
    assert [new for _, new, _ in result.mode_history][:3] == ["ground", "takeoff", "mission"]
    _assert_frozen_until_takeoff(watch.rows)


@pytest.mark.e2e
def test_a_ground_start_freezes_adaptation_until_takeoff_over_mavlink(tmp_path):
    log = tmp_path / "log"
    proc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim", "--lockstep",
                           "--quiet", "--gcs", "0", "--duration", "12", "--log", str(log), "--", "--start", "ground"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode in (0, 5), proc.stderr
    with open(log / "controller.csv", newline="") as f:
        rows = [(r["mode"], float(r["w_norm"])) for r in csv.DictReader(f)]
    _assert_frozen_until_takeoff(rows)


def test_the_estimators_filter_step_runs_after_the_command(monkeypatch):
    """On the raw sensors the flight loop sends each sample's command before that sample's filter
    step runs (Estimator.predict(defer_filter=True), then state_source.after_command()): every
    filter step of an aligned flight comes right after the command of its own sample."""
    from flightctl.estimation.estimator import Estimator
    events = []
    filter_step, send_step = Estimator._filter_step, InProcessVehicle.send_step

    def recorded_filter_step(self):
        events.append(("filter", self._t_imu))
        return filter_step(self)

    def recorded_send_step(self, time_usec, reference, commands, armed, scored=True):
        events.append(("command", time_usec))  # every command goes out here (send_command too)
        return send_step(self, time_usec, reference, commands, armed, scored)

    monkeypatch.setattr(Estimator, "_filter_step", recorded_filter_step)
    monkeypatch.setattr(InProcessVehicle, "send_step", recorded_send_step)
    ctrl, sim = _params("default")
    sim["SIM_RAW_EN"] = 1
    result = run_flight(ctrl, sim, PaperTrajectory(), control_rate_hz=RATE_HZ, start="ground", duration=8.0)
    assert result.loop_summary["state_source"] == "ekf"
    steps = [i for i, (kind, _) in enumerate(events) if kind == "filter"]
    assert len(steps) > 500  # aligned and flying on its estimate
    after_own_command = sum(events[i - 1] == ("command", events[i][1]) for i in steps)
    assert after_own_command == len(steps)
