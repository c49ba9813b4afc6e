"""The MAVLink link layer (flightctl.link): round trips, peer locking, drop counters, tlog, signing.

Every socket is opened on 127.0.0.1 at a free port (bound as port 0) and closed by the test.
Timeouts here are upper bounds for waiting, never performance limits.
"""
from __future__ import annotations

import contextlib
import socket
import struct
import time

import pytest

from flightctl.link import DROP_REASONS, LinkClosedError, MavLink, PortInUseError, mavlink

pytestmark = pytest.mark.unit

WAIT_S = 2.0
KEY = bytes(range(32))


@contextlib.contextmanager
def udp_pair(server_kwargs=None, client_kwargs=None):
    server = MavLink.udp_server(0, source_system=1, source_component=200, **(server_kwargs or {}))
    try:
        client = MavLink.udp_client("127.0.0.1", server.local_address[1], source_system=1,
                                    source_component=1, **(client_kwargs or {}))
        try:
            yield server, client
        finally:
            client.close()
    finally:
        server.close()


@contextlib.contextmanager
def raw_udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", 0))
        yield s
    finally:
        s.close()


def encoder(sysid=1, compid=1):
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def heartbeat_frame(enc=None):
    enc = enc or encoder()
    return enc.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0,
                                mavlink.MAV_STATE_ACTIVE).pack(enc)


def heartbeat(link):
    return link.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0,
                                     mavlink.MAV_STATE_ACTIVE)


def wait_messages(link, n, timeout=WAIT_S):
    got, deadline = [], time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        got.extend(link.poll(0.05))
    return got


def wait_until(link, condition, timeout=WAIT_S):
    """Poll (collecting messages) until condition() holds or the timeout passes."""
    got, deadline = [], time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        got.extend(link.poll(0.05))
    return got


# ---- round trips ---------------------------------------------------------------------------

def test_udp_round_trip_heartbeat_and_actuator_controls():
    with udp_pair() as (server, client):
        assert server.peer is None
        assert client.send(heartbeat(client))
        [(hb, t_ns)] = wait_messages(server, 1)
        assert hb.get_type() == "HEARTBEAT" and hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
        assert isinstance(t_ns, int) and t_ns <= time.monotonic_ns()
        assert server.peer == client.local_address

        controls = [0.25, 0.5, 0.75, 1.0] + [0.0] * 12
        server.send(heartbeat(server))
        client.mav.hil_actuator_controls_send(123456, controls, 129, 1)  # the pymavlink *_send path
        [(hb2, _)] = wait_messages(client, 1)
        assert (hb2.get_srcSystem(), hb2.get_srcComponent()) == (1, 200)
        [(act, _)] = wait_messages(server, 1)
        assert act.get_type() == "HIL_ACTUATOR_CONTROLS"
        assert (act.time_usec, list(act.controls), act.mode, act.flags) == (123456, controls, 129, 1)
        assert act._header.seq == 1  # our own sequence numbers, one per sent message
        assert server.dropped == dict.fromkeys(DROP_REASONS, 0)
        assert client.dropped == dict.fromkeys(DROP_REASONS, 0)


def test_mavlink2_is_on_the_wire():
    with udp_pair() as (server, client):
        client.send(heartbeat(client))
        [(hb, _)] = wait_messages(server, 1)
        assert hb.get_msgbuf()[0] == mavlink.PROTOCOL_MARKER_V2


def test_udp_server_sends_nothing_before_it_has_a_peer():
    with MavLink.udp_server(0) as server:
        assert server.send(heartbeat(server)) is False
        assert server.send_failures == 1


def test_server_locks_onto_first_peer_and_ignores_a_second_sender():
    with udp_pair() as (server, first):
        second = MavLink.udp_client("127.0.0.1", server.local_address[1], source_component=2)
        with second:
            first.send(heartbeat(first))
            assert len(wait_messages(server, 1)) == 1
            second.send(heartbeat(second))
            wait_until(server, lambda: server.dropped["wrong_peer"] == 1)
            assert server.dropped["wrong_peer"] == 1
            assert server.peer == first.local_address
            server.send(heartbeat(server))
            assert len(wait_messages(first, 1)) == 1
            assert second.poll(0.2) == []  # answers go to the locked peer only


def test_client_accepts_only_its_server():
    with udp_pair() as (server, client), raw_udp() as stranger:
        client.send(heartbeat(client))  # bind/learn nothing needed: the client knows its peer
        stranger.sendto(heartbeat_frame(), client.local_address)
        wait_until(client, lambda: client.dropped["wrong_peer"] == 1)
        assert client.dropped["wrong_peer"] == 1


def test_tcp_round_trip():
    with MavLink.tcp_server(0, source_component=200) as server:
        assert server.accept(0.0) is False
        with MavLink.tcp_client("127.0.0.1", server.local_address[1], timeout=WAIT_S) as client:
            assert server.accept(WAIT_S)
            client.send(heartbeat(client))
            client.mav.hil_actuator_controls_send(7, [0.5] * 16, 129, 0)
            msgs = wait_messages(server, 2)
            assert [m.get_type() for m, _ in msgs] == ["HEARTBEAT", "HIL_ACTUATOR_CONTROLS"]
            server.send(heartbeat(server))
            [(hb, _)] = wait_messages(client, 1)
            assert hb.get_srcComponent() == 200


def test_tcp_keeps_the_stream_buffer_across_reads_and_reports_a_closed_peer():
    with MavLink.tcp_server(0) as server:
        raw = socket.create_connection(server.local_address, timeout=WAIT_S)
        try:
            assert server.accept(WAIT_S)
            frame = heartbeat_frame()
            raw.sendall(b"junk" + frame[:5])
            assert wait_until(server, lambda: server.dropped["garbage"] == 1) == []
            raw.sendall(frame[5:])
            assert len(wait_messages(server, 1)) == 1
            assert server.dropped["truncated"] == 0
        finally:
            raw.close()
        with pytest.raises(LinkClosedError):
            wait_messages(server, 1)


def test_tcp_server_takes_its_connection_in_poll():
    with MavLink.tcp_server(0) as server:
        with MavLink.tcp_client("127.0.0.1", server.local_address[1], timeout=WAIT_S) as client:
            client.send(heartbeat(client))
            assert len(wait_messages(server, 1)) == 1 and server.connected


def test_recv_until_keeps_later_messages_for_poll():
    with udp_pair() as (server, client):
        client.send(heartbeat(client))
        client.mav.hil_actuator_controls_send(1, [0.0] * 16, 1, 0)
        client.mav.hil_actuator_controls_send(2, [0.0] * 16, 1, 0)
        found = server.recv_until(lambda m: m.get_type() == "HIL_ACTUATOR_CONTROLS", WAIT_S)
        assert found is not None and found[0].time_usec == 1
        rest = wait_messages(server, 1)
        assert [m.time_usec for m, _ in rest] == [2]
        assert server.recv_until(lambda m: True, 0.05) is None


# ---- what is dropped, and counted ----------------------------------------------------------

@pytest.fixture
def server_and_peer():
    """A UDP server locked onto a raw socket, through which the tests send crafted bytes."""
    with MavLink.udp_server(0) as server, raw_udp() as peer:
        peer.sendto(heartbeat_frame(), server.local_address)
        assert len(wait_messages(server, 1)) == 1 and server.peer == peer.getsockname()
        yield server, peer


def test_garbage_is_counted_and_the_next_datagram_still_arrives(server_and_peer):
    server, peer = server_and_peer
    peer.sendto(b"\x00\x01 this is not mavlink \x02", server.local_address)
    peer.sendto(heartbeat_frame(), server.local_address)
    msgs = wait_messages(server, 1)
    assert [m.get_type() for m, _ in msgs] == ["HEARTBEAT"]
    assert server.dropped["garbage"] == 1


def test_an_empty_datagram_is_counted_as_garbage(server_and_peer):
    server, peer = server_and_peer
    peer.sendto(b"", server.local_address)
    peer.sendto(heartbeat_frame(), server.local_address)
    assert [m.get_type() for m, _ in wait_messages(server, 1)] == ["HEARTBEAT"]
    assert server.dropped["garbage"] == 1


def test_garbage_before_a_frame_in_one_datagram(server_and_peer):
    server, peer = server_and_peer
    peer.sendto(b"noise" + heartbeat_frame(), server.local_address)
    assert len(wait_messages(server, 1)) == 1
    assert server.dropped["garbage"] == 1


def test_truncated_frame_does_not_swallow_the_next_datagram(server_and_peer):
    """With a buffer kept across datagrams (mavutil's udpin) the 15 bytes left of the truncated
    frame would take the first bytes of the next frame and both would be lost."""
    server, peer = server_and_peer
    enc = encoder()
    peer.sendto(enc.hil_actuator_controls_encode(5, [0.5] * 16, 129, 1).pack(enc)[:-20],
                server.local_address)
    peer.sendto(heartbeat_frame(enc), server.local_address)
    msgs = wait_messages(server, 1)
    assert [m.get_type() for m, _ in msgs] == ["HEARTBEAT"]
    assert server.dropped["truncated"] == 1


def test_bad_crc_is_counted(server_and_peer):
    server, peer = server_and_peer
    frame = bytearray(heartbeat_frame())
    frame[-1] ^= 0xFF
    peer.sendto(bytes(frame), server.local_address)
    peer.sendto(heartbeat_frame(), server.local_address)
    assert len(wait_messages(server, 1)) == 1
    assert server.dropped["bad_crc"] == 1


def test_unknown_message_id_is_counted(server_and_peer):
    """A well-formed MAVLink 2 frame whose id the dialect lacks: pymavlink cannot check its CRC
    (no CRC_EXTRA for the id) and returns a MAVLink_unknown, type 'UNKNOWN_<id>'."""
    server, peer = server_and_peer
    msg_id = 60000
    assert msg_id not in mavlink.mavlink_map
    payload = b"\x01\x02\x03\x04"
    header = struct.pack("<BBBBBBBHB", mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0, 0, 1, 1,
                         msg_id & 0xFFFF, msg_id >> 16)
    crc = mavlink.x25crc(header[1:] + payload + b"\x00").crc
    peer.sendto(header + payload + struct.pack("<H", crc), server.local_address)
    peer.sendto(heartbeat_frame(), server.local_address)
    assert [m.get_type() for m, _ in wait_messages(server, 1)] == ["HEARTBEAT"]
    assert server.dropped["unknown_msgid"] == 1


def test_unsupported_incompat_flags_are_counted_as_malformed(server_and_peer):
    server, peer = server_and_peer
    frame = bytearray(heartbeat_frame())
    frame[2] |= 0x02  # an incompat flag no MAVLink 2 implementation defines
    peer.sendto(bytes(frame), server.local_address)
    peer.sendto(heartbeat_frame(), server.local_address)
    assert len(wait_messages(server, 1)) == 1
    assert server.dropped["malformed"] == 1


def test_wrong_sysid_is_counted_and_not_locked_onto():
    with MavLink.udp_server(0, expected_sysid=1) as server:
        port = server.local_address[1]
        with MavLink.udp_client("127.0.0.1", port, source_system=7) as intruder, \
                MavLink.udp_client("127.0.0.1", port, source_system=1) as good:
            intruder.send(heartbeat(intruder))
            wait_until(server, lambda: server.dropped["wrong_sysid"] == 1)
            assert server.dropped["wrong_sysid"] == 1 and server.peer is None
            good.send(heartbeat(good))
            [(hb, _)] = wait_messages(server, 1)
            assert hb.get_srcSystem() == 1 and server.peer == good.local_address


def test_udp_port_in_use_fails_with_a_clear_message():
    with raw_udp() as holder:
        port = holder.getsockname()[1]
        with pytest.raises(PortInUseError, match=f"UDP port {port} on 127.0.0.1 is already in use "
                                                 r"\(a ground station may be listening there\)"):
            MavLink.udp_server(port)


def test_tcp_port_in_use_fails_with_a_clear_message():
    with MavLink.tcp_server(0) as first:
        port = first.local_address[1]
        with pytest.raises(PortInUseError, match=f"TCP port {port} on 127.0.0.1 is already in use"):
            MavLink.tcp_server(port)


# ---- tlog ----------------------------------------------------------------------------------

def test_tlog_reads_back_with_mavutil(tmp_path):
    from pymavlink import mavutil
    path = tmp_path / "flight.tlog"
    with udp_pair() as (server, client):
        server.open_tlog(path)
        client.send(heartbeat(client))
        client.mav.hil_actuator_controls_send(1, [0.1] * 16, 129, 1)
        assert len(wait_messages(server, 2)) == 2
        server.send(heartbeat(server))
        server.mav.hil_sensor_send(10, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4, 955.0, 0.0,
                                   488.0, 15.0, 0x1FFF)
        assert len(wait_messages(client, 2)) == 2
    log = mavutil.mavlink_connection(str(path))
    types = []
    while (m := log.recv_match()) is not None:
        types.append(m.get_type())
    log.close()
    assert types == ["HEARTBEAT", "HIL_ACTUATOR_CONTROLS", "HEARTBEAT", "HIL_SENSOR"]


# ---- signing -------------------------------------------------------------------------------

def test_signed_round_trip_and_unsigned_rejected():
    with udp_pair() as (server, client):
        server.enable_signing(KEY)
        client.enable_signing(KEY, link_id=1)
        client.send(heartbeat(client))
        [(hb, _)] = wait_messages(server, 1)
        assert hb.get_signed() and hb.get_link_id() == 1
        server.send(heartbeat(server))
        [(hb2, _)] = wait_messages(client, 1)
        assert hb2.get_signed()

        client.disable_signing()
        client.send(heartbeat(client))
        assert wait_until(server, lambda: server.dropped["bad_signature"] == 1) == []
        assert server.dropped["bad_signature"] == 1


def test_wrong_key_rejected_and_allow_unsigned_accepts_unsigned():
    with udp_pair() as (server, client):
        server.enable_signing(KEY)
        client.enable_signing(bytes(32))
        client.send(heartbeat(client))
        wait_until(server, lambda: server.dropped["bad_signature"] == 1)
        assert server.dropped["bad_signature"] == 1 and server.peer is None
        server.enable_signing(KEY, allow_unsigned=True)
        client.disable_signing()
        client.send(heartbeat(client))
        [(hb, _)] = wait_messages(server, 1)
        assert not hb.get_signed()


def test_signing_key_must_be_32_bytes():
    with MavLink.udp_server(0) as server, pytest.raises(ValueError):
        server.enable_signing(b"short")


# ---- lifecycle -----------------------------------------------------------------------------

def test_closed_link_refuses_use_and_close_is_idempotent():
    server = MavLink.udp_server(0)
    server.close()
    server.close()
    with pytest.raises(LinkClosedError):
        server.poll()


# ---- busy-poll waits (LOOP_SPIN_US, SIM_SPIN_US) ---------------------------------------------
def test_a_busy_poll_reads_what_arrives_inside_its_window():
    import threading
    with udp_pair() as (server, client):
        client.send(heartbeat(client))
        assert wait_messages(server, 1)  # the server has its peer
        timer = threading.Timer(0.02, lambda: server.send(heartbeat(server)))
        start = time.monotonic()
        timer.start()
        got = client.poll(timeout=1.0, spin=0.5)
        took = time.monotonic() - start
        timer.join()
    assert len(got) == 1 and got[0][0].get_type() == "HEARTBEAT"
    assert took < 0.4  # returned on arrival, not at the end of the window


def test_a_busy_poll_with_nothing_to_read_ends_with_its_timeout():
    with udp_pair() as (server, client):
        start = time.monotonic()
        assert client.poll(timeout=0.05, spin=0.02) == []
        took = time.monotonic() - start
        start = time.monotonic()
        assert client.poll(timeout=0.03, spin=1.0) == []  # the window never outlasts the timeout
        capped = time.monotonic() - start
    assert 0.045 <= took < 0.5 and 0.025 <= capped < 0.5


def test_max_reads_takes_one_datagram_at_a_time_in_arrival_order():
    """A lockstep autopilot reads a sample's sensors before the truth queued behind them
    (flightctl.vehicle_io: max_reads 1): each poll takes one datagram, whole, in arrival order."""
    with udp_pair() as (server, client):
        client.send(heartbeat(client))
        wait_messages(server, 1)
        server.send_batch([heartbeat(server), heartbeat(server)])  # one datagram, two messages
        server.send(client.mav.hil_actuator_controls_encode(7, [0.5] * 4 + [0.0] * 12, 129, 1))
        time.sleep(0.1)  # both datagrams are queued: still only one per poll
        first = client.poll(WAIT_S, 0.0, 1)
        assert [m.get_type() for m, _ in first] == ["HEARTBEAT", "HEARTBEAT"]
        second = client.poll(0.05, 0.0, 1)
        assert [m.get_type() for m, _ in second] == ["HIL_ACTUATOR_CONTROLS"]
        assert client.poll(0.0, 0.0, 1) == []
