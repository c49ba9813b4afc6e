#!/usr/bin/env python3
"""flightctl's estimator against PX4's EKF2 on the same simulator, scenario and seeds.

  tools/ekf2_compare.py --px4 DIR [--seeds 3] [--hold 30] [--alt 2.5] [--out out/ekf2_compare]

For each seed, sim_bridge flies Gazebo's iris on its raw sensors (``--vehicle iris --sensors raw
--lockstep --seed N``: the same IMU, barometer, magnetometer and GPS models and the same random
draws) twice:

- with a real PX4 SITL (tools/px4_sitl.py: EKF2 with PX4's defaults, takeoff with
  MAV_CMD_NAV_TAKEOFF to --alt, hold --hold seconds, land); EKF2's estimate is what PX4 streams
  (LOCAL_POSITION_NED and ATTITUDE_QUATERNION at 50 Hz, its own timestamps);
- with flightctl (``--est ekf --params params/iris.params``: our estimator with the same EKF2
  defaults), a mission that takes off to --alt and holds for --hold seconds, then lands; its
  estimate is scored every control step (250 Hz, the est_err_* columns of its CSV log).

Both are scored the same way against sim_bridge's truth over the hold (from 1 s after reaching
the height, --hold seconds): p95 of the horizontal and vertical position error in the estimator's
own local frame (the truth moved by the estimator's origin), of the tilt error (the angle between
the body z axes) and of the heading error.  Latency: sim_bridge's round trip, from a sensor sample
sent to the rotor command that answers it (wall clock, p50 / p99), which is what the estimate
and the controller cost together.  flightctl's is taken from the same flight flown a second time
without its CSV log (lockstep makes it the same flight, to the digit: checked), because the log is
written in the flight loop's thread, where PX4 writes its ULog from a thread of its own; the
logged flight's round trip is in the JSON too.

PX4 needs a network namespace with only loopback (``--isolate``, as tools/px4_sitl.py; on by
default here).  Writes a Markdown table (stdout and DIR/ekf2_compare.md) and DIR/ekf2_compare.json.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from flightctl import cli_args  # noqa: E402
from sim_bridge.harness.ports import free_port  # noqa: E402
from px4_sitl import percentile  # noqa: E402  (exact p-th percentile, as PX4's side is scored)

KEYS = ("horizontal_p95_m", "vertical_p95_m", "tilt_p95_deg", "heading_p95_deg")


def fly_px4(args, seed: int, out: Path) -> dict:
    work = out / f"px4_seed{seed}"
    cmd = [sys.executable, str(ROOT / "tools" / "px4_sitl.py"), "--px4", args.px4, "--hold", f"{args.hold:g}",
           "--alt", f"{args.alt:g}", "--out", str(work), "--json", str(out / f"px4_seed{seed}.json"), "--quiet"]
    if not args.no_isolate:
        cmd.append("--isolate")
    cmd += ["--sensors", args.sensors, "--", "--seed", str(seed)]
    print(f"PX4, seed {seed}: {' '.join(cmd)}", file=sys.stderr, flush=True)
    path = out / f"px4_seed{seed}.json"
    path.unlink(missing_ok=True)  # an earlier run's result must not stand in for a failed flight
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=args.timeout)
    if not path.exists():
        raise RuntimeError(f"PX4 flight of seed {seed} failed (exit {proc.returncode}): "
                           f"{(proc.stderr or proc.stdout).strip().splitlines()[-1:]}")
    r = json.loads(path.read_text())
    e = r["estimation_error_hold"]
    rt = r["sim_bridge"].get("roundtrip_us") or {}
    return {**{k: e[k] for k in KEYS}, "samples": e["position_samples"], "roundtrip_p50_us": rt.get("p50"),
            "roundtrip_p99_us": rt.get("p99"), "hold_error_p95_m": r["hold_error_p95_m"]}


def fly_flightctl(args, seed: int, out: Path) -> dict:
    work = out / f"flightctl_seed{seed}"
    work.mkdir(parents=True, exist_ok=True)
    mission = work / "takeoff_and_hold.csv"
    mission.write_text(f"t,x,y,z\n0,0,0,{args.alt:g}\n{1.0 + args.hold:g},0,0,{args.alt:g}\n")
    summary, sim_summary = work / "summary.json", work / "sim_summary.json"
    # this tool's own outputs of an earlier run in the same --out: gone, so that a failed flight
    # cannot be read from them (and flightctl keeps a non-empty --log directory)
    summary.unlink(missing_ok=True)
    sim_summary.unlink(missing_ok=True)
    shutil.rmtree(work / "log", ignore_errors=True)
    cmd = [sys.executable, "-m", "flightctl.cli", "--udp", str(free_port()), "--with-sim", "--lockstep",
           "--est", "ekf", "--params", str(ROOT / "params" / "iris.params"), "--mission", str(mission),
           "--then", "land", "--gcs", "0", "--quiet", "--log", str(work / "log"), "--summary-json", str(summary),
           "--", "--vehicle", "iris", "--sensors", args.sensors, "--seed", str(seed), "--summary-json", str(sim_summary)]
    print(f"flightctl, seed {seed}: {' '.join(cmd)}", file=sys.stderr, flush=True)
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=args.timeout)
    if not summary.exists():
        raise RuntimeError(f"flightctl flight of seed {seed} failed (exit {proc.returncode}): "
                           f"{proc.stderr.strip().splitlines()[-1:]}")
    rows = list(csv.DictReader(open(work / "log" / "controller.csv", newline="")))
    mission_t = [float(r["t"]) for r in rows if r["mode"].endswith("mission")]
    if not mission_t:
        raise RuntimeError(f"flightctl flight of seed {seed} never reached its mission")
    t0 = mission_t[0] + 1.0
    t1 = t0 + args.hold
    hold = [r for r in rows if t0 <= float(r["t"]) <= t1 and r["est_err_h"] != "nan"]
    cols = ("est_err_h", "est_err_v", "est_err_tilt_deg", "est_err_heading_deg")
    e = {k: percentile([float(r[c]) for r in hold], 0.95) for k, c in zip(KEYS, cols)}
    sim = json.loads(sim_summary.read_text()) if sim_summary.exists() else {}
    logged_rt = sim.get("roundtrip_us") or {}
    s = json.loads(summary.read_text())
    # the same flight again without the CSV log, for the latency (module docstring)
    unlogged, unlogged_sim = work / "summary_unlogged.json", work / "sim_summary_unlogged.json"
    unlogged.unlink(missing_ok=True)
    unlogged_sim.unlink(missing_ok=True)
    at = cmd.index("--log")
    again = [*cmd[:at], *cmd[at + 2:]]
    again[again.index(str(summary))] = str(unlogged)
    again[again.index(str(sim_summary))] = str(unlogged_sim)
    proc = subprocess.run(again, cwd=ROOT, capture_output=True, text=True, timeout=args.timeout)
    if not unlogged.exists() or not unlogged_sim.exists():
        raise RuntimeError(f"flightctl flight of seed {seed} without its log failed (exit {proc.returncode}): "
                           f"{proc.stderr.strip().splitlines()[-1:]}")
    u = json.loads(unlogged.read_text())
    if u.get("rmse_position") != s.get("rmse_position"):
        raise RuntimeError(f"seed {seed}: the flight without its log is not the same flight (RMSE "
                           f"{u.get('rmse_position')} against {s.get('rmse_position')})")
    rt = json.loads(unlogged_sim.read_text()).get("roundtrip_us") or {}
    return {**e, "samples": len(hold), "roundtrip_p50_us": rt.get("p50"), "roundtrip_p99_us": rt.get("p99"),
            "roundtrip_logged_p50_us": logged_rt.get("p50"), "roundtrip_logged_p99_us": logged_rt.get("p99"),
            "rmse_position_true": s.get("rmse_position"), "end": s.get("end")}


def fmt(v, digits):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--px4", default=os.environ.get("PX4_SITL_DIR"), metavar="DIR",
                    help="PX4 px4_sitl_default build directory (default: $PX4_SITL_DIR)")
    ap.add_argument("--seeds", type=cli_args.positive_count, default=3, metavar="N", help="seeds 1..N (default 3)")
    ap.add_argument("--hold", type=cli_args.positive, default=30.0, metavar="S", help="hold seconds (default 30)")
    ap.add_argument("--alt", type=cli_args.positive, default=2.5, metavar="M", help="hold height (default 2.5)")
    ap.add_argument("--sensors", default="raw", choices=("raw", "raw-light", "raw-gz"),
                    help="sim_bridge's raw sensor preset for both (default raw: Gazebo Classic's iris as PX4 "
                         "v1.15 flies it; raw-gz: today's Gazebo, white noise and no IMU bias)")
    ap.add_argument("--only", choices=("px4", "flightctl"), help="fly one side only")
    ap.add_argument("--no-isolate", action="store_true", help="run PX4 without a network namespace of its own")
    ap.add_argument("--timeout", type=cli_args.positive, default=600.0, metavar="S", help="wall seconds per flight")
    ap.add_argument("--out", default="out/ekf2_compare", metavar="DIR", help="logs, JSON and table (default out/ekf2_compare)")
    args = ap.parse_args(argv)
    if args.only != "flightctl" and not args.px4:
        ap.error("--px4 DIR (or PX4_SITL_DIR) is needed to fly PX4")
    if args.px4 and not (Path(args.px4) / "bin" / "px4").exists():
        ap.error(f"--px4 {args.px4}: no bin/px4 there (a px4_sitl_default build directory)")
    out = Path(args.out)
    cli_args.check_paths(ap, output_dirs=[("--out", str(out))])
    out.mkdir(parents=True, exist_ok=True)
    results = {"px4": {}, "flightctl": {}}
    try:
        for seed in range(1, args.seeds + 1):
            if args.only != "flightctl":
                results["px4"][seed] = fly_px4(args, seed, out)
            if args.only != "px4":
                results["flightctl"][seed] = fly_flightctl(args, seed, out)
    except (RuntimeError, subprocess.TimeoutExpired) as exc:
        print(f"ekf2_compare.py: {exc}", file=sys.stderr)
        return 3
    lines = [f"Estimation error against sim_bridge's truth over a {args.hold:g} s hold at {args.alt:g} m "
             f"(iris, --sensors {args.sensors}, lockstep 250 Hz), p95; round trip sample -> command (wall clock;"
             " flightctl's from the same flight without its CSV log):", "",
             "| estimator | seed | horizontal [m] | vertical [m] | tilt [deg] | heading [deg] | round trip p50 / p99 [us] | samples |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, label in (("px4", "PX4 EKF2"), ("flightctl", "flightctl")):
        for seed, r in results[name].items():
            lines.append(f"| {label} | {seed} | {fmt(r['horizontal_p95_m'], 3)} | {fmt(r['vertical_p95_m'], 3)} | "
                         f"{fmt(r['tilt_p95_deg'], 2)} | {fmt(r['heading_p95_deg'], 2)} | "
                         f"{fmt(r['roundtrip_p50_us'], 0)} / {fmt(r['roundtrip_p99_us'], 0)} | {r['samples']} |")
    text = "\n".join(lines)
    print(text)
    (out / "ekf2_compare.md").write_text(text + "\n")
    (out / "ekf2_compare.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
