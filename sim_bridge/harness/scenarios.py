"""The named test conditions of the paper and of docs/paper_corrections.md, defined once.

A condition is a change to the simulator's parameters (wind, noise, seed) and, for ``mismatch``,
to the controller's nominal model.  Used by the reproduction, the tests and the campaigns.
"""
from __future__ import annotations

from ..param_decls import WIND_CODES

# name -> (sim parameter changes, controller nominal-model factors, noisy)
CONDITIONS = {
    "ideal": ({"SIM_WIND": WIND_CODES["none"]}, {}, False),
    "wind": ({"SIM_WIND": WIND_CODES["paper"]}, {}, False),
    "wind_noise": ({"SIM_WIND": WIND_CODES["paper"], "SIM_NOISE_EN": 1}, {}, True),
    "mismatch": ({"SIM_WIND": WIND_CODES["paper"]},
                 {"VEH_MASS": 1.3, "VEH_IXX": 0.7, "VEH_IYY": 0.7, "VEH_IZZ": 0.7}, False),
    "strong_wind": ({"SIM_WIND": WIND_CODES["strong"]}, {}, False),
    "harder_wind": ({"SIM_WIND": WIND_CODES["harder"]}, {}, False),
}
PAPER_TABLE3 = {"ideal": 0.04852, "wind": 0.05168, "wind_noise": 0.05476}  # position RMSE, m


def apply_condition(name: str, controller_params: dict, sim_params: dict, seed: int = 0):
    """Return (controller_params, sim_params) for condition ``name`` with the given noise seed."""
    if name not in CONDITIONS:
        raise ValueError(f"unknown condition {name!r}; allowed: {', '.join(CONDITIONS)}")
    sim_changes, nominal_factors, _ = CONDITIONS[name]
    ctrl = dict(controller_params)
    sim = dict(sim_params)
    sim.update(sim_changes)
    sim["SIM_SEED"] = int(seed)
    for key, factor in nominal_factors.items():  # mass +30 %, inertia -30 % (docs/paper_corrections.md)
        ctrl[key] = ctrl[key] * factor
    return ctrl, sim


def is_noisy(name: str) -> bool:
    return CONDITIONS[name][2]


# --- measured sensors (issue 9): a sensor preset of sim_bridge.sensors in one of the winds above --
# name -> (sensor preset, wind condition)
SENSOR_CONDITIONS = {
    "light_wind": ("light", "wind"),
    "light_strong": ("light", "strong_wind"),
    "typical_wind": ("typical", "wind"),
    "typical_strong": ("typical", "strong_wind"),
}


def apply_sensor_condition(name: str, controller_params: dict, sim_params: dict, seed: int = 0,
                           delay_s: float | None = None):
    """(controller_params, sim_params) for sensor condition ``name``: its wind condition, the
    SIM_EP_* / SIM_GYR_* / SIM_SNS_DELAY values of its sensor preset, ``SIM_SEED = seed``, and
    ``delay_s`` (s) in place of the preset's delay when given."""
    from ..param_decls import sensor_preset_params
    if name not in SENSOR_CONDITIONS:
        raise ValueError(f"unknown sensor condition {name!r}; allowed: {', '.join(SENSOR_CONDITIONS)}")
    preset, wind = SENSOR_CONDITIONS[name]
    ctrl, sim = apply_condition(wind, controller_params, sim_params, seed)
    sim.update(sensor_preset_params(preset))
    if delay_s is not None:
        sim["SIM_SNS_DELAY"] = float(delay_s)
    return ctrl, sim
