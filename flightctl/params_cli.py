"""``flightctl params`` / ``sim_bridge params``: parameters at a desk, as PX4/ArduPilot users expect.

  list                      every parameter: name, value, unit, description
  show NAME                 one parameter in full (range, default, description)
  check FILE                validate a .params file (QGC, MAVProxy or Mission Planner format): every
                            value against its declaration, then the set as a whole (the preflight
                            checks flightctl arms with)
  diff FILE                 what FILE changes against the declared defaults
  export [--format F]       the defaults (or --params FILE over them) as qgc, mavproxy or mp
  save FILE [--gcs PORT]    write the current values: of a running flightctl fetched over its
                            ground-station port, or of --params FILE over the defaults
  docs                      the Markdown reference (params/README.md is generated from it)

Exit status 0 on success, 1 when check finds errors or save --gcs gets no full answer (each as file:line: reason, then the
preflight problems), 2 on misuse (a bad option, an unreadable or invalid --params file).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from flightctl import cli_args
from flightctl.params import ParamError, ParamSet, format_value, markdown_table


def _parser(prog: str) -> argparse.ArgumentParser:
    ap = cli_args.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", metavar="FILE", help="start from this file instead of the declared defaults")
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="every parameter with its value")
    show = sub.add_parser("show", help="one parameter in full")
    show.add_argument("name")
    for name in ("check", "diff"):
        sp = sub.add_parser(name, help=f"{name} a parameter file")
        sp.add_argument("file")
    export = sub.add_parser("export", help="print the values as a parameter file")
    export.add_argument("--format", choices=("qgc", "mavproxy", "mp"), default="qgc")
    save = sub.add_parser("save", help="write the current values to FILE (QGC format)")
    save.add_argument("file")
    save.add_argument("--gcs", type=cli_args.port, metavar="PORT", help="fetch them from a running flightctl's ground-station port")
    save.add_argument("--timeout", type=cli_args.positive, default=10.0, help="seconds to wait for the parameters (with --gcs)")
    sub.add_parser("docs", help="print the Markdown reference")
    return ap


def _fetch_over_mavlink(params: ParamSet, port: int, timeout: float) -> None:
    """Act as a ground station (system 255): PARAM_REQUEST_LIST, collect every PARAM_VALUE."""
    from flightctl.link import MavLink
    with MavLink.udp_client("127.0.0.1", port, source_system=255, source_component=190) as link:
        link.send(link.mav.heartbeat_encode(6, 8, 0, 0, 0))  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
        link.send(link.mav.param_request_list_encode(1, 1))
        got, count = {}, None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and (count is None or len(got) < count):
            for msg, _ in link.poll(0.1):
                if msg.get_type() == "PARAM_VALUE":
                    count = msg.param_count
                    name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id
                    got[name] = msg.param_value
        if count is None:  # nothing answered: not a usage error, the vehicle is not there for us
            raise ParamError(f"--gcs {port}: no PARAM_VALUE within {timeout:g} s: no flightctl ground-station port "
                             "there, or another ground station holds it (it answers one at a time)")
        if len(got) < count:
            raise ParamError(f"--gcs {port}: got {len(got)} of {count} parameters within {timeout:g} s (nothing written)")
    params.update({name: params.from_wire(name, value) for name, value in got.items() if name in params})


def main(argv, prog: str, factory, compid: int = 1, preflight=None) -> int:
    """``preflight(values) -> [problem, ...]``: the checks of the parameter set as a whole that
    ``check`` runs after the per-value ones (flightctl's arming checks)."""
    args = _parser(prog).parse_args(argv)
    params: ParamSet = factory()
    try:
        if args.params:
            cli_args.check_input_file("--params", args.params)
        if args.command in ("check", "diff"):
            cli_args.check_input_file(args.command, args.file)
    except cli_args.UsageError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    try:
        params.load(args.params, compid=compid) if args.params else None
    except (ParamError, OSError) as exc:
        print(f"{prog}: --params: {exc}", file=sys.stderr)
        return 2
    try:
        if args.command == "list":
            for p in params.decls:
                print(f"{p.name:<16} {format_value(p, params[p.name]):>12} {p.unit:<12} {p.short}")
        elif args.command == "show":
            if args.name not in params:
                print(f"{prog}: no parameter {args.name!r}", file=sys.stderr)
                return 2
            p = params.decl(args.name)
            print(f"{p.name} ({p.ptype}, group {p.group}): {p.short}")
            if p.long:
                print(f"  {p.long}")
            print(f"  value {format_value(p, params[p.name])} {p.unit}; default {format_value(p, p.default)}; "
                  f"range {format_value(p, p.min)} .. {format_value(p, p.max)}"
                  + ("; cannot change while armed" if p.reboot_required else ""))
        elif args.command == "check":
            values = params.load_file(args.file, compid=compid)
            problems = preflight({**params.as_dict(), **values}) if preflight is not None else []
            if problems:
                for problem in problems:
                    print(f"{args.file}: {problem}", file=sys.stderr)
                print(f"{args.file}: {len(values)} parameters, each valid, but the set fails "
                      f"{len(problems)} preflight check(s): flightctl would refuse to arm", file=sys.stderr)
                return 1
            print(f"{args.file}: {len(values)} parameters, all valid (each, and the set's preflight checks)")
        elif args.command == "diff":
            values = params.load_file(args.file, compid=compid)
            changed = {n: v for n, v in values.items() if v != params[n]}
            for name, value in changed.items():
                p = params.decl(name)
                print(f"{name:<16} {format_value(p, params[name]):>12} -> {format_value(p, value):<12} {p.unit}")
            print(f"{len(changed)} of {len(values)} values in {args.file} differ", file=sys.stderr)
        elif args.command == "export":
            import io
            import tempfile
            with tempfile.TemporaryDirectory() as tmp:
                path = os.path.join(tmp, "out.params")
                {"qgc": lambda: params.save_qgc(path, 1, compid), "mavproxy": lambda: params.save_mavproxy(path),
                 "mp": lambda: params.save_mission_planner(path)}[args.format]()
                sys.stdout.write(io.open(path).read())
        elif args.command == "save":
            cli_args.check_output_file("save", args.file)
            source = f"fetched from a running flightctl on UDP {args.gcs}" if args.gcs else (
                f"from {args.params} over the declared defaults" if args.params else "the declared defaults")
            if args.gcs:
                _fetch_over_mavlink(params, args.gcs, args.timeout)
            params.save_qgc(args.file, 1, compid, header=f"saved by {prog} save: {source}")
            print(f"wrote {len(params)} parameters to {args.file} ({source})")
        elif args.command == "docs":
            print(markdown_table(params.decls, title=f"{prog.split()[0]} parameters"))
    except ParamError as exc:
        print(str(exc), file=sys.stderr)
        return 1
    except BrokenPipeError:  # the reader had enough (``list | head``): no error, and nothing more to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the interpreter's exit flush too
        return 0
    except (OSError, cli_args.UsageError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    return 0
