"""In-process closed loop: simulator core + controller + trajectory, no MAVLink.

What the tests and tools use; the MAVLink programs put the same objects behind the wire.  The
controller runs at any rate that divides the physics rate; each control step it sees the state
sampled at its start, and its rotor commands are held over the following physics steps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightctl.control.quad import Measurement, QuadController
from flightctl.param_decls import default_params

from .param_decls import default_sim_params
from .simulation import Simulation, trim_on_reference

DIVERGENCE_POSITION_ERROR_M = 5.0


@dataclass
class FlightResult:
    rmse_position: float
    rmse_xi: float
    saturation_fraction: float
    diverged: bool
    duration_s: float
    steps: int
    touchdown: object = None
    record: dict = field(default_factory=dict)  # arrays of the recorded signals (record=True)

    def summary(self) -> dict:
        return {"rmse_position": self.rmse_position, "rmse_xi": self.rmse_xi,
                "saturation_fraction": self.saturation_fraction, "diverged": self.diverged,
                "duration_s": self.duration_s, "steps": self.steps,
                "touchdown_speed": None if self.touchdown is None else self.touchdown.vertical_speed}


def control_divider(physics_rate_hz: float, control_rate_hz: float) -> int:
    """Physics steps per control step; the control rate must divide the physics rate."""
    ratio = physics_rate_hz / control_rate_hz
    n = int(round(ratio))
    if n < 1 or abs(ratio - n) > 1e-9:
        raise ValueError(f"control rate {control_rate_hz:g} Hz does not divide the physics rate "
                         f"{physics_rate_hz:g} Hz")
    return n


def validated(values, param_set) -> dict:
    """Every value checked against its declaration before any simulation (raises ParamError
    naming each bad one); missing names take their declared defaults."""
    param_set.update(dict(values))
    return param_set.as_dict()


def run_flight(controller_params, sim_params, trajectory, control_rate_hz: float | None = None,
               duration: float | None = None, record: bool = False, start: str = "air",
               progress=None, wind_options: dict | None = None,
               initial_offset=None) -> FlightResult:
    """Fly ``trajectory`` with the controller of ``controller_params`` on the simulator of
    ``sim_params`` and score it (eq 36 RMSE of position and of xi over the flight).

    ``wind_options`` go to the wind model of ``SIM_WIND`` (:func:`sim_bridge.wind.make_wind`);
    ``initial_offset`` (m, NWU) is added to the trim start's position (airborne start only)."""
    controller_params = validated(controller_params, default_params())
    sim_params = validated(sim_params, default_sim_params())
    if start not in ("air", "ground"):
        raise ValueError(f"start must be 'air' or 'ground', not {start!r}")
    rate = float(control_rate_hz or controller_params["LOOP_RATE_HZ"])
    initial = trim_on_reference(trajectory.sample(0.0)) if start == "air" else None
    if initial_offset is not None and initial is not None:
        initial[0:3] = [p + float(d) for p, d in zip(initial[0:3], initial_offset, strict=True)]
    sim = Simulation(sim_params, initial_state=initial, wind_options=wind_options)
    divider = control_divider(1.0 / sim.dt, rate)
    dt = divider * sim.dt
    controller = QuadController(controller_params, trajectory)
    duration = trajectory.duration if duration is None else duration
    n_steps = int(round(duration / dt))

    sum_sq_position = sum_sq_xi = 0.0
    saturated_steps = 0
    diverged = False
    rec = _Recorder(n_steps) if record else None
    step = 0
    for step in range(n_steps):
        t = step * dt
        position, velocity, q, rates = sim.measure()
        out = controller.step(Measurement(position, velocity, q, rates), t, dt)
        ref = out.reference.position
        ex, ey, ez = position[0] - ref[0], position[1] - ref[1], position[2] - ref[2]
        sum_sq_position += ex * ex + ey * ey + ez * ez
        xi_des = out.attitude_reference.xi
        sum_sq_xi += sum((a - b) ** 2 for a, b in zip(out.xi, xi_des))
        saturated_steps += out.saturated
        if rec is not None:
            rec.add(step, t, sim, controller, out)
        if not (ex * ex + ey * ey + ez * ez < DIVERGENCE_POSITION_ERROR_M ** 2):  # also NaN
            diverged = True
            break
        for _ in range(divider):
            sim.step(out.rotor_commands)
        if progress is not None and step % 1000 == 0:
            progress(t, duration)
    steps = step + 1
    result = FlightResult(
        rmse_position=math.sqrt(sum_sq_position / steps), rmse_xi=math.sqrt(sum_sq_xi / steps),
        saturation_fraction=saturated_steps / steps, diverged=diverged, duration_s=steps * dt,
        steps=steps, touchdown=sim.plant.touchdown)
    if rec is not None:
        result.record = rec.arrays(steps)
    return result


class _Recorder:
    """Preallocated arrays of what the figures show."""

    SIGNALS = {"t": 1, "position": 3, "position_ref": 3, "velocity": 3, "xi": 4, "xi_dot": 4,
               "xi_des": 4, "xi_hat": 4, "observer_error": 4, "filtered_error": 4,
               "filtered_observer_error": 4, "nn_estimate": 4, "disturbance_estimate": 4,
               "drift": 4, "input_effect": 4, "thrusts": 4, "weight_norm": 1, "saturated": 1,
               "wind": 3}

    def __init__(self, n: int):
        self.data = {k: np.full((n, w), np.nan) for k, w in self.SIGNALS.items()}

    def add(self, i: int, t: float, sim: Simulation, controller: QuadController, out) -> None:
        d = self.data
        inner = controller.inner
        st = inner.status
        d["t"][i] = t
        d["position"][i] = sim.plant.position
        d["position_ref"][i] = out.reference.position
        d["velocity"][i] = sim.plant.velocity
        d["xi"][i] = out.xi
        d["xi_dot"][i] = out.xi_dot
        d["xi_des"][i] = out.attitude_reference.xi
        d["xi_hat"][i] = [a + b for a, b in zip(out.xi, st.observer_error)]
        d["observer_error"][i] = st.observer_error
        d["filtered_error"][i] = st.filtered_error
        d["filtered_observer_error"][i] = st.filtered_observer_error
        d["nn_estimate"][i] = st.nn_estimate
        d["disturbance_estimate"][i] = st.disturbance_estimate
        d["drift"][i] = controller.model.drift(out.xi, out.xi_dot)
        d["input_effect"][i] = controller.model.apply_input(out.xi, out.thrusts)
        d["thrusts"][i] = out.thrusts
        d["weight_norm"][i] = inner.weight_norm()
        d["saturated"][i] = out.saturated
        d["wind"][i] = sim.wind_now

    def arrays(self, steps: int) -> dict:
        rec = {k: v[:steps] for k, v in self.data.items()}
        # the true lumped disturbance in xi coordinates: xi_ddot - F - B u (eq 16's Delta + D)
        xi_ddot = np.gradient(rec["xi_dot"], rec["t"][:, 0], axis=0) if steps > 2 else rec["xi_dot"] * 0
        rec["true_disturbance"] = xi_ddot - rec["drift"] - rec["input_effect"]
        return rec
