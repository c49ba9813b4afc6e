#!/usr/bin/env python3
"""PX4 against the paper's controller: the same plant, the same wind (docs/px4_sitl.md).

  tools/versus_px4.py --px4 DIR [--seeds 3] [--scenarios hover,paper] [--winds none,paper,strong]

Flies, on ``sim_bridge --vehicle iris`` (lockstep, 250 Hz), for every scenario, wind and seed:

- PX4 (a real PX4 SITL: its EKF2 on the raw sensors ``--sensors raw``, its default iris tuning),
  taken off with MAV_CMD_NAV_TAKEOFF, brought to the scenario's first point and then flown in
  offboard mode with SET_POSITION_TARGET_LOCAL_NED (position, velocity, acceleration) at 50 Hz of
  simulated time;
- flightctl (the declared defaults with params/iris.params: the NN + DO controller with the
  translational learning loop), ground start, its own takeoff, then the same mission; it flies on
  its own estimator (``--est ekf``, PX4's EKF2 defaults) on the same raw sensors as PX4.

Scenarios: ``hover`` (2.5 m above the home for 30 s) and ``paper`` (the paper's trajectory, its
first 40 s: the circle at 8 m and the descent to 2 m).  Winds: sim_bridge's ``none``, ``paper``
(eq 37) and ``strong`` (strong_wind).  Scored on sim_bridge's truth (--truth-log) over the
mission window: position RMSE against the reference, p95 tilt, the fraction of samples with a
rotor command at 0 or 1 (saturation).  Writes a Markdown table, the per-flight CSV and a PNG.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from flightctl.link import mavlink  # noqa: E402
from flightctl.frames import vec_nwu_to_ned  # noqa: E402
from flightctl.trajectory import PaperTrajectory  # noqa: E402
from flightctl import cli_args  # noqa: E402

import px4_sitl  # noqa: E402

SCENARIOS = ("hover", "paper")
WINDS = ("none", "paper", "strong")
HOVER_Z, HOVER_S, PAPER_S = 2.5, 30.0, 40.0
SETTLE_S = 5.0
IGNORE_VEL_ACC = 0  # type_mask: position, velocity and acceleration used, yaw used, yaw rate ignored


class Hover:
    duration = HOVER_S

    def sample(self, t):
        return SimpleNamespace(position=(0.0, 0.0, HOVER_Z), velocity=(0.0, 0.0, 0.0),
                               acceleration=(0.0, 0.0, 0.0), yaw=0.0)


def mission(name):
    return Hover() if name == "hover" else PaperTrajectory()


def window_of(name) -> float:
    return HOVER_S if name == "hover" else PAPER_S


def ned(v):
    return (v[0], -v[1], -v[2])


def score(truth, reference, t_start: float, length: float, offset=(0.0, 0.0, 0.0)) -> dict:
    """truth rows (t, x, y, z NED, roll, pitch, u, armed) against reference(t - t_start) (NWU),
    over [t_start, t_start + length]; ``offset`` (NED) moves the reference into sim_bridge's frame."""
    sq, tilt, sat, n = 0.0, [], 0, 0
    for t, x, y, z, roll, pitch, u, armed, *_ in truth:
        if not t_start <= t <= t_start + length:
            continue
        r = ned(reference.sample(t - t_start).position)
        sq += (x - r[0] - offset[0]) ** 2 + (y - r[1] - offset[1]) ** 2 + (z - r[2] - offset[2]) ** 2
        tilt.append(math.degrees(math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch))))))
        sat += armed and any(c <= 0.0 or c >= 1.0 for c in u)
        n += 1
    if n == 0:
        return {"rmse": math.nan, "tilt_p95": math.nan, "saturation": math.nan, "samples": 0}
    return {"rmse": math.sqrt(sq / n), "tilt_p95": px4_sitl.percentile(tilt, 0.95), "saturation": sat / n, "samples": n}


# ---- flightctl ---------------------------------------------------------------------------------

def fly_flightctl(scn: str, wind: str, seed: int, work: Path) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    truth_csv, fc_json, sim_json = work / "truth.csv", work / "fc.json", work / "sim.json"
    mission_arg = "paper"
    if scn == "hover":
        mission_arg = str(work / "hover.csv")
        Path(mission_arg).write_text(f"t,x,y,z\n0,0,0,{HOVER_Z}\n{HOVER_S + 1},0,0,{HOVER_Z}\n")
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:  # a free loopback port
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    cmd = [sys.executable, "-m", "flightctl.cli", "--est", "ekf", "--udp", str(port), "--with-sim", "--lockstep", "--quiet",
           "--gcs", "0", "--params", "params/iris.params", "--mission", mission_arg, "--summary-json", str(fc_json)]
    if scn == "paper":
        cmd += ["--duration", f"{8.0 + PAPER_S + 0.5:g}"]
    else:  # the hover mission flown, then land (a mission ending in the air holds for ever)
        cmd += ["--then", "land"]
    cmd += ["--", "--vehicle", "iris", "--sensors", "raw", "--wind", wind, "--seed", str(seed),
            "--truth-log", str(truth_csv), "--summary-json", str(sim_json)]
    t0 = time.monotonic()
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    wall = time.monotonic() - t0
    fc = json.loads(fc_json.read_text())
    truth = px4_sitl.read_truth(truth_csv)
    start = None
    for e in fc["events"]:
        if "-> mission" in e["text"]:
            start = e["t"]
            break
    if start is None:
        return {"ok": False, "why": f"no mission phase ({fc['end']}: {fc['end_message']}; {out.stderr[-300:]})", "wall_s": wall}
    # flightctl's loop time 0 is the first sample it had a state for: on its estimator, after the
    # samples it answered while aligning (one truth row per sample, the first freewheeling)
    t_first = truth[min(int(fc.get("unanswered_without_state") or 0), len(truth) - 1)][0]
    # flightctl flies in its estimator's frame, about its first good GPS fix (where it stood), as
    # PX4 does: the origin it sent (GPS_GLOBAL_ORIGIN), in sim_bridge's NED, moves the reference
    origin = json.loads(sim_json.read_text()).get("target_origin_nwu_m") or (0.0, 0.0, 0.0)
    offset = vec_nwu_to_ned(origin)
    s = score(truth, mission(scn), t_first + start, window_of(scn), offset)
    s.update({"ok": True, "wall_s": wall, "end": fc["end"]})
    return s


# ---- PX4 ----------------------------------------------------------------------------------------

def fly_px4(px4: Path, scn: str, wind: str, seed: int, work: Path, instance: int = 0) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    if (work / "px4").exists():  # a run again into the same --out: PX4 starts from a fresh work dir
        shutil.rmtree(work / "px4")
    args = SimpleNamespace(instance=instance, sensors="raw", timeout=30.0, realtime=False,
                           sim_args=["--wind", wind, "--seed", str(seed)])
    sim = proc = gcs = None
    ref = mission(scn)
    t0w = time.monotonic()
    try:
        sim, proc, sim_json, truth_csv = px4_sitl.start_processes(args, px4, work, log=lambda t: None)

        def alive():
            if sim.poll() is not None:
                return "sim_bridge exited"
            if proc.poll() is not None:
                return "PX4 exited"
            return None
        gcs = px4_sitl.Px4Gcs(px4_sitl.PX4_GCS_PORT + instance, echo=lambda t: None)
        gcs.wait(lambda: "HEARTBEAT" in gcs.latest, 90, "PX4", alive)
        for msg_id, interval in px4_sitl.MSG_INTERVALS_US.items():
            gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval, timeout=2.0)
        gcs.wait(lambda: "HOME_POSITION" in gcs.latest, 90, "home", alive)
        home = gcs.latest["HOME_POSITION"]
        deadline = time.monotonic() + 90
        while gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, timeout=3.0) != mavlink.MAV_RESULT_ACCEPTED:
            if time.monotonic() > deadline:
                raise px4_sitl.ToolError("PX4 refused to arm")
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                gcs.pump(0.05)
        t_arm = gcs.px4_time()
        first = ref.sample(0.0)
        climb = first.position[2]
        gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan, home.altitude * 1e-3 + climb)

        def at_height():
            p = gcs.latest.get("LOCAL_POSITION_NED")
            return p is not None and abs(p.z - (home.z - climb)) < 0.3 and abs(p.vz) < 0.3
        gcs.wait(at_height, 180, "takeoff", alive)
        # offboard: stream setpoints (PX4 wants them before the switch), one per LOCAL_POSITION_NED (50 Hz sim time)
        mav = gcs.link.mav
        state = {"t_start": None, "last": None}

        def setpoint(t_px4):
            if state["t_start"] is None:
                r = ref.sample(0.0)
            else:
                r = ref.sample(max(0.0, t_px4 - state["t_start"]))
            p, v, a = ned(r.position), ned(r.velocity), ned(r.acceleration)
            gcs.link.send(mav.set_position_target_local_ned_encode(
                int(t_px4 * 1000) & 0xFFFFFFFF, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b0000100000000000,
                p[0] + home.x, p[1] + home.y, p[2] + home.z, v[0], v[1], v[2], a[0], a[1], a[2], 0.0, 0.0))

        def stream_until(predicate, timeout):
            deadline = time.monotonic() + timeout
            while not predicate():
                gcs.pump(0.01)
                m = gcs.latest.get("LOCAL_POSITION_NED")
                if m is not None and m.time_boot_ms != state["last"]:
                    state["last"] = m.time_boot_ms
                    setpoint(m.time_boot_ms * 1e-3)
                problem = alive()
                if problem or time.monotonic() > deadline:
                    raise px4_sitl.ToolError(problem or "offboard flight timed out")
        t_now = gcs.px4_time()
        stream_until(lambda: gcs.px4_time() > t_now + 1.0, 60)
        r = gcs.command(mavlink.MAV_CMD_DO_SET_MODE, 1.0, 6.0, timeout=3.0)  # custom, PX4 OFFBOARD
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise px4_sitl.ToolError(f"PX4 refused offboard mode ({r})")
        t_now = gcs.px4_time()
        stream_until(lambda: gcs.px4_time() > t_now + SETTLE_S, 120)  # at the first point
        state["t_start"] = gcs.px4_time()
        stream_until(lambda: gcs.px4_time() > state["t_start"] + window_of(scn) + 0.2, 600)
        t_start = state["t_start"]
        gcs.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, timeout=2.0)
    except px4_sitl.ToolError as exc:
        return {"ok": False, "why": str(exc), "wall_s": time.monotonic() - t0w}
    finally:
        px4_sitl.stop(proc)
        px4_sitl.stop(sim, px4_sitl.signal.SIGTERM)
        if gcs is not None:
            gcs.link.close()
    truth = px4_sitl.read_truth(truth_csv)
    anchor = px4_sitl.frame_anchor(truth, gcs.positions, t_arm)
    # the setpoints were sent in PX4's local frame about its home's local position; the reference
    # in sim_bridge's frame is the same offsets from where PX4's local frame sits (anchor) + home
    offset = (anchor[0] + home.x, anchor[1] + home.y, anchor[2] + home.z)
    s = score(truth, ref, t_start, window_of(scn), offset)
    s.update({"ok": True, "wall_s": time.monotonic() - t0w})
    return s


# ---- the campaign --------------------------------------------------------------------------------

def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(prog="versus_px4.py", description=__doc__.split("\n\n")[1],
                                 epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--px4", metavar="DIR", help="PX4 px4_sitl_default build directory (default: $PX4_SITL_DIR)")
    ap.add_argument("--seeds", type=cli_args.positive_count, default=3, metavar="N", help="seeds 0..N-1 (default 3)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma list of {', '.join(SCENARIOS)}")
    ap.add_argument("--winds", default=",".join(WINDS), help=f"comma list of {', '.join(WINDS)}")
    ap.add_argument("--controllers", default="px4,flightctl", help="comma list of px4, flightctl")
    ap.add_argument("--out", default="out/versus_px4", metavar="DIR", help="table, CSV, PNG and logs (default out/versus_px4)")
    ap.add_argument("--isolate", action="store_true", default=bool(os.environ.get("PX4_SITL_ISOLATE")),
                    help="run everything in a new network namespace with only loopback (PX4_SITL_ISOLATE=1)")
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        scenarios = [s for s in args.scenarios.split(",") if s]
        winds = [w for w in args.winds.split(",") if w]
        controllers = [c for c in args.controllers.split(",") if c]
        bad = ([s for s in scenarios if s not in SCENARIOS] + [w for w in winds if w not in WINDS]
               + [c for c in controllers if c not in ("px4", "flightctl")])
        if bad or not 1 <= args.seeds <= 20:
            raise px4_sitl.ToolError(f"unknown {', '.join(bad)}" if bad else "--seeds must be 1..20", 2)
        px4 = px4_sitl.px4_dir(args.px4) if "px4" in controllers else None
        if args.isolate and not args.inside:
            rest = [a for a in (sys.argv[1:] if argv is None else argv) if a != "--isolate"]
            env = {k: v for k, v in os.environ.items() if k != "PX4_SITL_ISOLATE"}
            return subprocess.run(["unshare", "--net", "sh", "-c", 'ip link set lo up && exec "$0" "$@"',
                                   sys.executable, str(Path(__file__).resolve()), "--inside", *rest], env=env).returncode
    except px4_sitl.ToolError as exc:
        print(f"versus_px4.py: {exc}", file=sys.stderr)
        return exc.status
    out = (ROOT / args.out) if not os.path.isabs(args.out) else Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for scn in scenarios:
        for wind in winds:
            for seed in range(args.seeds):
                for ctl in controllers:
                    work = out / "runs" / f"{ctl}_{scn}_{wind}_{seed}"
                    r = fly_px4(px4, scn, wind, seed, work) if ctl == "px4" else fly_flightctl(scn, wind, seed, work)
                    r.update({"controller": ctl, "scenario": scn, "wind": wind, "seed": seed})
                    rows.append(r)
                    print(f"{ctl:9s} {scn:6s} {wind:7s} seed {seed}: " + (
                        f"RMSE {r['rmse']:.3f} m, tilt p95 {r['tilt_p95']:.1f} deg, saturation {r['saturation']:.3f} "
                        f"({r['wall_s']:.0f} s)" if r["ok"] else f"FAILED: {r['why']}"), flush=True)
    with open(out / "flights.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["controller", "scenario", "wind", "seed", "ok", "rmse", "tilt_p95",
                                          "saturation", "samples", "wall_s", "why", "end"], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    lines = ["| scenario | wind | controller | position RMSE [m] mean (min-max) | tilt p95 [deg] | saturation | flights |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    groups = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["wind"], r["controller"]), []).append(r)
    for (scn, wind, ctl), rs in groups.items():
        ok = [r for r in rs if r["ok"]]
        if not ok:
            lines.append(f"| {scn} | {wind} | {ctl} | failed | | | 0/{len(rs)} |")
            continue
        e = [r["rmse"] for r in ok]
        lines.append(f"| {scn} | {wind} | {ctl} | {statistics.mean(e):.3f} ({min(e):.3f}-{max(e):.3f}) | "
                     f"{statistics.mean(r['tilt_p95'] for r in ok):.1f} | {statistics.mean(r['saturation'] for r in ok):.3f} | "
                     f"{len(ok)}/{len(rs)} |")
    table = "\n".join(lines)
    (out / "table.md").write_text(table + "\n")
    print("\n" + table)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axes = plt.subplots(1, len(scenarios), figsize=(6 * len(scenarios), 4), squeeze=False)
        for ax, scn in zip(axes[0], scenarios):
            for i, ctl in enumerate(controllers):
                vals = [[r["rmse"] for r in rows if r["ok"] and r["scenario"] == scn and r["wind"] == w and r["controller"] == ctl]
                        for w in winds]
                xs = [j + (i - 0.5) * 0.3 for j in range(len(winds))]
                ax.bar(xs, [statistics.mean(v) if v else 0 for v in vals], width=0.3, label=ctl)
                for x, v in zip(xs, vals):
                    ax.scatter([x] * len(v), v, color="k", s=8, zorder=3)
            ax.set_xticks(range(len(winds)), winds)
            ax.set_title(f"{scn}: position RMSE on the truth (iris, {args.seeds} seeds)")
            ax.set_ylabel("m")
            ax.legend()
        fig.tight_layout()
        fig.savefig(out / "versus_px4.png", dpi=110)
    except ImportError:
        print("versus_px4.py: matplotlib missing: no figure", file=sys.stderr)
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
