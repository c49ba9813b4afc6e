"""Monte Carlo campaigns: over which envelope of winds, gusts, model errors and seeds does a gain set
hold, and how does it compare with the baseline?  Flies thousands of in-process flights on Dask.

``python -m sim_bridge.harness.campaign SPEC.toml`` (or ``flightctl campaign SPEC.toml``) reads the spec
(sim_bridge/harness/campaign_spec.py documents it, with campaign_inputs.py, campaign_wind.py and campaign_plan.py; campaigns/ has two examples), checks it completely,
then flies every variant on every disturbance sample on a dask.distributed LocalCluster (one
single-threaded worker process per core, closed at the end) or, with ``--scheduler``, on an
existing Dask cluster.  Each result is appended to ``OUT/results.jsonl`` as it arrives; running
the same command again resumes, flying only what is missing.  When every flight is done it writes
``flights.csv`` (one row per flight: inputs and metrics), ``summary.csv`` / ``summary.md`` (per
variant: failure rate, median / p95 / max of the metrics) and the figures
``rmse_distributions.png``, ``envelope.png`` and ``worst_flights.png``.  ``--tune`` searches the
``[tune]`` gains instead, ranks them over the same disturbance set and writes ``best.params``.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import time
from pathlib import Path

from flightctl import cli_args

from . import campaign_report as report
from .campaign_run import ResultsFileError, ResultStore, Progress, dask_client, fly_all, fly_traces
from .campaign_inputs import SpecError, input_help
from .campaign_plan import plan
from .campaign_spec import METRIC_DOCS, load_spec

EXIT_SPEC, EXIT_FLIGHT_ERRORS, EXIT_INTERRUPTED = 2, 1, 130

EPILOG = f"""\
spec (TOML; unknown keys and impossible ranges are refused with the file and key):
  [campaign]  seed (required), name, description
  [flight]    params, sim_params (paths relative to the spec; default params/paper.params,
              params/sim_paper.params), trajectory ("paper"), trajectory_options, duration [s],
              control_rate_hz, start ("air" | "ground")
  [variants]  a list of flightctl variants, or name = {{variant, params, set = {{NAME = value}}}}
              or name = {{controller = "px4_pid", px4_gains = "tuned" | "px4", params, set}}
  [sampling]  samples (every variant flies each), method ("random" | "lhs")
  [inputs]    name = value | {{uniform = [lo, hi]}} | {{normal = [mean, std], min, max}}
              | {{choice = [...], weights = [...]}} | {{grid = [...]}} | {{grid = {{start, stop, num}}}}
  [metrics]   summary = [metrics], failure = {{metric = threshold}} (diverged always fails)
  [report]    envelope (input on the envelope's x axis), worst (flights per variant), worst_by
  [tune]      variant, method ("grid" | "random" | "lhs"), candidates, seed, metric,
              statistic ("median" | "mean" | "max" | "failure_rate" | "p95" ...), samples,
              include_base, gains = {{NAME = distribution}}

inputs:
{input_help()}

metrics:
""" + "\n".join(f"  {k:<20} {v}" for k, v in METRIC_DOCS.items()) + """

seeds: sample i draws from numpy SeedSequence(seed, spawn_key=(i, 0)) (or row i of a seeded Latin
hypercube) and flies with SIM_SEED from SeedSequence(seed, spawn_key=(i, 1)): results do not
depend on where or in what order flights run.

exit status: 0 done (or stopped by --limit), 1 some flights raised, 2 bad spec or results file,
130 interrupted (run the same command again to resume).
"""


def build_parser() -> argparse.ArgumentParser:
    ap = cli_args.ArgumentParser(
        prog="flightctl campaign",
        description="Monte Carlo campaigns on the in-process simulator, on Dask: fly every\n"
                    "controller variant of SPEC over sampled winds, gusts, model errors, initial\n"
                    "offsets and seeds; write a CSV row per flight, a summary per variant and\n"
                    "figures (RMSE distributions, failure rate against wind speed, the worst\n"
                    "flights); resume an interrupted campaign; search gains with --tune.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("spec", metavar="SPEC.toml", help="campaign spec (see below; examples in campaigns/)")
    ap.add_argument("--out", metavar="DIR", help="output directory (default out/campaigns/<spec file stem>, "
                    "with _tune for --tune); holds results.jsonl, the resume point")
    ap.add_argument("--scheduler", metavar="tcp://HOST:PORT", type=cli_args.scheduler_address,
                    help="run on this existing Dask scheduler instead of a LocalCluster")
    ap.add_argument("--workers", type=cli_args.positive_count, metavar="N",
                    help="LocalCluster worker processes (default: one per core)")
    ap.add_argument("--tune", action="store_true", help="search the [tune] gains and write best.params")
    ap.add_argument("--samples", type=cli_args.positive_count, metavar="N", help="fly N disturbance samples instead of "
                    "[sampling] samples (and [tune] samples): a smaller run of the same spec")
    ap.add_argument("--candidates", type=cli_args.positive_count, metavar="N", help="with --tune: N candidates instead "
                    "of [tune] candidates (random and lhs searches)")
    ap.add_argument("--fresh", action="store_true", help="discard the results already in --out")
    ap.add_argument("--limit", type=cli_args.count, metavar="N", help="fly at most N new flights, then stop "
                    "(run again to continue)")
    ap.add_argument("--check", action="store_true", help="check the spec, print the plan, fly nothing")
    ap.add_argument("--no-figures", action="store_true", help="write the tables only")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def _log(*parts) -> None:
    print(*parts, file=sys.stderr, flush=True)


def _error(text: str) -> None:
    _log(f"flightctl campaign: error: {text}")


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.workers is not None and args.scheduler:
        _error("--workers sizes the LocalCluster; an existing --scheduler has its own workers")
        return EXIT_SPEC
    try:
        spec = load_spec(args.spec, samples=args.samples, candidates=args.candidates)
        flights, gains = plan(spec, tune=args.tune)
    except SpecError as e:
        _error(str(e))
        return EXIT_SPEC
    mode = "tune" if args.tune else "compare"
    variants = list(dict.fromkeys(f.variant for f in flights))
    samples = len(flights) // len(variants)
    out = Path(args.out) if args.out else Path("out/campaigns") / (spec.path.stem + ("_tune" if args.tune else ""))
    try:
        cli_args.check_output_dir("--out", out)
    except cli_args.UsageError as e:
        _error(str(e))
        return EXIT_SPEC
    what = "candidates" if args.tune else "variants"
    intro = (f"campaign {spec.name!r} ({mode}, fingerprint {spec.fingerprint(mode)}): "
             f"{len(variants)} {what} x {samples} samples = {len(flights)} flights")
    if args.check:
        print(intro)
        if args.tune:
            print(f"  {what}: {', '.join(variants)}")
        else:
            for name, v in spec.variants.items():
                print(f"  variant {name}: {v.base}, {v.params_path.name}"
                      + (f", set {v.overrides}" if v.overrides else ""))
        for name, dist in spec.inputs.items():
            print(f"  {name} = {dist.describe()}")
        if args.tune:
            tune = spec.tune
            print(f"  tune: {tune.method} search of {len(gains) - tune.include_base} candidates from "
                  f"{tune.variant!r}, ranked by the {tune.statistic} of {tune.metric}")
            for name, dist in tune.gains.items():
                print(f"    {name} = {dist.describe()}")
        print(f"  output: {out}")
        return 0

    # Ctrl-C and kill PID stop cleanly, as flightctl and sim_bridge do: installed explicitly, since
    # a process started in the background by a non-interactive shell inherits SIGINT ignored
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _raise_interrupt)
    started = time.monotonic()
    store = None
    run = {"flown": 0}  # what runs.jsonl records of this run
    out_existed, new_store = out.exists(), args.fresh or not (out / "results.jsonl").exists()
    try:
        store = ResultStore(out / "results.jsonl", {"campaign": spec.name, "mode": mode,
                                                    "fingerprint": spec.fingerprint(mode),
                                                    "spec": str(spec.path), "flights": len(flights)},
                            fresh=args.fresh)
        before = sum(f.key in store.done for f in flights)
        _log(intro + (f"; {before} already in {store.path}" if before else ""))
        if store.dropped:
            _log(f"  dropped {store.dropped} unfinished line at the end of {store.path}")
        errors, traces = [], {}
        if before < len(flights) or not args.no_figures:
            stack = contextlib.ExitStack()
            try:
                client = stack.enter_context(dask_client(args.scheduler, args.workers, log=_log))
            except (OSError, TimeoutError, ValueError) as e:
                what = f"--scheduler {args.scheduler}: cannot connect" if args.scheduler else "no LocalCluster"
                _error(f"{what}: {e}")
                store.close()
                if new_store:  # leave nothing behind but what was there
                    store.path.unlink(missing_ok=True)
                    if not out_existed and not any(out.iterdir()):
                        out.rmdir()
                store = None
                return EXIT_SPEC
            with stack:
                run["cluster_s"] = time.monotonic() - started
                run["workers"] = len(client.scheduler_info().get("workers", {}))
                progress = Progress(len(flights), before, enabled=not args.quiet)
                mark = time.monotonic()
                try:
                    errors = fly_all(client, flights, store, progress, limit=args.limit)
                finally:
                    progress.close()
                    run["flights_s"] = time.monotonic() - mark
                    run["flown"] = sum(f.key in store.done for f in flights) - before
                if run["flown"]:
                    _log(f"flew {run['flown']} flights in {run['flights_s']:.1f} s on "
                         f"{run['workers']} workers ({run['flights_s'] * run['workers'] / run['flown']:.2f}"
                         " worker-s per flight)")
                if _complete(flights, store) and not args.no_figures:
                    mark = time.monotonic()
                    shown = _figure_variants(spec, flights, store.done, gains, args.tune)
                    worst = report.worst_flights(spec, flights, store.done, shown)
                    traces = fly_traces(client, worst, store.done, log=_log)
                    run["traces"], run["traces_s"] = len(worst), time.monotonic() - mark
        _check_code_versions(flights, store.done)
        for flight, text in errors[:5]:
            _log(f"error: flight {flight.key}: {text}")
        if errors:
            _log(f"error: {len(errors)} flights raised (not stored; a rerun retries them)")
        if not _complete(flights, store):
            left = len(flights) - sum(f.key in store.done for f in flights)
            _log(f"{left} flights still to fly; run the same command again to continue "
                 "(the tables and figures are written once every flight is stored)")
            return EXIT_FLIGHT_ERRORS if errors else 0
        _write_outputs(spec, flights, store.done, gains, out, args, traces)
        run["complete"] = True
        return EXIT_FLIGHT_ERRORS if errors else 0
    except ResultsFileError as e:
        _error(str(e))
        return EXIT_SPEC
    except KeyboardInterrupt:
        n = 0 if store is None else sum(f.key in store.done for f in flights)
        run["interrupted"] = True
        _log(f"\ninterrupted: {n} of {len(flights)} flights are stored in {out / 'results.jsonl'}; "
             "run the same command again to resume")
        return EXIT_INTERRUPTED
    finally:
        if store is not None:
            store.close()
            _record_run(out, store, flights, run, time.monotonic() - started, args)


def _complete(flights, store: ResultStore) -> bool:
    return all(f.key in store.done for f in flights)


def _check_code_versions(flights, done: dict) -> None:
    """Warn when the stored results of this campaign were flown by more than one version of the
    code (campaign_run.code_version): the table then mixes them."""
    versions = {}
    for f in flights:
        if f.key in done:
            code = done[f.key].get("code", "unknown")
            versions[code] = versions.get(code, 0) + 1
    if len(versions) > 1:
        counts = ", ".join(f"{n} by {code}" for code, n in sorted(versions.items(), key=lambda x: -x[1]))
        _log(f"warning: the stored flights were flown by {len(versions)} versions of the code "
             f"({counts}): it changed between runs, or workers started before a change; the "
             "tables mix them (--fresh flies everything again with one)")


def _figure_variants(spec, flights, done, gains, tune: bool) -> list[str]:
    """Variants the figures show: all of them, or for a tuning run the starting gains and the best."""
    variants = list(dict.fromkeys(f.variant for f in flights))
    if not tune:
        return variants
    rows = report.flight_rows(spec, flights, done, gains)
    ranked = report.rank_candidates(spec, rows, variants, gains)
    return list(dict.fromkeys(["base", ranked[0]["candidate"]] if "base" in variants
                              else [ranked[0]["candidate"]]))


def _record_run(out: Path, store: ResultStore, flights, run: dict, wall: float, args) -> None:
    """Append this run's timing to OUT/runs.jsonl: wall time of the whole command, of starting
    the cluster, of the flights, of re-flying the worst flights; flights flown and stored."""
    stored = [store.done[f.key] for f in flights if f.key in store.done]
    entry = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), "wall_s": round(wall, 3),
             "scheduler": args.scheduler, "workers_asked": args.workers,
             **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in run.items()},
             "stored": len(stored),
             "flight_compute_s_all_stored": round(sum(r.get("elapsed_s", 0.0) for r in stored), 3)}
    with open(out / "runs.jsonl", "a", encoding="utf-8") as f:
        f.write(json.dumps(entry) + "\n")


def _write_outputs(spec, flights, done, gains, out: Path, args, traces: dict) -> None:
    variants = list(dict.fromkeys(f.variant for f in flights))
    rows = report.flight_rows(spec, flights, done, gains)
    report.write_csv(out / "flights.csv", rows)
    summary = report.summary_rows(spec, rows, variants)
    report.write_csv(out / "summary.csv", summary)
    table = report.markdown_table(summary)
    (out / "summary.md").write_text(table, encoding="utf-8")
    written = ["flights.csv", "summary.csv", "summary.md"]
    shown = variants
    if args.tune:
        ranked = report.rank_candidates(spec, rows, variants, gains)
        report.write_csv(out / "tune.csv", ranked)
        controllers = {f.variant: f.ctrl for f in flights}
        command = " ".join(["flightctl campaign", args.spec, "--tune"]
                           + [f"--{k} {getattr(args, k)}" for k in ("samples", "candidates")
                              if getattr(args, k) is not None])
        best = report.write_best_params(spec, ranked, controllers, out / "best.params", command)
        written += ["tune.csv", "best.params"]
        shown = _figure_variants(spec, flights, done, gains, True)
        print(report.markdown_table(ranked[:10]), end="")
        key = f"{spec.tune.metric}_{spec.tune.statistic}"
        gain_text = ", ".join(f"{k} = {best[k]:.4g}" if isinstance(best[k], float) else f"{k} = {best[k]}"
                              for k in spec.tune.gains)
        print(f"best: {best['candidate']} ({gain_text}): {spec.tune.statistic} {spec.tune.metric} "
              f"{best[key]:.4g}, failure rate {best['failure_rate']:.3g} -> {out / 'best.params'}")
    else:
        # the table of the issue on stdout (failure rate, median / p95 / max RMSE); all in summary.md
        keys = ["variant", "flights", "failed", "failure_rate", "diverged"] + [
            f"{m}_{stat}" for m in ("rmse_position", "rmse_xi") for stat in ("median", "p95", "max")]
        print(report.markdown_table([{k: r[k] for k in keys if k in r} for r in summary]), end="")
    if not args.no_figures:
        title = f"campaign {spec.name}: {len(flights) // len(variants)} samples per {'candidate' if args.tune else 'variant'}"
        report.rmse_distributions(rows, shown, out / "rmse_distributions.png", title)
        written.append("rmse_distributions.png")
        if spec.envelope:
            report.envelope(spec, rows, shown, out / "envelope.png", title)
            written.append("envelope.png")
        worst = [f for f in flights if f.key in traces]
        report.worst_figure(spec, worst, done, traces, shown, out / "worst_flights.png", title)
        if worst:
            written.append("worst_flights.png")
        if args.tune:
            report.tune_figure(spec, report.rank_candidates(spec, rows, variants, gains),
                               out / "tune.png", title)
            written.append("tune.png")
    _log(f"wrote {', '.join(written)} in {out}")


if __name__ == "__main__":
    sys.exit(main())
