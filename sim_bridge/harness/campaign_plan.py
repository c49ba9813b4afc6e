"""The campaign's flights: every (variant, sample) of a spec as a picklable :class:`Flight`, each
checked (parameters against their declarations, wind options against the model) before any flies."""
from __future__ import annotations

from dataclasses import dataclass

from flightctl.param_decls import default_params
from flightctl.params import ParamError

from ..param_decls import WIND_CODES, default_sim_params
from ..wind import WIND_MODELS, make_wind
from .campaign_inputs import SpecError, sim_seed, tune_candidates, unit_samples
from .campaign_spec import CampaignSpec
from .campaign_wind import wind_options


@dataclass(frozen=True)
class Flight:
    """Everything one flight needs, picklable; built in the driver, flown on a worker."""

    variant: str
    sample: int
    sim_seed: int
    inputs: dict
    ctrl: dict
    sim: dict
    wind_options: dict
    initial_offset: tuple | None
    trajectory: str
    trajectory_options: dict
    duration: float | None
    control_rate_hz: float | None
    start: str
    controller: str = "ndo"
    px4_gains: str = "tuned"

    @property
    def key(self) -> str:
        return f"{self.variant}/{self.sample}"


def sample_sim(spec: CampaignSpec, inputs: dict, sample: int) -> tuple[dict, dict, tuple | None]:
    """(sim parameters, wind options, initial offset) of one sample."""
    sim = dict(spec.sim)
    for k, v in inputs.items():
        if k.startswith("SIM_"):
            sim[k] = v
    if "mass_factor" in inputs:
        sim["SIM_MASS"] = sim["SIM_MASS"] * float(inputs["mass_factor"])
    if "inertia_factor" in inputs:
        for k in ("SIM_IXX", "SIM_IYY", "SIM_IZZ"):
            sim[k] = sim[k] * float(inputs["inertia_factor"])
    if "drag_factor" in inputs:
        sim["SIM_DRAG_C"] = sim["SIM_DRAG_C"] * float(inputs["drag_factor"])
    if "wind_model" in inputs:
        sim["SIM_WIND"] = WIND_CODES[inputs["wind_model"]]
    sim["SIM_SEED"] = sim_seed(spec.seed, sample)
    model = WIND_MODELS[int(sim["SIM_WIND"])]
    offset_keys = ("offset_x_m", "offset_y_m", "offset_z_m")
    offset = (tuple(float(inputs.get(k, 0.0)) for k in offset_keys)
              if any(k in inputs for k in offset_keys) else None)
    return sim, wind_options(model, inputs), offset


def plan(spec: CampaignSpec, tune: bool = False) -> tuple[list[Flight], dict]:
    """Every flight of the campaign (variants x samples, or tuning candidates x samples), each
    checked (parameters against their declarations, wind options against the model), and
    ``{variant: {gain: value}}`` of the tuning candidates (empty without ``tune``)."""
    if tune:
        if spec.tune is None:
            raise SpecError(f"{spec.path}: --tune needs a [tune] table")
        base = spec.variants[spec.tune.variant]
        candidates = tune_candidates(spec.tune)
        controllers = {}
        for cname, gains in candidates:
            param_set = default_params()
            try:
                param_set.update({**base.ctrl, **gains})
            except ParamError as e:
                raise SpecError(f"{spec.path}: tune.gains: candidate {cname}: {e}") from None
            controllers[cname] = (param_set.as_dict(), base.controller, base.px4_gains)
        gains_by_variant = {cname: gains or {k: base.ctrl[k] for k in spec.tune.gains}
                            for cname, gains in candidates}
        n = spec.tune.samples
    else:
        controllers = {name: (v.ctrl, v.controller, v.px4_gains) for name, v in spec.variants.items()}
        gains_by_variant = {}
        n = spec.samples
    rows = unit_samples(spec.inputs, n, spec.method, spec.seed)
    samples = []
    checker = default_sim_params()
    for i, inputs in enumerate(rows):
        sim, options, offset = sample_sim(spec, inputs, i)
        try:
            checker.update(sim)
        except ParamError as e:
            raise SpecError(f"{spec.path}: inputs: sample {i} ({_brief(inputs)}) gives {e}") from None
        try:
            make_wind(WIND_MODELS[int(sim["SIM_WIND"])], 0, **options)
        except ValueError as e:
            raise SpecError(f"{spec.path}: inputs: sample {i} ({_brief(inputs)}): wind: {e}") from None
        samples.append((i, inputs, sim, options, offset))
    flights = [Flight(variant=vname, sample=i, sim_seed=int(sim["SIM_SEED"]), inputs=inputs,
                      ctrl=ctrl, sim=sim, wind_options=options, initial_offset=offset,
                      trajectory=spec.trajectory, trajectory_options=spec.trajectory_options,
                      duration=spec.duration, control_rate_hz=spec.control_rate_hz,
                      start=spec.start, controller=kind, px4_gains=px4_gains)
               for vname, (ctrl, kind, px4_gains) in controllers.items()
               for i, inputs, sim, options, offset in samples]
    return flights, gains_by_variant


def _brief(inputs: dict) -> str:
    return ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}" for k, v in inputs.items())
