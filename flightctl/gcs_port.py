"""What every ground-station port shares: the gate, STATUSTEXT, the heartbeat watch and the
MAVLink parameter protocol.  flightctl's :class:`flightctl.gcs.GroundStation` (the autopilot) and
sim_bridge's parameter port (``sim_bridge --gcs PORT``) are both a :class:`GcsPort`.

The gate (:meth:`GcsPort.admit`) ignores and counts, in :attr:`GcsPort.ignored`:

- ``own_sysid``: a message from our own system id;
- ``not_allowed``: from a system id the allow list refuses (``GCS_SYSID_ALLOW``: 0 admits any id
  but ours, as PX4 does, since QGroundControl and MAVProxy use 255 and MAVSDK 245; N admits only N);
- ``wrong_target``: target_system / target_component neither ours nor 0 (broadcast);
- ``other_gcs``: from another system id than the ground station admitted (a second ground
  station, or a stranger, on the same address: the link's peer lock already drops other
  addresses, as ``wrong_peer``).

While no ground station has been admitted the link's peer lock is released after an ignored
message, so a stranger cannot take the port; once admitted, a ground station (its address and its
system id) keeps it until it is lost (no HEARTBEAT for FS_GCS_T: the owner calls
:meth:`GcsPort.release`), and only then may another take over.

Admitted messages that are answered with a refusal are counted in :attr:`GcsPort.refused`:
``command_denied``, ``command_unsupported``, ``param_refused`` (a PARAM_SET the registry
refused: not finite, out of range, not while armed, or of another type than the parameter's), ``param_unknown`` (a name or index we do
not have) and ``param_list_flood`` (a PARAM_REQUEST_LIST while a list is still being sent: the
list in progress carries on, so a flood costs one paced list at a time, never a burst).
"""
from __future__ import annotations

import time
from collections import deque
from typing import Callable, Optional

from flightctl.link import mavlink
from flightctl.params import ParamError

SERVICE_PERIOD_S = 0.005       # real work at most every 5 ms; also the shortest message interval
SERVICE_BUDGET_S = 0.0005      # of which reading and answering ground-station messages at most 0.5 ms
PARAMS_PER_SERVICE = 5         # parameter list pace: ~1 PARAM_VALUE per ms, no burst floods a GCS
STATUSTEXT_CHARS = 50
ALLOW_PARAM = "GCS_SYSID_ALLOW"
IGNORED = ("own_sysid", "not_allowed", "wrong_target", "other_gcs")
REFUSED = ("command_denied", "command_unsupported", "param_refused", "param_unknown", "param_list_flood")


def statustext_msgs(mav, severity: int, text: str, text_id: int) -> list:
    """STATUSTEXT, split into numbered 50-character chunks when longer (MAVLink 2 chunking);
    ``text_id`` (1..65535) numbers a chunked text and is unused for a single message."""
    data = text.encode("ascii", "replace")
    chunks = [data[i:i + STATUSTEXT_CHARS] for i in range(0, len(data), STATUSTEXT_CHARS)] or [b""]
    if len(chunks) == 1:
        return [mav.statustext_encode(severity, chunks[0])]
    if len(chunks[-1]) == STATUSTEXT_CHARS:
        chunks.append(b"")  # the receiver knows the text ended from a chunk with a NUL in it
    return [mav.statustext_encode(severity, chunk, text_id, seq) for seq, chunk in enumerate(chunks)]


def _type_name(param_type: int) -> str:
    """MAV_PARAM_TYPE ``param_type`` as MAVLink names it (REAL32, INT32), or its number."""
    entry = mavlink.enums["MAV_PARAM_TYPE"].get(param_type)
    return entry.name.removeprefix("MAV_PARAM_TYPE_") if entry is not None else str(param_type)


class ParamService:
    """PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET for one ParamSet over one link.

    Every PARAM_SET of a known name is answered with PARAM_VALUE (the new value when accepted, the
    unchanged one with a STATUSTEXT when refused); accepted changes are listed in :attr:`changes`
    for the owner to apply at its one point.  ``say(severity, text)`` sends a STATUSTEXT."""

    MESSAGES = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")

    def __init__(self, link, params, say: Callable[[int, str], None], refused: dict):
        self.link, self.params, self._say, self._refused = link, params, say, refused
        self.changes: list[tuple[str, float]] = []
        # the owner's checks beyond the declaration: validator(name, value) -> why not, or ""
        self.validator: Callable[[str, float], str] | None = None
        self.list_requests = 0  # every PARAM_REQUEST_LIST admitted (served or a flood)
        self._queue: deque[int] = deque()

    def handle(self, msg, armed: bool) -> bool:
        """Answer ``msg`` if it is a parameter message (True), else leave it (False)."""
        kind = msg.get_type()
        if kind == "PARAM_SET":
            self._on_set(msg, armed)
        elif kind == "PARAM_REQUEST_READ":
            self._on_read(msg)
        elif kind == "PARAM_REQUEST_LIST":
            self.list_requests += 1
            if self._queue:
                self._refused["param_list_flood"] += 1  # the list in progress carries on
            else:
                self._queue = deque(range(len(self.params)))
        else:
            return False
        return True

    def pump(self) -> None:
        """Send the next few PARAM_VALUEs of a list in progress."""
        for _ in range(min(PARAMS_PER_SERVICE, len(self._queue))):
            self.link.send(self.value_msg(self._queue.popleft()))

    def value_msg(self, index: int):
        p = self.params.by_index(index)
        return self.link.mav.param_value_encode(p.name.encode("ascii"), self.params.to_wire(p.name),
                                                p.mav_type, len(self.params), index)

    def _on_read(self, msg) -> None:
        """By index when param_index >= 0 (the name is then ignored), by name when it is -1."""
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                self.link.send(self.value_msg(msg.param_index))
                return
            what = f"no parameter at index {msg.param_index}"
        elif msg.param_id in self.params:
            self.link.send(self.value_msg(self.params.index(msg.param_id)))
            return
        else:
            what = f"unknown parameter {msg.param_id!r}"
        self._refused["param_unknown"] += 1
        self._say(mavlink.MAV_SEVERITY_WARNING, what)

    def _on_set(self, msg, armed: bool) -> None:
        """Validate through the ParamSet.  An unknown name has no value to echo: STATUSTEXT only."""
        name = msg.param_id
        if name not in self.params:
            self._refused["param_unknown"] += 1
            self._say(mavlink.MAV_SEVERITY_WARNING, f"PARAM_SET: unknown parameter {name!r}")
            return
        version = self.params.version
        try:
            declared = self.params.decl(name).mav_type
            if msg.param_type != declared:  # PX4 refuses these too: the bytes would mean another number
                raise ParamError(f"{name}: PARAM_SET of type {_type_name(msg.param_type)}, the parameter is"
                                 f" {_type_name(declared)}")
            value = self.params.from_wire(name, msg.param_value)
            self.params.check(name, value, armed=armed)
            why = self.validator(name, value) if self.validator is not None else ""
            if why:
                raise ParamError(why)
            value = self.params.set(name, value, armed=armed)
        except ParamError as exc:
            self._refused["param_refused"] += 1
            self.link.send(self.value_msg(self.params.index(name)))
            self._say(mavlink.MAV_SEVERITY_WARNING, str(exc))
            return
        if self.params.version != version:
            self.changes.append((name, value))
        self.link.send(self.value_msg(self.params.index(name)))


class GcsPort:
    """A ground-station port on ``link`` (a ``MavLink.udp_server``) serving ``params``: the gate
    (:meth:`admit`), the parameter protocol (:attr:`param_service`), STATUSTEXT and the heartbeat
    watch.  Subclasses answer what they serve beyond parameters from their own service method."""

    def __init__(self, link, params):
        self.link = link
        self.params = params
        self.ignored = {reason: 0 for reason in IGNORED}
        self.refused = {reason: 0 for reason in REFUSED}
        self.received = 0                      # admitted messages
        self.gcs_system: Optional[int] = None  # of the admitted ground station; None: none yet
        self.last_heartbeat_s: Optional[float] = None  # monotonic time of its last HEARTBEAT
        self.last_heard_s: Optional[float] = None      # monotonic time of its last message of any kind
        self.param_service = ParamService(link, params, self.statustext, self.refused)
        self._next_service_s = 0.0
        self._text_id = 0

    @property
    def param_changes(self) -> list:
        return self.param_service.changes

    @param_changes.setter
    def param_changes(self, value: list) -> None:
        self.param_service.changes = value

    def allowed_sysid(self) -> int:
        """0: any system id but ours; else the only one admitted (GCS_SYSID_ALLOW if declared)."""
        return int(self.params[ALLOW_PARAM]) if ALLOW_PARAM in self.params else 0

    def admit(self, msg) -> bool:
        """The gate: True for a message we answer; the others are counted (module docstring)."""
        src = msg.get_srcSystem()
        allowed = self.allowed_sysid()
        reason = None
        if src == self.link.source_system:
            reason = "own_sysid"
        elif allowed and src != allowed:
            reason = "not_allowed"
        elif self.gcs_system is not None and src != self.gcs_system:
            reason = "other_gcs"
        elif (getattr(msg, "target_system", 0) not in (0, self.link.source_system)
              or getattr(msg, "target_component", 0) not in (0, self.link.source_component)):
            reason = "wrong_target"
        if reason is not None:
            self.ignored[reason] += 1
            if self.gcs_system is None:
                self.link.release_peer()  # nobody admitted yet: the port stays open to a real GCS
            return False
        self.received += 1
        self.gcs_system = src
        self.last_heard_s = now = time.monotonic()
        if msg.get_type() == "HEARTBEAT":
            self.last_heartbeat_s = now
        return True

    def heartbeat_age(self, now: float) -> Optional[float]:
        """Seconds since the admitted ground station's last HEARTBEAT (None: none heard yet)."""
        return None if self.last_heartbeat_s is None else now - self.last_heartbeat_s

    def silence_age(self, now: float) -> Optional[float]:
        """Seconds since the admitted ground station's last message of any kind (None: none admitted)."""
        return None if self.last_heard_s is None else now - self.last_heard_s

    def watch(self, now: float, timeout_s: float) -> Optional[str]:
        """The ground-station watchdog (FS_GCS_T = ``timeout_s``): "lost" when the admitted station's
        HEARTBEATs stopped (its link is lost: the failsafe acts), "silent" when a station admitted
        without any HEARTBEAT (a script, or one back after its loss with a stray message) has said
        nothing for as long (no link to lose, but the port is not held forever), else None."""
        hb_age = self.heartbeat_age(now)
        if hb_age is not None:
            return "lost" if hb_age > timeout_s else None
        quiet = self.silence_age(now)
        return "silent" if quiet is not None and quiet > timeout_s else None

    def release(self) -> None:
        """The ground station is lost: forget it and let the next one take the port."""
        self.gcs_system = None
        self.last_heartbeat_s = self.last_heard_s = None
        self.link.release_peer()

    def due(self, now: float) -> bool:
        """Rate limit: True at most every SERVICE_PERIOD_S."""
        if now < self._next_service_s:
            return False
        self._next_service_s = now + SERVICE_PERIOD_S
        return True

    def statustext(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT (chunked when long, in one datagram) to the ground station, if any."""
        if self.link.peer is None:
            return
        self._text_id = self._text_id % 65535 + 1
        # all chunks in one datagram: a receiver never sees half a text in one read
        self.link.send_batch(statustext_msgs(self.link.mav, severity, text, self._text_id))

    def counters(self) -> dict:
        """Everything counted, for summaries: link drops, the gate, refusals, list requests."""
        return {"received": self.received, "dropped": dict(self.link.dropped), "ignored": dict(self.ignored),
                "refused": dict(self.refused), "param_list_requests": self.param_service.list_requests}

    def close(self) -> None:
        self.link.close()
