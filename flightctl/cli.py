"""flightctl: the flight controller behind MAVLink.

Connects to a vehicle (a PX4-SITL-style simulator such as the bundled sim_bridge), arms, flies
the mission (the paper's trajectory and landing by default) with the composite-learning NN +
disturbance-observer controller, lands, disarms and prints a summary.

  flightctl --udp 14550                      fly a vehicle emulator listening on UDP 14550
  flightctl --udp 14550 --with-sim           ... starting the bundled sim_bridge first
  flightctl --udp 14550 --with-sim --lockstep -- --wind dryden --seed 3
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from flightctl.param_decls import default_params
from flightctl.params import ParamError

LOCKSTEP_RATE_HZ = 250.0  # PX4's rate on this link; k1 dt = 0.8 <= 1.2 with the paper's k1


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="flightctl", description=__doc__.split("\n\n")[1],
                                 epilog=__doc__.split("\n\n", 2)[2] + "\nsubcommands:\n" + "".join(
                                     f"  flightctl {k:<9} {v}\n" for k, v in SUBCOMMANDS.items()),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--udp", type=int, metavar="PORT", help="vehicle at UDP 127.0.0.1:PORT (default 14550)")
    where.add_argument("--tcp", metavar="HOST:PORT", help="vehicle as a TCP server (PX4 arrangement, e.g. 127.0.0.1:4560)")
    ap.add_argument("--with-sim", action="store_true", help="start the bundled sim_bridge on that port and stop it at the end")
    ap.add_argument("--sim-params", metavar="FILE", help="sim_bridge's parameter file (with --with-sim)")
    ap.add_argument("--lockstep", action="store_true", help="lockstep with the simulator (deterministic, faster than real time)")
    ap.add_argument("--rate", type=float, metavar="HZ", help=f"sensor/control rate (default {LOCKSTEP_RATE_HZ:g} in lockstep, LOOP_RATE_HZ otherwise)")
    ap.add_argument("--params", metavar="FILE", help="flightctl parameter file (.params, QGC format)")
    ap.add_argument("--mission", default="paper", help="paper (default); hover (hold where the vehicle is found, 10 s); step (1 m north from there); or a waypoint .csv / QGC .plan file")
    ap.add_argument("--duration", type=float, metavar="S", help="fly only the first S seconds of the mission (passed to --with-sim)")
    ap.add_argument("--frame", choices=("plus", "x"), help="rotor geometry and wire order (default: MOT_FRAME)")
    ap.add_argument("--gcs", type=int, default=14551, metavar="PORT", help="ground-station UDP port (default 14551, 0 = off)")
    ap.add_argument("--log", metavar="DIR", help="write .tlog files and the controller's signals (CSV) here")
    ap.add_argument("--summary-json", metavar="PATH", help="write the summary as JSON")
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    ap.add_argument("sim_args", nargs=argparse.REMAINDER, help="after --: options passed to sim_bridge")
    return ap


def _start_sim(args, rate: float) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "sim_bridge.cli"]
    cmd += ["--udp", str(args.udp)] if args.udp is not None else ["--tcp", args.tcp.rsplit(":", 1)[1]]
    cmd += ["--rate", f"{rate:g}"]
    if args.lockstep:
        cmd.append("--lockstep")
    if args.sim_params:
        cmd += ["--params", args.sim_params]
    if args.frame:
        cmd += ["--frame", args.frame]
    if args.quiet:
        cmd.append("--quiet")
    if args.duration:
        cmd += ["--duration", f"{args.duration:g}"]
    extra = [a for a in args.sim_args if a != "--"]
    cmd += extra
    return subprocess.Popen(cmd, start_new_session=True)


def _stop(proc: subprocess.Popen, grace: float) -> int | None:
    """Let the simulator finish on its own (its duration), else end it with SIGTERM (it then
    prints its summary and exits 0), else kill it."""
    try:
        return proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        pass
    for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, None)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return proc.wait()
        try:
            return proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            continue
    return proc.wait()


def print_summary(summary: dict) -> None:
    loop = summary["loop"]
    lat = loop["latency_us"]
    rows = [("position RMSE [m]", f"{summary['rmse_position']:.5f}"),
            ("xi RMSE", f"{summary['rmse_xi']:.3e}"),
            ("flight time [s]", f"{summary['duration_s']:.3f}"),
            ("control steps", str(summary["steps"])),
            ("state source", str(summary["state_source"])),
            ("saturated steps", f"{100 * summary['saturation_fraction']:.3f} %"),
            ("loop rate [Hz]", "-" if loop["rate_hz"] is None else f"{loop['rate_hz']:.1f}"),
            ("latency p50/p99/max [us]", "-" if lat["p50"] is None else f"{lat['p50']:.0f} / {lat['p99']:.0f} / {lat['max']:.0f}"),
            ("missed deadlines", "lockstep" if loop["missed_deadlines"] is None else str(loop["missed_deadlines"])),
            ("dropped packets", ", ".join(f"{k} {v}" for k, v in summary["dropped_packets"].items() if v) or "none")]
    print("\nflightctl summary")
    for name, value in rows:
        print(f"  {name:<26} {value}")


def fly(args) -> int:
    from flightctl.link import LinkError, MavLink
    from flightctl.loop import AtStart, FlightLoop, LoopOptions, Truncated, VehicleLost
    from flightctl.trajectory import make_trajectory

    params = default_params()
    try:
        if args.params:
            params.load(args.params)
        if args.frame:
            params.set("MOT_FRAME", ("plus", "x").index(args.frame))
        mission = AtStart(args.mission) if args.mission in ("hover", "step") else make_trajectory(args.mission)
        if args.duration is not None:
            if not args.duration > 0:
                raise ValueError(f"--duration must be > 0, not {args.duration}")
            mission = Truncated(mission, args.duration)
    except (ParamError, ValueError, OSError) as exc:
        print(f"flightctl: {exc}", file=sys.stderr)
        return 2
    rate = args.rate or (LOCKSTEP_RATE_HZ if args.lockstep else float(params["LOOP_RATE_HZ"]))
    if args.udp is None and args.tcp is None:
        args.udp = 14550
    sim = _start_sim(args, rate) if args.with_sim else None
    link = gcs = log = None
    try:
        if args.tcp:
            host, port = args.tcp.rsplit(":", 1)
            deadline = time.monotonic() + 10.0
            while True:  # the simulator (TCP server) may still be starting
                try:
                    link = MavLink.tcp_client(host, int(port), timeout=2.0, expected_sysid=1,
                                              source_system=1, source_component=1)
                    break
                except LinkError:
                    if time.monotonic() > deadline or (sim is not None and sim.poll() is not None):
                        raise
                    time.sleep(0.1)
        else:
            link = MavLink.udp_client("127.0.0.1", args.udp, expected_sysid=1, source_system=1, source_component=1)
        if args.gcs:
            from flightctl.gcs import GroundStation
            gcs = GroundStation(MavLink.udp_server(args.gcs, source_system=1, source_component=1), params)
        if args.log:
            from flightctl.flight_log import FlightLog
            log = FlightLog(args.log, {"vehicle": link, "gcs": gcs.link if gcs else None})
        loop = FlightLoop(link, params.as_dict(), mission, LoopOptions(lockstep=args.lockstep, rate_hz=rate,
                                                                       quiet=args.quiet), gcs=gcs, log=log)
        summary = loop.run()
    except (LinkError, VehicleLost) as exc:
        print(f"flightctl: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("flightctl: interrupted", file=sys.stderr)
        return 130
    finally:
        if log is not None:
            log.close()
        for l in (link, gcs.link if gcs else None):
            if l is not None:
                l.close()
        sim_status = _stop(sim, 2.0) if sim is not None else None
    print_summary(summary)
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(summary, indent=2))
    if sim_status not in (None, 0):
        print(f"flightctl: sim_bridge exited with status {sim_status}", file=sys.stderr)
        return 4
    return 0


SUBCOMMANDS = {
    "params": "inspect, check, diff and export parameter files (flightctl params --help)",
    "campaign": "Monte Carlo campaigns on the in-process simulator (flightctl campaign --help)",
}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "params":
        from flightctl.params_cli import main as params_main
        return params_main(argv[1:], prog="flightctl params", factory=default_params, compid=1)
    if argv and argv[0] == "campaign":
        # campaigns fly the simulator in process; flightctl never imports the true plant, so it
        # hands over to sim_bridge's campaign runner as a separate program (as --with-sim does)
        os.execv(sys.executable, [sys.executable, "-m", "sim_bridge.campaign", *argv[1:]])
    args = build_parser().parse_args(argv)
    return fly(args)


if __name__ == "__main__":
    sys.exit(main())
