"""Flying on measured data (issue 9): the runner scores the true plant while the controller sees
the estimator-output model, the declared defaults fly at typical noise within numeric bounds,
the paper's gains do not, px4_pid flies through the same runner, and the report tool's shape."""
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightctl.control.types import AttitudeReference, ControllerStatus, ControlOutput
from flightctl.param_decls import default_params
from flightctl.trajectory import Hover, PaperTrajectory
from sim_bridge.param_decls import default_sim_params
from sim_bridge.harness.runner import run_flight
from sim_bridge.harness.scenarios import SENSOR_CONDITIONS, apply_condition, apply_sensor_condition

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import realistic_sensors  # noqa: E402

pytestmark = pytest.mark.closed_loop


def sensor_flight(condition, seconds, params=None, seed=1, **kw):
    ctrl, sim = apply_sensor_condition(condition, params or default_params().as_dict(),
                                       default_sim_params().as_dict(), seed)
    return run_flight(ctrl, sim, PaperTrajectory(), duration=seconds, **kw)


def paper_params():
    p = default_params()
    p.load(ROOT / "params" / "paper.params")
    return p.as_dict()


def test_declared_defaults_fly_on_typical_sensors():
    """10 s of the paper's mission in strong wind on the typical estimator output (3 cm / 5 cm/s /
    0.3 deg errors, gyro noise and bias, 5 ms delay).  Measured (seed 1): position 0.066 m,
    xi 0.033, saturation 0.02 %, 0.064 N per step; the issue's acceptance is 0.08 m, 0.05, 3 %,
    0.1 N (over 50 s and 3 seeds: tools/realistic_sensors.py)."""
    r = sensor_flight("typical_strong", 10.0)
    assert not r.diverged and r.steps == 10000
    assert r.rmse_position < 0.08
    assert r.rmse_xi < 0.05
    assert r.saturation_fraction < 0.03
    assert r.rms_thrust_change < 0.1


def test_paper_gains_saturate_on_typical_sensors():
    """The proof that the measurement model is in the loop: Table 2's k1 = 200 and Gamma = 60
    saturate a rotor on most steps at typical noise (measured 83 % over these 3 s, 90 % over 20 s)."""
    r = sensor_flight("typical_wind", 3.0, paper_params())
    assert r.saturation_fraction > 0.5
    ideal = run_flight(*apply_condition("wind", paper_params(), default_sim_params().as_dict()),
                       PaperTrajectory(), duration=3.0)
    assert ideal.saturation_fraction == 0.0


def test_runner_scores_the_true_state_not_the_measurement():
    r = sensor_flight("typical_wind", 3.0, record=True)
    rec = r.record
    true_error = np.sum((rec["position"] - rec["position_ref"]) ** 2, axis=1)
    measured_error = np.sum((rec["measured_position"] - rec["position_ref"]) ** 2, axis=1)
    assert r.rmse_position == pytest.approx(math.sqrt(true_error.mean()), rel=1e-9)
    assert abs(math.sqrt(measured_error.mean()) - r.rmse_position) > 0.005
    xi_error = np.sum((rec["xi_true"] - rec["xi_des"]) ** 2, axis=1)
    assert r.rmse_xi == pytest.approx(math.sqrt(xi_error.mean()), rel=1e-9)
    assert not np.allclose(rec["xi_true"], rec["xi"])            # the controller saw other values
    assert np.allclose(rec["xi_true"][:, 0], rec["position"][:, 2])


def test_seeded_flights_repeat_and_seeds_differ():
    a, b = sensor_flight("typical_wind", 1.0, seed=3), sensor_flight("typical_wind", 1.0, seed=3)
    c = sensor_flight("typical_wind", 1.0, seed=4)
    assert a.summary() == b.summary()
    assert c.rmse_position != a.rmse_position


def test_px4_pid_flies_through_the_runner():
    ctrl, sim = apply_condition("wind", default_params().as_dict(), default_sim_params().as_dict())
    tuned = run_flight(ctrl, sim, PaperTrajectory(), duration=3.0, controller="px4_pid", record=True)
    px4 = run_flight(ctrl, sim, PaperTrajectory(), duration=3.0, controller="px4_pid", px4_gains="px4")
    assert not tuned.diverged and tuned.rmse_position < 0.02 and tuned.saturation_fraction == 0.0
    assert px4.rmse_position > 2.0 * tuned.rmse_position          # PX4's own gains are softer
    rec = tuned.record
    assert np.all(np.isfinite(rec["thrusts"])) and np.all(np.isnan(rec["nn_estimate"]))
    with pytest.raises(ValueError):
        run_flight(ctrl, sim, PaperTrajectory(), duration=0.01, controller="lqr")


def test_rms_thrust_change_is_the_rms_per_step_change_of_each_rotor():
    class Alternating:
        """Rotor thrusts a, b, a, b, ... (N): every step changes each rotor by |a - b|.  A
        controller by the contract of flightctl.control.types (the reference is handed in)."""

        kind = "alternating"

        def __init__(self, params):
            self.k = 0

        def step(self, m, ref, dt, freeze=False):
            self.k += 1
            thrusts = [1.3 if self.k % 2 else 1.5] * 4
            a = AttitudeReference((ref.position[2], 0.0, 0.0, 0.0), (0.0,) * 4, (0.0,) * 4,
                                  (0.0,) * 3, 9.81, False)
            return ControlOutput(thrusts, [math.sqrt(x / 4.0) for x in thrusts], ref, a,
                                 (m.position[2], 0.0, 0.0, 0.0), (0.0,) * 4, False)

        def reset(self):
            pass

        def apply_params(self, params):
            pass

        def status(self):
            return ControllerStatus(self.kind)

        def state_is_finite(self):
            return True

    r = run_flight(default_params().as_dict(), default_sim_params().as_dict(), Hover((0, 0, 5)),
                   duration=0.05, controller=Alternating)
    assert r.rms_thrust_change == pytest.approx(0.2, rel=1e-12)
    assert r.summary()["rms_thrust_change"] == r.rms_thrust_change


def test_sensor_conditions():
    assert set(SENSOR_CONDITIONS) == {"light_wind", "light_strong", "typical_wind", "typical_strong"}
    _, sim = apply_sensor_condition("light_strong", {}, {}, seed=5, delay_s=0.02)
    assert sim["SIM_SEED"] == 5 and sim["SIM_SNS_DELAY"] == 0.02 and sim["SIM_EP_POS_SD"] == 0.01
    with pytest.raises(ValueError):
        apply_sensor_condition("noisy", {}, {})


def test_report_shape_and_first_failure():
    def s(pos, sat, seed, diverged=False):
        return {"rmse_position": pos, "rmse_xi": 0.01, "saturation_fraction": sat,
                "rms_thrust_change": 0.05, "diverged": diverged, "seed": seed, "delay_ms": 5.0}
    flights = {("default", "light_wind", None, 1): s(0.02, 0.0, 1),
               ("default", "light_wind", None, 2): s(0.04, 0.0, 2),
               ("default", "typical_wind", 0, 1): s(0.06, 0.0, 1),
               ("default", "typical_wind", 10, 1): s(0.06, 0.05, 1),
               ("default", "typical_wind", 20, 1): s(9.0, 0.9, 1, True)}
    report = realistic_sensors.build_report(flights, ["default"], ["light_wind"], [0, 10, 20])
    assert set(report) == {"results", "delay_sweep"}
    e = report["results"]["default"]["light_wind"]
    assert e["rmse_position"] == pytest.approx(0.03) and e["seeds"] == [1, 2] and not e["diverged"]
    assert {"rmse_position", "rmse_xi", "saturation_fraction", "rms_thrust_change", "diverged"} <= set(e)
    sweep = report["delay_sweep"]["default"]
    assert list(sweep) == ["0", "10", "20"]
    assert [sweep[k]["fails"] for k in sweep] == [False, True, True]
    assert realistic_sensors.first_failure(sweep) == "10 ms"
    assert realistic_sensors.first_divergence(sweep) == "20 ms"


@pytest.mark.e2e
def test_tool_help():
    proc = subprocess.run([sys.executable, "tools/realistic_sensors.py", "--help"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "--json" in proc.stdout and "--figures" in proc.stdout
