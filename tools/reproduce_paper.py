#!/usr/bin/env python3
"""Reproduce the paper's Table 3 and figures 1-7, plus an ablation, with the in-process runner.

Flies the paper's scenario (eq 34-35 with the landing) in the conditions ideal, wind (eq 37) and
wind + noise (averaged over seeds), and the ablation variants over ideal, wind, wind_noise,
mismatch, strong_wind and harder_wind (docs/paper_corrections.md).  Prints tables, optionally writes
JSON and PNG figures.  Runs are independent and seeded, spread over worker processes.

Variants are parameter overrides (sim_bridge.harness.variants.VARIANTS) on top of --params, which is
params/paper.params by default, i.e. the paper's architecture (TRN_EN = 0: horizontal PD
guidance):
  full, nn_off, do_off, k3_off, pid, pd   the paper's architecture, inner-loop parts switched off
  trans       TRN_EN = 1: x, y flown by the translational NN + DO loop and its command filter,
              with the TRN_ gains of the parameter file (paper.params holds their declared
              defaults, our tuning; the inner loop stays Table 2's, softer in params/default.params)
  trans_pid   the same loop, gains and filter with its NN and DO off (a PID on position)
  stiff_pid   the same loop without NN and DO, stiffer: a = a_ref - 18 e_dot - 81 e - 108 int(e)
The default run is complete (9 variants x 6 conditions, 5 noise seeds: 90 flights, about 7
minutes on 2 cores); --quick flies only full, trans, trans_pid and stiff_pid (40 flights).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

from sim_bridge.harness import plots  # noqa: E402
from sim_bridge.harness.variants import VARIANTS  # noqa: E402
from flightctl.param_decls import default_params  # noqa: E402
from flightctl.params import ParamError  # noqa: E402
from flightctl.trajectory import PaperTrajectory  # noqa: E402
from sim_bridge.param_decls import default_sim_params  # noqa: E402
from sim_bridge.harness.runner import run_flight  # noqa: E402
from sim_bridge.harness.scenarios import CONDITIONS, PAPER_TABLE3, apply_condition, is_noisy  # noqa: E402
from flightctl import cli_args  # noqa: E402

MAIN_CONDITIONS = ("ideal", "wind", "wind_noise")
ABLATION_CONDITIONS = ("ideal", "wind", "wind_noise", "mismatch", "strong_wind", "harder_wind")
QUICK_VARIANTS = ("full", "trans", "trans_pid", "stiff_pid")
FIGURE_RUNS = {("full", "ideal", 0), ("full", "wind", 0), ("full", "wind_noise", 1)}
# the strong-wind comparison of the architectures (issue 7): position error over time
COMPARISON_CONDITION = "strong_wind"
COMPARISON_LABELS = {"full": "paper's architecture (full)", "trans": "trans (ours)",
                     "trans_pid": "trans_pid", "stiff_pid": "stiff_pid"}
COMPARISON_RUNS = {(v, COMPARISON_CONDITION, 0) for v in COMPARISON_LABELS}


def fly(task):
    """Worker: one flight.  task = (variant, condition, seed, ctrl, sim, duration, record)."""
    variant, condition, seed, ctrl, sim, duration, record = task
    ctrl = {**ctrl, **VARIANTS[variant]}
    ctrl, sim = apply_condition(condition, ctrl, sim, seed)
    result = run_flight(ctrl, sim, PaperTrajectory(), duration=duration, record=record)
    return (variant, condition, seed), result.summary(), (result.record if record else None)


def aggregate(summaries: list[dict], seeds: list[int]) -> dict:
    pos = [s["rmse_position"] for s in summaries]
    entry = {"rmse_position": statistics.fmean(pos),
             "rmse_xi": statistics.fmean(s["rmse_xi"] for s in summaries),
             "saturation_fraction": statistics.fmean(s["saturation_fraction"] for s in summaries),
             "diverged": any(s["diverged"] for s in summaries)}
    if len(seeds) > 1 or seeds != [0]:
        entry["seeds"] = seeds
        entry["rmse_position_std"] = statistics.stdev(pos) if len(pos) > 1 else 0.0
        entry["rmse_position_runs"] = pos
    return entry


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", default=str(ROOT / "params/paper.params"), help="flightctl parameter file")
    ap.add_argument("--sim-params", default=str(ROOT / "params/sim_paper.params"), help="sim_bridge parameter file")
    ap.add_argument("--seeds", type=cli_args.positive_count, default=5, help="noise seeds per noisy condition (default 5)")
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help="comma-separated ablation variants (full, the paper's controller, is always flown)")
    ap.add_argument("--quick", action="store_true",
                    help=f"only the variants {', '.join(QUICK_VARIANTS)} (overrides --variants)")
    ap.add_argument("--conditions", default=",".join(ABLATION_CONDITIONS),
                    help="comma-separated conditions of the ablation (full always flies Table 3's "
                         f"{', '.join(MAIN_CONDITIONS)} as well: the table is always printed)")
    ap.add_argument("--duration", type=cli_args.positive, default=None, help="flight length in s (default: the paper's 50 s)")
    ap.add_argument("--jobs", type=cli_args.positive_count, default=os.cpu_count() or 1, help="worker processes")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ap.add_argument("--figures", metavar="DIR", help="write paper-style PNG figures here")
    args = ap.parse_args(argv)
    cli_args.check_paths(ap, inputs=[("--params", args.params), ("--sim-params", args.sim_params)],
                         output_files=[("--json", args.json)], output_dirs=[("--figures", args.figures)])

    try:
        ctrl_set, sim_set = default_params(), default_sim_params()
        ctrl_set.load(args.params)
        sim_set.load(args.sim_params)
    except (ParamError, OSError) as exc:
        ap.error(f"{exc}")
    variants = list(QUICK_VARIANTS) if args.quick else [v for v in args.variants.split(",") if v]
    conditions = [c for c in args.conditions.split(",") if c]
    for name, known in (("variant", VARIANTS), ("condition", CONDITIONS)):
        for item in (variants if name == "variant" else conditions):
            if item not in known:
                ap.error(f"unknown {name} {item!r}; allowed: {', '.join(known)}")
    if args.seeds < 1:
        ap.error("--seeds must be at least 1")
    if "full" not in variants:
        variants.insert(0, "full")
    conditions = list(dict.fromkeys([*MAIN_CONDITIONS, *conditions]))

    ctrl, sim = ctrl_set.as_dict(), sim_set.as_dict()
    tasks = []
    for variant in variants:
        for condition in conditions:
            if variant != "full" and condition not in args.conditions.split(","):
                continue
            for seed in (range(1, args.seeds + 1) if is_noisy(condition) else [0]):
                record = bool(args.figures) and (variant, condition, seed) in FIGURE_RUNS | COMPARISON_RUNS
                tasks.append((variant, condition, seed, ctrl, sim, args.duration, record))

    start = time.perf_counter()
    results, records = {}, {}
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = [pool.submit(fly, t) for t in tasks]
        for done, fut in enumerate(as_completed(futures), 1):
            key, summary, record = fut.result()
            results[key] = summary
            if record is not None:
                records[key] = record
            print(f"[{done:3d}/{len(tasks)}] {key[0]:>9s} {key[1]:<12s} seed {key[2]}: "
                  f"position RMSE {summary['rmse_position']:.5f} m  ({time.perf_counter() - start:5.1f} s)",
                  file=sys.stderr, flush=True)

    def entry(variant, condition):
        keys = sorted(k for k in results if k[0] == variant and k[1] == condition)
        return aggregate([results[k] for k in keys], [k[2] for k in keys])

    report = {"conditions": {c: entry("full", c) for c in MAIN_CONDITIONS},
              "ablation": {v: {c: entry(v, c) for c in conditions
                               if any(k[0] == v and k[1] == c for k in results)} for v in variants},
              "paper_table3": PAPER_TABLE3,
              "params": {"controller": args.params, "simulator": args.sim_params},
              "wall_time_s": time.perf_counter() - start}
    print_report(report)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        cli_args.write_text_atomically(args.json, json.dumps(report, indent=2))
        print(f"wrote {args.json}", file=sys.stderr)
    if args.figures:
        write_figures(Path(args.figures), records)
    failed = any(e.get("diverged") for v in report["ablation"].values() for e in v.values())
    return 1 if failed else 0


def print_report(report: dict) -> None:
    print("\nTable 3 reproduction (variant full, position RMSE over [x, y, z], eq 36)")
    print(f"{'condition':<12} {'position RMSE [m]':>22} {'xi RMSE':>10} {'paper':>9} {'ratio':>7} {'saturated':>10}")
    for c, e in report["conditions"].items():
        pos = f"{e['rmse_position']:.5f}"
        if len(e.get("rmse_position_runs", ())) > 1:  # a spread over seeds (one seed has none)
            pos += f" ± {e['rmse_position_std']:.5f}"
        elif e.get("seeds"):
            pos += f" (seed {e['seeds'][0]})"
        paper = PAPER_TABLE3[c]
        print(f"{c:<12} {pos:>22} {e['rmse_xi']:>10.2e} {paper:>9.5f} {e['rmse_position'] / paper:>7.3f} "
              f"{100 * e['saturation_fraction']:>9.3f}%")
    conditions = list(next(iter(report["ablation"].values())).keys())
    print("\nAblation: position RMSE [m] / xi RMSE (noise entries are seed means)")
    print(f"{'variant':<10}" + "".join(f"{c:>24}" for c in conditions))
    for v, row in report["ablation"].items():
        cells = "".join(f"{row[c]['rmse_position']:>11.5f} / {row[c]['rmse_xi']:.2e}" if c in row else f"{'-':>24}"
                        for c in conditions)
        print(f"{v:<10}{cells}")
    print("\nRotor saturation [% of control steps] (* = a flight diverged)")
    print(f"{'variant':<10}" + "".join(f"{c:>13}" for c in conditions))
    for v, row in report["ablation"].items():
        cells = "".join((f"{100 * row[c]['saturation_fraction']:>12.3f}" + ("*" if row[c]["diverged"] else " "))
                        if c in row else f"{'-':>13}" for c in conditions)
        print(f"{v:<10}{cells}")
    print(f"\nwall time {report['wall_time_s']:.1f} s")


def write_figures(out: Path, records: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    comparison = {label: records[(v, COMPARISON_CONDITION, 0)] for v, label in COMPARISON_LABELS.items()
                  if (v, COMPARISON_CONDITION, 0) in records}
    if len(comparison) > 1:
        comparison_figure(comparison, out / f"{COMPARISON_CONDITION}_variants.png")
    records = {k: r for k, r in records.items() if k in FIGURE_RUNS}
    names = {("full", "ideal", 0): "ideal", ("full", "wind", 0): "wind", ("full", "wind_noise", 1): "wind_noise"}
    for key, rec in records.items():
        label = names[key]
        nice = label.replace("_", " + ")
        plots.trajectory_3d(rec, out / f"trajectory_{label}.png", f"Quadrotor trajectory ({nice})")
        plots.rotor_thrusts(rec, out / f"thrusts_{label}.png", f"Rotor thrusts ({nice})")
        plots.state_observer(rec, out / f"observer_{label}.png", f"State observer ({nice})")
        plots.disturbance_estimate(rec, out / f"disturbance_{label}.png", f"Disturbance estimate ({nice})")
    plots.tracking_errors({names[k]: r for k, r in records.items()}, out / "errors.png", "Tracking errors")
    print(f"wrote figures to {out}", file=sys.stderr)


def comparison_figure(records: dict, path: Path) -> None:
    """Position error over time per variant in the comparison condition: all of them on a log
    scale, and the translational-loop variants on a linear scale in mm."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    for i, (label, rec) in enumerate(records.items()):
        t = rec["t"][:, 0]
        error = np.linalg.norm(rec["position"] - rec["position_ref"], axis=1)
        axes[0].semilogy(t, error, lw=0.9, color=f"C{i}", label=label)
        if not label.startswith("paper"):
            axes[1].plot(t, 1e3 * error, lw=0.9, color=f"C{i}", label=label)
    axes[0].set_ylabel("|p - p_ref| [m]")
    axes[1].set_ylabel("|p - p_ref| [mm]"), axes[1].set_xlabel("t [s]")
    for a in axes:
        a.grid(True, alpha=0.3), a.legend(loc="upper right")
    fig.suptitle(f"Position error in {COMPARISON_CONDITION.replace('_', ' ')} (5 m/s steady + 5 m/s gusts every 10 s "
                 "from 15 s, docs/paper_corrections.md)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
