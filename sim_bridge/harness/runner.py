"""In-process flights: flightctl's FlightLoop on the simulation, no MAVLink.

What the reproduction, the campaigns, the realistic-sensor figures and many tests fly.  The flight
is flown by exactly the code ``flightctl --with-sim --lockstep`` flies (flightctl.loop.FlightLoop:
sample guard, mode machine, freeze on the ground, numerical fallback, command guard) over the
in-process transport (sim_bridge.harness.transport), which rounds samples and commands as the
MAVLink messages do: an in-process flight equals the lockstep flight over MAVLink.

The controller sees what the vehicle's sensors report (``Simulation.measure()``: the
estimator-output model of ``SIM_EP_*``, ``SIM_GYR_*``, ``SIM_SNS_DELAY`` and the white
``SIM_SNS_*`` noise, seeded by ``SIM_SEED``, the same object and seeding the MAVLink sim_bridge
sends from).  The flight is scored on the *true* plant state: the position error and the xi
error are the plant's position and attitude against the references the controller was given.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightctl.control.model import AttitudeAltitudeModel, nominal_vehicle_from_params
from flightctl import frames
from flightctl.control.px4_pid import Px4CascadedPid
from flightctl.control.quad import QuadController
from flightctl.control.rates import translational_divider
from flightctl.loop import FlightLoop, LoopOptions
from flightctl.missions import TAKEOFF_TIME_S
from flightctl.modes import SCORED
from flightctl.param_decls import default_params
from flightctl.rotations import quat_to_euler
from flightctl.state_source import SOURCES

from ..param_decls import default_sim_params
from ..simulation import STARTS, Simulation, control_divider, initial_state
from .transport import InProcessVehicle

DIVERGENCE_POSITION_ERROR_M = 5.0
_DIVERGENCE_SQ_M2 = DIVERGENCE_POSITION_ERROR_M ** 2
_TWO_PI = 2.0 * math.pi
CONTROLLERS = ("ndo", "px4_pid")
AFTER_MISSION_S = 30.0
ESTIMATOR_READY_S = 20.0  # an estimated flight first aligns and passes its GPS checks (EKF2_REQ_GPS_H 10 s)  # without a duration, the simulation ends this long after the mission (a hold never ends)


def make_controller(kind, controller_params: dict, px4_gains: str = "tuned"):
    """The controller a flight flies: ``"ndo"`` (QuadController, the NN + DO of the parameters),
    ``"px4_pid"`` (the PX4-style cascade, gain preset ``px4_gains`` of
    flightctl.control.px4_pid.PRESETS: "tuned" or PX4's own "px4"), or a callable
    ``factory(controller_params)`` returning an object that follows the controller contract
    (flightctl.control.types.Controller)."""
    if callable(kind):
        return kind(controller_params)
    if kind == "ndo":
        return QuadController(controller_params)
    if kind == "px4_pid":
        return Px4CascadedPid(controller_params, px4_gains)
    raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)} or a factory, not {kind!r}")


@dataclass
class FlightResult:
    """Scores of one flight, all on the true plant state (module docstring).

    ``rms_thrust_change``: N per control step, the RMS over steps and rotors of the change of
    each rotor's commanded (clipped) thrust from one control step to the next: how much of the
    measurement noise reaches the motors.  ``end`` and ``mode_history`` are the flight loop's
    (flightctl's summary)."""

    rmse_position: float
    rmse_xi: float
    saturation_fraction: float
    diverged: bool
    duration_s: float
    steps: int
    touchdown: object = None
    record: dict = field(default_factory=dict)  # arrays of the recorded signals (record=True)
    rms_thrust_change: float = 0.0
    max_position_error: float = 0.0  # m, the largest true position error of any step (inf: non-finite)
    end: str = ""
    mode_history: list = field(default_factory=list)
    loop_summary: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"rmse_position": self.rmse_position, "rmse_xi": self.rmse_xi,
                "saturation_fraction": self.saturation_fraction, "diverged": self.diverged,
                "rms_thrust_change": self.rms_thrust_change,
                "max_position_error": self.max_position_error,
                "duration_s": self.duration_s, "steps": self.steps,
                "touchdown_speed": None if self.touchdown is None else self.touchdown.vertical_speed,
                "end": self.end}


def validated(values, param_set) -> dict:
    """Every value checked against its declaration before any simulation (raises ParamError
    naming each bad one); missing names take their declared defaults."""
    param_set.update(dict(values))
    return param_set.as_dict()


def run_flight(controller_params, sim_params, trajectory, control_rate_hz: float | None = None,
               duration: float | None = None, record: bool = False, start: str = "air",
               progress=None, wind_options: dict | None = None,
               initial_offset=None, controller="ndo", px4_gains: str = "tuned", observers=(),
               then: str = "hold", state_source: str | None = None) -> FlightResult:
    """Fly the mission ``trajectory`` with the controller of ``controller_params`` on the
    simulator of ``sim_params`` through flightctl's flight loop, and score it (eq 36 RMSE of
    position and of xi over the flight, of the true plant state against the references).

    ``start``: "air" (in trim on the mission's first point, armed in flight) or "ground" (at rest
    below it: the loop arms, takes off, flies the mission).  ``duration`` (s) ends the simulation
    after that long; None flies until the flight loop ends the flight (a mission that ends on the
    ground lands and disarms), at most AFTER_MISSION_S after the mission (one that ends in the
    air holds).  The scores are over the planned flight (takeoff and mission), as flightctl's.
    ``then``: what a mission ending in the air does ("hold" or "land").  ``state_source``: what the
    flight loop flies on (EST_SOURCE): None picks "ekf" (our estimator) with the raw sensors
    (SIM_RAW_EN 1; it aligns at rest, so the flight starts on the ground) and "odometry" (the
    simulation's measurement, as ODOMETRY carries it) otherwise.  ``controller``:
    "ndo" (default), "px4_pid" (with the gain preset ``px4_gains``) or a factory, see
    :func:`make_controller`.  ``wind_options`` go to the wind model of ``SIM_WIND``
    (:func:`sim_bridge.wind.make_wind`); ``initial_offset`` (m, NWU) is added to the trim start's
    position (airborne start only).  ``observers`` get every step as the flight loop's observers
    do (``write_step(t, sample, out, controller, commands, latency_us)``)."""
    controller_params = validated(controller_params, default_params())
    sim_params = validated(sim_params, default_sim_params())
    if start not in STARTS:
        raise ValueError(f"start must be one of {STARTS}, not {start!r}")
    rate = float(control_rate_hz or controller_params["LOOP_RATE_HZ"])
    controller_params["LOOP_RATE_HZ"] = rate
    translational_divider(rate, controller_params["TRN_RATE_HZ"])  # refused before any flight
    if duration is not None and not duration > 0.0:
        raise ValueError(f"duration must be > 0 s, not {duration!r}")
    raw = bool(int(sim_params.get("SIM_RAW_EN", 0)))
    state_source = state_source or ("ekf" if raw else "odometry")
    if state_source not in SOURCES:
        raise ValueError(f"state_source must be one of {', '.join(SOURCES)}, not {state_source!r}")
    if state_source == "ekf" and not raw:
        raise ValueError("the estimator flies on the raw sensors: set SIM_RAW_EN 1 (sensor preset raw)")
    if state_source == "ekf" and start != "ground":
        raise ValueError("an estimated flight starts on the ground (the estimator aligns at rest): start='ground'")
    controller_params["EST_SOURCE"] = SOURCES.index(state_source)
    initial = initial_state(start, trajectory.sample(0.0))
    if initial_offset is not None and start == "air":
        initial[0:3] = [p + float(d) for p, d in zip(initial[0:3], initial_offset, strict=True)]
    sim = Simulation(sim_params, initial_state=initial, wind_options=wind_options)
    divider = control_divider(1.0 / sim.dt, rate)
    dt = divider * sim.dt
    if duration is None:
        duration = (trajectory.duration + (TAKEOFF_TIME_S if start == "ground" else 0.0) + AFTER_MISSION_S
                    + (ESTIMATOR_READY_S if state_source == "ekf" else 0.0))
    n_samples = int(round(duration / dt))
    transport = InProcessVehicle(sim, divider, n_samples, progress=progress)
    score = _TruthScore(transport, controller_params, record)
    loop = FlightLoop(transport, controller_params, trajectory,
                      # the simulation's home: what a mission's coordinates are about, as with --with-sim
                      LoopOptions(lockstep=True, rate_hz=rate, quiet=True, then=then, truth_origin=transport.home),
                      observers=[score, *observers],
                      controller_factory=lambda params: make_controller(controller, params, px4_gains))
    score.loop = loop  # its ``grounded``: a saturation on the ground does not count, as in flightctl's summary
    if state_source == "ekf":  # the flight's frame is the estimator's: its origin is its first good fix
        score.follow_origin(lambda: loop.state_source.origin)
    summary = loop.run()
    return score.result(dt, sim, summary)


class _TruthScore:
    """A step observer of the flight loop: the true plant state against each step's references,
    the divergence watch (closes the simulation) and, with ``record``, the figures' signals."""

    def __init__(self, transport: InProcessVehicle, controller_params: dict, record: bool):
        self.transport = transport
        self.steps = self.saturated = 0
        self.sum_sq_position = self.sum_sq_xi = self.sum_sq_thrust_change = 0.0
        self.max_sq_position = 0.0
        self.diverged = False
        self._last_thrusts = None
        self.loop = None                 # the flight loop it observes (its ``grounded``)
        self.recorder = _Recorder(controller_params) if record else None
        self._local_origin = None        # a callable: the flight's local origin (frames.Home) or None yet
        self._offset = (0.0, 0.0, 0.0)   # that origin in the plant's frame (NWU, m); the home by default

    def follow_origin(self, local_origin) -> None:
        """Score in the frame of ``local_origin()``: an estimated flight's references are about the
        estimator's origin (its first good GPS fix, PX4's initReference), a GPS error away from the
        simulation's home."""
        self._local_origin, self._offset = local_origin, None

    def _origin_offset(self):
        if self._offset is None:
            origin = self._local_origin()
            if origin is None:  # not yet (the vehicle is still aligning: nothing is scored)
                return (0.0, 0.0, 0.0)
            home = self.transport.home
            self._offset = frames.vec_ned_to_nwu(
                frames.geodetic_to_ned(origin.lat_deg, origin.lon_deg, origin.alt_m, home))
        return self._offset

    def write_step(self, t, sample, out, controller, commands, latency_us, mode) -> None:
        if mode not in SCORED:
            return  # the planned flight only (takeoff, mission), as flightctl scores
        plant = self.transport.sim.plant
        xi_des = out.attitude_reference.xi
        state = plant.state
        ref = out.reference.position
        o = self._offset if self._offset is not None else self._origin_offset()
        ex, ey, ez = state[0] - o[0] - ref[0], state[1] - o[1] - ref[1], state[2] - o[2] - ref[2]
        sq_position = ex * ex + ey * ey + ez * ez
        self.steps += 1
        self.sum_sq_position += sq_position
        if not sq_position <= self.max_sq_position:  # also NaN: max() would keep the old value
            self.max_sq_position = sq_position if sq_position == sq_position else math.inf
        # the plant's xi = [z, phi, theta, psi], its yaw taken the short way round from psi_des
        phi, theta, psi = quat_to_euler(state[6:10])
        psi_des = xi_des[3]
        psi = psi_des + math.remainder(psi - psi_des, _TWO_PI)
        e0, e1, e2, e3 = state[2] - xi_des[0], phi - xi_des[1], theta - xi_des[2], psi - psi_des
        self.sum_sq_xi += e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3
        if out.saturated and not self.loop.grounded:
            self.saturated += 1
        t0, t1, t2, t3 = out.thrusts
        last = self._last_thrusts
        if last is not None:
            d0, d1, d2, d3 = t0 - last[0], t1 - last[1], t2 - last[2], t3 - last[3]
            self.sum_sq_thrust_change += d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3
        self._last_thrusts = (t0, t1, t2, t3)
        if self.recorder is not None:
            self.recorder.add(t, self.transport.sim, controller, out, (state[2], phi, theta, psi), sample.measurement)
        if not (sq_position < _DIVERGENCE_SQ_M2):  # also NaN
            self.diverged = True
            self.transport.close(f"diverged: true position error {math.sqrt(sq_position):.2f} m "
                                 f"> {DIVERGENCE_POSITION_ERROR_M:g} m at t = {t:.3f} s")

    def result(self, dt: float, sim: Simulation, summary: dict) -> FlightResult:
        steps = max(self.steps, 1)
        result = FlightResult(
            rmse_position=math.sqrt(self.sum_sq_position / steps), rmse_xi=math.sqrt(self.sum_sq_xi / steps),
            saturation_fraction=self.saturated / steps, diverged=self.diverged, duration_s=self.steps * dt,
            steps=self.steps, touchdown=sim.plant.touchdown,
            rms_thrust_change=(math.sqrt(self.sum_sq_thrust_change / (4 * (self.steps - 1)))
                               if self.steps > 1 else 0.0),
            max_position_error=math.sqrt(self.max_sq_position), end=summary["end"],
            mode_history=summary["mode_history"], loop_summary=summary)
        if self.recorder is not None:
            result.record = self.recorder.arrays()
        return result


class _Recorder:
    """What the figures show, one row per step.  ``position``, ``velocity`` and ``xi_true`` are
    the true plant's; ``xi``, ``xi_dot`` and ``measured_position`` what the controller saw.  The
    NN + DO signals (the controller's status()) stay NaN for a controller without them (px4_pid);
    ``drift`` and ``input_effect`` are the nominal model's F and B u (eq 16), from the controller's
    parameters."""

    SIGNALS = {"t": 1, "position": 3, "position_ref": 3, "velocity": 3, "measured_position": 3,
               "xi": 4, "xi_dot": 4, "xi_true": 4,
               "xi_des": 4, "xi_hat": 4, "observer_error": 4, "filtered_error": 4,
               "filtered_observer_error": 4, "nn_estimate": 4, "disturbance_estimate": 4,
               "drift": 4, "input_effect": 4, "thrusts": 4, "weight_norm": 1, "saturated": 1,
               "wind": 3}
    NAN4 = (math.nan,) * 4

    def __init__(self, controller_params: dict):
        self.model = AttitudeAltitudeModel(nominal_vehicle_from_params(controller_params))
        self.rows = {k: [] for k in self.SIGNALS}

    def add(self, t: float, sim: Simulation, controller, out, true_xi, measurement) -> None:
        d = self.rows
        d["t"].append((t,))
        d["position"].append(sim.plant.position)
        d["position_ref"].append(out.reference.position)
        d["velocity"].append(sim.plant.velocity)
        d["measured_position"].append(measurement.position)
        d["xi"].append(out.xi)
        d["xi_dot"].append(out.xi_dot)
        d["xi_true"].append(true_xi)
        d["xi_des"].append(out.attitude_reference.xi)
        d["thrusts"].append(out.thrusts)
        d["saturated"].append((out.saturated,))
        d["wind"].append(sim.wind_now)
        d["drift"].append(self.model.drift(out.xi, out.xi_dot))
        d["input_effect"].append(self.model.apply_input(out.xi, out.thrusts))
        st = controller.status().inner
        if st is None or not st.observer_error:
            for k in ("xi_hat", "observer_error", "filtered_error", "filtered_observer_error",
                      "nn_estimate", "disturbance_estimate"):
                d[k].append(self.NAN4)
            d["weight_norm"].append((math.nan,))
            return
        d["xi_hat"].append([a + b for a, b in zip(out.xi, st.observer_error)])
        d["observer_error"].append(st.observer_error)
        d["filtered_error"].append(st.filtered_error)
        d["filtered_observer_error"].append(st.filtered_observer_error)
        d["nn_estimate"].append(st.nn_estimate)
        d["disturbance_estimate"].append(st.disturbance_estimate)
        d["weight_norm"].append((st.weight_norm,))

    def arrays(self) -> dict:
        rec = {k: np.asarray(v, dtype=float).reshape(len(v), self.SIGNALS[k]) for k, v in self.rows.items()}
        steps = len(rec["t"])
        # the true lumped disturbance in xi coordinates: xi_ddot - F - B u (eq 16's Delta + D)
        xi_ddot = np.gradient(rec["xi_dot"], rec["t"][:, 0], axis=0) if steps > 2 else rec["xi_dot"] * 0
        rec["true_disturbance"] = xi_ddot - rec["drift"] - rec["input_effect"]
        return rec
