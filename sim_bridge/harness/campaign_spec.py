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
import itertools
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats
from scipy.stats import qmc

from flightctl.param_decls import default_params
from flightctl.params import ParamError
from flightctl.trajectory import make_trajectory

from ..param_decls import WIND_CODES, default_sim_params
from ..simulation import control_divider
from ..wind import W20_KNOTS, WIND_MODELS, make_wind

SIM_SEED_MODULUS = 1_000_001  # SIM_SEED is declared 0 .. 1000000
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


SECTIONS = ("campaign", "flight", "variants", "sampling", "inputs", "metrics", "report", "tune")


class SpecError(ValueError):
    """A campaign spec that cannot be flown: ``file: key: reason``."""


# --- inputs: what a spec may vary ---------------------------------------------------------------
@dataclass(frozen=True)
class InputDecl:
    unit: str
    doc: str
    lo: float | None = None          # domain, inclusive unless open_lo / open_hi
    hi: float | None = None
    open_lo: bool = False
    values: tuple | None = None      # categorical domain
    integer: bool = False


INPUTS: dict[str, InputDecl] = {
    "wind_model": InputDecl("-", f"wind model ({', '.join(WIND_MODELS)}); default: SIM_WIND",
                            values=WIND_MODELS),
    "wind_speed": InputDecl("m/s", "steady wind (constant; dryden's mean wind), gust peak (gust),"
                            " eq 37 amplitude (paper)", lo=0.0),
    "wind_toward_deg": InputDecl("deg", "horizontal direction the air moves toward, from north (+x)"
                                 " toward west (+y)"),
    "wind_elevation_deg": InputDecl("deg", "angle of that direction above the horizontal",
                                    lo=-90.0, hi=90.0),
    "gust_start_s": InputDecl("s", "start of the first 1-cos gust (gust)", lo=0.0),
    "gust_period_s": InputDecl("s", "time between gust starts (gust; >= gust_length_s)", lo=0.0,
                               open_lo=True),
    "gust_length_s": InputDecl("s", "duration of one gust (gust)", lo=0.0, open_lo=True),
    "turbulence": InputDecl("-", "Dryden intensity (dryden)", values=tuple(W20_KNOTS)),
    "turbulence_altitude_m": InputDecl("m", "reference height of the Dryden scales (dryden)",
                                       lo=0.0, hi=304.8),
    "mass_factor": InputDecl("-", "true mass = SIM_MASS x factor (the controller keeps its VEH_MASS)",
                             lo=0.0, open_lo=True),
    "inertia_factor": InputDecl("-", "true SIM_IXX, SIM_IYY, SIM_IZZ x factor", lo=0.0, open_lo=True),
    "drag_factor": InputDecl("-", "true rotor drag SIM_DRAG_C x factor", lo=0.0),
    "offset_x_m": InputDecl("m", "initial position offset from the trim start, north"),
    "offset_y_m": InputDecl("m", "initial position offset, west"),
    "offset_z_m": InputDecl("m", "initial position offset, up"),
}
# SIM_ parameters set directly (absolute values) are inputs too, except these:
DERIVED_SIM = {"SIM_SEED": "it is derived from the campaign seed and the sample index",
               "SIM_WIND": "use the input wind_model"}
WIND_INPUTS = ("wind_speed", "wind_toward_deg", "wind_elevation_deg", "gust_start_s",
               "gust_period_s", "gust_length_s", "turbulence", "turbulence_altitude_m")
DRYDEN_MIN_AIRSPEED_MPS = 1.0  # Dryden's V = max(wind_speed, this): the air passing a hovering vehicle


def input_help() -> str:
    """The inputs a spec may vary, one a line (for --help)."""
    lines = [f"  {name:<22} [{d.unit}] {d.doc}" for name, d in INPUTS.items()]
    lines.append("  SIM_...                any sim_bridge parameter (absolute value), except "
                 + ", ".join(DERIVED_SIM))
    return "\n".join(lines)


# --- distributions -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Dist:
    """One input's distribution: fixed, uniform, normal (optionally truncated), choice or grid."""

    kind: str
    args: tuple = ()
    weights: tuple | None = None
    lo: float | None = None          # normal truncation
    hi: float | None = None

    @property
    def sampled(self) -> bool:
        return self.kind in ("uniform", "normal", "choice")

    def grid_values(self) -> tuple:
        return self.args if self.kind in ("grid", "choice") else ((self.args[0],) if self.kind == "fixed" else ())

    def support(self) -> tuple[float, float] | None:
        """(lowest, highest) value for numeric kinds, None for categorical values."""
        if self.kind == "uniform":
            return self.args
        if self.kind == "normal":
            return (-math.inf if self.lo is None else self.lo, math.inf if self.hi is None else self.hi)
        values = self.grid_values()
        if all(_is_number(v) for v in values):
            return (min(values), max(values))
        return None

    def from_unit(self, u: float):
        """The value at unit-interval coordinate u in [0, 1) (inverse CDF)."""
        if self.kind == "fixed":
            return self.args[0]
        if self.kind == "uniform":
            lo, hi = self.args
            return float(lo + u * (hi - lo))
        if self.kind == "normal":
            mean, std = self.args
            a = 0.0 if self.lo is None else stats.norm.cdf((self.lo - mean) / std)
            b = 1.0 if self.hi is None else stats.norm.cdf((self.hi - mean) / std)
            p = min(max(a + u * (b - a), 1e-15), 1.0 - 1e-15)
            x = float(mean + std * stats.norm.ppf(p))
            return min(max(x, -math.inf if self.lo is None else self.lo),
                       math.inf if self.hi is None else self.hi)
        # choice (and grid when drawn at random, as in a random gain search)
        weights = self.weights or (1.0,) * len(self.args)
        cumulative = np.cumsum(weights) / float(sum(weights))
        return self.args[min(int(np.searchsorted(cumulative, u, side="right")), len(self.args) - 1)]

    def describe(self) -> str:
        if self.kind == "fixed":
            return repr(self.args[0])
        if self.kind == "normal":
            cut = "" if self.lo is None and self.hi is None else f" in [{self.lo}, {self.hi}]"
            return f"normal(mean {self.args[0]}, std {self.args[1]}){cut}"
        return f"{self.kind}({', '.join(map(str, self.args))})"


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _number(where: str, v, what: str = "a finite number") -> float:
    if not _is_number(v):
        raise SpecError(f"{where}: expected {what}, got {v!r}")
    return v


def parse_dist(where: str, raw) -> Dist:
    """A distribution from its TOML value: a plain value (fixed), or a table with one of
    ``uniform = [lo, hi]``, ``normal = [mean, std]`` (with optional ``min`` / ``max``),
    ``choice = [...]`` (with optional ``weights``), ``grid = [...]`` or
    ``grid = {start, stop, num}``."""
    if isinstance(raw, (bool, int, float, str)):
        if isinstance(raw, float) and not math.isfinite(raw):
            raise SpecError(f"{where}: value must be finite, got {raw!r}")
        return Dist("fixed", (raw,))
    if isinstance(raw, list):
        raise SpecError(f"{where}: a list is ambiguous; write {{choice = [...]}} to draw one at "
                        "random or {grid = [...]} to fly each")
    if not isinstance(raw, dict):
        raise SpecError(f"{where}: expected a value or a distribution table, got {raw!r}")
    kinds = [k for k in ("uniform", "normal", "choice", "grid") if k in raw]
    if len(kinds) != 1:
        raise SpecError(f"{where}: a distribution table needs exactly one of uniform, normal, "
                        f"choice, grid (got {', '.join(sorted(raw)) or 'none'})")
    kind = kinds[0]
    allowed = {"uniform": {"uniform"}, "normal": {"normal", "min", "max"},
               "choice": {"choice", "weights"}, "grid": {"grid"}}[kind]
    _check_keys(where, raw, allowed)
    value = raw[kind]
    if kind == "uniform":
        if not (isinstance(value, list) and len(value) == 2):
            raise SpecError(f"{where}.uniform: expected [low, high], got {value!r}")
        lo, hi = (_number(f"{where}.uniform", v) for v in value)
        if not lo < hi:
            raise SpecError(f"{where}.uniform: impossible range [{lo}, {hi}]: need low < high "
                            "(for a constant write the value itself)")
        return Dist("uniform", (lo, hi))
    if kind == "normal":
        if not (isinstance(value, list) and len(value) == 2):
            raise SpecError(f"{where}.normal: expected [mean, std], got {value!r}")
        mean, std = (_number(f"{where}.normal", v) for v in value)
        if not std > 0.0:
            raise SpecError(f"{where}.normal: std must be > 0, got {std}")
        lo = None if "min" not in raw else _number(f"{where}.min", raw["min"])
        hi = None if "max" not in raw else _number(f"{where}.max", raw["max"])
        if lo is not None and hi is not None and not lo < hi:
            raise SpecError(f"{where}: impossible range: min ({lo}) must be below max ({hi})")
        a = 0.0 if lo is None else stats.norm.cdf((lo - mean) / std)
        b = 1.0 if hi is None else stats.norm.cdf((hi - mean) / std)
        if not b - a > 1e-9:
            raise SpecError(f"{where}: impossible range: [{lo}, {hi}] lies more than 6 std from "
                            f"the mean {mean}")
        return Dist("normal", (mean, std), lo=lo, hi=hi)
    if kind == "grid" and isinstance(value, dict):
        _check_keys(f"{where}.grid", value, {"start", "stop", "num"}, required={"start", "stop", "num"})
        start, stop = _number(f"{where}.grid.start", value["start"]), _number(f"{where}.grid.stop", value["stop"])
        num = value["num"]
        if not (isinstance(num, int) and not isinstance(num, bool) and num >= 1):
            raise SpecError(f"{where}.grid.num: expected a positive integer, got {num!r}")
        if num > 1 and not start < stop:
            raise SpecError(f"{where}.grid: impossible range: start ({start}) must be below stop ({stop})")
        value = [round(float(v), 12) for v in np.linspace(start, stop, num)]
    if not (isinstance(value, list) and value):
        raise SpecError(f"{where}.{kind}: expected a non-empty list, got {value!r}")
    for v in value:
        if not (isinstance(v, (str, bool)) or _is_number(v)):
            raise SpecError(f"{where}.{kind}: values must be numbers or strings, got {v!r}")
    if len(set(map(repr, value))) != len(value):
        raise SpecError(f"{where}.{kind}: repeated values in {value!r}")
    weights = None
    if "weights" in raw:
        weights = raw["weights"]
        if not (isinstance(weights, list) and len(weights) == len(value)
                and all(_is_number(w) and w >= 0 for w in weights) and sum(weights) > 0):
            raise SpecError(f"{where}.weights: expected {len(value)} non-negative numbers with a "
                            f"positive sum, got {weights!r}")
        weights = tuple(float(w) for w in weights)
    return Dist(kind, tuple(value), weights=weights)


def check_domain(where: str, dist: Dist, decl: InputDecl) -> None:
    """Refuse a distribution that can reach values outside its input's domain."""
    if decl.values is not None:
        if dist.kind in ("uniform", "normal"):
            raise SpecError(f"{where}: takes one of {', '.join(decl.values)} (fixed, choice or "
                            f"grid), not a {dist.kind} distribution")
        bad = [v for v in dist.grid_values() if v not in decl.values]
        if bad:
            raise SpecError(f"{where}: {bad[0]!r} is not allowed; one of {', '.join(decl.values)}")
        return
    support = dist.support()
    if support is None:
        raise SpecError(f"{where}: expected numbers, got {dist.describe()}")
    if decl.integer:
        if dist.kind in ("uniform", "normal"):
            raise SpecError(f"{where}: an integer parameter takes choice or grid values, not {dist.kind}")
        bad = [v for v in dist.grid_values() if not (isinstance(v, int) or float(v).is_integer())]
        if bad:
            raise SpecError(f"{where}: {bad[0]!r} is not an integer")
    lo, hi = support
    unit = "" if decl.unit in ("-", "") else f" {decl.unit}"
    if decl.lo is not None and (lo < decl.lo or (decl.open_lo and lo <= decl.lo)):
        bound = "above" if decl.open_lo else "at least"
        raise SpecError(f"{where}: impossible range: {dist.describe()} reaches {lo}, but the value "
                        f"must be {bound} {decl.lo}{unit}")
    if decl.hi is not None and hi > decl.hi:
        raise SpecError(f"{where}: impossible range: {dist.describe()} reaches {hi}, but the value "
                        f"must be at most {decl.hi}{unit}")


def _param_input_decl(param) -> InputDecl:
    return InputDecl(param.unit, param.short, lo=param.min, hi=param.max,
                     integer=param.ptype == "INT32")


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


def _check_keys(where: str, table: dict, allowed: set, required: set = frozenset()) -> None:
    for key in table:
        if key not in allowed and where and key in SECTIONS:
            raise SpecError(f"{where}.{key}: unknown key; {key} belongs at the top level (a key "
                            "after a [table] header belongs to that table)")
        if key not in allowed:
            close = difflib.get_close_matches(key, sorted(allowed), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f" (allowed: {', '.join(sorted(allowed))})"
            raise SpecError(f"{where + '.' if where else ''}{key}: unknown key{hint}")
    for key in sorted(required - set(table)):
        raise SpecError(f"{where + '.' if where else ''}{key}: missing (required)")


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
    _check_keys("", raw, set(SECTIONS))
    for section in ("campaign", "variants", "sampling"):
        if section not in raw:
            misplaced = [k for k, v in raw.items() if isinstance(v, dict) and section in v]
            if misplaced:
                raise SpecError(f"{misplaced[0]}.{section}: unknown key; {section} belongs at the "
                                "top level (a key after a [table] header belongs to that table)")
            raise SpecError(f"{section}: missing (required)")
    camp = _table("", raw, "campaign")
    _check_keys("campaign", camp, {"name", "seed", "description"}, required={"seed"})
    name = _str("campaign.name", camp.get("name", path.stem))
    seed = _int("campaign.seed", camp["seed"])
    description = _str("campaign.description", camp.get("description", ""))

    flight = _table("", raw, "flight")
    _check_keys("flight", flight, {"params", "sim_params", "trajectory", "trajectory_options",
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
    if duration is not None and not (_is_number(duration) and duration > 0):
        raise SpecError(f"flight.duration: expected a number of seconds > 0, got {duration!r}")
    rate = flight.get("control_rate_hz")
    if rate is not None:
        decl = default_params().decl("LOOP_RATE_HZ")
        if not (_is_number(rate) and decl.min <= rate <= decl.max):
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
        _check_keys(where, vraw, {"controller", "variant", "px4_gains", "params", "set"})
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
    _check_keys("sampling", sampling, {"samples", "method"}, required={"samples"})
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
            decl = _param_input_decl(sim_decls.decl(iname))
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
    _check_keys("metrics", metrics, {"summary", "failure"})
    summary = metrics.get("summary", list(DEFAULT_SUMMARY))
    if not (isinstance(summary, list) and summary):
        raise SpecError(f"metrics.summary: expected a non-empty list of metrics, got {summary!r}")
    for m in summary:
        _str("metrics.summary", m, METRICS)
    failure = _table("metrics.", metrics, "failure")
    for m, threshold in failure.items():
        _str("metrics.failure", m, [x for x in METRICS if x != "diverged"])
        _number(f"metrics.failure.{m}", threshold)
    report = _table("", raw, "report")
    _check_keys("report", report, {"envelope", "worst", "worst_by"})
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
    _check_keys("tune", tune, {"variant", "method", "candidates", "seed", "metric", "statistic",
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
        check_domain(where, dist, _param_input_decl(decls.decl(gname)))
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


# --- sampling -----------------------------------------------------------------------------------
def unit_samples(dists: dict, n: int, method: str, seed: int) -> list[dict]:
    """Row i: {name: value} of sample i, a pure function of (dists, n, method, seed, i)."""
    sampled = [k for k, d in dists.items() if d.sampled]
    grid_names = [k for k, d in dists.items() if d.kind == "grid"]
    grid = list(itertools.product(*(dists[k].args for k in grid_names)))
    if method == "lhs" and sampled:
        generator = np.random.default_rng(np.random.SeedSequence(seed))
        design = qmc.LatinHypercube(d=len(sampled), rng=generator).random(n)
    rows = []
    for i in range(n):
        if method == "lhs":
            u = design[i] if sampled else ()
        else:
            u = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i, 0))).random(len(sampled))
        row = {}
        for k, d in dists.items():
            if d.kind == "fixed":
                row[k] = d.args[0]
            elif d.kind == "grid":
                row[k] = grid[i % len(grid)][grid_names.index(k)]
        for k, x in zip(sampled, u):
            row[k] = dists[k].from_unit(float(x))
        rows.append({k: row[k] for k in dists})
    return rows


def sim_seed(campaign_seed: int, sample: int) -> int:
    """SIM_SEED of sample ``sample`` (module docstring)."""
    state = np.random.SeedSequence(campaign_seed, spawn_key=(sample, 1)).generate_state(1)[0]
    return int(state) % SIM_SEED_MODULUS


def tune_candidates(tune: TuneSpec) -> list[tuple[str, dict]]:
    """(name, {gain: value}) of every candidate; ``base`` (the variant's own gains) first."""
    if tune.method == "grid":
        names = list(tune.gains)
        points = itertools.product(*(tune.gains[k].grid_values() for k in names))
        rows = [dict(zip(names, p)) for p in points]
    else:
        # a random or Latin-hypercube search draws grid values like choices
        dists = {k: (Dist("choice", d.args) if d.kind == "grid" else d) for k, d in tune.gains.items()}
        rows = unit_samples(dists, tune.candidates, tune.method, tune.seed)
    width = len(str(len(rows)))
    out = [("base", {})] if tune.include_base else []
    return out + [(f"c{i:0{width}d}", row) for i, row in enumerate(rows)]


# --- the flights --------------------------------------------------------------------------------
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


def _direction(inputs: dict) -> tuple[float, float, float]:
    az = math.radians(float(inputs.get("wind_toward_deg", 0.0)))
    el = math.radians(float(inputs.get("wind_elevation_deg", 0.0)))
    return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))


def wind_options(model: str, inputs: dict) -> dict:
    """make_wind options of ``model`` from the sample's wind inputs (inputs a model does not use
    are ignored; a model's own defaults fill what the spec does not give)."""
    options: dict = {}
    speed = inputs.get("wind_speed")
    has_direction = "wind_toward_deg" in inputs or "wind_elevation_deg" in inputs
    d = _direction(inputs)
    if model == "constant":
        if speed is not None or has_direction:
            s = 5.0 if speed is None else float(speed)
            options["vector"] = tuple(s * c for c in d)
    elif model == "dryden":
        if speed is not None or has_direction:
            s = 0.0 if speed is None else float(speed)
            options["mean_wind"] = tuple(s * c for c in d)
            options["airspeed"] = max(s, DRYDEN_MIN_AIRSPEED_MPS)
        if "turbulence" in inputs:
            options["intensity"] = inputs["turbulence"]
        if "turbulence_altitude_m" in inputs:
            options["altitude"] = float(inputs["turbulence_altitude_m"])
    elif model == "gust":
        if speed is not None:
            options["peak"] = float(speed)
        if has_direction:
            options["direction"] = d
        for name, option in (("gust_start_s", "first_start"), ("gust_period_s", "period"),
                             ("gust_length_s", "duration")):
            if name in inputs:
                options[option] = float(inputs[name])
    elif model == "paper":
        if speed is not None:
            options["amplitude"] = float(speed)
    return options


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
