"""Campaign inputs: what a spec may vary, the distributions it draws them from, and the draws.

Part of the campaign spec (sim_bridge/harness/campaign_spec.py has the file format and the seed
rules): the declared inputs (:data:`INPUTS`, plus any ``SIM_`` parameter), a distribution per
input (:class:`Dist`, parsed by :func:`parse_dist` and checked against the input's domain by
:func:`check_domain`), and the samples (:func:`unit_samples`, :func:`sim_seed`,
:func:`tune_candidates`): each a pure function of (spec, sample index).
"""
from __future__ import annotations

import difflib
import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy import stats
from scipy.stats import qmc

from ..wind import W20_KNOTS, WIND_MODELS

SIM_SEED_MODULUS = 1_000_001  # SIM_SEED is declared 0 .. 1000000
SECTIONS = ("campaign", "flight", "variants", "sampling", "inputs", "metrics", "report", "tune")  # of a spec


class SpecError(ValueError):
    """A campaign spec that cannot be flown: ``file: key: reason``."""


def check_keys(where: str, table: dict, allowed: set, required: set = frozenset()) -> None:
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
        if all(is_number(v) for v in values):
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


def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def number(where: str, v, what: str = "a finite number") -> float:
    if not is_number(v):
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
    check_keys(where, raw, allowed)
    value = raw[kind]
    if kind == "uniform":
        if not (isinstance(value, list) and len(value) == 2):
            raise SpecError(f"{where}.uniform: expected [low, high], got {value!r}")
        lo, hi = (number(f"{where}.uniform", v) for v in value)
        if not lo < hi:
            raise SpecError(f"{where}.uniform: impossible range [{lo}, {hi}]: need low < high "
                            "(for a constant write the value itself)")
        return Dist("uniform", (lo, hi))
    if kind == "normal":
        if not (isinstance(value, list) and len(value) == 2):
            raise SpecError(f"{where}.normal: expected [mean, std], got {value!r}")
        mean, std = (number(f"{where}.normal", v) for v in value)
        if not std > 0.0:
            raise SpecError(f"{where}.normal: std must be > 0, got {std}")
        lo = None if "min" not in raw else number(f"{where}.min", raw["min"])
        hi = None if "max" not in raw else number(f"{where}.max", raw["max"])
        if lo is not None and hi is not None and not lo < hi:
            raise SpecError(f"{where}: impossible range: min ({lo}) must be below max ({hi})")
        a = 0.0 if lo is None else stats.norm.cdf((lo - mean) / std)
        b = 1.0 if hi is None else stats.norm.cdf((hi - mean) / std)
        if not b - a > 1e-9:
            raise SpecError(f"{where}: impossible range: [{lo}, {hi}] lies more than 6 std from "
                            f"the mean {mean}")
        return Dist("normal", (mean, std), lo=lo, hi=hi)
    if kind == "grid" and isinstance(value, dict):
        check_keys(f"{where}.grid", value, {"start", "stop", "num"}, required={"start", "stop", "num"})
        start, stop = number(f"{where}.grid.start", value["start"]), number(f"{where}.grid.stop", value["stop"])
        num = value["num"]
        if not (isinstance(num, int) and not isinstance(num, bool) and num >= 1):
            raise SpecError(f"{where}.grid.num: expected a positive integer, got {num!r}")
        if num > 1 and not start < stop:
            raise SpecError(f"{where}.grid: impossible range: start ({start}) must be below stop ({stop})")
        value = [round(float(v), 12) for v in np.linspace(start, stop, num)]
    if not (isinstance(value, list) and value):
        raise SpecError(f"{where}.{kind}: expected a non-empty list, got {value!r}")
    for v in value:
        if not (isinstance(v, (str, bool)) or is_number(v)):
            raise SpecError(f"{where}.{kind}: values must be numbers or strings, got {v!r}")
    if len(set(map(repr, value))) != len(value):
        raise SpecError(f"{where}.{kind}: repeated values in {value!r}")
    weights = None
    if "weights" in raw:
        weights = raw["weights"]
        if not (isinstance(weights, list) and len(weights) == len(value)
                and all(is_number(w) and w >= 0 for w in weights) and sum(weights) > 0):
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


def param_input_decl(param) -> InputDecl:
    return InputDecl(param.unit, param.short, lo=param.min, hi=param.max,
                     integer=param.ptype == "INT32")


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


def tune_candidates(tune) -> list[tuple[str, dict]]:
    """(name, {gain: value}) of every candidate of a campaign_spec.TuneSpec; ``base`` (the variant's
    own gains) first."""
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


