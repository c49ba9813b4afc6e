"""Security of the ground-station port: MAVLink 2 signing (pymavlink's), the key file, the system-id
allow list, and signing end to end on both programs.

In process: a GroundStation on a free 127.0.0.1 port and a fake loop (tests/test_gcs.py's Harness);
the attacker is a raw UDP socket or a second encoder.  End to end: flightctl --with-sim, stopped by
PID in a finally.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightctl.link import LinkError, MavLink, mavlink
from flightctl.signing import load_signing_key
from test_gcs import GCS_COMP, GCS_SYS, Harness
from ports import free_port

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parent.parent
KEY = bytes(range(1, 33))
N = 40


def signer(key=KEY, sysid=GCS_SYS, link_id=1):
    """A bare pymavlink encoder that signs (what a ground station with the key does)."""
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=GCS_COMP)
    enc.signing.secret_key, enc.signing.link_id, enc.signing.sign_outgoing = key, link_id, True
    enc.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    return enc


def request_version(enc) -> bytes:
    return enc.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                   0, 0, 0, 0, 0, 0).pack(enc)


@pytest.fixture
def signed():
    """A signing GroundStation, and a raw socket that is its ground station's address."""
    h = Harness()
    h.gs.link.enable_signing(KEY)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", 0))
    raw.setblocking(False)
    h.raw, h.addr = raw, h.gs.link.local_address
    try:
        yield h
    finally:
        raw.close()
        h.close()


def acks(h, seconds=0.3):
    """Service the ground station for a while; the COMMAND_ACKs it sent to the raw socket."""
    parser = mavlink.MAVLink(None)
    parser.signing.secret_key = KEY  # what it sends is signed: read it as the key holder
    got, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        h.gs.service(h.loop)
        try:
            data = h.raw.recv(65535)
        except BlockingIOError:
            time.sleep(0.002)
            continue
        got += [m for m in parser.parse_buffer(data) or [] if m.get_type() == "COMMAND_ACK"]
    return got


def test_signed_commands_work_and_unsigned_wrong_key_and_replayed_are_all_rejected(signed):
    h = signed
    good = signer()
    frame = request_version(good)
    h.raw.sendto(frame, h.addr)
    [ack] = acks(h)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.get_signed()  # answers are signed too
    before = dict(h.gs.link.dropped)

    plain = mavlink.MAVLink(None, srcSystem=GCS_SYS, srcComponent=GCS_COMP)
    wrong = signer(key=bytes(32))
    for _ in range(N):
        h.raw.sendto(request_version(plain), h.addr)   # unsigned
        h.raw.sendto(request_version(wrong), h.addr)   # signed with another key
        h.raw.sendto(frame, h.addr)                    # a replay of the accepted one
    assert acks(h, 0.5) == []                          # 100 % rejected: nothing was answered
    assert h.gs.link.dropped["bad_signature"] - before["bad_signature"] == 3 * N
    assert h.gs.received == 1

    h.raw.sendto(request_version(good), h.addr)        # the real ground station still gets through
    [ack] = acks(h)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED


def test_a_forged_future_timestamp_cannot_lock_the_ground_station_out(signed):
    """pymavlink records a stream's timestamp before checking the signature; the link undoes that
    for a rejected datagram, so a wrong-key packet stamped a year ahead changes nothing."""
    h = signed
    forger = signer(key=bytes(32))
    forger.signing.timestamp += 100_000 * 3600 * 24 * 365
    for _ in range(5):
        h.raw.sendto(request_version(forger), h.addr)
    h.raw.sendto(request_version(signer()), h.addr)
    [ack] = acks(h)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and h.gs.link.dropped["bad_signature"] == 5


def test_signing_key_file_rules(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    raw.chmod(0o600)
    assert load_signing_key(raw) == KEY
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex() + "\n")
    hexed.chmod(0o400)
    assert load_signing_key(hexed) == KEY
    raw.chmod(0o644)
    with pytest.raises(LinkError, match="group or others"):
        load_signing_key(raw)
    raw.chmod(0o640)
    with pytest.raises(LinkError, match="chmod 600"):
        load_signing_key(raw)
    short = tmp_path / "short.key"
    short.write_bytes(b"x" * 31)
    short.chmod(0o600)
    with pytest.raises(LinkError, match="32 raw bytes"):
        load_signing_key(short)
    with pytest.raises(LinkError):
        load_signing_key(tmp_path / "missing.key")


# --- the allow list -----------------------------------------------------------------------------

def command(h, sysid, cmd=mavlink.MAV_CMD_NAV_LAND):
    """A COMMAND_LONG from ``sysid`` (same socket, another system id)."""
    h.gcs.mav.srcSystem = sysid
    h.send(h.gcs.mav.command_long_encode(1, 1, cmd, 0, 0, 0, 0, 0, 0, 0, 0))
    h.pump(0.1)


@pytest.mark.parametrize("allow, refused, other", [(0, (1,), (245, 42)), (255, (245, 1, 42), ())])
def test_commands_only_from_allowed_system_ids(allow, refused, other):
    """GCS_SYSID_ALLOW 0 admits any id but ours, the first to speak keeps the port (a second
    ground station on its address is ``other_gcs``); 255 admits only 255."""
    h = Harness()
    try:
        h.params.set("GCS_SYSID_ALLOW", allow)
        h.hello()  # as 255
        for sysid in (255,) + refused + other:
            command(h, sysid)
        assert h.loop.requests == ["land"]
        assert h.gs.ignored["not_allowed"] == sum(1 for s in refused if s != 1)
        assert h.gs.ignored["own_sysid"] == refused.count(1) and h.gs.ignored["other_gcs"] == len(other)
        h.gcs.mav.srcSystem = 245
        h.param_set("GDN_KP_XY", 7.0)
        h.pump(0.2)
        assert h.params["GDN_KP_XY"] != 7.0  # parameter writes the same
    finally:
        h.close()


def test_a_stranger_cannot_take_the_port_before_the_ground_station():
    """Ignored messages do not lock the port: the allowed ground station, from another address,
    is still answered."""
    h = Harness()
    try:
        h.params.set("GCS_SYSID_ALLOW", 255)
        with MavLink.udp_client("127.0.0.1", h.gs.link.local_address[1], source_system=42) as stranger:
            stranger.send(stranger.mav.heartbeat_encode(6, 8, 0, 0, 4))
            h.pump(0.1)
            assert h.gs.ignored["not_allowed"] == 1 and h.gs.link.peer is None
        h.hello()
        assert h.gs.gcs_system == 255
    finally:
        h.close()


# --- end to end -------------------------------------------------------------------------------------



@pytest.mark.e2e
def test_signed_flight_end_to_end_and_a_readable_key_refused(tmp_path):
    key = tmp_path / "fc.key"
    key.write_bytes(KEY)
    key.chmod(0o644)
    base = [sys.executable, "-m", "flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim", "--lockstep", "--quiet",
            "--params", str(ROOT / "params" / "paper.params"), "--sim-params", str(ROOT / "params" / "sim_paper.params")]
    refused = subprocess.run(base + ["--signing-key", str(key), "--gcs", "0"], cwd=ROOT, capture_output=True,
                             text=True, timeout=60)
    assert refused.returncode == 2 and "group or others" in refused.stderr
    key.chmod(0o600)
    gcs_port = free_port()
    fc_json, sim_json = tmp_path / "fc.json", tmp_path / "sim.json"
    proc = subprocess.Popen(base + ["--signing-key", str(key), "--gcs", str(gcs_port), "--duration", "4",
                                    "--summary-json", str(fc_json), "--", "--summary-json", str(sim_json)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        with MavLink.udp_client("127.0.0.1", gcs_port, source_system=GCS_SYS, source_component=GCS_COMP) as gcs, \
                MavLink.udp_client("127.0.0.1", gcs_port, source_system=GCS_SYS, source_component=GCS_COMP) as plain:
            gcs.enable_signing(KEY, link_id=1)
            got_plain, got = [], []
            deadline = time.monotonic() + 30
            while proc.poll() is None and time.monotonic() < deadline:
                plain.send(plain.mav.heartbeat_encode(6, 8, 0, 0, 4))
                gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))
                gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                          mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
                got += [m for m, _ in gcs.poll(0.1)]
                got_plain += [m for m, _ in plain.poll(0.0)]
        status = proc.wait(30)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert status == 0, err
    fc, sim = json.loads(fc_json.read_text()), json.loads(sim_json.read_text())
    assert fc["end"] == "completed" and fc["scored_steps"] == 1000 and fc["rmse_position"] < 0.08
    assert sim["dropped_packets"]["bad_signature"] == 0 and fc["dropped_packets"]["bad_signature"] == 0
    acked = [m for m in got if m.get_type() == "COMMAND_ACK" and m.result == mavlink.MAV_RESULT_ACCEPTED]
    assert acked and all(m.get_signed() for m in got)
    assert got_plain == []  # the unsigned ground station heard nothing
    g = fc["gcs"]
    assert g["dropped"]["bad_signature"] + g["dropped"]["wrong_peer"] > 0
