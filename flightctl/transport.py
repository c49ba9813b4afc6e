"""The transport contract: what :class:`flightctl.loop.FlightLoop` needs of the vehicle it flies.

Two transports implement it, so every way of flying goes through the same flight step:

- :class:`flightctl.vehicle_io.MavlinkVehicle`: a simulator (or a vehicle) behind PX4's
  simulator protocol over MAVLink; its clock is the wall clock.
- ``sim_bridge.harness.transport.InProcessVehicle``: the simulation stepped directly, no sockets;
  its clock is the simulated time.  It rounds samples and commands to float32 exactly as the
  MAVLink messages do, so an in-process flight equals a lockstep flight over MAVLink.

A transport is duck-typed; this Protocol states the contract (and a test holds both to it).
"""
from __future__ import annotations

from typing import Optional, Protocol


class Transport(Protocol):
    lockstep: bool     # the vehicle steps only on our answer (missed deadlines are not counted)
    realtime: bool     # the vehicle steps on a wall clock (answers can be late)
    synchronous: bool  # optional: a sample is always ready at once (in process; no waiting, no heartbeat)

    def clock(self) -> float:
        """The watchdogs' clock, seconds."""

    def now_ns(self) -> int:
        """Stamp for 'command sent' (same base as the receipt stamps of :meth:`receive`)."""

    def describe(self) -> str:
        """Where the vehicle is, for messages to a user."""

    def vehicle_gone(self) -> Optional[str]:
        """Why the vehicle is gone for good (simulator exited, simulation over), or None."""

    def receive(self, timeout: float, spin: float, last_time_usec: Optional[int]):
        """State samples (flightctl.messages.StateSample) newer than ``last_time_usec`` with their
        receipt stamps (ns), oldest first; waits at most ``timeout`` s (busy-polling ``spin`` s)."""

    def send_step(self, time_usec: int, reference, commands, armed: bool, scored: bool = True) -> None:
        """The answer to the sample of ``time_usec``: the reference (``scored``: a step of the
        planned flight, which a simulator may score; not, on the ground, landing, holding) and the
        rotor commands."""

    def send_command(self, time_usec: int, commands, armed: bool) -> None:
        """Rotor commands outside a step (failsafe thrust, motors to zero now)."""

    def heartbeat(self, mode, armed: bool) -> None:
        """Our HEARTBEAT on the vehicle link for flight mode ``mode`` (nothing to do in process)."""

    def send_origin(self, origin) -> None:
        """The local frame's origin (flightctl.frames.Home, once the estimator has one) as PX4
        sends it, GPS_GLOBAL_ORIGIN, so a simulator can score our local targets (nothing to do in
        process: the harness asks the loop)."""

    def counters(self) -> dict:
        """What the transport counted, for the summary."""
