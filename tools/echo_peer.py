#!/usr/bin/env python3
"""A bare pymavlink echo peer for tools/bench.py's latency floor: on UDP 127.0.0.1:PORT it answers
every ODOMETRY with a POSITION_TARGET_LOCAL_NED and a HIL_ACTUATOR_CONTROLS in one datagram (what
flightctl sends), doing nothing else.  With --spin it busy-polls its socket instead of sleeping in
recvfrom (as flightctl does with LOOP_SPIN_US).  Exits after --count answers or --timeout seconds
of silence."""
from __future__ import annotations

import os
import socket
import time

from flightctl import cli_args

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402


class _Sink:
    def write(self, data):  # pymavlink wants a file; we send ourselves
        pass


def main() -> int:
    ap = cli_args.ArgumentParser(description=__doc__)
    ap.add_argument("--port", type=cli_args.port, required=True)
    ap.add_argument("--count", type=cli_args.positive_count, default=10000)
    ap.add_argument("--timeout", type=cli_args.positive, default=5.0)
    ap.add_argument("--spin", action="store_true", help="busy-poll instead of sleeping in recvfrom")
    args = ap.parse_args()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", args.port))
    sock.settimeout(0.0 if args.spin else args.timeout)
    mav = mavlink.MAVLink(_Sink(), srcSystem=1, srcComponent=1)
    answered = 0
    last = time.monotonic()
    while answered < args.count:
        try:
            data, peer = sock.recvfrom(2048)
        except BlockingIOError:
            if time.monotonic() - last > args.timeout:
                break
            continue
        except socket.timeout:
            break
        last = time.monotonic()
        for msg in mav.parse_buffer(data) or []:
            if msg.get_type() == "ODOMETRY":
                # as flightctl answers: the command, then the target in a datagram of its own
                command = mav.hil_actuator_controls_encode(msg.time_usec, [0.5] * 4 + [0.0] * 12, 129, 0)
                sock.sendto(command.pack(mav), peer)
                target = mav.position_target_local_ned_encode(0, 1, 0, *([0.0] * 11))
                sock.sendto(target.pack(mav), peer)
                answered += 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
