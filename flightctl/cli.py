"""flightctl: the flight controller behind MAVLink.

Connects to a vehicle (a PX4-SITL-style simulator such as the bundled sim_bridge), arms, flies
the mission (the paper's trajectory and landing by default) with the composite-learning NN +
disturbance-observer controller, lands, disarms and prints a summary.

  flightctl --udp 14550                      fly a vehicle emulator listening on UDP 14550
  flightctl --udp 14550 --with-sim           ... starting the bundled sim_bridge first
  flightctl --udp 14550 --with-sim --lockstep -- --wind dryden --seed 3

exit status: 0 mission completed, landed or disarmed on command; 2 bad option or parameter file;
3 vehicle lost (no state for FS_LOST_T, the simulator exited, the link closed); 4 the bundled
sim_bridge failed; 5 the flight was ended by a failsafe; 128+N stopped by signal N (130 SIGINT,
143 SIGTERM) after FS_TERM_ACT's action.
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
    ap.add_argument("--mission", default="paper", help="paper (default); hover (hold where the vehicle is found, 10 s or --duration); step (1 m north from there); or a waypoint .csv / QGC .plan file")
    ap.add_argument("--duration", type=float, metavar="S", help="fly only the first S seconds of the mission (passed to --with-sim)")
    ap.add_argument("--frame", choices=("plus", "x"), help="rotor geometry and wire order (default: MOT_FRAME)")
    ap.add_argument("--gcs", type=int, default=14551, metavar="PORT", help="ground-station UDP port (default 14551, 0 = off)")
    ap.add_argument("--bind", default="127.0.0.1", metavar="ADDR", help="address the ground-station port binds (default 127.0.0.1)")
    ap.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing on the ground-station port (and, with --with-sim,"
                    " the simulator link): 32 bytes or 64 hex digits, readable by the owner only")
    ap.add_argument("--sign-vehicle-link", action="store_true", help="with --signing-key, sign the link to an external simulator too")
    ap.add_argument("--no-auto-arm", action="store_true", help="ground start: wait for a ground station to arm and take off")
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
    if args.signing_key:
        cmd += ["--signing-key", args.signing_key]
    if args.duration:
        cmd += ["--duration", f"{args.duration:g}"]
    extra = [a for a in args.sim_args if a != "--"]
    cmd += extra
    return subprocess.Popen(cmd, start_new_session=True)


def _stop(proc: subprocess.Popen, grace: float) -> int | None:
    """Let the simulator finish on its own (its duration), else end it with SIGTERM (it then
    prints its summary and exits 0; a SIGTERM that lands while it is already exiting kills it,
    which is our doing, so it counts as 0), else kill it."""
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
            status = proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            continue
        return 0 if status == -signal.SIGTERM else status
    return proc.wait()


EXIT_STATUS = {"completed": 0, "landed": 0, "disarmed": 0, "failsafe": 5, "vehicle_lost": 3, "link_closed": 3}


def exit_status(summary: dict, signum: int | None) -> int:
    if summary["end"] == "signal":
        return 128 + (signum or signal.SIGTERM)
    return EXIT_STATUS.get(summary["end"], 5)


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
            ("dropped packets", ", ".join(f"{k} {v}" for k, v in summary["dropped_packets"].items() if v) or "none"),
            ("rejected samples", ", ".join(f"{k} {v}" for k, v in summary["rejected_samples"].items() if v) or "none"),
            ("ended", f"{summary['end']} in mode {summary['mode']}")]
    if summary["gcs"] is not None:
        g = summary["gcs"]
        counted = {**g["dropped"], **g["ignored"], **g["refused"]}
        rows.append(("ground station", f"{g['received']} received; " + (", ".join(f"{k} {v}" for k, v in counted.items() if v)
                                                                     or "nothing refused")))
    print("\nflightctl summary")
    for name, value in rows:
        print(f"  {name:<26} {value}")


def _signing_key(args):
    if not args.signing_key:
        return None
    from flightctl.signing import load_signing_key
    return load_signing_key(args.signing_key)


def fly(args) -> int:
    from flightctl.control.quad import translational_divider
    from flightctl.link import LinkError, MavLink
    from flightctl.loop import FlightLoop, LoopOptions
    from flightctl.missions import AtStart, Truncated
    from flightctl.trajectory import make_trajectory
    from flightctl.vehicle_io import MavlinkVehicle

    params = default_params()
    try:
        if args.params:
            params.load(args.params)
        if args.frame:
            params.set("MOT_FRAME", ("plus", "x").index(args.frame))
        if args.mission in ("hover", "step"):
            mission = AtStart(args.mission, args.duration) if args.duration else AtStart(args.mission)
        else:
            mission = make_trajectory(args.mission)
        if args.duration is not None:
            if not args.duration > 0:
                raise ValueError(f"--duration must be > 0, not {args.duration}")
            mission = Truncated(mission, args.duration)
        key = _signing_key(args)
    except (ParamError, ValueError, OSError, LinkError) as exc:
        print(f"flightctl: {exc}", file=sys.stderr)
        return 2
    rate = args.rate or (LOCKSTEP_RATE_HZ if args.lockstep else float(params["LOOP_RATE_HZ"]))
    try:  # the rate flown is the rate the controller is told, and the one a ground station reads
        params.set("LOOP_RATE_HZ", rate)
        translational_divider(rate, params["TRN_RATE_HZ"])
    except (ParamError, ValueError) as exc:
        print(f"flightctl: control rate {rate:g} Hz: {exc}", file=sys.stderr)
        return 2
    if args.udp is None and args.tcp is None:
        args.udp = 14550
    sim = _start_sim(args, rate) if args.with_sim else None
    link = gcs = log = loop = None
    signals = []
    summary = None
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
        if key is not None and (args.with_sim or args.sign_vehicle_link):
            link.enable_signing(key, link_id=1)
        if args.gcs:
            from flightctl.gcs import GroundStation
            gcs_link = MavLink.udp_server(args.gcs, args.bind, source_system=1, source_component=1)
            if key is not None:
                gcs_link.enable_signing(key, link_id=0)
            gcs = GroundStation(gcs_link, params)
        if args.log:
            from flightctl.flight_log import FlightLog
            log = FlightLog(args.log, {"vehicle": link, "gcs": gcs.link if gcs else None})
        alive = None
        if sim is not None:
            alive = lambda: None if sim.poll() is None else f"sim_bridge exited with status {sim.returncode}: vehicle lost"  # noqa: E731
        loop = FlightLoop(MavlinkVehicle(link, args.lockstep, alive), params.as_dict(), mission,
                          LoopOptions(lockstep=args.lockstep, rate_hz=rate, quiet=args.quiet,
                                      auto_arm=not args.no_auto_arm), gcs=gcs, log=log)

        def on_signal(signum, frame):  # only a flag: the loop acts on it at its next iteration
            signals.append(signum)
            loop.request_stop(signal.Signals(signum).name)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
        summary = loop.run()
    except LinkError as exc:
        print(f"flightctl: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:  # a SIGINT before the loop took the signals over
        print("flightctl: interrupted", file=sys.stderr)
        return 130
    finally:
        if log is not None:
            log.close()
        for l in (link, gcs.link if gcs else None):
            if l is not None:
                l.close()
        grace = 2.0 if summary is not None and summary["end"] in ("completed", "landed") else 0.5
        sim_status = _stop(sim, grace) if sim is not None else None
    print_summary(summary)
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(summary, indent=2))
    status = exit_status(summary, signals[0] if signals else None)
    if summary["end"] != "completed":
        print(f"flightctl: flight ended: {summary['end']}" + (f" ({summary['end_message']})" if summary["end_message"] else "")
              + f"; exit status {status}", file=sys.stderr)
    if status == 0 and sim_status not in (None, 0):
        print(f"flightctl: sim_bridge exited with status {sim_status}", file=sys.stderr)
        return 4
    return status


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
        os.execv(sys.executable, [sys.executable, "-m", "sim_bridge.harness.campaign", *argv[1:]])
    args = build_parser().parse_args(argv)
    return fly(args)


if __name__ == "__main__":
    sys.exit(main())
