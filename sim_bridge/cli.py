"""``sim_bridge``: the quadrotor emulator as a PX4-SITL-style simulator on a MAVLink link.

Builds the Simulation from sim_bridge's parameters (defaults, then ``--params FILE``, then the
options), opens the link, runs a :class:`~sim_bridge.endpoint.VehicleEndpoint` and prints what the
truth says about the flight.  Exit codes: 0 completed (or stopped by SIGINT/SIGTERM/SIGHUP), 1 controller
lost, link closed or the port taken, 2 a bad option, parameter file or signing key.

Both ports bind 127.0.0.1 unless ``--bind`` says otherwise.  ``--gcs PORT`` opens the simulator's
own parameter port (sim_bridge.gcs); ``--signing-key FILE`` signs the simulator link and that port
(MAVLink 2 signing, pymavlink's; unsigned, wrongly signed and replayed packets are dropped and
counted as bad_signature).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from types import SimpleNamespace

from flightctl import cli_args
from flightctl.cpu_affinity import pin_to_cpus
from flightctl.frames import Home, simulator_home
from flightctl.link import LinkError, MavLink
from flightctl.signing import load_signing_key
from flightctl.params import ParamError, ParamSet
from flightctl.trajectory import PaperTrajectory, make_trajectory

from .endpoint import EndpointConfig, VehicleEndpoint
from .param_decls import SENSOR_PRESETS, VEHICLES, WIND_CODES, default_sim_params, sensor_preset_params
from .simulation import STARTS, Simulation, control_divider, initial_state

PROG = "sim_bridge"
DEFAULT_UDP_PORT, DEFAULT_TCP_PORT = 14550, 4560
FRAME_CODES = {"plus": 0, "x": 1}
SYSTEM_ID, COMPONENT_ID = 1, 200
CONTROLLER_SYSID = None  # any autopilot system id (PX4 instance n is 1 + n); the link locks onto the first
HOST = "127.0.0.1"
# per vehicle profile: (rate Hz in real time, in lockstep, start, duration s, timeout s)
PROFILE_DEFAULTS = {"paper": (1000.0, 250.0, "air", 50.0, 5.0),
                    "iris": (250.0, 250.0, "ground", math.inf, 30.0)}


class CliError(Exception):
    """A bad option: one line on stderr, exit status 2."""


def home_from(args, environ=None) -> Home:
    """--home, else PX4_HOME_LAT / PX4_HOME_LON / PX4_HOME_ALT when set (as PX4 SITL reads them),
    else PX4 SITL's default home (flightctl.frames.simulator_home)."""
    try:
        return simulator_home(args.home, os.environ if environ is None else environ)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    ap = cli_args.ArgumentParser(
        prog=PROG,
        description="Quadrotor vehicle emulator speaking PX4's simulator MAVLink protocol: sends "
                    "HIL_SENSOR, HIL_STATE_QUATERNION, ODOMETRY, HIL_GPS and HEARTBEAT, takes "
                    "HIL_ACTUATOR_CONTROLS, and at the end scores the flight against the truth "
                    "(position RMSE against the controller's POSITION_TARGET_LOCAL_NED).",
        epilog="Exit status: 0 completed (or stopped by SIGINT/SIGTERM), 1 controller lost / link "
               "closed / port taken, 2 bad option or parameter file.  "
               "'sim_bridge params --help': the simulator's parameters at a desk (list, show, check, diff, export).")
    link = ap.add_mutually_exclusive_group()
    link.add_argument("--udp", type=cli_args.port, nargs="?", const=DEFAULT_UDP_PORT, metavar="PORT",
                      help=f"bind UDP {HOST}:PORT and answer the controller that sends first "
                           f"(default: UDP {DEFAULT_UDP_PORT})")
    link.add_argument("--tcp", type=cli_args.port, nargs="?", const=-1, metavar="PORT",
                      help=f"be the TCP server on {HOST}:PORT, as PX4 SITL expects (default port "
                           f"{DEFAULT_TCP_PORT} + --instance)")
    ap.add_argument("--instance", type=int, default=0, metavar="N",
                    help="PX4 SITL instance N: TCP port 4560 + N when --tcp has no port (PX4 instance N "
                         "connects there as system 1 + N; any system id is accepted)")
    ap.add_argument("--vehicle", choices=tuple(VEHICLES), default="paper",
                    help="vehicle profile, applied before --params: paper (the paper's vehicle, airborne "
                         "start, 50 s; default) or iris (Gazebo's iris as PX4 SITL flies it: "
                         "params/sim_iris.params, ground start, no duration limit, 250 Hz)")
    ap.add_argument("--home", metavar="LAT,LON,ALT",
                    help="the local frame's origin (degrees, degrees, metres AMSL); default "
                         "PX4_HOME_LAT/LON/ALT when set, else PX4 SITL's home (47.397742, 8.545594, 488)")
    ap.add_argument("--lockstep", action="store_true",
                    help="lockstep from the first HIL_ACTUATOR_CONTROLS with the lockstep flag: a sample is "
                         "simulated when its command (time_usec at or after the sample's) arrives, or after "
                         "SIM_LOCKSTEP_T with the last command (counted); deterministic with flightctl")
    ap.add_argument("--rate", type=cli_args.positive, metavar="HZ",
                    help="sensor/command rate, a divisor of SIM_RATE_HZ (default 1000 in real "
                         "time, 250 in lockstep; iris 250)")
    ap.add_argument("--timeout", type=cli_args.positive, metavar="S",
                    help="wall seconds without a command before the controller is reported lost "
                         "(default 5; iris 30: PX4 boots before its first command)")
    ap.add_argument("--start", choices=STARTS,
                    help="air: in trim on the mission's first point (paper default); ground: resting "
                         "level at z = 0 below it (iris default: at the home)")
    ap.add_argument("--start-mission", metavar="MISSION",
                    help="the mission whose first point the vehicle starts at: paper (the paper profile's "
                         "default), hover, step, or a waypoint .csv / QGC .plan file (flightctl --with-sim "
                         "passes its own); the iris profile starts at the home")
    ap.add_argument("--frame", choices=tuple(FRAME_CODES),
                    help="rotor geometry and wire order (SIM_FRAME): plus (the paper's) or x (PX4 quad-X)")
    ap.add_argument("--wind", choices=tuple(WIND_CODES),
                    help="wind model (SIM_WIND; default paper, the shear wind of eq 37)")
    ap.add_argument("--noise", action="store_true",
                    help="band-limited white process noise on the accelerations (SIM_NOISE_EN=1)")
    ap.add_argument("--sensors", choices=SENSOR_PRESETS,
                    help="ideal, light, typical: an estimator's output in ODOMETRY (SIM_EP_*, SIM_GYR_*, "
                         "SIM_SNS_DELAY; what flightctl flies on); raw (Gazebo Classic's iris sensors as PX4 v1.15 "
                         "flies them), raw-light (a better IMU and GPS), raw-gz (today's Gazebo: white noise, "
                         "no IMU bias): raw sensors in HIL_SENSOR / HIL_GPS, each at its own rate, "
                         "ODOMETRY off (what PX4 flies on).  Default: as the parameters say (ideal)")
    ap.add_argument("--seed", type=cli_args.count, metavar="N", help="seed of every random process (SIM_SEED)")
    ap.add_argument("--duration", type=cli_args.non_negative, metavar="S",
                    help="simulated seconds to fly from the first command (default 50, the paper's flight; "
                         "iris: no limit; 0: no limit)")
    ap.add_argument("--params", metavar="FILE",
                    help="sim_bridge parameter file (.params), applied before the options above")
    ap.add_argument("--summary-json", metavar="PATH", help="also write the summary as JSON to PATH")
    ap.add_argument("--log", metavar="DIR", help="record the link as a .tlog in DIR")
    ap.add_argument("--truth-log", metavar="PATH",
                    help="write the truth per sample as CSV (time_us, phase, NED position and velocity, "
                         "roll/pitch/yaw, rotor commands, armed, wind) at the end")
    ap.add_argument("--gcs", type=cli_args.port, metavar="PORT",
                    help="the simulator's own parameter port (UDP, MAVLink parameter protocol; off by default)")
    ap.add_argument("--bind", default=HOST, metavar="ADDR", help=f"address both ports bind (default {HOST})")
    ap.add_argument("--signing-key", metavar="FILE",
                    help="MAVLink 2 signing on the simulator link and the parameter port (32 bytes or 64 hex "
                         "digits, readable by the owner only)")
    ap.add_argument("--quiet", action="store_true", help="no progress or status lines on stderr")
    return ap


def sim_param_set_from_args(args) -> ParamSet:
    ps = default_sim_params()
    ps.update(VEHICLES[getattr(args, "vehicle", "paper")])
    if args.params:
        ps.load(args.params, compid=COMPONENT_ID)
    overrides = {}
    if args.wind is not None:
        overrides["SIM_WIND"] = WIND_CODES[args.wind]
    if args.noise:
        overrides["SIM_NOISE_EN"] = 1
    if args.sensors is not None:
        overrides.update(sensor_preset_params(args.sensors))
    if args.seed is not None:
        overrides["SIM_SEED"] = args.seed
    if args.frame is not None:
        overrides["SIM_FRAME"] = FRAME_CODES[args.frame]
    ps.update(overrides)
    return ps


def open_link(args) -> MavLink:
    kw = dict(expected_sysid=CONTROLLER_SYSID, source_system=SYSTEM_ID, source_component=COMPONENT_ID)
    host = getattr(args, "bind", HOST)
    if args.tcp is not None:
        port = args.tcp if args.tcp >= 0 else DEFAULT_TCP_PORT + getattr(args, "instance", 0)
        return MavLink.tcp_server(port, host, **kw)
    return MavLink.udp_server(DEFAULT_UDP_PORT if args.udp is None else args.udp, host, **kw)


def format_summary(s: dict) -> str:
    ended = s["end"] + (" (by a signal: SIGINT, SIGHUP, or SIGTERM as flightctl ends its bundled simulator)"
                        if s["end"] == "interrupted" else "")
    rows = [("ended", ended),
            ("mode", f"{s['mode']} at {s['rate_hz']:g} Hz"),
            ("position RMSE (truth vs target)",
             "n/a (no POSITION_TARGET_LOCAL_NED received)" if s["rmse_position"] is None
             else f"{s['rmse_position']:.5f} m over {s['scored_steps']} steps"),
            ("steps", f"{s['steps']} ({s['duration_s']:.3f} s simulated, {s['wall_s']:.2f} s wall)")]
    td = s["touchdown"]
    rows.append(("touchdown", "none" if td is None else
                 f"t = {td['time_s']:.3f} s, {td['vertical_speed_mps']:.3f} m/s down, "
                 f"{td['horizontal_speed_mps']:.3f} m/s horizontal"))
    rows.append(("saturation fraction", f"{s['saturation_fraction']:.4f}"))
    rows.append(("freewheeling", f"{s['freewheel_samples']} samples before the first command"))
    rows.append(("missed deadlines", f"n/a (lockstep; {s['lockstep_timeouts']} bounded waits ran out)"
                 if s["missed_deadlines"] is None
                 else f"{s['missed_deadlines']} (schedule slips {s['schedule_slips']})"))
    if s.get("autopilot"):
        rows.append(("autopilot", f"system {s['autopilot']['sysid']} component {s['autopilot']['compid']}"))
    rows.append(("commands", ", ".join(f"{k} {v}" for k, v in s["commands"].items())))
    dropped = {k: v for k, v in s["dropped_packets"].items() if v}
    rows.append(("dropped packets", ", ".join(f"{k} {v}" for k, v in dropped.items()) or "none"))
    losses = s["command_loss"]["events"]
    if losses:
        rows.append(("command loss", "; ".join(f"motors to zero {e['after_s']:.3f} s after the last command "
                                               f"(t = {e['sim_time_s']:.3f} s)" for e in losses)))
    width = max(len(name) for name, _ in rows)
    return "\n".join([f"{PROG} summary"] + [f"  {name:<{width}}  {value}" for name, value in rows])


MIN_RATE_HZ = 1.0          # the slowest sample rate (a sample is 1 / rate of physics steps)
MAX_DURATION_S = 1.0e7     # about 116 days of simulated time


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "params":  # the simulator's own parameters, at a desk
        from flightctl.params_cli import main as params_main
        from .param_decls import default_sim_params
        return params_main(argv[1:], prog="sim_bridge params", factory=default_sim_params, compid=200)
    args = build_parser().parse_args(argv)

    def say(text: str) -> None:
        print(f"{PROG}: {text}", file=sys.stderr, flush=True)

    info = (lambda text: None) if args.quiet else say
    rt_rate, ls_rate, start, duration, timeout = PROFILE_DEFAULTS[args.vehicle]
    rate = args.rate if args.rate is not None else (ls_rate if args.lockstep else rt_rate)
    start = args.start or start
    duration = args.duration if args.duration is not None else duration
    if duration == 0:
        duration = math.inf
    timeout = args.timeout if args.timeout is not None else timeout
    if not (duration > 0 and timeout > 0 and rate > 0 and math.isfinite(timeout) and math.isfinite(rate)):
        say("error: --duration, --timeout and --rate must be positive")
        return 2
    if rate < MIN_RATE_HZ:
        say(f"error: --rate {rate:g}: below {MIN_RATE_HZ:g} Hz (a sample would take that many seconds of physics)")
        return 2
    if math.isfinite(duration) and duration > MAX_DURATION_S:
        say(f"error: --duration {duration:g}: longer than {MAX_DURATION_S:g} s (0: until the autopilot stops)")
        return 2
    if not 0 <= args.instance <= 255 - SYSTEM_ID:
        say("error: --instance must be 0..254")
        return 2
    if args.instance and not (args.tcp is not None and args.tcp < 0):
        say(f"error: --instance {args.instance} names the TCP port 4560 + N: give it with --tcp and no port"
            " (it has no meaning with --udp or --tcp PORT)")
        return 2
    if start == "air" and args.vehicle == "iris" and not args.start_mission:
        say("error: --start air --vehicle iris: the iris starts at its home, on the ground; give --start-mission"
            " for a point in the air to start at")
        return 2
    try:
        if args.summary_json:
            cli_args.check_output_file("--summary-json", args.summary_json)
        if args.log:
            cli_args.check_output_dir("--log", args.log)
        if args.truth_log:
            cli_args.check_output_file("--truth-log", args.truth_log)
        if args.params:
            cli_args.check_input_file("--params", args.params)
        home = home_from(args)
        param_set = sim_param_set_from_args(args)
        params = param_set.as_dict()
        divider = control_divider(float(params["SIM_RATE_HZ"]), rate)
        key = load_signing_key(args.signing_key) if args.signing_key else None
        if args.start_mission:  # where the mission flightctl flies starts
            first = make_trajectory(args.start_mission).sample(0.0)
        elif args.vehicle == "iris":  # at the home, yaw north
            first = SimpleNamespace(position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0),
                                    acceleration=(0.0, 0.0, 0.0), jerk=(0.0, 0.0, 0.0), snap=(0.0, 0.0, 0.0),
                                    yaw=0.0, yaw_rate=0.0)
        else:
            first = PaperTrajectory().sample(0.0)
        sim = Simulation(params, initial_state(start, first))
        pin_to_cpus(int(params["SIM_CPU_MASK"]), "SIM_CPU_MASK")
    except (ParamError, ValueError, LinkError, CliError, OSError) as exc:
        say(f"error: {exc}")
        return 2
    gcs = None
    try:
        link = open_link(args)
        if args.gcs:
            from .gcs import SimParamPort
            gcs = SimParamPort(MavLink.udp_server(args.gcs, args.bind, source_system=SYSTEM_ID,
                                                  source_component=COMPONENT_ID), param_set)
    except LinkError as exc:  # PortInUseError included: we never share a port; a taken port or an
        say(f"error: {exc}")   # address that cannot be bound is a bad option, as flightctl's --gcs is
        if gcs is None and "link" in locals():
            link.close()
        return 2
    if key is not None:
        link.enable_signing(key, link_id=2)
        if gcs is not None:
            gcs.link.enable_signing(key, link_id=3)
    try:
        if args.log:
            os.makedirs(args.log, exist_ok=True)
            path = os.path.join(args.log, time.strftime(f"{PROG}-%Y%m%d-%H%M%S.tlog"))
            link.open_tlog(path)
            info(f"logging the link to {path}")
        config = EndpointConfig(rate, divider, duration, args.lockstep, timeout,
                                float(params["SIM_CMD_LOSS_T"]), float(params["SIM_SPIN_US"]) * 1e-6,
                                float(params["SIM_LOCKSTEP_T"]), home)
        endpoint = VehicleEndpoint(link, sim, config, log=say, progress=info, gcs=gcs)
        if args.truth_log:
            endpoint.truth_rows = []
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # SIGHUP: its terminal closed
            signal.signal(sig, lambda signum, frame: endpoint.request_stop("interrupted"))
        host, port = link.local_address
        info(f"{'TCP' if args.tcp is not None else 'UDP'} {host}:{port}, vehicle {args.vehicle}, start {start}, "
             f"wind {sim.wind_name}, sensors {(args.sensors or 'raw') if int(params['SIM_RAW_EN']) else 'estimator output'}, "
             f"home {home.lat_deg:.6f},{home.lon_deg:.6f},{home.alt_m:g}; waiting for an autopilot (any system id)")
        if gcs is not None:
            info(f"parameter port UDP {args.bind}:{gcs.link.local_address[1]}")
        end = endpoint.run()
    finally:
        link.close()
        if gcs is not None:
            gcs.close()
    summary = endpoint.summary(end)
    if args.truth_log:
        from .endpoint import write_truth_csv
        write_truth_csv(args.truth_log, endpoint.truth_rows)
    print(format_summary(summary), flush=True)
    if args.summary_json:
        cli_args.write_text_atomically(args.summary_json, json.dumps(cli_args.json_safe(summary), indent=2,
                                                                     allow_nan=False))
    return 0 if end in ("completed", "interrupted") else 1


if __name__ == "__main__":
    sys.exit(main())
