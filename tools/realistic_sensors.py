#!/usr/bin/env python3
"""Fly on realistic measurements (issue 9): the paper's gains, our defaults, our defaults without
learning and a PX4-style cascaded PID, on an estimator's output instead of the true state.

Every flight is the paper's 50 s mission on the in-process runner (1 kHz physics and control)
with the estimator-output sensor model of sim_bridge.sensors (presets light and typical: pose
errors, gyro noise and bias, delay), scored on the TRUE plant state.  Variants:
  paper            params/paper.params (Table 2: k1 = 200, Gamma = 60; the paper's architecture)
  default          the declared defaults (params/default.params)
  default_nolearn  the defaults with NDO_NN_EN = NDO_DO_EN = TRN_NN_EN = TRN_DO_EN = 0
  px4_pid          flightctl.control.px4_pid, gain preset "tuned" (PX4's cascade and structure,
                   its gains stiffened within PX4's ranges), on the declared vehicle
Conditions: light_wind, light_strong, typical_wind, typical_strong (sensor preset x the paper's
wind or strong_wind, docs/paper_corrections.md), seeds 1..N, mean and spread.  Delay sweep: typical noise in
the paper's wind with SIM_SNS_DELAY = 0, 2, 5, 10, 20 ms; an entry "fails" when a flight
diverged, saturated on more than 3 % of the steps or its position RMSE exceeded 0.08 m (the
typical-noise acceptance of issue 9).  The 5 ms entry is the typical_wind flight.

Output: a table on stdout, progress on stderr, --json PATH with
  {"results": {VARIANT: {CONDITION: ENTRY}}, "delay_sweep": {VARIANT: {MS: ENTRY}}}
where ENTRY has rmse_position, rmse_xi, saturation_fraction, rms_thrust_change (N per control
step, RMS over steps and rotors), diverged (any seed) as seed means, plus the per-seed runs and
the spread; --figures DIR writes position error and rotor thrusts over time, variants side by
side (seed 1 of each condition).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

from flightctl.param_decls import default_params  # noqa: E402
from flightctl.trajectory import PaperTrajectory  # noqa: E402
from sim_bridge.param_decls import default_sim_params  # noqa: E402
from sim_bridge.harness.runner import run_flight  # noqa: E402
from sim_bridge.harness.scenarios import SENSOR_CONDITIONS, apply_sensor_condition  # noqa: E402
from sim_bridge.sensors import PRESETS  # noqa: E402
from flightctl import cli_args  # noqa: E402

VARIANTS = ("paper", "default", "default_nolearn", "px4_pid")
NOLEARN = {"NDO_NN_EN": 0, "NDO_DO_EN": 0, "TRN_NN_EN": 0, "TRN_DO_EN": 0}
PX4_PRESET = "tuned"
CONDITIONS = tuple(SENSOR_CONDITIONS)
DELAYS_MS = (0, 2, 5, 10, 20)
DELAY_CONDITION = "typical_wind"
FAIL_SATURATION = 0.03   # typical-noise acceptance of issue 9
FAIL_POSITION_M = 0.08
METRICS = ("rmse_position", "rmse_xi", "saturation_fraction", "rms_thrust_change")
FIGURE_SEED = 1
FIGURE_ZOOM_S = (20.0, 21.0)  # a one-second window of the thrusts, to show the noise


def variant_setup(variant: str) -> tuple[dict, str]:
    """(controller parameters, runner controller kind) of a variant."""
    params = default_params()
    if variant == "paper":
        params.load(ROOT / "params" / "paper.params")
    elif variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; allowed: {', '.join(VARIANTS)}")
    ctrl = params.as_dict()
    if variant == "default_nolearn":
        ctrl.update(NOLEARN)
    return ctrl, ("px4_pid" if variant == "px4_pid" else "ndo")


def fly(task):
    """Worker: one flight.  task = (variant, condition, delay_ms or None, seed, duration, figure)."""
    variant, condition, delay_ms, seed, duration, figure = task
    ctrl, kind = variant_setup(variant)
    ctrl, sim = apply_sensor_condition(condition, ctrl, default_sim_params().as_dict(), seed,
                                       None if delay_ms is None else delay_ms / 1000.0)
    started = time.perf_counter()
    result = run_flight(ctrl, sim, PaperTrajectory(), duration=duration, record=figure,
                        controller=kind, px4_gains=PX4_PRESET)
    summary = {k: float(getattr(result, k)) for k in METRICS}
    summary.update(diverged=bool(result.diverged), seed=seed, duration_s=float(result.duration_s),
                   delay_ms=float(sim["SIM_SNS_DELAY"]) * 1000.0,
                   elapsed_s=time.perf_counter() - started)
    trace = None
    if figure:
        import numpy as np
        rec = result.record
        trace = {"t": rec["t"][:, 0],
                 "error": np.linalg.norm(rec["position"] - rec["position_ref"], axis=1),
                 "thrusts": rec["thrusts"]}
    return task, summary, trace


def aggregate(runs: list[dict]) -> dict:
    """Seed means of the metrics, diverged if any seed did, the spread and the runs."""
    entry = {k: statistics.fmean(r[k] for r in runs) for k in METRICS}
    entry["diverged"] = any(r["diverged"] for r in runs)
    pos = [r["rmse_position"] for r in runs]
    entry.update(rmse_position_std=statistics.stdev(pos) if len(pos) > 1 else 0.0,
                 rmse_position_min=min(pos), rmse_position_max=max(pos),
                 saturation_fraction_max=max(r["saturation_fraction"] for r in runs),
                 seeds=[r["seed"] for r in runs], delay_ms=runs[0]["delay_ms"],
                 runs=[{k: r[k] for k in (*METRICS, "diverged", "seed")} for r in runs])
    return entry


def fails(entry: dict) -> bool:
    return bool(entry["diverged"] or entry["saturation_fraction"] > FAIL_SATURATION
                or entry["rmse_position"] > FAIL_POSITION_M)


def build_report(flights: dict, variants, conditions, delays_ms) -> dict:
    """flights: {(variant, condition, delay_ms or None, seed): summary} -> the JSON report."""
    def runs(variant, condition, delay):
        return [s for (v, c, d, _), s in sorted(flights.items(), key=lambda kv: kv[0][3])
                if v == variant and c == condition and d == delay]
    results = {v: {c: aggregate(runs(v, c, None)) for c in conditions if runs(v, c, None)}
               for v in variants}
    sweep = {}
    for v in variants:
        row = {}
        for ms in delays_ms:
            r = runs(v, DELAY_CONDITION, ms)
            if r:
                e = aggregate(r)
                e["fails"] = fails(e)
                row[str(ms)] = e
        sweep[v] = row
    return {"results": results, "delay_sweep": sweep}


def first_failure(row: dict) -> str:
    for ms, e in row.items():
        if e["fails"]:
            return f"{ms} ms"
    return "none"


def first_divergence(row: dict) -> str:
    for ms, e in row.items():
        if e["diverged"]:
            return f"{ms} ms"
    return "none"


def print_report(report: dict, wall_s: float, seeds: int, duration: float) -> None:
    res, sweep = report["results"], report["delay_sweep"]
    print(f"\nRealistic sensors: {duration:g} s flights, seeds 1-{seeds} (mean ± std over seeds), "
          f"scored on the true state; px4_pid = preset {PX4_PRESET!r}")
    print(f"{'variant':<16} {'condition':<15} {'position RMSE [m]':>20} {'xi RMSE':>8} "
          f"{'saturated':>10} {'dT [N/step]':>12} {'diverged':>9}")
    for v, row in res.items():
        for c, e in row.items():
            pos = f"{e['rmse_position']:.4f} ± {e['rmse_position_std']:.4f}"
            print(f"{v:<16} {c:<15} {pos:>20} {e['rmse_xi']:>8.4f} "
                  f"{100 * e['saturation_fraction']:>9.2f}% {e['rms_thrust_change']:>12.4f} "
                  f"{sum(r['diverged'] for r in e['runs']):>5d}/{len(e['runs'])}")
    if any(sweep.values()):
        delays = list(next(r for r in sweep.values() if r).keys())
        print(f"\nDelay sweep ({DELAY_CONDITION} noise, SIM_SNS_DELAY): position RMSE [m] / saturation "
              f"[%] (* fails: diverged, saturation > {100 * FAIL_SATURATION:g} % or position > "
              f"{FAIL_POSITION_M} m)")
        print(f"{'variant':<16}" + "".join(f"{ms + ' ms':>18}" for ms in delays)
              + f"{'first fails':>13}{'diverges':>10}")
        for v, row in sweep.items():
            cells = "".join(f"{row[ms]['rmse_position']:>9.4f} /{100 * row[ms]['saturation_fraction']:>6.2f}"
                            + ("*" if row[ms]["fails"] else " ") if ms in row else f"{'-':>18}"
                            for ms in delays)
            print(f"{v:<16}{cells}{first_failure(row):>13}{first_divergence(row):>10}")
    print(f"\nwall time {wall_s:.1f} s")


def write_figures(out: Path, traces: dict, variants, conditions) -> None:
    from sim_bridge.harness.plots import _pyplot
    plt = _pyplot()
    out.mkdir(parents=True, exist_ok=True)
    for c in conditions:
        have = [v for v in variants if (v, c) in traces]
        if not have:
            continue
        fig, axes = plt.subplots(3, len(have), figsize=(4.2 * len(have), 8.5), squeeze=False,
                                 sharey="row")
        for j, v in enumerate(have):
            tr = traces[(v, c)]
            t, err, thr = tr["t"], tr["error"], tr["thrusts"]
            axes[0][j].plot(t, err, lw=0.7)
            axes[0][j].set_title(v)
            zoom = (t >= FIGURE_ZOOM_S[0]) & (t < FIGURE_ZOOM_S[1])
            for i in range(thr.shape[1]):
                axes[1][j].plot(t, thr[:, i], lw=0.4, label=f"T{i + 1}")
                axes[2][j].plot(t[zoom], thr[zoom, i], lw=0.6, label=f"T{i + 1}")
            axes[2][j].set_xlabel("t [s]")
            for a in axes[:, j]:
                a.grid(True, alpha=0.3)
        axes[0][0].set_ylabel("|p - p_ref| (true) [m]")
        axes[1][0].set_ylabel("rotor thrust [N]")
        axes[2][0].set_ylabel(f"thrust, t = {FIGURE_ZOOM_S[0]:g}-{FIGURE_ZOOM_S[1]:g} s [N]")
        axes[1][0].legend(loc="upper right", fontsize=7, ncol=4)
        fig.suptitle(f"{c.replace('_', ' ')} sensors, seed {FIGURE_SEED}")
        fig.tight_layout()
        fig.savefig(out / f"realistic_{c}.png", dpi=100)
        plt.close(fig)
    print(f"wrote figures to {out}", file=sys.stderr)


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=cli_args.positive_count, default=3, help="seeds per condition, 1..N (default 3)")
    ap.add_argument("--delay-seeds", type=cli_args.positive_count, default=1,
                    help="seeds per delay of the sweep (default 1; the 5 ms entry reuses typical_wind's)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated variants")
    ap.add_argument("--conditions", default=",".join(CONDITIONS), help="comma-separated conditions")
    ap.add_argument("--delays", default=",".join(map(str, DELAYS_MS)),
                    help="comma-separated delays of the sweep in ms ('' for none)")
    ap.add_argument("--duration", type=cli_args.positive, default=None, help="flight length in s (default 50)")
    ap.add_argument("--quick", action="store_true",
                    help="1 seed, 20 s flights, delays 0, 5, 20 ms (a smoke run: not the acceptance numbers)")
    ap.add_argument("--jobs", type=cli_args.positive_count, default=1, help="worker processes (default 1)")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ap.add_argument("--figures", metavar="DIR", help="write PNG figures here")
    args = ap.parse_args(argv)
    cli_args.check_paths(ap, output_files=[("--json", args.json)], output_dirs=[("--figures", args.figures)])

    variants = [v for v in args.variants.split(",") if v]
    conditions = [c for c in args.conditions.split(",") if c]
    try:
        delays = [int(d) for d in args.delays.split(",") if d.strip()]
    except ValueError:
        ap.error(f"--delays must be integers in ms, got {args.delays!r}")
    for name, items, known in (("variant", variants, VARIANTS), ("condition", conditions, CONDITIONS)):
        for item in items:
            if item not in known:
                ap.error(f"unknown {name} {item!r}; allowed: {', '.join(known)}")
    if args.seeds < 1 or args.delay_seeds < 1 or args.jobs < 1 or any(d < 0 for d in delays):
        ap.error("--seeds, --delay-seeds and --jobs must be >= 1, delays >= 0")
    seeds, delay_seeds, duration = args.seeds, args.delay_seeds, args.duration
    if args.quick:
        seeds, delay_seeds, duration, delays = 1, 1, duration or 20.0, [0, 5, 20]
    duration = duration or PaperTrajectory().duration

    # the 5 ms typical_wind flight of the sweep is the typical_wind flight of the same seed
    tasks, sweep_alias = {}, {}
    for v in variants:
        for c in conditions:
            for s in range(1, seeds + 1):
                tasks[(v, c, None, s)] = bool(args.figures) and s == FIGURE_SEED
        preset_ms = round(1000.0 * PRESETS[SENSOR_CONDITIONS[DELAY_CONDITION][0]].delay)
        for ms in delays:
            for s in range(1, delay_seeds + 1):
                if ms == preset_ms and (v, DELAY_CONDITION, None, s) in tasks:
                    sweep_alias[(v, DELAY_CONDITION, ms, s)] = (v, DELAY_CONDITION, None, s)
                else:
                    tasks[(v, DELAY_CONDITION, ms, s)] = False
    todo = [(*key, duration, figure) for key, figure in tasks.items()]
    key_of = {t: t[:4] for t in todo}
    for t in todo:  # the variant and condition names are checked above; fail early on a setup error
        variant_setup(t[0])

    start = time.perf_counter()
    flights, traces = {}, {}

    def collect(done, task, summary, trace):
        key = key_of[task]
        flights[key] = summary
        if trace is not None:
            traces[(key[0], key[1])] = trace
        delay = "" if key[2] is None else f" delay {key[2]} ms"
        print(f"[{done:3d}/{len(todo)}] {key[0]:<15} {key[1]:<14}{delay} seed {key[3]}: position "
              f"{summary['rmse_position']:.4f} m, saturated {100 * summary['saturation_fraction']:.2f} %"
              f"{' DIVERGED' if summary['diverged'] else ''} ({summary['elapsed_s']:.1f} s; "
              f"{time.perf_counter() - start:.0f} s)", file=sys.stderr, flush=True)

    if args.jobs == 1:
        for done, task in enumerate(todo, 1):
            collect(done, *fly(task))
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(fly, t) for t in todo]
            for done, fut in enumerate(as_completed(futures), 1):
                collect(done, *fut.result())
    for alias, key in sweep_alias.items():
        flights[alias] = flights[key]

    report = build_report(flights, variants, conditions, delays)
    wall = time.perf_counter() - start
    print_report(report, wall, seeds, duration)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        cli_args.write_text_atomically(args.json, json.dumps(report, indent=2))
        print(f"wrote {args.json}", file=sys.stderr)
    if args.figures:
        write_figures(Path(args.figures), traces, variants, conditions)
    return 0


if __name__ == "__main__":
    sys.exit(main())
