#!/usr/bin/env python3
"""The campaign acceptance measurements: 1 vs 2 workers, an existing Dask cluster, kill and resume.

Runs ``python -m sim_bridge.harness.campaign SPEC`` (the envelope example by default) as a user would,
each run into its own directory under ``--root``, and prints what it measured:

- **scaling** (always): the campaign on a LocalCluster of ``--workers-list`` workers (default 1
  and 2), each from scratch (``--fresh``); the wall time of each whole command and of its flight
  phase (from ``OUT/runs.jsonl``), the ratio of the first to the others (the acceptance asks
  2 workers >= 1.7 times faster than 1), and whether the per-flight CSVs are identical row for
  row (sorted by variant and flight index) and the summary tables byte for byte.
- **--scheduler-check**: a ``dask scheduler --host 127.0.0.1`` and two ``dask worker ...
  --nthreads 1`` processes started here by hand, on loopback; the campaign with ``--scheduler``
  must give the same tables as the last timed run; the processes are stopped by their PIDs.
- **--resume-check int|kill|both**: the campaign on 2 workers is stopped with SIGINT (Ctrl-C) or
  SIGKILL (``kill -9``) when half its flights are stored, then the same command runs again: it
  must fly only the missing flights and give the same tables.

Every run's stored results carry the version of the code that flew them; a check whose runs were
flown by different code (someone edited the controller meanwhile), or by a spec whose parameter
files changed, says so: its tables may then differ.  Measure timing on an otherwise idle machine:
the load average is printed before and after each timed run.

    .venv/bin/python tools/campaign_scaling.py                      # the full acceptance timing
    .venv/bin/python tools/campaign_scaling.py --scheduler-check --resume-check both
    .venv/bin/python tools/campaign_scaling.py --samples 13 --scheduler-check --resume-check both
                                                                    # a small rehearsal (52 flights)
Exit status: 0 when every check passed (the timing ratio is reported, not judged, unless
--min-ratio), 1 otherwise.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from flightctl import cli_args
from sim_bridge.harness.ports import free_port

ROOT = Path(__file__).resolve().parent.parent
TABLES = ("flights.csv", "summary.csv")


def campaign_cmd(args, out: Path, *extra: str) -> list[str]:
    cmd = [sys.executable, "-m", "sim_bridge.harness.campaign", str(args.spec), "--out", str(out), *extra]
    if args.samples:
        cmd += ["--samples", str(args.samples)]
    if not args.figures:
        cmd.append("--no-figures")
    return cmd


def load() -> str:
    return "load average %.2f %.2f %.2f" % os.getloadavg()


def last_run(out: Path) -> dict:
    lines = (out / "runs.jsonl").read_text().splitlines()
    return json.loads(lines[-1])


def results(out: Path) -> list[dict]:
    lines = (out / "results.jsonl").read_text().splitlines()
    return [json.loads(x) for x in lines[1:]]


def fingerprint(out: Path) -> str:
    return json.loads((out / "results.jsonl").read_text().splitlines()[0])["fingerprint"]


def code_versions(*outs: Path) -> set:
    return {r.get("code", "unknown") for out in outs for r in results(out)}


def run(cmd: list[str], quiet: bool) -> tuple[int, float]:
    print("$ " + " ".join(cmd), flush=True)
    started = time.monotonic()
    proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL if quiet else None)
    return proc.returncode, time.monotonic() - started


def sorted_rows(path: Path) -> list[tuple]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    v, s = header.index("variant"), header.index("sample")
    return [tuple(header)] + sorted((tuple(r) for r in body), key=lambda r: (r[v], int(r[s])))


def compare(reference: Path, other: Path, label: str) -> bool:
    """Same per-flight rows (sorted by variant and flight index) and the same summary bytes."""
    ok = True
    a, b = sorted_rows(reference / "flights.csv"), sorted_rows(other / "flights.csv")
    differing = sum(x != y for x, y in zip(a, b)) + abs(len(a) - len(b))
    print(f"  {label}: flights.csv {len(b) - 1} rows, "
          + ("identical row for row" if not differing else f"{differing} rows DIFFER"))
    ok &= not differing
    same = (reference / "summary.csv").read_bytes() == (other / "summary.csv").read_bytes()
    print(f"  {label}: summary.csv " + ("identical" if same else "DIFFERS"))
    ok &= same
    if fingerprint(reference) != fingerprint(other):
        print(f"  {label}: NOTE the spec's fingerprints differ ({fingerprint(reference)}, "
              f"{fingerprint(other)}): a parameter file changed between the runs")
    versions = code_versions(reference, other)
    if len(versions) > 1:
        print(f"  {label}: NOTE the flights were flown by {len(versions)} versions of the code "
              f"({', '.join(sorted(versions))}): the code changed during the measurement")
    return ok


# --- scaling ------------------------------------------------------------------------------------
def scaling(args) -> tuple[bool, Path]:
    outs = []
    times = []
    for n in args.workers_list:
        out = args.root / f"workers_{n}"
        print(f"\n== {n} worker{'s' if n != 1 else ''}: {load()}")
        code, wall = run(campaign_cmd(args, out, "--workers", str(n), "--fresh"), args.quiet)
        if code != 0:
            print(f"  the campaign exited with {code}")
            return False, out
        entry = last_run(out)
        stored = entry["stored"]
        print(f"  {load()}")
        print(f"  {stored} flights: command {wall:.1f} s wall (cluster start {entry.get('cluster_s', 0):.1f} s,"
              f" flights {entry.get('flights_s', 0):.1f} s, worst-flight traces {entry.get('traces_s', 0):.1f} s);"
              f" {entry['flight_compute_s_all_stored'] / stored:.2f} s of a worker per flight")
        outs.append(out)
        times.append((wall, entry.get("flights_s", wall)))
    ok = True
    print("\n== scaling")
    for n, (wall, flights) in zip(args.workers_list, times):
        print(f"  {n} worker{'s' if n != 1 else ' '}: command {wall:8.1f} s   flight phase {flights:8.1f} s")
    for n, (wall, flights) in list(zip(args.workers_list, times))[1:]:
        ratio, ratio_f = times[0][0] / wall, times[0][1] / flights
        print(f"  {args.workers_list[0]} -> {n} workers: {ratio:.2f} times faster (command), "
              f"{ratio_f:.2f} (flight phase)")
        if args.min_ratio is not None and ratio < args.min_ratio:
            print(f"  FAIL: below {args.min_ratio}")
            ok = False
    for n, out in list(zip(args.workers_list, outs))[1:]:
        ok &= compare(outs[0], out, f"{args.workers_list[0]} vs {n} workers")
    return ok, outs[-1]


# --- an existing cluster, started by hand -------------------------------------------------------


def stop(proc: subprocess.Popen, name: str) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    print(f"  stopped {name} (pid {proc.pid}, exit {proc.returncode})")


def listeners(pids: list[int]) -> list[str]:
    import psutil

    every = set(pids)
    for pid in pids:
        try:
            every |= {c.pid for c in psutil.Process(pid).children(recursive=True)}
        except psutil.NoSuchProcess:
            pass
    return sorted({f"{c.laddr.ip}:{c.laddr.port}" for c in psutil.net_connections("inet")
                   if c.pid in every and c.status == psutil.CONN_LISTEN})


def scheduler_check(args, reference: Path) -> bool:
    dask = str(Path(sys.executable).with_name("dask"))
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    logs = args.root / "cluster_logs"
    logs.mkdir(parents=True, exist_ok=True)
    print(f"\n== an existing cluster on {address}: {load()}")
    procs = []
    try:
        cmd = [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
               "--dashboard-address", "127.0.0.1:0"]
        print("$ " + " ".join(cmd))
        procs.append(("scheduler", subprocess.Popen(cmd, stdout=subprocess.DEVNULL,
                                                    stderr=open(logs / "scheduler.log", "w"))))
        for i in range(2):
            cmd = [dask, "worker", address, "--nthreads", "1", "--nworkers", "1", "--host",
                   "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0",
                   "--name", f"by-hand-{i}"]
            print("$ " + " ".join(cmd))
            procs.append((f"worker {i}", subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL,
                                                          stderr=open(logs / f"worker{i}.log", "w"))))
        from distributed import Client

        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
            print(f"  {len(client.scheduler_info()['workers'])} workers connected")
        heard = listeners([p.pid for _, p in procs])
        print(f"  listening: {', '.join(heard)}")
        loopback = all(a.startswith("127.0.0.1:") for a in heard)
        if not loopback:
            print("  FAIL: a cluster process listens beyond loopback")
        out = args.root / "scheduler"
        code, wall = run(campaign_cmd(args, out, "--scheduler", address, "--fresh"), args.quiet)
        print(f"  --scheduler run: exit {code}, {wall:.1f} s wall")
        alive = all(p.poll() is None for _, p in procs)
        print("  the cluster " + ("is still running (the command left it as it was)" if alive
                                  else "DIED during the run"))
        return code == 0 and alive and loopback and compare(reference, out, "LocalCluster vs --scheduler")
    finally:
        for name, proc in reversed(procs):
            stop(proc, name)


# --- kill and resume ------------------------------------------------------------------------------
def resume_check(args, reference: Path, how: str) -> bool:
    sig = {"int": signal.SIGINT, "kill": signal.SIGKILL}[how]
    out = args.root / f"resume_{how}"
    total = len(results(reference))
    print(f"\n== stopped with {sig.name} halfway, then resumed: {load()}")
    cmd = campaign_cmd(args, out, "--workers", "2", "--fresh", "--quiet")
    print("$ " + " ".join(cmd))
    import psutil

    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
    children = []
    try:
        path = out / "results.jsonl"
        while proc.poll() is None:
            if path.exists() and len(path.read_text().splitlines()) - 1 >= total // 2:
                break
            time.sleep(0.2)
        children = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(sig)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stored = len(results(out))
    print(f"  exit {proc.returncode} with {stored} of {total} flights stored")
    def running(c):
        try:
            return c.is_running() and c.status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    deadline = time.monotonic() + 30  # worker processes notice that their parent is gone
    while any(running(c) for c in children) and time.monotonic() < deadline:
        time.sleep(0.5)
    left = [c.pid for c in children if running(c)]
    print("  worker processes left running: " + (", ".join(map(str, left)) if left else "none"))
    code, wall = run(campaign_cmd(args, out, "--workers", "2"), args.quiet)
    entry = last_run(out)
    flew = entry.get("flown", 0)
    print(f"  resumed: exit {code}, {wall:.1f} s wall, flew {flew} flights (expected {total - stored})")
    ok = code == 0 and flew == total - stored and 0 < stored < total and not left
    if not 0 < stored < total:  # the check needs a campaign stopped part-way: say why it cannot judge
        print(f"  FAILED: the {sig.name} came with {stored} of {total} flights stored, not part-way;"
              " give the campaign more flights (--samples) so that it is still flying")
    return compare(reference, out, f"uninterrupted vs {sig.name} + resume") and ok


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spec", type=Path, default=ROOT / "campaigns/envelope.toml",
                    help="campaign spec (default campaigns/envelope.toml)")
    ap.add_argument("--root", type=Path, default=ROOT / "out/campaigns/scaling",
                    help="where each run writes its own directory (default out/campaigns/scaling)")
    ap.add_argument("--samples", type=cli_args.positive_count, metavar="N", help="fly N samples instead of the spec's "
                    "(a rehearsal at small scale)")
    ap.add_argument("--workers-list", default="1,2", metavar="N,M",
                    help="LocalCluster sizes to time, the first is the reference (default 1,2)")
    ap.add_argument("--no-scaling", action="store_true", help="skip the timing runs; the checks "
                    "then compare with a single 2-worker run")
    ap.add_argument("--scheduler-check", action="store_true",
                    help="also run on a dask scheduler and two dask workers started here by hand")
    ap.add_argument("--resume-check", choices=("int", "kill", "both"),
                    help="also stop a run halfway with SIGINT / SIGKILL and resume it")
    ap.add_argument("--figures", action="store_true", help="draw the figures in the check runs too "
                    "(they re-fly the worst flights; the timed runs always draw them)")
    ap.add_argument("--min-ratio", type=cli_args.positive, metavar="R",
                    help="fail when a larger cluster is less than R times faster than the first")
    ap.add_argument("--quiet", action="store_true", help="hide the campaigns' tables")
    args = ap.parse_args(argv)
    cli_args.check_paths(ap, inputs=[("--spec", args.spec)], output_dirs=[("--root", args.root)])
    try:
        args.workers_list = [cli_args.positive_count(x) for x in args.workers_list.split(",")]
    except Exception as exc:  # argparse.ArgumentTypeError
        ap.error(f"argument --workers-list: {exc}")
    args.root.mkdir(parents=True, exist_ok=True)
    print(f"{args.spec}{f' with --samples {args.samples}' if args.samples else ''}, {os.cpu_count()} cores, "
          f"results under {args.root}")
    results_ok = {}
    if args.no_scaling:
        args.workers_list = [2]
    figures, args.figures = args.figures, True  # the timed runs are the whole command, figures too
    ok, reference = scaling(args)  # the checks compare with the last timed run (nearest in time)
    args.figures = figures
    results_ok["tables"] = ok
    if args.scheduler_check:
        results_ok["scheduler"] = scheduler_check(args, reference)
    if args.resume_check:
        for how in (("int", "kill") if args.resume_check == "both" else (args.resume_check,)):
            results_ok[f"resume {how}"] = resume_check(args, reference, how)
    print("\n== " + ", ".join(f"{k}: {'ok' if v else 'FAILED'}" for k, v in results_ok.items()))
    return 0 if all(results_ok.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
