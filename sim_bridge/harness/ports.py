"""Free loopback ports for the processes a test starts.

A port from ``bind(("127.0.0.1", 0))`` comes from the kernel's ephemeral range, which is also
where every socket a started process opens without a port (flightctl's vehicle link, sim_bridge's
clients) gets its own: between the test choosing a port and the process binding it, another of
the test's processes can take it.  So ports are drawn below that range (which the kernel never
hands out by itself), checked free for both UDP and TCP, and never handed out twice in a session.
"""
from __future__ import annotations

import random
import socket

_LOW, _HIGH = 20000, 32000  # below Linux's default ephemeral range 32768-60999
_given: set[int] = set()
_rng = random.Random()


def _free(port: int) -> bool:
    for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def free_port(kind=socket.SOCK_DGRAM) -> int:
    """A loopback port free for UDP and TCP that no process gets by accident (``kind`` is
    accepted for the callers that say which they need)."""
    for _ in range(1000):
        port = _rng.randrange(_LOW, _HIGH)
        if port not in _given and _free(port):
            _given.add(port)
            return port
    raise RuntimeError(f"no free loopback port in {_LOW}-{_HIGH}")
