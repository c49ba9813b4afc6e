"""Hostile input: tools/fuzz_link.py against a short lockstep flight (the acceptance run, the whole
paper flight at 2,000 packets per second, is the tool's default; its figures are in the README),
and the link's rule that one bad datagram is one count."""
from __future__ import annotations

import pytest

import json
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

from flightctl.link import MavLink, mavlink

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parent.parent


def test_fuzzing_both_ports_every_bad_packet_is_counted_and_the_flight_is_unchanged(tmp_path):
    """8 s of the default flight (then its landing) under 1,500 hostile datagrams per second, a
    stranger's valid disarms, landings and parameter sets among them: every one counted, the mode
    history and the position RMSE those of the clean flight (lockstep: nothing may change them)."""
    out = tmp_path / "fuzz.json"
    proc = subprocess.run([sys.executable, "tools/fuzz_link.py", "--rate", "1500", "--duration", "8", "--clean",
                           "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    r = json.loads(out.read_text())
    assert r["ok"] and r["status"] == {"fuzzed": 0, "clean": 0} and r["mission_complete"]
    for target in ("gcs", "sim"):
        assert all(n > 0 for n in r["sent"][target].values()), r["sent"]  # every kind was sent
    gcs, sim = r["accounting"]["gcs"], r["accounting"]["sim"]
    assert gcs["counted"] == gcs["sent_bad"] > 0 and gcs["flood_counted"] == gcs["sent_flood"] > 0
    assert gcs["ignored"]["other_gcs"] == r["sent"]["gcs"]["stranger"]  # the second ground station, every time
    assert gcs["ignored"]["own_sysid"] > 0 and gcs["refused"]["param_refused"] > 0
    assert sim["counted"] == sim["sent"] > 0
    rmse = r["rmse_position"]
    assert rmse["fuzzed_fc"] == rmse["clean_fc"] and rmse["fuzzed_sim"] == rmse["clean_sim"]
    assert rmse["clean_fc"] == pytest.approx(0.0015951, rel=0.02)  # deterministic: the defaults' first 8 s


def test_one_bad_datagram_is_one_count_whatever_is_in_it():
    rng = random.Random(7)
    with MavLink.udp_server(0) as server, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        peer.sendto(enc.heartbeat_encode(6, 8, 0, 0, 4).pack(enc), server.local_address)
        deadline = time.monotonic() + 2
        while server.peer is None and time.monotonic() < deadline:
            server.poll(0.05)
        frame = enc.param_request_read_encode(1, 1, b"NDO_GAMMA", -1).pack(enc)
        n = 300
        for i in range(n):
            kind = i % 3
            if kind == 0:  # several bad "frames" in one datagram: garbage, a 0xFD start, more garbage
                data = rng.randbytes(20) + b"\xfd" + rng.randbytes(40) + b"\xfe" + rng.randbytes(10)
            elif kind == 1:
                data = frame[:rng.randint(1, len(frame) - 1)]
            else:
                data = bytearray(frame)
                data[rng.randrange(1, len(data))] ^= 1 << rng.randrange(8)
                data = bytes(data)
            peer.sendto(data, server.local_address)
        got, deadline = [], time.monotonic() + 2
        while sum(server.dropped.values()) < n and time.monotonic() < deadline:
            got += server.poll(0.05)
    assert sum(server.dropped.values()) == n and got == []
