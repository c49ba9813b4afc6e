"""Short closed-loop flights: the controller on the true plant, in process (sim_bridge.harness.runner)."""
import numpy as np
import pytest

from flightctl.param_decls import default_params
from flightctl.trajectory import Hover, PaperTrajectory
from sim_bridge.param_decls import default_sim_params
from sim_bridge.harness.runner import run_flight
from sim_bridge.simulation import control_divider
from sim_bridge.harness.scenarios import apply_condition

pytestmark = pytest.mark.closed_loop


def condition(name, seed=0, **changes):
    ctrl, sim = apply_condition(name, default_params().as_dict(), default_sim_params().as_dict(),
                                seed=seed)
    for key, value in changes.items():
        (ctrl if key in ctrl else sim)[key] = value
    return ctrl, sim


def test_paper_flight_with_wind_tracks():
    ctrl, sim = condition("wind")
    result = run_flight(ctrl, sim, PaperTrajectory(), duration=5.0, record=True)
    assert not result.diverged
    assert result.steps == 5000
    assert result.rmse_position < 0.08
    assert result.rmse_xi < 0.005
    assert result.saturation_fraction == 0.0
    rec = result.record
    assert np.all(np.isfinite(rec["position"]))
    assert np.max(np.abs(rec["position"] - rec["position_ref"])) < 0.15
    assert np.max(np.abs(rec["wind"])) > 0.1  # the paper's shear really blew
    assert np.all((rec["thrusts"] >= 0.0) & (rec["thrusts"] <= 4.0))


def test_x_frame_flight_tracks():
    """The PX4 quad-X geometry and wire order on both sides (MOT_FRAME = SIM_FRAME = 1)."""
    ctrl, sim = condition("wind", MOT_FRAME=1, SIM_FRAME=1)
    result = run_flight(ctrl, sim, PaperTrajectory(), duration=3.0)
    assert not result.diverged
    assert result.rmse_position < 0.08 and result.rmse_xi < 0.005


def test_seeded_noise_is_deterministic():
    def fly(seed):
        ctrl, sim = condition("wind_noise", seed=seed)
        return run_flight(ctrl, sim, PaperTrajectory(), duration=2.0, record=True)

    a, b, c = fly(7), fly(7), fly(8)
    assert a.rmse_position == b.rmse_position and a.rmse_xi == b.rmse_xi
    for key in ("position", "thrusts", "xi_hat"):
        assert np.array_equal(a.record[key], b.record[key])
    assert a.rmse_xi != c.rmse_xi
    assert np.max(np.abs(a.record["thrusts"] - c.record["thrusts"])) > 1e-3
    assert not a.diverged and not c.diverged


def test_control_rate_must_divide_physics_rate():
    assert control_divider(1000.0, 1000.0) == 1
    assert control_divider(1000.0, 500.0) == 2
    assert control_divider(1000.0, 250.0) == 4
    for bad in (300.0, 1500.0, 700.0):
        with pytest.raises(ValueError):
            control_divider(1000.0, bad)
    ctrl, sim = condition("wind")
    with pytest.raises(ValueError):
        run_flight(ctrl, sim, PaperTrajectory(), control_rate_hz=300.0, duration=0.1)


def test_500hz_control_still_tracks():
    ctrl, sim = condition("wind")
    result = run_flight(ctrl, sim, PaperTrajectory(), control_rate_hz=500.0, duration=3.0)
    assert result.steps == 1500 and result.duration_s == pytest.approx(3.0)
    assert not result.diverged
    assert result.rmse_position < 0.08 and result.rmse_xi < 0.005


def test_hover_holds_position():
    ctrl, sim = condition("ideal")
    result = run_flight(ctrl, sim, Hover((0.5, -0.3, 1.0), duration=3.0, yaw=0.4), record=True)
    assert not result.diverged
    error = result.record["position"] - result.record["position_ref"]
    assert np.max(np.abs(error)) < 2e-3
    assert np.max(np.abs(result.record["xi"][:, 3] - 0.4)) < 1e-3
