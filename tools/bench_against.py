#!/usr/bin/env python3
"""Same-run speed comparison of this checkout against an earlier commit: the in-process flight
(tools/bench.py's ``inprocess_realtime_factor``) and the controller step (``controller_step_us``).

    .venv/bin/python tools/bench_against.py --against b7b1b12 --pairs 5 --cpu 1

The commit is checked out in a temporary ``git worktree`` (removed at the end) and both trees are
run by this interpreter, each with its own tools/bench.py, alternately in fresh processes (pair
by pair, the order of the two swapped every pair, so a drift of the machine's speed falls on both),
each process pinned to ``--cpu`` when given, with PYTHONHASHSEED=0.  Each pair prints the wall
time per simulated 1 kHz step (the inverse of ``inprocess_realtime_factor``) and the controller
step's p50 for both trees, with the ratio of this checkout over the other (above 1: slower); the
summary gives the ratios of the minima and of the medians.  The in-process flight's RMSE is
printed for both, to show that the two fly the same scenario (b7b1b12 and issue 13's code agree
to 4e-6 relative, not to the bit: the in-process transport now rounds samples and commands to
float32, as MAVLink does).

Timings on a shared machine move 10-30 % from run to run; only ratios of one run mean much.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from flightctl import cli_args  # noqa: E402

# What runs in each tree: its own bench module, with the tree's packages ahead of any installed copy.
PROBE = r"""
import json, os, sys, time
tree = sys.argv[1]
sys.path[:0] = [tree, os.path.join(tree, "tools")]
os.chdir(tree)
import flightctl
if not os.path.realpath(flightctl.__file__).startswith(os.path.realpath(tree) + os.sep):
    sys.exit(f"flightctl imported from {flightctl.__file__}, not from {tree}")
import bench
ctrl, sim = bench.load_params()
start = time.perf_counter()
result = bench.run_flight(ctrl, sim, bench.PaperTrajectory())
wall = time.perf_counter() - start
summary = getattr(result, "loop_summary", None)
simulated = summary["duration_s"] if summary else result.duration_s  # every simulated second flown
controller, _ = bench.bench_steps(ctrl, sim, float(sys.argv[2]))
print(json.dumps({"realtime_factor": simulated / wall, "us_per_simulated_ms": wall / simulated * 1e3,
                  "rmse_position": result.rmse_position, "controller_step_p50_us": controller["p50"]}))
"""

FIGURES = (("us_per_simulated_ms", "in-process wall time per 1 kHz step [us]"),
           ("controller_step_p50_us", "controller_step_us p50 [us]"))


def log(msg: str) -> None:
    print(f"bench_against: {msg}", file=sys.stderr, flush=True)


def git(*args, cwd=ROOT) -> str:
    out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"git {args[0]} failed")
    return out.stdout.strip()


def probe(tree: Path, cpu: int | None, step_seconds: float) -> dict:
    env = dict(os.environ, PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MAVLINK20="1")
    pin = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
    out = subprocess.run([sys.executable, "-c", PROBE, str(tree), str(step_seconds)], capture_output=True,
                         text=True, env=env, preexec_fn=pin, timeout=900)
    if out.returncode != 0:
        tail = (out.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise RuntimeError(f"the benchmark in {tree} failed: {tail}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare(pairs: list[dict]) -> dict:
    out = {}
    for key, _ in FIGURES:
        here = [p["here"][key] for p in pairs]
        other = [p["other"][key] for p in pairs]
        out[key] = {"here": here, "other": other,
                    "ratio_of_minima": min(here) / min(other),
                    "ratio_of_medians": statistics.median(here) / statistics.median(other),
                    "pair_ratios": [h / o for h, o in zip(here, other)]}
    out["rmse_position"] = {"here": pairs[0]["here"]["rmse_position"], "other": pairs[0]["other"]["rmse_position"]}
    return out


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, metavar="REV", help="the commit to compare with (e.g. b7b1b12)")
    ap.add_argument("--pairs", type=cli_args.positive_count, default=3, help="alternating pairs (default 3)")
    ap.add_argument("--cpu", type=cli_args.count, default=None,
                    help="pin every benchmark process to this CPU (default: the operating system decides)")
    ap.add_argument("--step-seconds", type=cli_args.positive, default=5.0,
                    help="simulated seconds of the controller-step measurement (default 5)")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = ap.parse_args(argv)
    cli_args.check_paths(ap, output_files=[("--json", args.json)])
    if args.cpu is not None and args.cpu not in os.sched_getaffinity(0):
        ap.error(f"argument --cpu: CPU {args.cpu} is not available to this process "
                 f"(available: {sorted(os.sched_getaffinity(0))})")
    try:
        commit = git("rev-parse", "--verify", "--quiet", f"{args.against}^{{commit}}")
    except (RuntimeError, OSError):
        commit = ""
    if not commit:
        ap.error(f"argument --against: {args.against!r} is not a commit of {ROOT}")
    dirty = git("status", "--porcelain", "--untracked-files=no")
    here = git("rev-parse", "--short", "HEAD") + (" (with uncommitted changes)" if dirty else "")
    with tempfile.TemporaryDirectory(prefix="bench_against_") as tmp:
        tree = Path(tmp) / "tree"
        git("worktree", "add", "--detach", "--quiet", str(tree), commit)
        try:
            pairs = []
            for i in range(args.pairs):
                order = ("here", "other") if i % 2 == 0 else ("other", "here")
                pair = {}
                for side in order:
                    log(f"pair {i + 1}/{args.pairs}: {side}")
                    pair[side] = probe(ROOT if side == "here" else tree, args.cpu, args.step_seconds)
                pairs.append(pair)
                print(f"pair {i + 1}: in process {pair['here']['us_per_simulated_ms']:.1f} against "
                      f"{pair['other']['us_per_simulated_ms']:.1f} us per step "
                      f"({pair['here']['us_per_simulated_ms'] / pair['other']['us_per_simulated_ms']:.3f}), "
                      f"controller p50 {pair['here']['controller_step_p50_us']:.1f} against "
                      f"{pair['other']['controller_step_p50_us']:.1f} us", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)
    result = compare(pairs)
    result.update(here=here, against=args.against, against_commit=commit, cpu=args.cpu, pairs=args.pairs)
    print(f"\nthis checkout ({here}) against {args.against} ({commit[:10]}), {args.pairs} pair(s)"
          f"{'' if args.cpu is None else f', pinned to CPU {args.cpu}'}:")
    print("| figure | here | other | ratio of minima | ratio of medians |")
    print("| --- | --- | --- | --- | --- |")
    for key, label in FIGURES:
        r = result[key]
        print(f"| {label} | {min(r['here']):.1f}-{max(r['here']):.1f} | {min(r['other']):.1f}-{max(r['other']):.1f} "
              f"| {r['ratio_of_minima']:.3f} | {r['ratio_of_medians']:.3f} |")
    rmse = result["rmse_position"]
    same = ("the same to the bit" if rmse["here"] == rmse["other"]
            else f"{abs(rmse['here'] / rmse['other'] - 1):.1e} apart, relative")
    print(f"in-process paper flight RMSE: {rmse['here']!r} against {rmse['other']!r} ({same})")
    if args.json:
        cli_args.write_text_atomically(args.json, json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except RuntimeError as exc:
        print(f"bench_against: {exc}", file=sys.stderr)
        sys.exit(1)
