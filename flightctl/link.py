"""The MAVLink link both programs use: one socket, one peer, pymavlink for framing, CRC and signing.

Why not ``mavutil.mavlink_connection('udpin:...')`` (docs/mavlink.md): it writes to every peer
that ever sent to it, and it keeps its parse buffer across datagrams, so a truncated datagram
swallows the start of the next valid frame (which stalls a lockstep exchange).  Here the link owns
its socket, feeds each UDP datagram to a pymavlink ``MAVLink`` parser on its own (the parser's
buffer is reset after every datagram), and locks onto one peer.  TCP is a stream: the buffer is
kept across reads there, but errors are still counted.

Dialect: MAVLink 2 ``common`` (HIL_SENSOR, HIL_STATE_QUATERNION, ODOMETRY, HIL_ACTUATOR_CONTROLS,
HIL_GPS and the ground-station messages are all in it).  It is re-exported as
``flightctl.link.mavlink`` so callers use the same module for constants and message classes.

Sending: build a message with the link's parser, ``link.send(link.mav.heartbeat_encode(...))``,
or call ``link.mav.heartbeat_send(...)``: both encode once (pymavlink) and make one ``sendto``.

Dropped input never raises out of :meth:`MavLink.poll`; it is counted in ``link.dropped``:

- ``garbage``: bytes that do not start a frame (pymavlink's "Bad prefix" BAD_DATA), or an empty datagram.
- ``bad_crc``: a frame of a known id whose checksum (with its CRC_EXTRA) is wrong.
- ``truncated``: a datagram that ends inside a frame (bytes left in the parser).  UDP only.
- ``unknown_msgid``: an id the dialect lacks.  pymavlink cannot check such a frame's CRC (the
  CRC_EXTRA seed is per message) and returns ``MAVLink_unknown`` (type ``UNKNOWN_<id>``).
- ``malformed``: a frame-shaped packet pymavlink cannot decode (unknown incompat flags, a payload
  that does not unpack, or any other parser failure).
- ``bad_signature``: with signing enabled, a packet unsigned or with a bad signature or timestamp.
- ``wrong_sysid``: a valid message from a system id other than ``expected_sysid``.
- ``wrong_peer``: a UDP datagram from an address other than the locked peer's (not parsed).

UDP counts packets: a datagram is counted once, under the first reason found in it (a datagram of
random bytes can hold several bad "frames"; it is still one bad packet), so a sender's count of
bad datagrams equals the sum of these counters.  TCP, a stream, counts every bad frame.

Signing (:meth:`MavLink.enable_signing`, pymavlink's implementation): unsigned, wrongly signed and
replayed packets (timestamp not newer than the last of their stream) count as ``bad_signature``.
pymavlink records a stream's timestamp before it checks the signature, so one forged packet with
a far-future timestamp would lock the real sender out; a datagram that brought only rejected
signatures therefore leaves the stream timestamps as they were.  Key files are read by
:func:`flightctl.signing.load_signing_key`.
"""
from __future__ import annotations

import errno
import os
import select
import socket
import struct
import time
from types import SimpleNamespace
from typing import Callable, Optional

os.environ.setdefault("MAVLINK20", "1")  # before any pymavlink import (mavutil reads it)

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

Received = tuple[mavlink.MAVLink_message, int]  # (message, time.monotonic_ns() at receipt)

DROP_REASONS = ("garbage", "bad_crc", "truncated", "unknown_msgid", "malformed", "bad_signature",
                "wrong_sysid", "wrong_peer")

_UDP, _TCP = "udp", "tcp"
_MAX_READS_PER_POLL = 4096  # bound one poll() even under a flood
_TLOG_STAMP = struct.Struct(">Q")  # tlog: big-endian wall-clock microseconds, then the raw frame
_SIGNING_EPOCH_S = 1420070400  # MAVLink 2 signing timestamps count 10 us units from 2015-01-01
_TCP_SEND_TIMEOUT_S = 1.0
_UDP_RCVBUF_BYTES = 1 << 21  # room for a burst while the process is held up (capped by rmem_max)


class LinkError(Exception):
    """A link could not be set up or used."""


class PortInUseError(LinkError):
    """The local port is taken by another program (we never share it)."""


class LinkClosedError(LinkError):
    """The link was closed, or its TCP peer went away."""


def _bind(sock: socket.socket, proto: str, host: str, port: int, hint: str) -> None:
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise PortInUseError(f"{proto} port {port} on {host} is already in use ({hint})") from exc
        raise LinkError(f"cannot bind {proto} {host}:{port}: {exc.strerror or exc}") from exc


def _enlarge_receive_buffer(sock: socket.socket) -> None:
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _UDP_RCVBUF_BYTES)
    except OSError:
        pass  # the default buffer still works; only a long stall under a flood loses datagrams


def _resolve(host: str) -> str:
    try:
        return socket.gethostbyname(host)
    except OSError as exc:
        raise LinkError(f"cannot resolve host {host!r}: {exc}") from exc


class MavLink:
    """One MAVLink endpoint: a UDP or TCP socket, one peer, and a pymavlink parser/encoder.

    Build it with :meth:`udp_server`, :meth:`udp_client`, :meth:`tcp_server` or
    :meth:`tcp_client`.  ``source_system``/``source_component`` are our own identity on the wire
    (e.g. 1/200 for the simulator, 1/1 for the controller).  With ``expected_sysid`` set, valid
    messages from any other system id are dropped (counted as ``wrong_sysid``).
    """

    def __init__(self, kind: str, sock: Optional[socket.socket], peer: Optional[tuple[str, int]],
                 source_system: int, source_component: int, expected_sysid: Optional[int],
                 listener: Optional[socket.socket] = None, description: str = ""):
        self._kind = kind
        self._server = kind == _UDP and peer is None
        self._sock = sock
        self._listener = listener
        self._peer = peer
        self._description = description
        self._peer_closed = False
        self._closed = False
        self.expected_sysid = expected_sysid
        # pymavlink's MAVLink.send encodes and then writes the frame to this "file": one sendto
        writer = SimpleNamespace(write=self._transmit)
        self.mav = mavlink.MAVLink(writer, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True  # bad input comes back as MAVLink_bad_data, not an exception
        self.dropped: dict[str, int] = {reason: 0 for reason in DROP_REASONS}
        self.send_failures = 0  # frames not sent: no peer yet, or the socket refused them
        self._sent_ok = False
        self._pending: list[Received] = []
        self._tlog = None
        self._batch: list[bytes] | None = None

    # ---- construction ----------------------------------------------------------------------

    @classmethod
    def udp_server(cls, port: int, host: str = "127.0.0.1", expected_sysid: Optional[int] = None, *,
                   source_system: int = 1, source_component: int = 1) -> "MavLink":
        """Bind UDP host:port (port 0: any free port) and lock onto the first peer that sends a
        valid message (from ``expected_sysid`` if set).  No SO_REUSEADDR: a taken port fails."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        _bind(sock, "UDP", host, port, "a ground station may be listening there")
        _enlarge_receive_buffer(sock)
        sock.setblocking(False)
        return cls(_UDP, sock, None, source_system, source_component, expected_sysid,
                   description=f"UDP server {host}:{sock.getsockname()[1]}")

    @classmethod
    def udp_client(cls, host: str, port: int, expected_sysid: Optional[int] = None, *,
                   source_system: int = 1, source_component: int = 1) -> "MavLink":
        """Send to UDP host:port from an ephemeral port; accept datagrams only from that address."""
        ip = _resolve(host)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        _bind(sock, "UDP", "127.0.0.1" if ip.startswith("127.") else "0.0.0.0", 0, "no free ephemeral port")
        _enlarge_receive_buffer(sock)
        sock.setblocking(False)
        return cls(_UDP, sock, (ip, port), source_system, source_component, expected_sysid,
                   description=f"UDP client -> {ip}:{port}")

    @classmethod
    def tcp_server(cls, port: int, host: str = "127.0.0.1", expected_sysid: Optional[int] = None, *,
                   source_system: int = 1, source_component: int = 1) -> "MavLink":
        """Listen on TCP host:port for one connection; :meth:`accept` (or :meth:`poll`) takes it.
        SO_REUSEADDR is set (it only skips TIME_WAIT; a live listener on the port still fails)."""
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        _bind(listener, "TCP", host, port, "another simulator may be listening there")
        listener.listen(1)
        listener.setblocking(False)
        return cls(_TCP, None, None, source_system, source_component, expected_sysid, listener=listener,
                   description=f"TCP server {host}:{listener.getsockname()[1]}")

    @classmethod
    def tcp_client(cls, host: str, port: int, timeout: float = 5.0, expected_sysid: Optional[int] = None, *,
                   source_system: int = 1, source_component: int = 1) -> "MavLink":
        """Connect to a TCP server, retrying refused connections until ``timeout`` s have passed
        (the simulator may start a moment after us)."""
        ip = _resolve(host)
        deadline = time.monotonic() + timeout
        while True:
            try:
                sock = socket.create_connection((ip, port), timeout=max(deadline - time.monotonic(), 0.05))
                break
            except (ConnectionRefusedError, socket.timeout) as exc:
                if time.monotonic() >= deadline:
                    raise LinkError(f"no TCP server accepted a connection on {ip}:{port} within "
                                    f"{timeout:g} s (is the simulator running?)") from exc
                time.sleep(0.05)
            except OSError as exc:
                raise LinkError(f"cannot connect to TCP {ip}:{port}: {exc}") from exc
        link = cls(_TCP, None, None, source_system, source_component, expected_sysid,
                   description=f"TCP client -> {ip}:{port}")
        link._adopt_tcp(sock)
        return link

    def _adopt_tcp(self, sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # one frame = one segment, now
        sock.settimeout(_TCP_SEND_TIMEOUT_S)  # sends may wait this long; receives select() first
        self._sock = sock
        self._peer = sock.getpeername()[:2]

    def accept(self, timeout: Optional[float] = 0.0) -> bool:
        """TCP server: take the connection if one is waiting (or wait up to ``timeout`` s; None
        waits forever).  True once connected.  The listener is closed after the one connection."""
        if self._sock is not None:
            return True
        if self._listener is None:
            raise LinkClosedError(f"{self._description}: closed")
        if timeout is None or timeout > 0.0:
            select.select([self._listener], [], [], timeout)
        try:
            conn, _ = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return False
        self._adopt_tcp(conn)
        self._listener.close()
        self._listener = None
        return True

    # ---- state -----------------------------------------------------------------------------

    @property
    def local_address(self) -> tuple[str, int]:
        s = self._sock if self._sock is not None else self._listener
        if s is None:
            raise LinkClosedError(f"{self._description}: closed")
        return s.getsockname()[:2]

    @property
    def peer(self) -> Optional[tuple[str, int]]:
        """The address we send to and accept from (None: a server that has not heard anyone yet)."""
        return self._peer

    @property
    def connected(self) -> bool:
        return self._peer is not None and self._sock is not None and not self._peer_closed

    def release_peer(self) -> None:
        """UDP server: forget the locked peer, so the next valid sender becomes the peer (a ground
        station that went away, or an address that sent only what the owner ignores)."""
        if self._server:
            self._peer = None

    @property
    def source_system(self) -> int:
        return self.mav.srcSystem

    @property
    def source_component(self) -> int:
        return self.mav.srcComponent

    def describe(self) -> str:
        """For messages to a user: e.g. 'UDP client -> 127.0.0.1:14550'."""
        return self._description

    def __repr__(self) -> str:
        peer = f"{self._peer[0]}:{self._peer[1]}" if self._peer else "no peer yet"
        return (f"<MavLink {self._description}, peer {peer}, "
                f"sys {self.source_system} comp {self.source_component}>")

    # ---- sending ---------------------------------------------------------------------------

    def send(self, msg: mavlink.MAVLink_message) -> bool:
        """Encode ``msg`` with our identity and sequence, and send it to the peer in one write.
        Returns False (and counts ``send_failures``) when there is no peer yet or UDP refused it;
        raises LinkClosedError if the link or its TCP connection is gone."""
        self._sent_ok = False
        self.mav.send(msg)
        return self._sent_ok

    def send_batch(self, msgs) -> bool:
        """Encode several messages (one sample's worth) and send them in one datagram / write.
        pymavlink still encodes each one (sequence numbers, signing); only the write is shared."""
        self._batch = []
        try:
            for msg in msgs:
                self.mav.send(msg)
            frames = self._batch
        finally:
            self._batch = None
        self._sent_ok = False
        if frames:
            self._write(b"".join(frames), frames)
        return self._sent_ok

    def _transmit(self, frame: bytes) -> None:
        if self._batch is not None:
            self._batch.append(frame)
            return
        self._write(frame, (frame,))

    def _write(self, data: bytes, frames) -> None:
        frame = data
        if self._closed:
            raise LinkClosedError(f"{self._description}: closed")
        if self._peer is None or self._sock is None:
            self.send_failures += 1
            return
        if self._kind == _UDP:
            try:
                self._sock.sendto(frame, self._peer)
            except OSError:  # buffer full, or an ICMP error from a peer that went away
                self.send_failures += 1
                return
        else:
            if self._peer_closed:
                raise LinkClosedError(f"{self._description}: TCP peer closed the connection")
            try:
                self._sock.sendall(frame)
            except OSError as exc:
                self._peer_closed = True
                raise LinkClosedError(f"{self._description}: TCP send failed: {exc}") from exc
        if self._tlog is not None:
            stamp = _TLOG_STAMP.pack(time.time_ns() // 1000)
            for f in frames:
                self._tlog.write(stamp + f)
        self._sent_ok = True

    # ---- receiving -------------------------------------------------------------------------

    def poll(self, timeout: float = 0.0, spin: float = 0.0, max_reads: int = _MAX_READS_PER_POLL) -> list[Received]:
        """Every valid message available now, each with ``time.monotonic_ns()`` at its receipt.

        Waits up to ``timeout`` s for the first data if nothing is ready, then drains without
        blocking.  ``spin`` s of that wait (its start) are a busy poll instead of a sleep in
        select(): the process stays on its CPU, so a message expected in that window is read
        without the wake-up of a sleeping process (on this 2-core VM about 150-250 us, taken
        again by everything cold after it).  ``max_reads`` bounds the datagrams (UDP) or reads
        (TCP) of one call: a lockstep autopilot reads one at a time, so it acts on a sample's
        sensors before it parses the truth queued behind them.  Malformed or unwanted input is counted in
        :attr:`dropped`, never raised.  A TCP server takes its connection here if it has not
        yet.  Raises LinkClosedError only when the link is closed or a TCP peer went away
        (after returning what came before)."""
        if self._closed:
            raise LinkClosedError(f"{self._description}: closed")
        if self._peer_closed:
            raise LinkClosedError(f"{self._description}: TCP peer closed the connection")
        out, self._pending = self._pending, []
        if self._sock is None:  # TCP server without its connection yet
            if not self.accept(0.0 if out else timeout):
                return out
            timeout = 0.0
        drain = self._drain_udp if self._kind == _UDP else self._drain_tcp
        reads = max(1, min(int(max_reads), _MAX_READS_PER_POLL))
        if spin > 0.0 and not out and timeout > 0.0:
            spin = min(spin, timeout)
            end = time.monotonic() + spin
            while True:
                drain(out, reads)
                if out or time.monotonic() >= end:
                    break
            if out:
                return out
            timeout -= spin
        if timeout > 0.0 and not out:
            select.select([self._sock], [], [], timeout)
        drain(out, reads)
        return out

    def _drain_udp(self, out: list[Received], reads: int = _MAX_READS_PER_POLL) -> None:
        sock = self._sock
        dropped = self.dropped
        for _ in range(reads):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. an ICMP error reported on the socket: nothing to read
                return
            t_ns = time.monotonic_ns()
            if self._peer is not None and addr != self._peer:
                dropped["wrong_peer"] += 1
                continue
            if not data:  # an empty datagram carries no frame: counted as bytes that start none
                dropped["garbage"] += 1
                continue
            n_before = len(out)
            reasons = self._parse(data, t_ns, out)
            if self.mav.buf_len() > 0:  # the datagram ended inside a frame: drop it, start afresh
                reasons.append("truncated")
                self._reset_parser()
            if reasons:
                dropped[reasons[0]] += 1  # one datagram, one count (module docstring)
            if self._peer is None and len(out) > n_before:
                self._peer = addr  # lock onto the first peer that sent a valid message

    def _drain_tcp(self, out: list[Received], reads: int = _MAX_READS_PER_POLL) -> None:
        sock = self._sock
        for _ in range(reads):
            readable, _, _ = select.select([sock], [], [], 0.0)
            if not readable:
                return
            try:
                data = sock.recv(65536)
            except (BlockingIOError, InterruptedError, socket.timeout):
                return
            except OSError:
                data = b""
            if not data:  # EOF or reset: report it on the next call, after these messages
                self._peer_closed = True
                return
            for reason in self._parse(data, time.monotonic_ns(), out):
                self.dropped[reason] += 1

    def _parse(self, data: bytes, t_ns: int, out: list[Received]) -> list[str]:
        """Append the valid messages of ``data`` to ``out``; return the drop reasons met, in order
        (counting them is the caller's: per datagram for UDP, per frame for TCP)."""
        signing = self.mav.signing
        streams = dict(signing.stream_timestamps) if signing.secret_key is not None else None
        n_before = len(out)
        try:
            msgs = self.mav.parse_buffer(data)
        except Exception:  # robust_parsing turns MAVError into BAD_DATA; anything else lands here
            self._reset_parser()
            return ["malformed"]
        if not msgs:
            return []
        reasons = []
        expected = self.expected_sysid
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_bad_data):
                reasons.append(self._classify(m.reason))
            elif isinstance(m, mavlink.MAVLink_unknown):
                reasons.append("unknown_msgid")
            elif expected is not None and m.get_srcSystem() != expected:
                reasons.append("wrong_sysid")
            else:
                if self._tlog is not None:
                    self._tlog.write(_TLOG_STAMP.pack(time.time_ns() // 1000) + m.get_msgbuf())
                out.append((m, t_ns))
        if streams is not None and len(out) == n_before and "bad_signature" in reasons:
            signing.stream_timestamps = streams  # a forged timestamp must not lock the sender out
        return reasons

    @staticmethod
    def _classify(reason: str) -> str:
        if reason == "Bad prefix":
            return "garbage"
        if reason.startswith("invalid MAVLink CRC"):
            return "bad_crc"
        if reason == "Invalid signature":
            return "bad_signature"
        return "malformed"

    def _reset_parser(self) -> None:
        """Forget any partial frame (pymavlink has no public reset; these are its parse state)."""
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def recv_until(self, predicate: Callable[[mavlink.MAVLink_message], bool], timeout: float,
                   on_other: Optional[Callable[[mavlink.MAVLink_message, int], None]] = None
                   ) -> Optional[Received]:
        """For handshakes: the first message for which ``predicate`` is true, or None after
        ``timeout`` s.  Messages before it go to ``on_other`` (else are discarded); messages after
        it in the same batch are kept for the next :meth:`poll`."""
        deadline = time.monotonic() + timeout
        remaining = timeout
        while True:
            batch = self.poll(max(remaining, 0.0))
            for i, item in enumerate(batch):
                if predicate(item[0]):
                    self._pending.extend(batch[i + 1:])
                    return item
                if on_other is not None:
                    on_other(*item)
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None

    # ---- options ---------------------------------------------------------------------------

    def open_tlog(self, path: str | os.PathLike) -> None:
        """Record every message sent and received (valid ones) in pymavlink's tlog format, which
        ``mavlogdump.py`` and ``mavutil.mavlink_connection(path)`` read back."""
        self.close_tlog()
        self._tlog = open(path, "wb")

    def close_tlog(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def enable_signing(self, secret_key: bytes, link_id: int = 0, allow_unsigned: bool = False,
                       initial_timestamp: Optional[int] = None) -> None:
        """MAVLink 2 signing through pymavlink's ``mav.signing``: sign everything we send; accept
        only correctly signed messages unless ``allow_unsigned`` (then pymavlink accepts any
        message whose signature fails, too).  Rejected ones count as ``bad_signature``."""
        if len(secret_key) != 32:
            raise ValueError("a MAVLink 2 signing key is 32 bytes")
        if not 0 <= link_id <= 255:
            raise ValueError("link_id is 0..255")
        s = self.mav.signing
        s.secret_key = bytes(secret_key)
        s.link_id = link_id
        s.sign_outgoing = True
        s.allow_unsigned_callback = (lambda mav, msg_id: True) if allow_unsigned else None
        if initial_timestamp is None:
            initial_timestamp = int((max(time.time(), _SIGNING_EPOCH_S) - _SIGNING_EPOCH_S) * 100_000)
        s.timestamp = initial_timestamp

    def disable_signing(self) -> None:
        s = self.mav.signing
        s.secret_key = None
        s.sign_outgoing = False
        s.allow_unsigned_callback = None

    # ---- teardown --------------------------------------------------------------------------

    def close(self) -> None:
        """Close the socket(s) and flush the tlog.  Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self.close_tlog()
        for s in (self._sock, self._listener):
            if s is not None:
                s.close()
        self._sock = self._listener = None

    def __enter__(self) -> "MavLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

