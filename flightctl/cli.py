"""flightctl: the flight controller behind MAVLink.

Connects to a vehicle (a PX4-SITL-style simulator such as the bundled sim_bridge), arms, flies
the mission (the paper's trajectory and landing by default) with the composite-learning NN +
disturbance-observer controller, lands, disarms and prints a summary.

  flightctl --udp 14550                      fly a vehicle emulator listening on UDP 14550
  flightctl --udp 14550 --with-sim           ... starting the bundled sim_bridge first
  flightctl --udp 14550 --with-sim --lockstep -- --wind dryden --seed 3

A mission that ends on the ground lands and disarms (the land detector says when); one that ends
in the air holds at its last point (--then hold, PX4's way) or lands (--then land); a --duration
limit ends with a landing.  SIGINT/SIGTERM/SIGHUP in the air lands first (FS_TERM_ACT).

exit status: 0 mission completed (flown within the FLT_ limits, landed, disarmed), landed or
disarmed on command; 2 bad option, parameter file or mission; 3 vehicle lost (no state for
FS_LOST_T, the simulator exited, the link closed); 4 the bundled sim_bridge failed; 5 the flight
was ended by a failsafe, or never armed (arming refused for 60 s); 6 the mission was flown beyond the FLT_ limits (error, saturation);
128+N stopped by signal N (130 SIGINT, 143 SIGTERM, 129 SIGHUP) after FS_TERM_ACT's action.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

from flightctl import cli_args
from flightctl.state_source import SOURCES
from flightctl.cli_args import UsageError
from flightctl.cpu_affinity import check_cpus, pin_to_cpus
from flightctl.frames import simulator_home
from flightctl.geometry import FRAMES, MOT_FRAMES
from flightctl.param_decls import default_params
from flightctl.params import ParamError

LOCKSTEP_RATE_HZ = 250.0  # PX4's rate on this link; k1 dt = 0.8 <= 1.2 with the paper's k1
START_RELATIVE = ("hover", "step")


def build_parser() -> argparse.ArgumentParser:
    ap = cli_args.ArgumentParser(prog="flightctl", description=__doc__.split("\n\n")[1],
                                 epilog=__doc__.split("\n\n", 2)[2] + "\nsubcommands:\n" + "".join(
                                     f"  flightctl {k:<9} {v}\n" for k, v in SUBCOMMANDS.items()),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--udp", type=cli_args.port, metavar="PORT", help="vehicle at UDP 127.0.0.1:PORT (default 14550)")
    where.add_argument("--tcp", type=cli_args.host_port, metavar="HOST:PORT",
                       help="vehicle as a TCP server (PX4 arrangement, e.g. 127.0.0.1:4560)")
    ap.add_argument("--with-sim", action="store_true", help="start the bundled sim_bridge on that port, where the mission starts, and stop it at the end")
    ap.add_argument("--sim-params", metavar="FILE", help="sim_bridge's parameter file (with --with-sim)")
    ap.add_argument("--lockstep", action="store_true", help="lockstep with the simulator (deterministic, faster than real time)")
    ap.add_argument("--rate", type=cli_args.positive, metavar="HZ",
                    help=f"sensor/control rate (default {LOCKSTEP_RATE_HZ:g} in lockstep, LOOP_RATE_HZ otherwise)")
    ap.add_argument("--params", metavar="FILE", action="append", help="flightctl parameter file (.params, QGC"
                    " format); repeat to load several, in order (a vehicle, then a sensor profile)")
    ap.add_argument("--mission", default="paper", help="paper (default); hover (hold where the vehicle is found: a 10 s mission, then --then; --duration to stop); step (1 m north from there); or a waypoint .csv / QGC .plan file")
    ap.add_argument("--then", choices=("hold", "land"), default="hold",
                    help="when a mission ends in the air: hold at its last point (default, as PX4) or land")
    ap.add_argument("--duration", type=cli_args.positive, metavar="S", help="fly only the first S seconds of the mission, then land")
    ap.add_argument("--frame", choices=MOT_FRAMES, help="rotor geometry and wire order (default: MOT_FRAME; rotors:"
                    " the CA_ROTORn_ parameters)")
    ap.add_argument("--est", choices=SOURCES, help="state source (EST_SOURCE; default ekf): ekf, our estimator on"
                    " HIL_SENSOR + HIL_GPS; odometry, an external estimator's ODOMETRY; truth, the simulator's"
                    " HIL_STATE_QUATERNION (diagnosis only)")
    ap.add_argument("--gcs", type=cli_args.port_or_zero, default=14551, metavar="PORT", help="ground-station UDP port (default 14551, 0 = off)")
    ap.add_argument("--bind", default="127.0.0.1", metavar="ADDR", help="address the ground-station port binds (default 127.0.0.1)")
    ap.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing on the ground-station port (and, with --with-sim,"
                    " the simulator link): 32 bytes or 64 hex digits, readable by the owner only")
    ap.add_argument("--sign-vehicle-link", action="store_true", help="with --signing-key, sign the link to an external simulator too")
    ap.add_argument("--no-auto-arm", action="store_true", help="ground start: wait for a ground station to arm and take off")
    ap.add_argument("--log", metavar="DIR", help="write .tlog files and the controller's signals (CSV) into this new (or empty) directory")
    ap.add_argument("--summary-json", metavar="PATH", help="write the summary as JSON")
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    ap.add_argument("sim_args", nargs=argparse.REMAINDER, help="after --: options passed to sim_bridge")
    return ap


class BundledSim:
    """The bundled sim_bridge, started where the mission starts; its stderr is relayed line by
    line (the last lines are kept: a failed start is reported with sim_bridge's own message)."""

    def __init__(self, args, rate: float, source: str):
        cmd = [sys.executable, "-m", "sim_bridge.cli"]
        cmd += ["--udp", str(args.udp)] if args.udp is not None else ["--tcp", str(args.tcp[1])]
        cmd += ["--rate", f"{rate:g}", "--duration", "0"]  # flightctl ends the simulation
        if args.mission.lower() != "paper":  # the vehicle starts where the mission starts
            start = args.mission if args.mission.lower() not in START_RELATIVE else "hover"
            cmd += ["--start-mission", str(Path(start).resolve()) if start.lower().endswith((".csv", ".plan")) else start]
        if args.lockstep:
            cmd.append("--lockstep")
        if args.sim_params:
            cmd += ["--params", args.sim_params]
        if args.frame in FRAMES:  # rotors: the simulator's layout is its own parameters' (--sim-params)
            cmd += ["--frame", args.frame]
        if args.quiet:
            cmd.append("--quiet")
        if args.signing_key:
            cmd += ["--signing-key", args.signing_key]
        extra = [a for a in args.sim_args if a != "--"]
        if source == "ekf":  # the estimator eats raw sensors and aligns at rest: a ground start
            if not any(a == "--sensors" or a.startswith("--sensors=") for a in extra):
                cmd += ["--sensors", "raw"]
            if not any(a == "--start" or a.startswith("--start=") for a in extra):
                cmd += ["--start", "ground"]
        cmd += extra
        self.proc = subprocess.Popen(cmd, start_new_session=True, stderr=subprocess.PIPE, text=True, bufsize=1)
        self.last_lines: deque[str] = deque(maxlen=5)
        self._relay = threading.Thread(target=self._relay_stderr, daemon=True)
        self._relay.start()

    def _relay_stderr(self) -> None:
        relay = True
        for line in self.proc.stderr:
            self.last_lines.append(line.rstrip())
            if relay:
                try:
                    sys.stderr.write(line)
                    sys.stderr.flush()
                except (OSError, ValueError):  # our terminal closed (SIGHUP): keep reading, say nothing
                    relay = False

    def failure(self) -> str | None:
        """None while it runs; else what it said when it exited."""
        if self.proc.poll() is None:
            return None
        self._relay.join(timeout=1.0)
        said = next((line for line in reversed(self.last_lines) if line.strip()), "")
        code = self.proc.returncode
        how = f"was killed by {signal.Signals(-code).name}" if code < 0 and -code in signal.valid_signals() \
            else f"exited with status {code}"
        return f"sim_bridge {how}" + (f": {said}" if said else "")


def bundled_sim_home(args, environ=None):
    """The home the bundled sim_bridge flies about (flightctl.frames.simulator_home of its --home
    after --, as sim_bridge reads it): the truth's local origin, so that on ``--est truth`` heights
    are above the simulator's ground, as on its ODOMETRY.  None when it cannot be read (sim_bridge
    then refuses it itself)."""
    extra = [a for a in args.sim_args if a != "--"]
    text = None
    for i, a in enumerate(extra):
        if a == "--home" and i + 1 < len(extra):
            text = extra[i + 1]
        elif a.startswith("--home="):
            text = a.split("=", 1)[1]
    try:
        return simulator_home(text, os.environ if environ is None else environ)
    except ValueError:
        return None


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


EXIT_STATUS = {"completed": 0, "landed": 0, "disarmed": 0, "failsafe": 5, "arming_refused": 5, "vehicle_lost": 3,
               "link_closed": 3,
               "out_of_limits": 6}


def exit_status(summary: dict, signum: int | None) -> int:
    if summary["end"] == "signal":
        return 128 + (signum or signal.SIGTERM)
    return EXIT_STATUS.get(summary["end"], 5)


def _figure(value, fmt: str, unit: str = "") -> str:
    return "n/a (no mission step)" if value is None else f"{value:{fmt}}{unit}"


def print_summary(summary: dict) -> None:
    loop = summary["loop"]
    lat = loop["latency_us"]
    truth_scored = summary["state_source"] == "ekf" and summary.get("truth") and summary["truth"]["scored_steps"]
    rows = [("position RMSE [m]", _figure(summary["rmse_position"], ".5f") + (" (true position)" if truth_scored else "")),
            ("xi RMSE", _figure(summary["rmse_xi"], ".3e")),
            ("largest error [m]", _figure(summary["max_position_error"], ".4f")),
            ("flight time [s]", f"{summary['duration_s']:.3f}"),
            ("control steps", f"{summary['steps']} ({summary['scored_steps']} of the mission, scored)"),
            ("state source", str(summary["state_source"])),
            *(_estimation_rows(summary)),
            ("saturated steps", _figure(None if summary["saturation_fraction"] is None
                                        else 100 * summary["saturation_fraction"], ".3f", " %")),
            ("loop rate [Hz]", "-" if loop["rate_hz"] is None else f"{loop['rate_hz']:.1f}"),
            ("latency p50/p99/max [us]", "-" if lat["p50"] is None else f"{lat['p50']:.0f} / {lat['p99']:.0f} / {lat['max']:.0f}"),
            ("missed deadlines", "lockstep" if loop["missed_deadlines"] is None else str(loop["missed_deadlines"])),
            ("dropped packets", ", ".join(f"{k} {v}" for k, v in summary["dropped_packets"].items() if v) or "none"),
            ("rejected samples", ", ".join(f"{k} {v}" for k, v in summary["rejected_samples"].items() if v) or "none"),
            ("modes", " -> ".join([summary["mode_history"][0][0]] + [h[1] for h in summary["mode_history"]])
             if summary["mode_history"] else summary["mode"]),
            ("ended", f"{summary['end']} in mode {summary['mode']}")]
    if summary["gcs"] is not None:
        g = summary["gcs"]
        counted = {**g["dropped"], **g["ignored"], **g["refused"]}
        rows.append(("ground station", f"{g['received']} received; " + (", ".join(f"{k} {v}" for k, v in counted.items() if v)
                                                                     or "nothing refused")))
    print("\nflightctl summary")
    for name, value in rows:
        print(f"  {name:<26} {value}")


def _estimation_rows(summary: dict) -> list:
    """The estimate against the truth (when the simulator sent it) and what flew on it."""
    rows = []
    e = summary.get("estimation_error")
    if e:
        rows.append(("estimation error p95", f"{e['horizontal_p95_m']:.3f} m horizontal, {e['vertical_p95_m']:.3f} m "
                     f"vertical, {e['tilt_p95_deg']:.2f} deg tilt, {e['heading_p95_deg']:.2f} deg heading"))
        if summary["state_source"] == "ekf":
            rows.append(("position RMSE flown [m]", _figure(summary["rmse_position_flown"], ".5f")
                         + " (against the estimate)"))
    return rows


def _signing_key(args):
    if not args.signing_key:
        return None
    from flightctl.signing import load_signing_key
    return load_signing_key(args.signing_key)


def prepare_flight(args):
    """Everything a flight needs that a user can get wrong, checked before anything starts:
    (params, mission, rate, signing key).  UsageError / ParamError / ValueError / OSError name
    the input."""
    from flightctl.control.rates import translational_divider
    from flightctl.missions import AtStart, Truncated
    from flightctl.modes import parameter_problems
    from flightctl.trajectory import Envelope, check_envelope, make_trajectory

    if args.summary_json:
        cli_args.check_output_file("--summary-json", args.summary_json)
    if args.log:
        cli_args.check_output_dir("--log", args.log, fresh=True)
    if args.sim_params and not args.with_sim:
        raise UsageError("--sim-params needs --with-sim (it is the bundled sim_bridge's file)")
    sim_args = [a for a in args.sim_args if a != "--"]
    if sim_args and not args.with_sim:
        raise UsageError(f"options after -- ({' '.join(sim_args)}) are the bundled sim_bridge's: they need --with-sim")
    for own in ("--udp", "--tcp", "--lockstep", "--rate", "--signing-key", "--params", "--duration",
                "--start-mission", "--frame"):
        if any(a == own or a.startswith(own + "=") for a in sim_args):
            instead = {"--params": "--sim-params", "--start-mission": "--mission"}.get(own, own)
            raise UsageError(f"{own} after --: flightctl sets the bundled sim_bridge's {own} itself "
                             f"(give flightctl's {instead})")
    sensors = next((a.split("=", 1)[1] if "=" in a else (sim_args[i + 1] if i + 1 < len(sim_args) else "")
                    for i, a in enumerate(sim_args) if a == "--sensors" or a.startswith("--sensors=")), None)
    if args.est == "odometry" and sensors is not None and sensors.startswith("raw"):
        raise UsageError(f"--est odometry flies on ODOMETRY, which sim_bridge does not send with --sensors {sensors}"
                         " (raw sensors only, as Gazebo): give --est ekf")
    if args.sim_params:  # sim_bridge checks its values when it starts (flightctl does not read them)
        cli_args.check_input_file("--sim-params", args.sim_params)
    params = default_params()
    for path in args.params or ():
        cli_args.check_input_file("--params", path)
    for path in args.params or ():
        params.load(path, compid=1)
    if args.frame:
        params.set("MOT_FRAME", MOT_FRAMES.index(args.frame))
    if args.est:
        params.set("EST_SOURCE", SOURCES.index(args.est))
    if args.mission.lower() in START_RELATIVE:
        mission = AtStart(args.mission.lower(), args.duration) if args.duration else AtStart(args.mission.lower())
    else:
        if args.mission.lower().endswith((".csv", ".plan")):
            cli_args.check_input_file("--mission", args.mission)
        mission = make_trajectory(args.mission)
        try:
            check_envelope(mission, Envelope.from_params(params))
        except ValueError as exc:
            raise UsageError(f"--mission {args.mission}: {exc}") from None
    if args.duration is not None:
        mission = Truncated(mission, args.duration)
    check_cpus(int(params["LOOP_CPU_MASK"]), "LOOP_CPU_MASK")  # pinned in fly(), after a bundled simulator started
    rate = args.rate or (LOCKSTEP_RATE_HZ if args.lockstep else float(params["LOOP_RATE_HZ"]))
    try:  # the rate flown is the rate the controller is told, and the one a ground station reads
        params.set("LOOP_RATE_HZ", rate)
        translational_divider(rate, params["TRN_RATE_HZ"])
    except (ParamError, ValueError) as exc:
        raise UsageError(f"control rate {rate:g} Hz: {exc}") from None
    problems = parameter_problems(params.as_dict(), rate)
    if problems:
        raise UsageError("parameters refused by the preflight checks: " + "; ".join(problems))
    if args.udp is None and args.tcp is None:
        args.udp = 14550
    if args.gcs and args.udp is not None and args.gcs == args.udp:
        raise UsageError(f"--gcs {args.gcs}: the ground-station port cannot be the vehicle's --udp port")
    return params, mission, rate, _signing_key(args)


def fly(args) -> int:
    from flightctl.link import LinkError, MavLink

    try:
        params, mission, rate, key = prepare_flight(args)
    except (ParamError, ValueError, OSError, LinkError) as exc:
        print(f"flightctl: {exc}", file=sys.stderr)
        return 2
    gcs_link = None
    if args.gcs:  # our own port: a bad --bind or a taken port is a usage error, before any flight
        try:
            gcs_link = MavLink.udp_server(args.gcs, args.bind, source_system=1, source_component=1)
        except (LinkError, OSError) as exc:
            print(f"flightctl: --gcs {args.gcs} --bind {args.bind}: {exc}", file=sys.stderr)
            return 2
    source = SOURCES[int(params["EST_SOURCE"])]
    if source == "truth" and not args.quiet:
        print("flightctl: flying on the simulator's ground truth (EST_SOURCE truth): for diagnosis only,"
              " no real vehicle has it", file=sys.stderr)
    sim = BundledSim(args, rate, source) if args.with_sim else None
    try:  # after the simulator started: it pins itself (checked in prepare_flight already)
        pin_to_cpus(int(params["LOOP_CPU_MASK"]), "LOOP_CPU_MASK")
    except ValueError as exc:  # the CPUs went away since the check
        print(f"flightctl: {exc}", file=sys.stderr)
        if sim is not None:
            _stop(sim.proc, 0.0)
        return 2
    # the controller's imports (numpy, scipy) after the simulator started: both start up at once
    from flightctl.loop import FlightLoop, LoopOptions
    from flightctl.vehicle_io import MavlinkVehicle
    link = gcs = log = loop = None
    signals = []
    summary = None
    try:
        if args.tcp:
            host, port = args.tcp
            deadline = time.monotonic() + 10.0
            while True:  # the simulator (TCP server) may still be starting
                try:
                    link = MavLink.tcp_client(host, port, timeout=2.0, expected_sysid=None,
                                              source_system=1, source_component=1)
                    break
                except LinkError:
                    if time.monotonic() > deadline or (sim is not None and sim.failure()):
                        raise
                    time.sleep(0.1)
        else:
            link = MavLink.udp_client("127.0.0.1", args.udp, expected_sysid=None, source_system=1, source_component=1)
        if key is not None and (args.with_sim or args.sign_vehicle_link):
            link.enable_signing(key, link_id=1)
        if gcs_link is not None:
            from flightctl.gcs import GroundStation
            if key is not None:
                gcs_link.enable_signing(key, link_id=0)
            gcs = GroundStation(gcs_link, params)
        if args.log:
            from flightctl.flight_log import FlightLog
            log = FlightLog(args.log, {"vehicle": link, "gcs": gcs.link if gcs else None})
        alive = sim.failure if sim is not None else None
        loop = FlightLoop(MavlinkVehicle(link, args.lockstep, alive), params.as_dict(), mission,
                          LoopOptions(lockstep=args.lockstep, rate_hz=rate, quiet=args.quiet,
                                      truth_origin=bundled_sim_home(args) if args.with_sim else None,
                                      auto_arm=not args.no_auto_arm, then=args.then), gcs=gcs, log=log)

        def on_signal(signum, frame):  # only a flag: the loop acts on it at its next iteration
            signals.append(signum)
            loop.request_stop(signal.Signals(signum).name)
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # SIGHUP: the terminal closed
            signal.signal(sig, on_signal)
        summary = loop.run()
    except LinkError as exc:
        failed = sim.failure() if sim is not None else None
        print(f"flightctl: {failed or exc}", file=sys.stderr)
        return 4 if failed else 3
    except KeyboardInterrupt:  # a SIGINT before the loop took the signals over
        print("flightctl: interrupted", file=sys.stderr)
        return 130
    finally:
        if log is not None:
            log.close()
        for l in (link, gcs_link):
            if l is not None:
                l.close()
        sim_failed = sim.failure() if sim is not None else None  # before we stop it ourselves
        if sim is not None:
            _stop(sim.proc, 0.0)  # it runs until we end it (--duration 0): SIGTERM, it prints its summary
    if sim_failed and summary["steps"] == 0 and sim.proc.returncode == 2:
        # it refused its options before any sample (a bad value after --, a bad --sim-params): bad
        # input, said in its own words above; no flight happened, so no summary
        print("flightctl: nothing flown: the bundled sim_bridge refused its options (above); exit status 2",
              file=sys.stderr)
        return 2
    if args.summary_json:  # first: a terminal that closed (SIGHUP) fails the prints below, not this
        cli_args.write_text_atomically(args.summary_json, json.dumps(cli_args.json_safe(summary), indent=2,
                                                                     allow_nan=False))
    try:
        print_summary(summary)
    except (OSError, ValueError):
        sys.stdout = open(os.devnull, "w")
    status = exit_status(summary, signals[0] if signals else None)
    if sim_failed and summary["end"] not in ("completed", "landed", "disarmed", "out_of_limits"):
        _say_last(f"flightctl: {sim_failed}; exit status 4")
        return 4
    if summary["end"] != "completed":
        why = summary["end_message"] or "; ".join(summary.get("limit_problems") or [])
        _say_last(f"flightctl: flight ended: {summary['end']}" + (f" ({why})" if why else "") + f"; exit status {status}")
    return status


def _say_last(text: str) -> None:
    """The run's last words on stderr; a terminal that closed (SIGHUP) does not change the exit
    status: stderr is then sent nowhere, so the interpreter's own last flush fails no more."""
    try:
        print(text, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        sys.stderr = open(os.devnull, "w")


SUBCOMMANDS = {
    "params": "inspect, check, diff and export parameter files (flightctl params --help)",
    "campaign": "Monte Carlo campaigns on the in-process simulator (flightctl campaign --help)",
}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "params":
        from flightctl.params_cli import main as params_main
        from flightctl.modes import parameter_problems

        def preflight(values):  # at the rate flightctl flies in real time and in lockstep
            found = []
            for rate in dict.fromkeys((float(values["LOOP_RATE_HZ"]), LOCKSTEP_RATE_HZ)):
                found += [f"at {rate:g} Hz: {p}" for p in parameter_problems({**values, "LOOP_RATE_HZ": rate}, rate)]
            return found
        return params_main(argv[1:], prog="flightctl params", factory=default_params, compid=1, preflight=preflight)
    if argv and argv[0] == "campaign":
        # campaigns fly the simulator in process; flightctl never imports the true plant, so it
        # hands over to sim_bridge's campaign runner as a separate program (as --with-sim does)
        os.execv(sys.executable, [sys.executable, "-m", "sim_bridge.harness.campaign", *argv[1:]])
    args = build_parser().parse_args(argv)
    return fly(args)


if __name__ == "__main__":
    sys.exit(main())
