#!/usr/bin/env python3
"""Hostile input while a lockstep flight runs: every bad packet must be counted, nothing may crash
or hang, and the flight must not notice.

Starts ``flightctl --with-sim --lockstep`` on free ports, waits until it flies (ATTITUDE on the
ground-station port), then sends bad packets at ``--rate`` per second (split between the targets)
until the mission's end, while both sides still read and count (the landing and the disarm after
it, three seconds of flight time at least, leave them time to):

- to flightctl's ground-station port, from the socket that introduced itself there as a ground
  station (system 255) with a HEARTBEAT (sent on, valid, once a second), so every packet reaches
  the parser and the gate;
- to sim_bridge's simulator port from a second socket: the simulator link is locked onto
  flightctl's address, so these are dropped unparsed and counted as ``wrong_peer``.

Kinds: ``random`` bytes, ``truncated`` and ``bitflip`` (1 or 3 bits) valid frames, valid frames
with ``nan_fields`` (NaN, inf, huge: parameter values, command parameters, rotor commands),
``wrong_ids`` (our own system id 1, a wrong target system or component, an id the allow list
refuses with ``--allow-list``), ``stranger``s (valid and dangerous: a forced disarm, a disarm,
AUTO.LAND, LAND, NDO_DO_EN = 0, from a second ground station, system 77, on the ground station's
own address; to the simulator, full throttle from another address), ``unknown_msgid`` frames and
a ``param_flood`` of PARAM_REQUEST_LIST.  None of them may change the flight: each would, if it
were wrongly accepted.

At the end it prints what was sent by kind and target, what each side counted (flightctl's
summary: the ground-station port's link drops, gate and refusals, and its parameter-list
requests; sim_bridge's summary: its link drops), checks that the sums match, and with ``--clean``
compares the position RMSE with a clean run of the same flight.  Exit status 0 when every check
holds.

  python tools/fuzz_link.py --rate 2000 --clean              # the whole paper flight, declared defaults
  python tools/fuzz_link.py --rate 1000 --duration 5 --json out/fuzz.json
"""
from __future__ import annotations

import argparse
import json
import os
import random
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("MAVLINK20", "1")

from flightctl.link import mavlink  # noqa: E402
from flightctl.trajectory import PaperTrajectory  # noqa: E402
from flightctl import cli_args  # noqa: E402
from sim_bridge.harness.ports import free_port  # noqa: E402

KINDS = ("random", "truncated", "bitflip", "nan_fields", "wrong_ids", "stranger", "unknown_msgid", "param_flood")
BURST_S = 0.005
RMSE_TOLERANCE = 0.01  # fuzzed vs clean position RMSE (relative): lockstep, so nothing may change it
GCS_SYS, GCS_COMP, OUR_SYS, OTHER_SYS, STRANGER_SYS = 255, 190, 1, 42, 77
HUGE = (float("nan"), float("inf"), float("-inf"), 1e30, -1e30)




class Packets:
    """Bad packets of each kind for one target ("gcs" or "sim")."""

    def __init__(self, rng: random.Random, target: str, refused_sysid: int | None):
        self.rng, self.target, self.refused_sysid = rng, target, refused_sysid
        self.enc = mavlink.MAVLink(None, srcSystem=GCS_SYS, srcComponent=GCS_COMP)
        self.own = mavlink.MAVLink(None, srcSystem=OUR_SYS, srcComponent=1)
        self.other = mavlink.MAVLink(None, srcSystem=refused_sysid or OTHER_SYS, srcComponent=GCS_COMP)
        self.stranger = mavlink.MAVLink(None, srcSystem=STRANGER_SYS, srcComponent=GCS_COMP)

    def _valid(self) -> bytes:
        """A harmless valid frame (for truncation and bit flips)."""
        e, r = self.enc, self.rng.randrange(4)
        if r == 0:
            msg = e.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        elif r == 1:
            msg = e.param_request_read_encode(1, 1, b"NDO_GAMMA", -1)
        elif r == 2:
            msg = e.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        else:
            msg = e.hil_actuator_controls_encode(1, [0.5] * 16, 129, 1)
        return msg.pack(e)

    def make(self, kind: str) -> bytes:
        rng, e = self.rng, self.enc
        if kind == "random":
            data = bytearray(rng.randbytes(rng.randint(1, 280)))
            if data[0] in (mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2):
                data[0] ^= 0x01
            return bytes(data)
        if kind == "truncated":
            frame = self._valid()
            return frame[:rng.randint(1, len(frame) - 1)]
        if kind == "bitflip":
            frame = bytearray(self._valid())
            for bit in rng.sample(range(len(frame) * 8), rng.choice((1, 3))):
                frame[bit // 8] ^= 1 << (bit % 8)
            return bytes(frame)
        if kind == "nan_fields":
            v = rng.choice(HUGE)
            r = rng.randrange(5)
            if r == 0:
                msg = e.param_set_encode(1, 1, b"NDO_K1_Z", v, mavlink.MAV_PARAM_TYPE_REAL32)
            elif r == 1:
                msg = e.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, v, 0, 0, 0, 0, 0, 0)
            elif r == 2:
                msg = e.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, v, 0, 0, 0, 0, 0, 0)
            elif r == 3:
                msg = e.command_long_encode(1, 1, mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 0, v, 0, 0, 0, 0, 0, 0)
            else:
                msg = e.hil_actuator_controls_encode(2**63, [v] * 16, 129, 1)
                if self.target == "gcs":  # not for a ground-station port: a PARAM_SET to one instead
                    msg = e.param_set_encode(1, 1, b"GDN_KP_XY", v, mavlink.MAV_PARAM_TYPE_REAL32)
            return msg.pack(e)
        if kind == "wrong_ids":
            r = rng.randrange(4 if self.refused_sysid else 3)
            land = (mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
            if r == 0:  # from our own system id
                return self.own.command_long_encode(1, 1, *land).pack(self.own)
            if r == 1:  # for another system
                return e.command_long_encode(7, 1, *land).pack(e)
            if r == 2:  # for another component
                return e.param_set_encode(1, 99, b"NDO_DO_EN", 0.0, mavlink.MAV_PARAM_TYPE_INT32).pack(e)
            return self.other.command_long_encode(1, 1, *land).pack(self.other)  # not in the allow list
        if kind == "stranger":  # valid, dangerous, from a second ground station on the same address
            st = self.stranger
            if self.target == "sim":  # full throttle from another address: the peer lock drops it
                return st.hil_actuator_controls_encode(1, [1.0] * 16, 129, 1).pack(st)
            r = rng.randrange(5)
            if r == 0:
                msg = st.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
            elif r == 1:
                msg = st.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
            elif r == 2:
                msg = st.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6, 0, 0, 0, 0)  # AUTO.LAND
            elif r == 3:
                msg = st.param_set_encode(1, 1, b"NDO_DO_EN", 0.0, mavlink.MAV_PARAM_TYPE_INT32)
            else:
                msg = st.command_int_encode(1, 1, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_LAND, 0, 0,
                                            0, 0, 0, 0, 0, 0, 0)
            return msg.pack(st)
        if kind == "unknown_msgid":
            msg_id = rng.randrange(60000, 2**24)
            while msg_id in mavlink.mavlink_map:
                msg_id = rng.randrange(60000, 2**24)
            payload = rng.randbytes(rng.randint(1, 40))
            header = struct.pack("<BBBBBBBHB", mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0, 0, GCS_SYS, GCS_COMP,
                                 msg_id & 0xFFFF, msg_id >> 16)
            crc = mavlink.x25crc(header[1:] + payload + b"\x00").crc
            return header + payload + struct.pack("<H", crc)
        if kind == "param_flood":
            return e.param_request_list_encode(1, 1).pack(e)
        raise ValueError(kind)


def flightctl_cmd(args, sim_port, gcs_port, tmp: Path, tag: str, params_file: str) -> list[str]:
    cmd = [sys.executable, "-m", "flightctl.cli", "--est", "odometry", "--udp", str(sim_port), "--with-sim", "--lockstep", "--quiet",
           "--gcs", str(gcs_port), "--params", params_file, "--summary-json", str(tmp / f"{tag}_fc.json")]
    if args.sim_params:
        cmd += ["--sim-params", args.sim_params]
    if args.duration:
        cmd += ["--duration", f"{args.duration:g}"]
    return cmd + ["--", "--summary-json", str(tmp / f"{tag}_sim.json")]


def run(args, tmp: Path, tag: str, params_file: str, fuzz: bool) -> dict:
    sim_port, gcs_port = free_port(), free_port()
    proc = subprocess.Popen(flightctl_cmd(args, sim_port, gcs_port, tmp, tag, params_file), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    rng = random.Random(args.seed)
    targets = {"both": ("gcs", "sim"), "gcs": ("gcs",), "sim": ("sim",)}[args.target]
    sent = {t: {k: 0 for k in KINDS} for t in targets}
    makers = {t: Packets(random.Random(rng.random()), t, OTHER_SYS if args.allow_list else None) for t in targets}
    addr = {"gcs": ("127.0.0.1", gcs_port), "sim": ("127.0.0.1", sim_port)}
    gcs_sock, sim_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sockets = {"gcs": gcs_sock, "sim": sim_sock}
    for s in sockets.values():
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
    hello = mavlink.MAVLink(None, srcSystem=GCS_SYS, srcComponent=GCS_COMP)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    flying, t_start, t_fuzz, t_end, replies, flight_t = False, time.monotonic(), None, None, 0, 0.0
    stop_at = args.duration or PaperTrajectory().duration  # the mission's end: the landing follows
    next_hb = next_burst = 0.0
    try:
        while proc.poll() is None:
            now = time.monotonic()
            if now - t_start > args.timeout:
                raise TimeoutError(f"{tag}: flightctl did not finish within {args.timeout:g} s (a hang)")
            if now >= next_hb:  # a ground station: valid, never counted as bad
                next_hb = now + (1.0 if flying else 0.1)
                gcs_sock.sendto(hello.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                       mavlink.MAV_STATE_ACTIVE).pack(hello), addr["gcs"])
            while select.select([gcs_sock], [], [], 0)[0]:  # drain what the autopilot answers
                data = gcs_sock.recv(65535)
                replies += 1
                for m in parser.parse_buffer(data) or []:  # ATTITUDE: the vehicle is found (and the
                    if m.get_type() == "ATTITUDE":          # simulator locked onto flightctl); flight time
                        flying, flight_t = True, m.time_boot_ms * 1e-3
            if fuzz and t_end is None and flight_t >= stop_at:
                t_end = now  # stop while both sides still read: every packet sent can be counted
            if flying and fuzz and t_end is None and now >= next_burst:
                if t_fuzz is None:
                    t_fuzz = next_burst = now
                next_burst += BURST_S
                due = int(round(args.rate * (next_burst - t_fuzz))) - sum(sum(v.values()) for v in sent.values())
                for i in range(max(due, 0)):
                    target = targets[i % len(targets)]
                    kind = rng.choice(KINDS)
                    sockets[target].sendto(makers[target].make(kind), addr[target])
                    sent[target][kind] += 1
            time.sleep(max(min(next_burst, next_hb) - time.monotonic(), 0.0005) if fuzz and flying else 0.01)
        t_end = t_end or time.monotonic()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for s in sockets.values():
            s.close()
    err = proc.stderr.read()
    fc_path, sim_path = tmp / f"{tag}_fc.json", tmp / f"{tag}_sim.json"
    fc = json.loads(fc_path.read_text()) if fc_path.exists() else None
    sim = json.loads(sim_path.read_text()) if sim_path.exists() else None
    fuzz_s = (t_end - t_fuzz) if t_fuzz is not None else 0.0
    return {"status": proc.returncode, "stderr": err[-2000:], "fc": fc, "sim": sim, "sent": sent,
            "fuzz_s": fuzz_s, "replies": replies}


def account(result: dict) -> dict:
    """What each side counted against what was sent to it."""
    fc, sim, sent = result["fc"], result["sim"], result["sent"]
    out = {}
    if "gcs" in sent:
        g = fc["gcs"]
        refused = {k: v for k, v in g["refused"].items() if k != "param_list_flood"}
        counted = sum(g["dropped"].values()) + sum(g["ignored"].values()) + sum(refused.values())
        bad = sum(v for k, v in sent["gcs"].items() if k != "param_flood")
        out["gcs"] = {"sent_bad": bad, "counted": counted, "sent_flood": sent["gcs"]["param_flood"],
                      "flood_counted": g["param_list_requests"], "dropped": g["dropped"], "ignored": g["ignored"],
                      "refused": g["refused"],
                      "ok": counted == bad and g["param_list_requests"] == sent["gcs"]["param_flood"]}
    if "sim" in sent:
        counted = sum(sim["dropped_packets"].values())
        total = sum(sent["sim"].values())
        out["sim"] = {"sent": total, "counted": counted, "dropped": sim["dropped_packets"], "ok": counted == total}
    return out


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=cli_args.positive, default=2000.0, help="bad packets per second, all targets together (default 2000)")
    ap.add_argument("--target", choices=("both", "gcs", "sim"), default="both")
    ap.add_argument("--duration", type=cli_args.positive, help="fly only the first S seconds (default: the whole mission)")
    ap.add_argument("--params", default=str(ROOT / "params" / "default.params"),
                    help="flightctl parameters (default: the declared defaults, the README's first flight)")
    ap.add_argument("--sim-params", help="sim_bridge parameters (default: its declared defaults)")
    ap.add_argument("--allow-list", action="store_true",
                    help=f"set GCS_SYSID_ALLOW to the fuzzer's id {GCS_SYS}; wrong_ids then also come from id {OTHER_SYS}")
    ap.add_argument("--seed", type=cli_args.count, default=1)
    ap.add_argument("--clean", action="store_true",
                    help=f"fly a clean run first and compare the position RMSE ({100 * RMSE_TOLERANCE:g} %% bound)")
    ap.add_argument("--timeout", type=cli_args.positive, default=900.0, help="wall seconds before a flight counts as hung")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = ap.parse_args(argv)
    cli_args.check_paths(ap, inputs=[("--params", args.params), ("--sim-params", args.sim_params)],
                         output_files=[("--json", args.json)])
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        params_file = args.params
        if args.allow_list:
            from flightctl.param_decls import default_params
            ps = default_params()
            ps.load(args.params)
            ps.set("GCS_SYSID_ALLOW", GCS_SYS)  # the fuzzer's ground station is the one allowed
            params_file = str(tmp / "fuzz.params")
            ps.save_qgc(params_file)
        clean = run(args, tmp, "clean", params_file, fuzz=False) if args.clean else None
        fuzzed = run(args, tmp, "fuzzed", params_file, fuzz=True)
    report = {"rate_requested": args.rate, "fuzz_s": fuzzed["fuzz_s"], "sent": fuzzed["sent"],
              "status": {"fuzzed": fuzzed["status"], "clean": None if clean is None else clean["status"]}}
    ok = fuzzed["status"] == 0 and fuzzed["fc"] is not None and fuzzed["sim"] is not None
    if not ok:
        print(f"flight failed (status {fuzzed['status']}):\n{fuzzed['stderr']}", file=sys.stderr)
    else:
        total = sum(sum(v.values()) for v in fuzzed["sent"].values())
        report["rate_achieved"] = total / fuzzed["fuzz_s"] if fuzzed["fuzz_s"] else 0.0
        report["accounting"] = account(fuzzed)
        ok = all(a["ok"] for a in report["accounting"].values())
        report["rmse_position"] = {"fuzzed_fc": fuzzed["fc"]["rmse_position"], "fuzzed_sim": fuzzed["sim"]["rmse_position"]}
        report["flightctl_end"] = fuzzed["fc"]["end"]
        report["sim_end"] = fuzzed["sim"]["end"]
        report["mission_complete"] = any(e["text"].startswith("mode mission -> land: mission complete")
                                         for e in fuzzed["fc"]["events"])
        # flightctl ends its bundled sim_bridge (SIGTERM: "interrupted") once the flight is over
        ok = ok and fuzzed["fc"]["end"] == "completed" and report["mission_complete"]
        if clean is not None:
            if clean["status"] != 0:
                print(f"clean flight failed (status {clean['status']}):\n{clean['stderr']}", file=sys.stderr)
                ok = False
            else:
                c, f = clean["fc"]["rmse_position"], fuzzed["fc"]["rmse_position"]
                report["rmse_position"].update(clean_fc=c, clean_sim=clean["sim"]["rmse_position"],
                                               relative_change=abs(f - c) / c)
                ok = ok and abs(f - c) <= RMSE_TOLERANCE * c
        print_report(report)
    report["ok"] = ok
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        cli_args.write_text_atomically(args.json, json.dumps(report, indent=2))
    print("fuzz: " + ("every check holds" if ok else "FAILED"))
    return 0 if ok else 1


def print_report(r: dict) -> None:
    print(f"fuzzing {r['fuzz_s']:.1f} s at {r['rate_achieved']:.0f} packets/s (asked {r['rate_requested']:g})")
    print(f"  {'kind':<14}" + "".join(f"{t:>10}" for t in r["sent"]))
    for kind in KINDS:
        print(f"  {kind:<14}" + "".join(f"{r['sent'][t][kind]:>10}" for t in r["sent"]))
    for target, a in r["accounting"].items():
        if target == "gcs":
            print(f"  flightctl GCS port: {a['sent_bad']} bad sent, {a['counted']} counted "
                  f"(dropped {_nz(a['dropped'])}; ignored {_nz(a['ignored'])}; refused {_nz(a['refused'])}); "
                  f"{a['sent_flood']} PARAM_REQUEST_LIST sent, {a['flood_counted']} counted"
                  f" -> {'ok' if a['ok'] else 'MISMATCH'}")
        else:
            print(f"  sim_bridge link: {a['sent']} sent, {a['counted']} counted ({_nz(a['dropped'])})"
                  f" -> {'ok' if a['ok'] else 'MISMATCH'}")
    rm = r["rmse_position"]
    line = f"  position RMSE fuzzed {rm['fuzzed_fc']:.6f} m (truth {rm['fuzzed_sim']:.6f} m)"
    if "clean_fc" in rm:
        line += f", clean {rm['clean_fc']:.6f} m (truth {rm['clean_sim']:.6f} m): change {100 * rm['relative_change']:.3f} %"
    print(line)


def _nz(d: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in d.items() if v) or "none"


if __name__ == "__main__":
    sys.exit(main())
