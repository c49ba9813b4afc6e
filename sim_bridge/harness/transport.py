"""The in-process transport: the simulation stepped directly under flightctl's FlightLoop.

:class:`InProcessVehicle` implements the transport contract of flightctl.transport the way
sim_bridge's endpoint serves a lockstep flight (sim_bridge.endpoint): the endpoint freewheels
one sample period (``Simulation.freewheel_step``: at rest on the ground, or an airborne start held)
and sends sample 1, which flightctl answers at once, so lockstep starts there; sample k is what
the sensors report after k control periods (``Simulation.measure()``, drawn once per sample), its
time_usec is ``round(k * period)`` (never 0), and the commands answering it are held over the
next ``divider`` physics steps.  Samples are rounded as ODOMETRY's float32 fields round them and commands as
HIL_ACTUATOR_CONTROLS' float32 controls (decoded as the endpoint decodes them), so a flight here
equals the same flight in lockstep over MAVLink, number for number.  No sockets; the clock is the simulated time.

With the raw sensors (SIM_RAW_EN 1: ``--sensors raw``) each sample is the messages sim_bridge's
endpoint would send (its SampleComposer: HIL_STATE_QUATERNION, HIL_GPS when a delayed fix is
due, HIL_SENSOR), packed and decoded as on the wire and read by flightctl's own reader
(flightctl.sensor_input.SimulatorMessages), so the estimator flies here on the very numbers it
gets over MAVLink; ``receive`` then hands out the sample's sensor and truth items, once.

The simulation ends after ``n_samples`` commanded samples (None: when the flight loop ends) or when
:meth:`close` is called (the harness does on divergence): the next :meth:`receive` raises
LinkClosedError, as a simulator that closes the link.
"""
from __future__ import annotations

import struct
import time
from types import SimpleNamespace
from typing import Callable, Optional

from flightctl.control.types import Measurement
from flightctl.link import LinkClosedError
from flightctl.messages import StateSample
from flightctl.rotations import rotate, rotate_inverse

from flightctl.frames import PX4_SITL_HOME, Home
from flightctl.link import mavlink
from flightctl.sensor_input import SimulatorMessages

from ..sim_messages import ARMED, SampleComposer, decode_controls
from ..simulation import Simulation

_F32x13 = struct.Struct("<13f")
_F32x4 = struct.Struct("<4f")


class InProcessVehicle:
    """``sim`` at ``divider`` physics steps per sample; see the module docstring.  ``progress``
    (optional) is called as ``progress(t, duration)`` every ``progress_every`` samples."""

    lockstep = True
    realtime = False
    synchronous = True   # a sample is always ready: the flight loop never waits (flightctl.loop)

    def __init__(self, sim: Simulation, divider: int, n_samples: Optional[int] = None,
                 progress: Optional[Callable[[float, Optional[float]], None]] = None, progress_every: int = 1000,
                 home: Home = PX4_SITL_HOME):
        self.sim, self.divider, self.n_samples, self.home = sim, divider, n_samples, home
        self.period_us = divider * sim.dt * 1e6
        self.raw = bool(int(sim.params.get("SIM_RAW_EN", 0)))
        if self.raw:  # the endpoint's messages, on the wire and back (module docstring)
            self._mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=200)
            self._wire_decoder = mavlink.MAVLink(None)
            self._composer = SampleComposer(self._mav, sim, self.period_us, home, 0)
            self.input = SimulatorMessages()
        self.k = 0
        self._progress, self._progress_every = progress, max(1, int(progress_every))
        self._pending = None            # the commands answering sample k
        self._armed = True
        self._wire = SimpleNamespace(controls=(), mode=0)  # HIL_ACTUATOR_CONTROLS as decoded
        self._closed: Optional[str] = None
        self.stale_commands = 0
        self._delivered = None          # raw sensors: the sample whose items were handed out
        self.saturated = 0              # answered samples with an armed rotor at 0 or 1 (as the endpoint counts)
        step = sim.freewheel_step       # the endpoint's freewheeling start: one period, then sample 1
        for _ in range(divider):
            step()
        self.k = self._k0 = 1
        self._sample = self._build()

    # --- clocks ---------------------------------------------------------------------------------
    def clock(self) -> float:
        return self.sim.plant.time  # Simulation.time, without its property's call

    now_ns = staticmethod(time.monotonic_ns)

    def describe(self) -> str:
        return "the in-process simulation"

    def vehicle_gone(self) -> Optional[str]:
        return None

    def close(self, reason: str) -> None:
        """End the simulation: the flight loop's next receive ends the flight with ``reason``."""
        self._closed = self._closed or reason

    # --- samples --------------------------------------------------------------------------------
    def sample_us(self, k: int) -> int:
        return int(round(k * self.period_us))

    def _build_raw(self, t_us: int):
        """Sample k's items (sensor and truth) as flightctl reads them off the wire."""
        mav, decode, feed = self._mav, self._wire_decoder.decode, self.input.feed
        items = []
        for msg in self._composer.messages(t_us):
            item = feed(decode(bytearray(msg.pack(mav))))
            if item is not None:
                items.append(item)
        return items

    def _build(self):
        """Sample k as flightctl reads it from ODOMETRY: position, quaternion, body velocity and
        rates rounded to float32 as the message carries them, the velocity rotated back with the
        float32 quaternion.  The message's NED / FRD fields are these NWU / FLU values with signs
        flipped (exact in floating point, and float32 rounding is symmetric), so this is bit for
        bit what flightctl.messages.sample_from_odometry makes of the ODOMETRY sim_bridge sends
        (tests/test_inprocess.py holds the two equal); it skips the wire's two frame flips."""
        self._sample_us = t_us = int(round(self.k * self.period_us))
        if self.raw:
            return self._build_raw(t_us)
        position, velocity, q, rates = self.sim.measure()
        v_body = rotate_inverse(q, velocity)  # ODOMETRY's child-frame velocity
        f = _F32x13.unpack(_F32x13.pack(*position, *q, *v_body, *rates))
        q32 = f[3:7]
        return StateSample(t_us, Measurement(f[0:3], rotate(q32, f[7:10]), q32, f[10:13]),
                           "odometry")

    def receive(self, timeout: float, spin: float, last_time_usec):
        commands = self._pending
        if commands is not None:  # the answer to sample k arrived: simulate it, then sample k + 1
            self._pending = None
            step, armed = self.sim.step, self._armed
            for _ in range(self.divider):
                step(commands, armed)
            k = self.k = self.k + 1
            if self._progress is not None and k % self._progress_every == 0:
                self._progress(self.sim.time, None if self.n_samples is None else self.n_samples * self.period_us * 1e-6)
            self._sample = self._build() if (self.n_samples is None or k - self._k0 < self.n_samples) else None
        if self._closed is not None:
            raise LinkClosedError(self._closed)
        sample = self._sample
        if sample is None:
            raise LinkClosedError(f"simulation ended after {self.n_samples} samples")
        if self.raw:  # each sample's items once: a second read would feed the estimator twice
            if self._delivered == self.k:
                return ()
            self._delivered = self.k
            return [(item, 0) for item in sample]
        if last_time_usec is not None and sample.time_usec <= last_time_usec:
            return ()  # answered already (the loop sends one answer per sample)
        # received at 0 ns: the flight loop does not time a synchronous transport (no latency
        # to measure in process), so no clock is read per sample
        return ((sample, 0),)

    # --- commands -------------------------------------------------------------------------------
    def send_command(self, time_usec: int, commands, armed: bool) -> None:
        self.send_step(time_usec, None, commands, armed)

    def send_step(self, time_usec: int, reference, commands, armed: bool, scored: bool = True) -> None:
        """The commands are taken when they answer the current sample (as the lockstep endpoint
        takes them), else counted stale; float32 and decoded exactly as HIL_ACTUATOR_CONTROLS.
        The reference and ``scored`` are what the endpoint's summary reads; the runner scores
        here itself (sim_bridge.harness.runner)."""
        sample = self._sample
        if self._pending is not None or sample is None or time_usec != self._sample_us:
            self.stale_commands += 1
            return
        controls = _F32x4.unpack(_F32x4.pack(*commands))
        c0, c1, c2, c3 = controls
        self._armed = bool(armed)
        if armed and 0.0 < c0 < 1.0 and 0.0 < c1 < 1.0 and 0.0 < c2 < 1.0 and 0.0 < c3 < 1.0:
            self._pending = controls  # what decode_controls gives for this (the common case)
            return
        wire = self._wire
        wire.controls, wire.mode = controls, ARMED if armed else 0
        rotor, _, saturated = decode_controls(wire)
        if saturated:
            self.saturated += 1
        self._pending = rotor

    def heartbeat(self, mode, armed: bool) -> None:
        pass

    def send_origin(self, origin) -> None:
        pass  # the runner scores in the flight's frame itself (sim_bridge.harness.runner)

    def counters(self) -> dict:
        out = {"stale_samples": 0, "resent_answers": 0, "stale_commands": self.stale_commands,
               "dropped_packets": {}}
        if self.raw:
            out["unusable"] = {k: v for k, v in self.input.unusable.items() if v}
            out["arrivals"] = self.input.report()
        return out
