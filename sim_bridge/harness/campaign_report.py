"""What a campaign writes: the per-flight CSV, the per-variant summary, the tuning ranking and the
best ``.params`` file, and the figures (RMSE distributions, the envelope, the worst flights).

Everything here is a function of the plan and the stored results only, in plan order, so two
runs of the same spec give byte-identical CSV files wherever and in whatever order they flew.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from flightctl.param_decls import default_params

from .campaign_plan import Flight
from .campaign_spec import METRICS, CampaignSpec

ENVELOPE_MAX_LEVELS = 20  # an envelope input with more distinct values is binned
ENVELOPE_BINS = 10


# --- per-flight table -----------------------------------------------------------------------------
def failed(metrics: dict, failure: dict) -> bool:
    """A flight fails when it diverged or a metric exceeds its failure threshold (a missing
    touchdown speed, no ground contact, exceeds nothing)."""
    if metrics["diverged"]:
        return True
    for name, threshold in failure.items():
        v = metrics.get(name)
        if v is not None and not (v <= threshold):  # NaN counts as failing; None does not
            return True
    return False


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def flight_rows(spec: CampaignSpec, flights: list[Flight], done: dict, gains: dict) -> list[dict]:
    """One row per finished flight, in plan order: variant, sample, sim_seed, tuned gains, the
    inputs, the metrics and whether it failed."""
    gain_names = list(dict.fromkeys(k for g in gains.values() for k in g))
    rows = []
    for f in flights:
        result = done.get(f.key)
        if result is None:
            continue
        m = result["metrics"]
        row = {"variant": f.variant, "sample": f.sample, "sim_seed": f.sim_seed}
        row.update({k: f.ctrl[k] for k in gain_names})
        row.update(f.inputs)
        row.update({k: m[k] for k in METRICS})
        row["failed"] = failed(m, spec.failure)
        rows.append(row)
    return rows


def write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        path.write_text("", encoding="utf-8")
        return
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(rows[0].keys())
        for row in rows:
            writer.writerow(_cell(v) for v in row.values())
    tmp.replace(path)


# --- statistics -----------------------------------------------------------------------------------
def statistic(values, name: str) -> float:
    """median | mean | max | pNN of the finite-or-infinite values (None / NaN dropped)."""
    x = np.array([v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))],
                 dtype=float)
    if x.size == 0:
        return math.nan
    if name == "median":
        value = np.percentile(x, 50.0)
    elif name == "mean":
        value = np.mean(x)
    elif name == "max":
        value = np.max(x)
    elif name.startswith("p"):
        value = np.percentile(x, float(name[1:]))
    else:
        raise ValueError(f"unknown statistic {name!r}")
    return math.inf if math.isnan(value) else float(value)  # inf - inf inside an interpolation


def summary_rows(spec: CampaignSpec, rows: list[dict], variants: list[str]) -> list[dict]:
    """Per variant: flights, failures, failure rate, divergences, and median / p95 / max of each
    summary metric."""
    out = []
    for v in variants:
        mine = [r for r in rows if r["variant"] == v]
        n = len(mine)
        fails = sum(r["failed"] for r in mine)
        row = {"variant": v, "flights": n, "failed": fails,
               "failure_rate": fails / n if n else math.nan,
               "diverged": sum(bool(r["diverged"]) for r in mine)}
        for metric in spec.summary_metrics:
            if metric == "diverged":
                continue
            values = [r[metric] for r in mine]
            for stat in ("median", "p95", "max"):
                row[f"{metric}_{stat}"] = statistic(values, stat)
        out.append(row)
    return out


def markdown_table(rows: list[dict]) -> str:
    if not rows:
        return "(no flights)\n"
    keys = list(rows[0])

    def fmt(v):
        if isinstance(v, float):
            return "" if math.isnan(v) else f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# --- tuning -----------------------------------------------------------------------------------------
def rank_candidates(spec: CampaignSpec, rows: list[dict], candidates: list[str],
                    gains: dict) -> list[dict]:
    """Candidates best first by the tune statistic of the tune metric over the disturbance set
    (a diverged flight counts as infinitely bad), then by failure rate, then by the median."""
    tune = spec.tune
    ranked = []
    for c in candidates:
        mine = [r for r in rows if r["variant"] == c]
        if not mine:
            continue
        n = len(mine)
        fails = sum(r["failed"] for r in mine)
        values = [math.inf if r["diverged"] else r[tune.metric] for r in mine]
        value = fails / n if tune.statistic == "failure_rate" else statistic(values, tune.statistic)
        ranked.append({"candidate": c, **{k: gains[c].get(k) for k in tune.gains},
                       "flights": n, "failure_rate": fails / n,
                       f"{tune.metric}_{tune.statistic}": value,
                       f"{tune.metric}_median": statistic(values, "median")})
    key = f"{tune.metric}_{tune.statistic}"
    ranked.sort(key=lambda r: (r[key], r["failure_rate"], r[f"{tune.metric}_median"], r["candidate"]))
    for i, r in enumerate(ranked, 1):
        r["rank"] = i
    return [{"rank": r.pop("rank"), **r} for r in ranked]


def write_best_params(spec: CampaignSpec, ranked: list[dict], controllers: dict, path: Path,
                      command: str) -> dict:
    """Write the best candidate's controller parameters as a QGC ``.params`` file whose comment
    says how it was found (``command``: the command line that finds it again); return the best
    row."""
    tune = spec.tune
    best = ranked[0]
    key = f"{tune.metric}_{tune.statistic}"
    base = next((r for r in ranked if r["candidate"] == "base"), None)
    variant = spec.variants[tune.variant]
    param_set = default_params()
    param_set.update(controllers[best["candidate"]])
    gains = ", ".join(f"{k} = {best[k]:.6g}" if isinstance(best[k], float) else f"{k} = {best[k]}"
                      for k in tune.gains)
    header = [
        f"Best gains of a {tune.method} search: {command}",
        f"campaign {spec.name!r}, fingerprint {spec.fingerprint('tune')}, search seed {tune.seed}",
        f"searched {', '.join(tune.gains)} over {len([r for r in ranked if r['candidate'] != 'base'])}"
        f" candidates from variant {tune.variant!r} ({variant.base}, {variant.params_path.name})",
        f"each flown on the same {tune.samples} disturbance samples (seed {spec.seed},"
        f" {spec.method} sampling; {spec.trajectory} trajectory,"
        f" {spec.duration or 'full'} s at {spec.control_rate_hz or 'LOOP_RATE_HZ'} Hz)",
        f"ranked by the {tune.statistic} of {tune.metric} (diverged flights count as infinite),"
        f" then failure rate",
        f"best {best['candidate']}: {gains}: {tune.statistic} {best[key]:.6g},"
        f" failure rate {best['failure_rate']:.3g}"
        + (f"; the starting gains: {base[key]:.6g}, failure rate {base['failure_rate']:.3g}" if base else ""),
    ]
    if spec.control_rate_hz:
        header.append(f"LOOP_RATE_HZ = {spec.control_rate_hz:g} is the control rate it was flown at "
                      "(flight.control_rate_hz)")
    param_set.save_qgc(path, header="\n".join(header))
    return best


# --- figures ------------------------------------------------------------------------------------------
def _label(name: str) -> str:
    """An input's name with its unit, for axes."""
    from .campaign_inputs import INPUTS
    from ..param_decls import default_sim_params

    sim = default_sim_params()
    unit = INPUTS[name].unit if name in INPUTS else (sim.decl(name).unit if name in sim else "-")
    return name if unit in ("-", "") else f"{name} [{unit}]"


def _unit(name: str) -> str:
    label = _label(name)
    return label[label.index("[") + 1:-1] if "[" in label else ""


MARKERS = "os^vD<>"


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _finite(values) -> np.ndarray:
    x = np.array([v for v in values if v is not None], dtype=float)
    return x[np.isfinite(x)]


def rmse_distributions(rows: list[dict], variants: list[str], path: Path, title: str) -> None:
    """Empirical CDFs of position and xi RMSE per variant (log x), with median and p95 marked."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, metric, label in ((axes[0], "rmse_position", "position RMSE [m]"),
                              (axes[1], "rmse_xi", "xi RMSE")):
        for i, v in enumerate(variants):
            x = np.sort(_finite(r[metric] for r in rows if r["variant"] == v))
            if x.size == 0:
                continue
            y = np.arange(1, x.size + 1) / x.size
            ax.step(x, y, where="post", color=f"C{i}", lw=1.4,
                    label=f"{v}: median {np.median(x):.3g}, p95 {np.percentile(x, 95):.3g}")
            ax.axvline(np.percentile(x, 95), color=f"C{i}", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlabel(label), ax.set_ylabel("fraction of flights")
        ax.grid(True, which="both", alpha=0.3), ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _levels(values: np.ndarray, discrete: bool):
    """(centres, index of each value's level) for the envelope's x axis."""
    unique = np.unique(values)
    if discrete or unique.size <= ENVELOPE_MAX_LEVELS:
        return unique, np.searchsorted(unique, values)
    edges = np.linspace(values.min(), values.max(), ENVELOPE_BINS + 1)
    index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, ENVELOPE_BINS - 1)
    return 0.5 * (edges[:-1] + edges[1:]), index


def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return math.nan, math.nan
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def envelope(spec: CampaignSpec, rows: list[dict], variants: list[str], path: Path, title: str) -> None:
    """Failure rate (with 95 % Wilson intervals) and median / p95 position RMSE per variant
    against the envelope input (usually the wind speed).  The variants' points are set slightly
    apart along x so that equal rates stay visible."""
    plt = _pyplot()
    name = spec.envelope
    discrete = spec.inputs[name].kind in ("grid", "choice")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    n_variants = max(1, len(variants))
    handles = []
    for i, v in enumerate(variants):
        mine = [r for r in rows if r["variant"] == v]
        if not mine:
            continue
        x = np.array([float(r[name]) for r in mine])
        centres, index = _levels(x, discrete)
        step = float(np.min(np.diff(centres))) if len(centres) > 1 else 1.0
        dodge = (i - (n_variants - 1) / 2) * 0.12 * step / max(1, n_variants - 1) * 2
        fails = np.array([bool(r["failed"]) for r in mine])
        rmse = np.array([r["rmse_position"] for r in mine], dtype=float)
        rate, lo, hi, med, p95 = [], [], [], [], []
        for j in range(len(centres)):
            sel = index == j
            n, k = int(sel.sum()), int(fails[sel].sum())
            rate.append(k / n if n else math.nan)
            a, b = _wilson(k, n)
            lo.append(a), hi.append(b)
            med.append(np.median(rmse[sel]) if n else math.nan)
            p95.append(np.percentile(rmse[sel], 95) if n else math.nan)
        rate, lo, hi = np.array(rate), np.array(lo), np.array(hi)
        marker = MARKERS[i % len(MARKERS)]
        line = axes[0].errorbar(centres + dodge, rate, yerr=[rate - lo, hi - rate], fmt="-",
                                marker=marker, color=f"C{i}", lw=1.3, ms=5, mfc="none",
                                elinewidth=0.8, capsize=2, label=v)
        handles.append(line)
        axes[1].plot(centres, p95, "-", marker=marker, color=f"C{i}", lw=1.4, ms=5, mfc="none")
        axes[1].plot(centres, med, "--", color=f"C{i}", lw=1.0)
    crit = ["diverged"] + [f"{k} > {t:g}" for k, t in spec.failure.items()]
    axes[0].set_ylim(-0.03, 1.03)
    axes[0].set_ylabel("failure rate (95 % Wilson interval)")
    axes[0].set_title("failed: " + " or ".join(crit), fontsize=9)
    axes[1].set_ylabel("position RMSE [m]"), axes[1].set_yscale("log")
    axes[1].set_title("solid: p95, dashed: median", fontsize=9)
    for ax in axes:
        ax.set_xlabel(_label(name)), ax.grid(True, which="both", alpha=0.3)
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=9,
               frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def worst_flights(spec: CampaignSpec, flights: list[Flight], done: dict, variants: list[str]) -> list[Flight]:
    """The ``report.worst`` flights of each variant by ``report.worst_by`` (diverged first)."""
    by_variant = {}
    for f in flights:
        if f.key in done:
            by_variant.setdefault(f.variant, []).append(f)

    def badness(f):
        m = done[f.key]["metrics"]
        v = m[spec.worst_by]
        v = -math.inf if v is None or (isinstance(v, float) and math.isnan(v)) else v
        return (not m["diverged"], -v, f.sample)

    return [f for v in variants for f in sorted(by_variant.get(v, []), key=badness)[:spec.worst]]


def worst_figure(spec: CampaignSpec, worst: list[Flight], done: dict, traces: dict,
                 variants: list[str], path: Path, title: str) -> None:
    """Per variant: the worst flights' x-y tracks against the reference, and their error in time."""
    plt = _pyplot()
    rows = [v for v in variants if any(f.variant == v for f in worst)]
    if not rows:
        return
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 3.6 * len(rows)), squeeze=False)
    for r, v in enumerate(rows):
        ax_xy, ax_e = axes[r]
        for j, f in enumerate(x for x in worst if x.variant == v):
            tr = traces.get(f.key)
            if tr is None:
                continue
            m = done[f.key]["metrics"]
            if j == 0:
                ax_xy.plot(tr["position_ref"][:, 0], tr["position_ref"][:, 1], "k--", lw=1, label="reference")
            wind = f.inputs.get(spec.envelope) if spec.envelope else None
            unit = _unit(spec.envelope) if spec.envelope else ""
            label = (f"#{f.sample}" + (f" {spec.envelope} {wind:.3g} {unit}" if isinstance(wind, float) else "")
                     + f": max {m['max_error']:.2f} m" + (" DIVERGED" if m["diverged"] else ""))
            ax_xy.plot(tr["position"][:, 0], tr["position"][:, 1], color=f"C{j}", lw=1.1, label=label)
            ax_e.plot(tr["t"], tr["error"], color=f"C{j}", lw=1.1, label=label)
        ax_xy.set_aspect("equal", adjustable="datalim")
        ax_xy.set_xlabel("x (north) [m]"), ax_xy.set_ylabel("y (west) [m]")
        ax_xy.set_title(f"{v}: worst {spec.worst} by {spec.worst_by}", fontsize=10)
        ax_e.set_xlabel("t [s]"), ax_e.set_ylabel("|p - p_ref| [m]")
        for ax in (ax_xy, ax_e):
            ax.grid(True, alpha=0.3), ax.legend(fontsize=7)
        for name, threshold in spec.failure.items():
            if name == "max_error":
                ax_e.axhline(threshold, color="r", lw=0.8, ls=":")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def tune_figure(spec: CampaignSpec, ranked: list[dict], path: Path, title: str) -> None:
    """The tune statistic over the searched gains (a scatter for two gains, ranked bars otherwise)."""
    plt = _pyplot()
    tune = spec.tune
    key = f"{tune.metric}_{tune.statistic}"
    names = list(tune.gains)
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    values = np.array([r[key] for r in ranked], dtype=float)
    finite = values[np.isfinite(values)]
    if len(names) == 2:
        x = [r[names[0]] for r in ranked]
        y = [r[names[1]] for r in ranked]
        c = np.where(np.isfinite(values), values, finite.max() if finite.size else 1.0)
        sc = ax.scatter(x, y, c=c, cmap="viridis_r", s=60, edgecolors="k", linewidths=0.4)
        fig.colorbar(sc, ax=ax, label=f"{tune.statistic} {tune.metric}")
        for r, xi, yi in zip(ranked, x, y):
            if not math.isfinite(r[key]):
                ax.plot(xi, yi, "rx", ms=9)
            if r["candidate"] == "base":
                ax.plot(xi, yi, "s", mfc="none", mec="k", ms=13, label="starting gains")
        ax.plot(x[0], y[0], "*", color="r", ms=18, mec="k", label=f"best ({ranked[0]['candidate']})")
        ax.set_xlabel(names[0]), ax.set_ylabel(names[1]), ax.legend(fontsize=8)
    else:
        labels = [r["candidate"] for r in ranked]
        ax.barh(range(len(ranked)), np.where(np.isfinite(values), values, 0.0), color="C0")
        ax.set_yticks(range(len(ranked)), labels, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel(f"{tune.statistic} {tune.metric}")
    ax.grid(True, alpha=0.3)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
