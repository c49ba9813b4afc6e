"""sim_bridge's own parameter service on a ground-station port of its own (``sim_bridge --gcs
PORT``, off by default): the simulator's SIM_ parameters listed, read and set with the same MAVLink
parameter protocol as flightctl's (the shared :class:`flightctl.gcs_port.GcsPort`), as system 1,
component 200, with a HEARTBEAT at 1 Hz once a ground station has spoken.

A value set here is applied by the endpoint at the next step boundary
(:meth:`sim_bridge.endpoint.VehicleEndpoint.apply_params`).  Parameters that need a restart
(SIM_RATE_HZ, SIM_FRAME) are refused: the simulation is running from the start.
"""
from __future__ import annotations

import time

from flightctl.gcs_port import GcsPort
from flightctl.link import mavlink

from .sim_messages import heartbeat_msg

HEARTBEAT_PERIOD_S = 1.0
GCS_RELEASE_S = 10.0   # no heartbeat from the ground station this long: the port is free again


class SimParamPort(GcsPort):
    """See the module docstring.  The endpoint calls :meth:`service` between steps."""

    def __init__(self, link, params):
        super().__init__(link, params)
        self._next_heartbeat_s = 0.0

    def service(self) -> None:
        now = time.monotonic()
        if not self.due(now):
            return
        for msg, _ in self.link.poll(0.0):
            if self.admit(msg):
                if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT"):  # a component acknowledges each command
                    self.link.send(self.link.mav.command_ack_encode(
                        msg.command, mavlink.MAV_RESULT_UNSUPPORTED, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
                else:
                    self.param_service.handle(msg, armed=True)
        if self.watch(now, GCS_RELEASE_S):  # its heartbeats stopped, or one that never sent any went silent
            self.release()
        if self.gcs_system is None:
            return
        self.param_service.pump()
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + HEARTBEAT_PERIOD_S
            self.link.send(heartbeat_msg(self.link.mav))
