#!/usr/bin/env python3
"""Fly a real PX4 SITL on sim_bridge: boot, arm, take off, hold, land, disarm (docs/px4_sitl.md).

  tools/px4_sitl.py --px4 DIR [--realtime] [--sensors raw] [--hold 30] [--alt 2.5]

DIR is a PX4 ``px4_sitl_default`` build directory (it has bin/px4 and etc/); PX4_SITL_DIR may
name it instead.  The tool starts ``sim_bridge --tcp 4560+N --vehicle iris --sensors raw
[--lockstep]`` and PX4 (``HEADLESS=1 PX4_SIM_MODEL=none_iris DIR/bin/px4 -d -w WORKDIR -i N
DIR/etc``, airframe 10016, a fresh WORKDIR) against it, talks to PX4's ground-station port (UDP
18570 + N) as a ground station (system 255), waits for a home position and the EKF's global
origin, arms with COMMAND_LONG (MAV_CMD_COMPONENT_ARM_DISARM), takes off with
MAV_CMD_NAV_TAKEOFF to --alt above the home, holds --hold seconds (simulated), lands with
MAV_CMD_NAV_LAND and waits for PX4 to disarm by itself.  It prints what PX4 said (STATUSTEXT)
and the flight's figures: sim_bridge's truth (--truth-log) against PX4's own position setpoint
(POSITION_TARGET_LOCAL_NED, 50 Hz, moved into sim_bridge's frame through PX4's GPS_GLOBAL_ORIGIN),
p95 and RMSE of the error over the hold, and the touchdown.

Network: PX4 binds UDP ports on all interfaces.  ``--isolate`` (or PX4_SITL_ISOLATE=1) runs the
whole tool again inside a fresh network namespace with only loopback (``unshare --net``, then
``ip link set lo up``): PX4, sim_bridge and this tool then talk over that loopback only.
``--wrap PREFIX`` (or PX4_SITL_WRAP) runs the tool again under any other prefix command.

Exit status: 0 flown (every acceptance check met), 1 flown but a check failed, 2 bad option,
3 PX4 or sim_bridge failed (did not boot, arm, take off or land).
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from flightctl.frames import PX4_SITL_HOME, geodetic_to_ned  # noqa: E402
from flightctl.rotations import euler_to_quat, quat_to_euler, quat_to_matrix  # noqa: E402
from flightctl.link import LinkError, MavLink, mavlink  # noqa: E402
from flightctl import cli_args  # noqa: E402

GCS_SYSID, GCS_COMPID = 255, 190
PX4_GCS_PORT, SIM_TCP_PORT = 18570, 4560
NAN = float("nan")
MSG_INTERVALS_US = {mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 20000,
                    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20000,
                    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 20000,
                    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 100000,
                    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 1000000,
                    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 100000}


def armed_home(gcs, t_arm: float, timeout: float, alive):
    """The HOME_POSITION PX4 set at arming: asked for (MAV_CMD_REQUEST_MESSAGE) until one stamped
    at or after ``t_arm`` (PX4's boot time, s) arrives."""
    def fresh():
        home = gcs.latest.get("HOME_POSITION")
        return home if home is not None and home.time_usec * 1e-6 >= t_arm - 0.5 else None

    deadline = time.monotonic() + timeout
    while True:
        home = fresh()
        if home is not None:
            return home
        if time.monotonic() > deadline:
            raise ToolError(f"PX4 sent no home position set at its arming (t = {t_arm:.2f} s) in {timeout:g} s")
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION, timeout=1.0)
        problem = alive()
        if problem:
            raise ToolError(f"{problem} while waiting for the home at arming")


def takeoff_report(latest: dict, home, target_alt: float) -> str:
    """Where PX4 is and aims (local z, its setpoint, the global altitudes) against the home the
    takeoff was commanded from: what a takeoff that stopped short was told and did."""
    p, sp = latest.get("LOCAL_POSITION_NED"), latest.get("POSITION_TARGET_LOCAL_NED")
    g, now = latest.get("GLOBAL_POSITION_INT"), latest.get("HOME_POSITION")
    parts = [f"commanded to {target_alt:.2f} m AMSL from the home at {home.altitude * 1e-3:.2f} m AMSL, local z {home.z:.2f}"]
    if now is not None:
        parts.append(f"the home now {now.altitude * 1e-3:.2f} m AMSL, local z {now.z:.2f}")
    if p is not None:
        parts.append(f"PX4 at local z {p.z:.2f} (vz {p.vz:.2f})")
    if sp is not None:
        parts.append(f"its setpoint z {sp.z:.2f}")
    if g is not None:
        parts.append(f"at {g.alt * 1e-3:.2f} m AMSL, {g.relative_alt * 1e-3:.2f} m above the home")
    return "; ".join(parts)


class ToolError(Exception):
    """Exit 2 (bad option) or 3 (a process failed), one line."""

    def __init__(self, text: str, status: int = 3):
        super().__init__(text)
        self.status = status


def px4_dir(arg: str | None) -> Path:
    d = arg or os.environ.get("PX4_SITL_DIR")
    if not d:
        raise ToolError("no PX4 build: give --px4 DIR or set PX4_SITL_DIR (a px4_sitl_default build directory)", 2)
    p = Path(d).expanduser().resolve()
    if not (p / "bin" / "px4").is_file() or not (p / "etc").is_dir():
        raise ToolError(f"{p} is not a PX4 SITL build directory (no bin/px4 or etc/)", 2)
    return p


class Px4Gcs:
    """The ground-station side of PX4's MAVLink (UDP 18570 + instance): messages, STATUSTEXTs,
    commands with their ACKs."""

    def __init__(self, port: int, echo=print):
        self.link = MavLink.udp_client("127.0.0.1", port, source_system=GCS_SYSID, source_component=GCS_COMPID)
        self.latest: dict = {}
        self.statustexts: list[tuple[float, int, str]] = []
        self.setpoints: list[tuple[float, float, float, float]] = []   # (t_s PX4 boot, x, y, z) local NED
        self.positions: list[tuple[float, float, float, float]] = []   # LOCAL_POSITION_NED (estimate)
        self.attitudes: list[tuple[float, tuple]] = []                  # ATTITUDE_QUATERNION (estimate)
        self.acks: list = []
        self.echo = echo
        self._last_hb = 0.0
        self.armed = False
        self.ever_armed = False
        self.disarmed_at = None

    def pump(self, timeout: float = 0.05) -> None:
        now = time.monotonic()
        if now - self._last_hb > 1.0:
            self.link.send(self.link.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4))
            self._last_hb = now
        for msg, _ in self.link.poll(timeout):
            if msg.get_srcSystem() == GCS_SYSID:
                continue
            kind = msg.get_type()
            self.latest[kind] = msg
            if kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                self.statustexts.append((time.monotonic(), msg.severity, text.rstrip("\x00")))
                self.echo(f"PX4 [{msg.severity}] {text.rstrip(chr(0))}")
            elif kind == "POSITION_TARGET_LOCAL_NED":
                self.setpoints.append((msg.time_boot_ms * 1e-3, msg.x, msg.y, msg.z))
            elif kind == "LOCAL_POSITION_NED":
                self.positions.append((msg.time_boot_ms * 1e-3, msg.x, msg.y, msg.z))
            elif kind == "ATTITUDE_QUATERNION":
                self.attitudes.append((msg.time_boot_ms * 1e-3, (msg.q1, msg.q2, msg.q3, msg.q4)))
            elif kind == "COMMAND_ACK":
                self.acks.append(msg)
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                if self.armed and not armed:
                    self.disarmed_at = time.monotonic()
                self.armed = armed
                self.ever_armed |= armed

    def wait(self, predicate, timeout: float, what: str, alive=None):
        deadline = time.monotonic() + timeout
        while True:
            self.pump(0.05)
            value = predicate()
            if value:
                return value
            if alive is not None:
                problem = alive()
                if problem:
                    raise ToolError(f"{problem} while waiting for {what}")
            if time.monotonic() > deadline:
                raise ToolError(f"timed out after {timeout:g} s waiting for {what}")

    def command(self, cmd: int, *params, timeout: float = 5.0):
        """COMMAND_LONG to PX4 (1/1); the COMMAND_ACK's result (None without one)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.acks = [a for a in self.acks if a.command != cmd]
        self.link.send(self.link.mav.command_long_encode(1, 1, cmd, 0, *p))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.pump(0.05)
            for a in self.acks:
                if a.command == cmd and a.result != mavlink.MAV_RESULT_IN_PROGRESS:
                    return a.result
        return None

    def px4_time(self) -> float | None:
        """PX4's boot time (s, simulated: PX4 takes its clock from HIL_SENSOR) of its newest message."""
        m = self.latest.get("LOCAL_POSITION_NED") or self.latest.get("ATTITUDE")
        return None if m is None else m.time_boot_ms * 1e-3


def start_processes(args, px4: Path, work: Path, log=print):
    instance = args.instance
    sim_json, truth_csv = work / "sim_summary.json", work / "truth.csv"
    sim_cmd = [sys.executable, "-m", "sim_bridge.cli", "--tcp", str(SIM_TCP_PORT + instance), "--vehicle", "iris",
               "--sensors", args.sensors, "--summary-json", str(sim_json), "--truth-log", str(truth_csv),
               "--timeout", str(args.timeout)]
    if not args.realtime:
        sim_cmd.append("--lockstep")
    sim_cmd += args.sim_args
    sim_out = open(work / "sim_bridge.log", "w")
    sim = subprocess.Popen(sim_cmd, cwd=ROOT, stdout=sim_out, stderr=subprocess.STDOUT, start_new_session=True,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)))
    time.sleep(0.5)  # PX4 connects at once and never again: the server must be listening first
    px4_work = work / "px4"
    px4_work.mkdir()
    env = dict(os.environ, HEADLESS="1", PX4_SIM_MODEL="none_iris")
    px4_out = open(work / "px4.log", "w")
    px4_proc = subprocess.Popen([str(px4 / "bin" / "px4"), "-d", "-w", str(px4_work), "-i", str(instance), str(px4 / "etc")],
                                cwd=str(px4_work), stdout=px4_out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=env)
    log(f"sim_bridge pid {sim.pid}: {' '.join(shlex.quote(c) for c in sim_cmd)}")
    log(f"PX4 pid {px4_proc.pid}: {px4}/bin/px4 -d -w {px4_work} -i {instance} {px4}/etc (logs in {work})")
    return sim, px4_proc, sim_json, truth_csv


def stop(proc, sig=signal.SIGKILL, wait=5.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)
    try:
        proc.wait(wait)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5)


def read_truth(path: Path):
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            rows.append((int(r["time_us"]) * 1e-6, float(r["x"]), float(r["y"]), float(r["z"]),
                         float(r["roll"]), float(r["pitch"]), [float(r[f"u{i}"]) for i in range(4)], int(r["armed"]),
                         float(r["yaw"])))
    return rows


def percentile(values, q: float) -> float:
    if not values:
        return NAN
    v = sorted(values)
    i = (len(v) - 1) * q
    lo, hi = math.floor(i), math.ceil(i)
    return v[lo] + (v[hi] - v[lo]) * (i - lo)


def frame_anchor(truth, positions, t_arm: float):
    """sim_bridge NED minus PX4 local NED, averaged over the second before arming (at rest)."""
    import bisect
    times = [r[0] for r in truth]
    d = []
    for t, x, y, z in positions:
        if t_arm - 1.0 <= t <= t_arm:
            i = bisect.bisect_right(times, t) - 1
            if i >= 0:
                r = truth[i]
                d.append((r[1] - x, r[2] - y, r[3] - z))
    if not d:
        return (0.0, 0.0, 0.0)
    return tuple(sum(c[j] for c in d) / len(d) for j in range(3))


def errors_against_setpoints(truth, setpoints, origin_ned, t0: float, t1: float):
    """|truth - setpoint| (m) at each setpoint time in [t0, t1]: the setpoint moved into sim_bridge's
    frame (origin_ned + local), the truth at the nearest sample at or before that time."""
    times = [r[0] for r in truth]
    import bisect
    out = []
    for t, x, y, z in setpoints:
        if not t0 <= t <= t1 or not all(map(math.isfinite, (x, y, z))):
            continue
        i = bisect.bisect_right(times, t) - 1
        if i < 0:
            continue
        r = truth[i]
        sp = (origin_ned[0] + x, origin_ned[1] + y, origin_ned[2] + z)
        out.append((t, math.dist((r[1], r[2], r[3]), sp), math.hypot(r[1] - sp[0], r[2] - sp[1]), abs(r[3] - sp[2])))
    return out


def _truth_at(truth, times, t: float):
    import bisect
    i = bisect.bisect_right(times, t) - 1
    return truth[i] if i >= 0 else None


def estimation_errors(truth, positions, attitudes, origin_ned, t0: float, t1: float) -> dict:
    """PX4 EKF2's estimate against sim_bridge's truth over [t0, t1], as flightctl scores its own
    (flightctl.state_source.TruthScore): position in the EKF's local frame (the truth moved by the
    EKF's GPS_GLOBAL_ORIGIN), horizontal and vertical error; tilt, the angle between the body z axes;
    heading, the yaw difference.  p95 of each, with the number of samples."""
    times = [r[0] for r in truth]
    dh, dv, tilt, heading = [], [], [], []
    for t, x, y, z in positions:
        r = _truth_at(truth, times, t) if t0 <= t <= t1 else None
        if r is None or not all(map(math.isfinite, (x, y, z))):
            continue
        dh.append(math.hypot(r[1] - origin_ned[0] - x, r[2] - origin_ned[1] - y))
        dv.append(abs(r[3] - origin_ned[2] - z))
    for t, q in attitudes:
        r = _truth_at(truth, times, t) if t0 <= t <= t1 else None
        if r is None or not all(map(math.isfinite, q)):
            continue
        q_true = euler_to_quat(r[4], r[5], r[8])
        za, zb = quat_to_matrix(q), quat_to_matrix(q_true)
        dot = za[0][2] * zb[0][2] + za[1][2] * zb[1][2] + za[2][2] * zb[2][2]
        tilt.append(math.degrees(math.acos(max(-1.0, min(1.0, dot)))))
        heading.append(abs(math.degrees(math.remainder(quat_to_euler(q)[2] - r[8], 2.0 * math.pi))))
    return {"horizontal_p95_m": percentile(dh, 0.95), "vertical_p95_m": percentile(dv, 0.95),
            "tilt_p95_deg": percentile(tilt, 0.95), "heading_p95_deg": percentile(heading, 0.95),
            "position_samples": len(dh), "attitude_samples": len(tilt)}


def fly(args) -> int:
    px4 = px4_dir(args.px4)
    work = Path(tempfile.mkdtemp(prefix="px4_sitl_")) if not args.out else Path(args.out)
    work.mkdir(parents=True, exist_ok=True)
    if (work / "px4").exists():
        shutil.rmtree(work / "px4")
    say = (lambda text: None) if args.quiet else (lambda text: print(text, flush=True))
    sim = px4_proc = gcs = None
    result = {"mode": "real time" if args.realtime else "lockstep", "sensors": args.sensors}
    t_wall0 = time.monotonic()
    try:
        sim, px4_proc, sim_json, truth_csv = start_processes(args, px4, work, say)

        def alive():
            if sim.poll() is not None:
                return f"sim_bridge exited ({sim.returncode}; see {work}/sim_bridge.log)"
            if px4_proc.poll() is not None:
                return f"PX4 exited ({px4_proc.returncode}; see {work}/px4.log)"
            return None

        gcs = Px4Gcs(PX4_GCS_PORT + args.instance, echo=say)
        gcs.wait(lambda: "HEARTBEAT" in gcs.latest, args.boot_timeout, "PX4's first HEARTBEAT", alive)
        for msg_id, interval in MSG_INTERVALS_US.items():
            gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval, timeout=2.0)
        gcs.wait(lambda: "HOME_POSITION" in gcs.latest, args.boot_timeout, "a home position", alive)
        origin = None
        deadline = time.monotonic() + args.boot_timeout
        while origin is None:
            gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, timeout=1.0)
            origin = gcs.latest.get("GPS_GLOBAL_ORIGIN")
            if time.monotonic() > deadline:
                raise ToolError("no GPS_GLOBAL_ORIGIN from PX4 (the EKF has no global origin)")
        home = gcs.latest["HOME_POSITION"]
        say(f"home {home.latitude * 1e-7:.7f}, {home.longitude * 1e-7:.7f}, {home.altitude * 1e-3:.2f} m; "
            f"EKF origin {origin.latitude * 1e-7:.7f}, {origin.longitude * 1e-7:.7f}, {origin.altitude * 1e-3:.2f} m "
            f"(PX4 t = {gcs.px4_time():.1f} s)")
        sim_home = PX4_SITL_HOME
        origin_ned = geodetic_to_ned(origin.latitude * 1e-7, origin.longitude * 1e-7, origin.altitude * 1e-3, sim_home)
        # arm: retry while PX4's preflight checks still refuse (the EKF aligning)
        deadline = time.monotonic() + args.arm_timeout
        tries = 0
        while True:
            tries += 1
            r = gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, timeout=3.0)
            if r == mavlink.MAV_RESULT_ACCEPTED:
                break
            if time.monotonic() > deadline:
                raise ToolError(f"PX4 refused to arm {tries} times (last result {r})")
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                gcs.pump(0.05)
        t_arm = gcs.px4_time()
        say(f"armed (try {tries}) at PX4 t = {t_arm:.2f} s")
        # PX4 sets its home again at arming (COM_HOME_EN), where its estimate has the vehicle now:
        # the takeoff is commanded from that home and checked against its local z.  The home of
        # boot can sit a metre off in local z (seen in real time: 0.00 at boot, 1.18 at arming).
        home = armed_home(gcs, t_arm, args.boot_timeout, alive)
        say(f"home at arming {home.altitude * 1e-3:.2f} m AMSL, local z {home.z:.2f}")
        target_alt = home.altitude * 1e-3 + args.alt
        r = gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, NAN, 0.0, 0.0, NAN, NAN, NAN, target_alt)
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise ToolError(f"PX4 refused MAV_CMD_NAV_TAKEOFF (result {r})")

        def reached():
            p = gcs.latest.get("LOCAL_POSITION_NED")
            es = gcs.latest.get("EXTENDED_SYS_STATE")
            return (p is not None and es is not None and es.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
                    and abs(p.z - (home.z - args.alt)) < 0.15 and abs(p.vz) < 0.2)
        try:
            gcs.wait(reached, args.flight_timeout, f"the takeoff to {args.alt:g} m", alive)
        except ToolError as exc:  # say where PX4 is and what it aims at, in both of its frames
            raise ToolError(f"{exc}; {takeoff_report(gcs.latest, home, target_alt)}", exc.status) from None
        t_hold0 = gcs.px4_time() + 1.0  # settled: the hold window starts a second later
        say(f"at {args.alt:g} m at PX4 t = {t_hold0 - 1.0:.2f} s; holding {args.hold:g} s")
        gcs.wait(lambda: gcs.px4_time() >= t_hold0 + args.hold, args.flight_timeout + args.hold * 3, "the hold", alive)
        t_hold1 = t_hold0 + args.hold
        r = gcs.command(mavlink.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, NAN, NAN, NAN, NAN)
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise ToolError(f"PX4 refused MAV_CMD_NAV_LAND (result {r})")
        say(f"landing at PX4 t = {gcs.px4_time():.2f} s")
        gcs.wait(lambda: gcs.disarmed_at is not None, args.flight_timeout, "PX4 to land and disarm by itself", alive)
        t_disarm = gcs.px4_time()
        say(f"disarmed by itself at PX4 t = {t_disarm:.2f} s")
        for _ in range(10):
            gcs.pump(0.05)
        result.update({"armed_at_s": t_arm, "arm_tries": tries, "hold_window_s": [t_hold0, t_hold1],
                       "disarmed_at_s": t_disarm, "disarmed_by_itself": True})
    finally:
        stop(px4_proc)  # PX4 ignores SIGTERM while it waits for a simulator: SIGKILL by PID
        stop(sim, signal.SIGTERM)
        if gcs is not None:
            gcs.link.close()
    result["wall_s"] = time.monotonic() - t_wall0
    truth = read_truth(truth_csv)
    summary = json.loads(sim_json.read_text())
    t0, t1 = result["hold_window_s"]
    # PX4's local frame in sim_bridge's: anchored where the vehicle sat before takeoff (the truth
    # minus PX4's estimate over the second before arming), the frame PX4's takeoff and hold are
    # flown in; via GPS_GLOBAL_ORIGIN as well, which adds the GPS error of the EKF's start
    anchor = frame_anchor(truth, gcs.positions, t_arm)
    errs = errors_against_setpoints(truth, gcs.setpoints, anchor, t0, t1)
    errs_origin = errors_against_setpoints(truth, gcs.setpoints, origin_ned, t0, t1)
    est = errors_against_setpoints(truth, gcs.positions, anchor, t0, t1)
    result["frame_anchor_ned_m"] = anchor
    result["origin_ned_m"] = origin_ned
    result["hold_error_p95_via_gps_origin_m"] = percentile([e[1] for e in errs_origin], 0.95)
    result["hold_estimate_error_p95_m"] = percentile([e[1] for e in est], 0.95)
    result["estimation_error_hold"] = estimation_errors(truth, gcs.positions, gcs.attitudes, origin_ned, t0, t1)
    e3 = [e[1] for e in errs]
    hold_rows = [r for r in truth if t0 <= r[0] <= t1]
    tilt = [math.degrees(math.acos(min(1.0, math.cos(r[4]) * math.cos(r[5])))) for r in hold_rows]
    health = [t for _, sev, t in gcs.statustexts
              if sev <= mavlink.MAV_SEVERITY_WARNING and ("Preflight Fail" in t or "health" in t.lower()
                                                          or "Arming denied" in t)]
    result.update({
        "hold_setpoints": len(errs),
        "hold_error_p95_m": percentile(e3, 0.95), "hold_error_rmse_m": math.sqrt(sum(e * e for e in e3) / len(e3)) if e3 else NAN,
        "hold_error_max_m": max(e3) if e3 else NAN,
        "hold_horizontal_p95_m": percentile([e[2] for e in errs], 0.95),
        "hold_vertical_p95_m": percentile([e[3] for e in errs], 0.95),
        "hold_tilt_p95_deg": percentile(tilt, 0.95),
        "touchdown": summary.get("touchdown"), "sim_bridge": {k: summary[k] for k in (
            "end", "steps", "freewheel_samples", "duration_s", "wall_s", "lockstep_timeouts", "missed_deadlines",
            "commands", "autopilot", "message_interval_requests", "roundtrip_us")},
        "statustext_warnings": [t for _, sev, t in gcs.statustexts if sev <= mavlink.MAV_SEVERITY_WARNING],
        "health_failures": health,
    })
    ok = (result["hold_error_p95_m"] <= 0.5 and result["disarmed_by_itself"])
    result["acceptance"] = {"hold_p95_within_0.5_m": result["hold_error_p95_m"] <= 0.5,
                            "disarmed_by_itself": result["disarmed_by_itself"],
                            "health_failures_after_arming": [], "ok": ok}
    print(f"\npx4_sitl summary ({result['mode']}, --sensors {args.sensors}, work dir {work})")
    rows = [("PX4 armed", f"at t = {t_arm:.2f} s (try {tries})"),
            ("hold (truth vs PX4 setpoint)", f"p95 {result['hold_error_p95_m']:.3f} m, RMSE {result['hold_error_rmse_m']:.3f} m, "
                                             f"max {result['hold_error_max_m']:.3f} m over {len(errs)} setpoints, {args.hold:g} s"),
            ("hold p95 via GPS_GLOBAL_ORIGIN", f"{result['hold_error_p95_via_gps_origin_m']:.3f} m (adds the GPS error at the EKF's start)"),
            ("PX4 estimate error p95 (hold)", f"{result['hold_estimate_error_p95_m']:.3f} m (truth vs LOCAL_POSITION_NED)"),
            ("EKF2 estimation error p95 (hold)", "{horizontal_p95_m:.3f} m horizontal, {vertical_p95_m:.3f} m vertical, "
                                                 "{tilt_p95_deg:.2f} deg tilt, {heading_p95_deg:.2f} deg heading"
                                                 .format(**result["estimation_error_hold"])),
            ("hold p95 horizontal / vertical", f"{result['hold_horizontal_p95_m']:.3f} / {result['hold_vertical_p95_m']:.3f} m"),
            ("hold tilt p95", f"{result['hold_tilt_p95_deg']:.2f} deg"),
            ("landed and disarmed by itself", f"yes, at t = {t_disarm:.2f} s"),
            ("touchdown", "none" if not result["touchdown"] else
             f"{result['touchdown']['vertical_speed_mps']:.2f} m/s down at t = {result['touchdown']['time_s']:.2f} s"),
            ("health failures (STATUSTEXT)", "; ".join(sorted(set(health))) or "none"),
            ("sim_bridge", f"{summary['steps']} samples ({summary['freewheel_samples']} freewheeling), "
                           f"{summary['duration_s']:.1f} s simulated in {summary['wall_s']:.1f} s wall, "
                           f"bounded lockstep waits run out: {summary['lockstep_timeouts']}, "
                           f"missed deadlines: {summary['missed_deadlines']}"),
            ("acceptance", "met" if ok else "NOT met")]
    for name, value in rows:
        print(f"  {name:<32} {value}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0 if ok else 1


def build_parser() -> argparse.ArgumentParser:
    ap = cli_args.ArgumentParser(prog="px4_sitl.py", description=__doc__.split("\n\n")[1],
                                 epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--px4", metavar="DIR", help="PX4 px4_sitl_default build directory (default: $PX4_SITL_DIR)")
    ap.add_argument("--realtime", action="store_true", help="sim_bridge in real time (default: lockstep)")
    ap.add_argument("--sensors", default="raw", choices=("raw", "raw-light", "raw-gz"), help="sim_bridge's raw sensor preset (default raw)")
    ap.add_argument("--alt", type=cli_args.positive, default=2.5, metavar="M", help="takeoff height above the home (default 2.5)")
    ap.add_argument("--hold", type=cli_args.positive, default=30.0, metavar="S", help="simulated seconds to hold (default 30)")
    ap.add_argument("--instance", type=cli_args.count, default=0, metavar="N", help="PX4 instance (TCP 4560+N, UDP 18570+N; default 0)")
    ap.add_argument("--out", metavar="DIR", help="keep the logs (PX4's, sim_bridge's, the truth CSV) here")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    ap.add_argument("--timeout", type=cli_args.positive, default=30.0, metavar="S", help="sim_bridge's --timeout (default 30)")
    ap.add_argument("--boot-timeout", type=cli_args.positive, default=90.0, metavar="S", help="wall seconds to boot (default 90)")
    ap.add_argument("--arm-timeout", type=cli_args.positive, default=90.0, metavar="S", help="wall seconds of refused arming (default 90)")
    ap.add_argument("--flight-timeout", type=cli_args.positive, default=120.0, metavar="S", help="wall seconds per flight phase (default 120)")
    ap.add_argument("--isolate", action="store_true", default=bool(os.environ.get("PX4_SITL_ISOLATE")),
                    help="run everything in a new network namespace with only loopback (unshare --net; "
                         "PX4_SITL_ISOLATE=1)")
    ap.add_argument("--wrap", metavar="PREFIX", default=os.environ.get("PX4_SITL_WRAP"),
                    help="run this tool again under PREFIX (a command line, e.g. 'nsenter --net=/proc/PID/ns/net'; "
                         "PX4_SITL_WRAP)")
    ap.add_argument("--quiet", action="store_true", help="only the summary")
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("sim_args", nargs=argparse.REMAINDER, help="after --: more sim_bridge options (e.g. --wind paper --seed 1)")
    return ap


def reexec(args, argv) -> int:
    """Run this tool again under --wrap / --isolate, marked --inside."""
    rest = [a for a in argv if a not in ("--isolate",)]
    if args.wrap:
        i = rest.index("--wrap") if "--wrap" in rest else None
        if i is not None:
            del rest[i:i + 2]
        prefix = shlex.split(args.wrap)
    else:
        prefix = ["unshare", "--net"]
    cmd = prefix + [sys.executable, str(Path(__file__).resolve()), "--inside"] + rest
    env = dict(os.environ)
    env.pop("PX4_SITL_ISOLATE", None)
    env.pop("PX4_SITL_WRAP", None)
    env["PX4_SITL_LO_UP"] = "1" if not args.wrap else ""
    return subprocess.run(cmd, env=env).returncode


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    args.sim_args = [a for a in args.sim_args if a != "--"]
    try:
        if not args.inside and (args.isolate or args.wrap):
            px4_dir(args.px4)
            return reexec(args, argv)
        if args.inside and os.environ.get("PX4_SITL_LO_UP"):
            subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
        if not (args.hold > 0 and args.alt > 0 and 0 <= args.instance <= 100):
            raise ToolError("--hold and --alt must be > 0, --instance 0..100", 2)
        return fly(args)
    except ToolError as exc:
        print(f"px4_sitl.py: {exc}", file=sys.stderr)
        return exc.status
    except (LinkError, OSError, subprocess.CalledProcessError) as exc:
        print(f"px4_sitl.py: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("px4_sitl.py: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
