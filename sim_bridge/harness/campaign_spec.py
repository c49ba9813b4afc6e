"""Campaign specs: the TOML file that says what a Monte Carlo campaign flies, checked before any flight.

A spec names the controller parameter files and variants to compare, the distributions of the
disturbance inputs (wind model, speed and direction, gust timing, turbulence, mass / inertia /
rotor-drag mismatch of the true plant, initial offsets, any ``SIM_`` parameter), how many samples
to draw and how, the metrics and the failure thresholds, and optionally a gain search
(``[tune]``).  Every problem is reported as ``SPEC: key: reason`` (:class:`SpecError`) before any
flight is flown.

Seeds and order independence.  Sample ``i`` of a campaign with seed ``S`` draws its inputs from
``numpy.random.SeedSequence(S, spawn_key=(i, 0))`` (method ``random``) or from row ``i`` of a Latin
hypercube seeded by ``SeedSequence(S)`` (method ``lhs``, scipy.stats.qmc), and its simulator seed
``SIM_SEED`` is ``SeedSequence(S, spawn_key=(i, 1)).generate_state(1)[0] % 1000001``.  Grid inputs
cycle over their cartesian product: sample ``i`` takes grid point ``i mod G``.  So every flight's
inputs are a pure function of (spec, variant, i): where and in what order flights run does not
change any result, and every variant flies exactly the same disturbances (paired comparison).
With ``random`` sampling, sample ``i`` stays the same when ``samples`` grows; a Latin hypercube is
stratified over all samples, so changing ``samples`` changes every row.
"""
from __future__ import annotations

import difflib
import hashlib
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from flightctl.param_decls import default_params
from flightctl.params import ParamError
from flightctl.trajectory import make_trajectory

from ..param_decls import default_sim_params
from ..simulation import control_divider
from .campaign_inputs import (DERIVED_SIM, INPUTS, SECTIONS, SpecError, check_domain, check_keys,
                              is_number, number, param_input_decl, parse_dist)

METRICS = ("rmse_position", "rmse_xi", "max_error", "saturation_fraction", "diverged",
           "touchdown_speed", "rms_thrust_change")
METRIC_DOCS = {
    "rmse_position": "position RMSE over [x, y, z] (eq 36, the paper's Table 3 value), m",
    "rmse_xi": "RMSE of xi = [z, phi, theta, psi] against its reference",
    "max_error": "largest true position error |p - p_ref| during the flight, m",
    "saturation_fraction": "fraction of control steps with a rotor at a thrust limit",
    "diverged": "1 if the position error passed the runner's 5 m limit (the flight stops there)",
    "touchdown_speed": "vertical speed at the first ground contact, m/s (empty: no contact)",
    "rms_thrust_change": "RMS change of each rotor's thrust command per control step, N (how much"
                         " noise reaches the motors)",
}
STATISTICS = ("median", "mean", "max", "failure_rate")  # and pNN, e.g. p95
DEFAULT_SUMMARY = ("rmse_position", "rmse_xi", "max_error")





# --- spec ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Variant:
    name: str
    base: str                     # name in sim_bridge.harness.variants.VARIANTS, or px4_pid:PRESET
    params_path: Path
    overrides: dict               # explicit parameter values (``set``)
    ctrl: dict                    # the full controller parameters this variant flies
    controller: str = "ndo"       # sim_bridge.harness.runner's controller choice
    px4_gains: str = "tuned"      # its gain preset (controller = "px4_pid")


@dataclass(frozen=True)
class TuneSpec:
    variant: str
    method: str
    candidates: int
    seed: int
    metric: str
    statistic: str
    samples: int
    gains: dict                   # name -> Dist
    include_base: bool


@dataclass
class CampaignSpec:
    path: Path
    name: str
    seed: int
    description: str
    sim: dict                     # base sim_bridge parameters
    sim_params_path: Path
    trajectory: str
    trajectory_options: dict
    duration: float | None
    control_rate_hz: float | None
    start: str
    variants: dict                # name -> Variant (in spec order)
    samples: int
    method: str
    inputs: dict                  # name -> Dist (in spec order)
    summary_metrics: tuple
    failure: dict                 # metric -> threshold
    envelope: str | None
    worst: int
    worst_by: str
    tune: TuneSpec | None
    raw: dict = field(repr=False, default_factory=dict)
    files: dict = field(repr=False, default_factory=dict)  # resolved path -> text, for the fingerprint

    def fingerprint(self, mode: str) -> str:
        """Hash of everything that decides the flights' results: the seed, [flight], [variants],
        [sampling], [inputs], for ``tune`` the search (not its ranking), the contents of the
        parameter files, the mode.  A results file of another fingerprint is not resumed; the
        name, description, [metrics] and [report] only shape the tables, so changing a failure
        threshold and running again rewrites the report without flying anything."""
        flying = {k: self.raw.get(k) for k in ("flight", "variants", "sampling", "inputs")}
        flying["seed"] = self.seed
        if mode == "tune":
            flying["tune"] = {k: v for k, v in self.raw.get("tune", {}).items()
                              if k not in ("metric", "statistic")}
        blob = json.dumps({"spec": flying, "files": self.files, "mode": mode}, sort_keys=True,
                          default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _table(where: str, raw: dict, key: str, default=None) -> dict:
    value = raw.get(key, {} if default is None else default)
    if not isinstance(value, dict):
        raise SpecError(f"{where}{key}: expected a table, got {value!r}")
    return value


def _int(where: str, v, lo: int = 0) -> int:
    if not (isinstance(v, int) and not isinstance(v, bool) and v >= lo):
        raise SpecError(f"{where}: expected an integer >= {lo}, got {v!r}")
    return v


def _str(where: str, v, allowed=None) -> str:
    if not isinstance(v, str):
        raise SpecError(f"{where}: expected a string, got {v!r}")
    if allowed is not None and v not in allowed:
        raise SpecError(f"{where}: {v!r} is not one of {', '.join(allowed)}")
    return v


def _statistic(where: str, v) -> str:
    v = _str(where, v)
    if v in STATISTICS:
        return v
    if v.startswith("p") and v[1:].replace(".", "", 1).isdigit() and 0 < float(v[1:]) <= 100:
        return v
    raise SpecError(f"{where}: {v!r} is not a statistic (median, mean, max, failure_rate, or a "
                    "percentile such as p95)")


def load_spec(path, samples: int | None = None, candidates: int | None = None) -> CampaignSpec:
    """Read and check a campaign spec; raise :class:`SpecError` naming the file and the key.

    ``samples`` replaces ``[sampling] samples`` (and ``[tune] samples`` where the spec gives it),
    ``candidates`` replaces ``[tune] candidates``: a smaller run of the same spec.  They change
    the spec as written, so its fingerprint too (a run with other sizes is not resumed from)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except OSError as e:
        raise SpecError(f"{path}: cannot read: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: TOML syntax: {e}") from None
    try:
        if samples is not None:
            _int("--samples", samples, 1)
            if isinstance(raw.get("sampling"), dict):
                raw["sampling"]["samples"] = samples
            if isinstance(raw.get("tune"), dict) and "samples" in raw["tune"]:
                raw["tune"]["samples"] = samples
        if candidates is not None:
            _int("--candidates", candidates, 1)
            if not isinstance(raw.get("tune"), dict):
                raise SpecError("--candidates: the spec has no [tune] table")
            if raw["tune"].get("method", "random") == "grid":
                raise SpecError("--candidates: a grid search flies every grid point")
            raw["tune"]["candidates"] = candidates
        return _parse(path, raw)
    except SpecError as e:
        raise SpecError(f"{path}: {e}") from None


def _load_params(where: str, base_dir: Path, value, param_set, files: dict) -> tuple[dict, Path]:
    rel = _str(where, value)
    resolved = (base_dir / rel).resolve()
    try:
        files[f"{where} = {rel}"] = resolved.read_text(encoding="utf-8")
        param_set.load(resolved)
    except OSError as e:
        raise SpecError(f"{where}: cannot read {resolved}: {e.strerror or e}") from None
    except ParamError as e:
        raise SpecError(f"{where}: {e}") from None
    return param_set.as_dict(), resolved


def _parse(path: Path, raw: dict) -> CampaignSpec:
    from flightctl.control.px4_pid import PRESETS as PX4_PRESETS
    from .variants import VARIANTS  # read at run time: other variants come and go

    from .runner import CONTROLLERS

    base_dir = path.parent
    files: dict = {}
    check_keys("", raw, set(SECTIONS))
    for section in ("campaign", "variants", "sampling"):
        if section not in raw:
            misplaced = [k for k, v in raw.items() if isinstance(v, dict) and section in v]
            if misplaced:
                raise SpecError(f"{misplaced[0]}.{section}: unknown key; {section} belongs at the "
                                "top level (a key after a [table] header belongs to that table)")
            raise SpecError(f"{section}: missing (required)")
    camp = _table("", raw, "campaign")
    check_keys("campaign", camp, {"name", "seed", "description"}, required={"seed"})
    name = _str("campaign.name", camp.get("name", path.stem))
    seed = _int("campaign.seed", camp["seed"])
    description = _str("campaign.description", camp.get("description", ""))

    flight = _table("", raw, "flight")
    check_keys("flight", flight, {"params", "sim_params", "trajectory", "trajectory_options",
                                   "duration", "control_rate_hz", "start"})
    root = Path(__file__).resolve().parent.parent
    ctrl_default = flight.get("params", os.path.relpath(root / "params/paper.params", base_dir))
    sim_default = flight.get("sim_params", os.path.relpath(root / "params/sim_paper.params", base_dir))
    sim, sim_path = _load_params("flight.sim_params", base_dir, sim_default, default_sim_params(), files)
    flight_ctrl = _load_params("flight.params", base_dir, ctrl_default, default_params(), files)
    trajectory = _str("flight.trajectory", flight.get("trajectory", "paper"))
    trajectory_options = _table("flight.", flight, "trajectory_options")
    try:
        traj = make_trajectory(trajectory, **trajectory_options)
    except (ValueError, TypeError) as e:
        raise SpecError(f"flight.trajectory: {e}") from None
    duration = flight.get("duration")
    if duration is not None and not (is_number(duration) and duration > 0):
        raise SpecError(f"flight.duration: expected a number of seconds > 0, got {duration!r}")
    rate = flight.get("control_rate_hz")
    if rate is not None:
        decl = default_params().decl("LOOP_RATE_HZ")
        if not (is_number(rate) and decl.min <= rate <= decl.max):
            raise SpecError(f"flight.control_rate_hz: expected {decl.min:g} .. {decl.max:g} Hz "
                            f"(LOOP_RATE_HZ's range), got {rate!r}")
        try:
            control_divider(float(sim["SIM_RATE_HZ"]), float(rate))
        except ValueError as e:
            raise SpecError(f"flight.control_rate_hz: {e}") from None
    start = _str("flight.start", flight.get("start", "air"), ("air", "ground"))
    if duration is None and not math.isfinite(getattr(traj, "duration", math.inf)):
        raise SpecError("flight.duration: the trajectory has no end; give a duration")

    # variants
    raw_variants = raw["variants"]
    if isinstance(raw_variants, list):
        raw_variants = {_str("variants", v): {"variant": v} for v in raw_variants}
    if not isinstance(raw_variants, dict) or not raw_variants:
        raise SpecError("variants: expected a list of variant names or a table of variants")
    variants = {}
    for vname, vraw in raw_variants.items():
        where = f"variants.{vname}"
        if not isinstance(vraw, dict):
            raise SpecError(f"{where}: expected a table (controller, variant, px4_gains, params, set)")
        check_keys(where, vraw, {"controller", "variant", "px4_gains", "params", "set"})
        controller = _str(f"{where}.controller", vraw.get("controller", "ndo"), CONTROLLERS)
        px4_gains = "tuned"
        if controller == "ndo":
            if "px4_gains" in vraw:
                raise SpecError(f"{where}.px4_gains: only for controller = \"px4_pid\"")
            base = _str(f"{where}.variant", vraw.get("variant", vname))
            if base not in VARIANTS:
                raise SpecError(f"{where}.variant: unknown controller variant {base!r}; "
                                f"flightctl has {', '.join(VARIANTS)}")
            variant_values = VARIANTS[base]
        else:
            if "variant" in vraw:
                raise SpecError(f"{where}.variant: the variants of flightctl.control.quad are "
                                f"NN + DO ones; {controller} takes px4_gains")
            px4_gains = _str(f"{where}.px4_gains", vraw.get("px4_gains", "tuned"), list(PX4_PRESETS))
            base, variant_values = f"{controller}:{px4_gains}", {}
        ctrl, ctrl_path = (_load_params(f"{where}.params", base_dir, vraw["params"], default_params(),
                                        files) if "params" in vraw else flight_ctrl)
        overrides = _table(f"{where}.", vraw, "set")
        if rate is not None and "LOOP_RATE_HZ" in overrides:
            raise SpecError(f"{where}.set.LOOP_RATE_HZ: flight.control_rate_hz sets the loop rate "
                            "of every variant")
        param_set = default_params()
        try:
            param_set.update({**ctrl, **variant_values})
            param_set.update(overrides)
            if rate is not None:
                # the loop rate the controller is told (the translational NN + DO divides it)
                param_set.update({"LOOP_RATE_HZ": float(rate)})
        except ParamError as e:
            raise SpecError(f"{where}.set: {e}") from None
        variants[vname] = Variant(vname, base, ctrl_path, dict(overrides), param_set.as_dict(),
                                  controller=controller, px4_gains=px4_gains)

    # sampling and inputs
    sampling = _table("", raw, "sampling")
    check_keys("sampling", sampling, {"samples", "method"}, required={"samples"})
    samples = _int("sampling.samples", sampling["samples"], 1)
    method = _str("sampling.method", sampling.get("method", "random"), ("random", "lhs"))
    sim_decls = default_sim_params()
    inputs = {}
    for iname, iraw in _table("", raw, "inputs").items():
        where = f"inputs.{iname}"
        if iname in DERIVED_SIM:
            raise SpecError(f"{where}: not an input: {DERIVED_SIM[iname]}")
        if iname in INPUTS:
            decl = INPUTS[iname]
        elif iname in sim_decls:
            decl = param_input_decl(sim_decls.decl(iname))
        else:
            allowed = [*INPUTS, *(n for n in sim_decls.names() if n not in DERIVED_SIM)]
            close = difflib.get_close_matches(iname, allowed, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise SpecError(f"{where}: unknown input{hint} (see --help for the list)")
        dist = parse_dist(where, iraw)
        check_domain(where, dist, decl)
        inputs[iname] = dist
    n_grid = math.prod(len(d.args) for d in inputs.values() if d.kind == "grid")
    if samples < n_grid:
        raise SpecError(f"sampling.samples: {samples} samples cannot cover the {n_grid} grid points")

    # metrics and report
    metrics = _table("", raw, "metrics")
    check_keys("metrics", metrics, {"summary", "failure"})
    summary = metrics.get("summary", list(DEFAULT_SUMMARY))
    if not (isinstance(summary, list) and summary):
        raise SpecError(f"metrics.summary: expected a non-empty list of metrics, got {summary!r}")
    for m in summary:
        _str("metrics.summary", m, METRICS)
    failure = _table("metrics.", metrics, "failure")
    for m, threshold in failure.items():
        _str("metrics.failure", m, [x for x in METRICS if x != "diverged"])
        number(f"metrics.failure.{m}", threshold)
    report = _table("", raw, "report")
    check_keys("report", report, {"envelope", "worst", "worst_by"})
    envelope = report.get("envelope", "wind_speed" if "wind_speed" in inputs else None)
    if envelope is not None:
        _str("report.envelope", envelope)
        if envelope not in inputs or inputs[envelope].support() is None:
            raise SpecError(f"report.envelope: {envelope!r} is not a numeric input of this spec")
    worst = _int("report.worst", report.get("worst", 3))
    worst_by = _str("report.worst_by", report.get("worst_by", "max_error"),
                    [m for m in METRICS if m != "diverged"])

    tune = _parse_tune(raw, variants, seed, samples) if "tune" in raw else None
    spec = CampaignSpec(path=path, name=name, seed=seed, description=description, sim=sim,
                        sim_params_path=sim_path, trajectory=trajectory,
                        trajectory_options=dict(trajectory_options), duration=duration,
                        control_rate_hz=rate, start=start, variants=variants, samples=samples,
                        method=method, inputs=inputs, summary_metrics=tuple(summary),
                        failure=dict(failure), envelope=envelope, worst=worst, worst_by=worst_by,
                        tune=tune, raw=raw, files=files)
    return spec


def _parse_tune(raw: dict, variants: dict, seed: int, samples: int) -> TuneSpec:
    tune = _table("", raw, "tune")
    check_keys("tune", tune, {"variant", "method", "candidates", "seed", "metric", "statistic",
                               "samples", "gains", "include_base"}, required={"gains"})
    variant = _str("tune.variant", tune.get("variant", next(iter(variants))), list(variants))
    if variants[variant].controller != "ndo":
        raise SpecError(f"tune.variant: {variant!r} flies {variants[variant].controller}, whose gains "
                        "are a preset (px4_gains), not flightctl parameters; tune an ndo variant")
    method = _str("tune.method", tune.get("method", "random"), ("grid", "random", "lhs"))
    metric = _str("tune.metric", tune.get("metric", "rmse_position"),
                  [m for m in METRICS if m != "diverged"])
    statistic = _statistic("tune.statistic", tune.get("statistic", "p95"))
    include_base = tune.get("include_base", True)
    if not isinstance(include_base, bool):
        raise SpecError(f"tune.include_base: expected true or false, got {include_base!r}")
    decls = default_params()
    gains = {}
    for gname, graw in _table("tune.", tune, "gains").items():
        where = f"tune.gains.{gname}"
        if gname not in decls:
            close = difflib.get_close_matches(gname, decls.names(), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise SpecError(f"{where}: not a flightctl parameter{hint}")
        dist = parse_dist(where, graw)
        if method == "grid" and dist.kind in ("uniform", "normal"):
            raise SpecError(f"{where}: a grid search takes grid or choice values, not {dist.kind}")
        check_domain(where, dist, param_input_decl(decls.decl(gname)))
        gains[gname] = dist
    if not gains:
        raise SpecError("tune.gains: name at least one gain to search")
    if method == "grid":
        if "candidates" in tune:
            raise SpecError("tune.candidates: a grid search flies every grid point; remove candidates")
        candidates = math.prod(len(d.grid_values()) for d in gains.values())
    else:
        candidates = _int("tune.candidates", tune.get("candidates", 16), 1)
    return TuneSpec(variant=variant, method=method, candidates=candidates,
                    seed=_int("tune.seed", tune.get("seed", seed)), metric=metric,
                    statistic=statistic, samples=_int("tune.samples", tune.get("samples", samples), 1),
                    gains=gains, include_base=include_base)


