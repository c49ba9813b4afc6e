"""The quadrotor flight controller: trajectory -> guidance -> composite-learning NN + DO -> rotors.

Two architectures, chosen by ``TRN_EN``:

- the paper's (``TRN_EN = 0``): a horizontal PD guidance with feed-forward (GDN_) turns the x, y
  reference into attitude references for the NN + DO on xi = [z, phi, theta, psi];
- ours (``TRN_EN = 1``, the declared default, issue 7): x and y are a second instance of the same
  composite-learning NN + DO (flightctl.control.translational), its clamped acceleration command
  goes through a critically damped command filter, and the filter's acceleration, jerk and snap
  give the attitude references and their derivatives (eq 31-33 as corrected).

Pure: ``step(measurement, reference, dt, freeze)`` in (the setpoint is handed in, sampled by the
flight loop), rotor commands out; no I/O, no clock.  It follows the controller contract of
flightctl.control.types.  Built from a parameter mapping (the ``flightctl`` parameter
declarations), whose ``LOOP_RATE_HZ`` is the rate the controller is stepped at (the flight loop
writes the rate it flies there); ``apply_params`` is the one point where parameter changes are
turned into gains and models.
"""
from __future__ import annotations

import math

from flightctl.rotations import body_rates_to_euler_rates, quat_to_euler

from .guidance import Guidance, GuidanceGains, attitude_reference
from .model import AttitudeAltitudeModel, RotorLagLead, hold_output, nominal_vehicle_from_params
from .ndo import CompositeLearningNdo, NdoGains
from .translational import CommandFilter, TranslationalModel, vertical_specific_force
from .rates import translational_divider
from .types import (DEFAULT_Q_TOL, AttitudeReference, ControlOutput, ControllerStatus,
                    LearningLoopStatus, Measurement, Reference, measurement_is_valid)

CHANNELS = ("Z", "PHI", "THE", "PSI")
AXES = ("X", "Y")

def _vector(params, prefix: str) -> tuple[float, ...]:
    return tuple(float(params[f"{prefix}_{c}"]) for c in CHANNELS)


def ndo_gains_from_params(params) -> NdoGains:
    return NdoGains(
        lambda1=_vector(params, "NDO_LAM1"), lambda2=_vector(params, "NDO_LAM2"),
        k1=_vector(params, "NDO_K1"), k2=_vector(params, "NDO_K2"),
        k3=_vector(params, "NDO_K3"), k4=_vector(params, "NDO_K4"),
        gamma=float(params["NDO_GAMMA"]), sigma_w=float(params["NDO_SIGMA_W"]),
        weight_norm_max=float(params["NDO_W_MAX"]),
        use_nn=bool(params["NDO_NN_EN"]), use_do=bool(params["NDO_DO_EN"]),
        use_composite=bool(params["NDO_CL_EN"]), use_integral=bool(params["NDO_INT_EN"]),
        freeze_on_saturation=bool(params["NDO_SAT_FRZ"]))


def trn_gains_from_params(params) -> NdoGains:
    """The translational instance's gains (TRN_, per axis x, y)."""
    def axes(prefix):
        return tuple(float(params[f"{prefix}_{a}"]) for a in AXES)
    return NdoGains(
        lambda1=axes("TRN_LAM1"), lambda2=axes("TRN_LAM2"), k1=axes("TRN_K1"), k2=axes("TRN_K2"),
        k3=axes("TRN_K3"), k4=axes("TRN_K4"),
        gamma=float(params["TRN_GAMMA"]), sigma_w=float(params["TRN_SIGMA_W"]),
        weight_norm_max=float(params["TRN_W_MAX"]),
        use_nn=bool(params["TRN_NN_EN"]), use_do=bool(params["TRN_DO_EN"]),
        use_composite=bool(params["TRN_CL_EN"]), use_integral=True,
        freeze_on_saturation=bool(params["TRN_SAT_FRZ"]))


REBOOT_PARAMS = ("NN_HIDDEN", "NN_SEED", "TRN_HIDDEN", "TRN_SEED", "LOOP_RATE_HZ")  # fixed once built


class QuadController:
    """Altitude/attitude NN + DO inner loop under either the paper's horizontal PD guidance
    (TRN_EN = 0) or a translational NN + DO loop with a command filter (TRN_EN = 1)."""

    kind = "ndo"

    def __init__(self, params):
        self.params = dict(params)
        self.model = AttitudeAltitudeModel(nominal_vehicle_from_params(self.params))
        self.inner = CompositeLearningNdo(self.model, ndo_gains_from_params(self.params),
                                          n_hidden=int(self.params["NN_HIDDEN"]),
                                          seed=int(self.params["NN_SEED"]))
        self.guidance = Guidance(self._guidance_gains())
        # the translational loop always exists (TRN_EN can change in flight); cheap when unused
        self.command_filter = CommandFilter(float(self.params["TRN_FLT_BW"]))
        self.trans_model = TranslationalModel(self.command_filter, float(self.params["GDN_TILT_MAX"]))
        self.trans = CompositeLearningNdo(self.trans_model, trn_gains_from_params(self.params),
                                          n_hidden=int(self.params["TRN_HIDDEN"]),
                                          seed=int(self.params["TRN_SEED"]))
        self.translational = bool(self.params["TRN_EN"])
        self._trn_divider = translational_divider(self.params["LOOP_RATE_HZ"], self.params["TRN_RATE_HZ"])
        self._trn_phase = 0            # control steps since the outer loop last ran
        self._trn_command = (0.0, 0.0)
        self._trn_saturated = False    # a rotor saturated (or a freeze) since it last ran
        self._trn_updates = 0
        self._q_tol = float(self.params.get("FS_Q_TOL", DEFAULT_Q_TOL))
        self._yaw = None
        self.rejected_measurements = 0
        self._last_output: ControlOutput | None = None
        self.lead = self._rotor_lag_lead(self.params)

    @staticmethod
    def _rotor_lag_lead(params) -> RotorLagLead | None:
        """The command lead of MOT_TAU (None when it is 0); ValueError for MOT_TAU_RESP > MOT_TAU."""
        tau = float(params.get("MOT_TAU", 0.0))
        if tau <= 0.0:
            return None
        return RotorLagLead(tau, min(float(params["MOT_TAU_RESP"]), tau), 1.0 / float(params["LOOP_RATE_HZ"]))

    def _guidance_gains(self) -> GuidanceGains:
        p = self.params
        self._tan_tilt_max = math.tan(float(p["GDN_TILT_MAX"]))
        return GuidanceGains(kp=float(p["GDN_KP_XY"]), kd=float(p["GDN_KD_XY"]),
                             tilt_max=float(p["GDN_TILT_MAX"]), feedforward=bool(p["GDN_FF_EN"]))

    def apply_params(self, params) -> None:
        """The one place parameter changes become gains and models (takes effect next step).
        ValueError, with nothing changed, for what a built controller cannot take: the networks'
        size and seed, the control rate, a TRN_RATE_HZ that does not divide it."""
        new = dict(params)
        changed = [k for k in REBOOT_PARAMS if new[k] != self.params[k]]
        if changed:
            raise ValueError(f"{', '.join(changed)}: cannot change on a built controller (reboot required)")
        divider = translational_divider(new["LOOP_RATE_HZ"], new["TRN_RATE_HZ"])
        gains, trn_gains = ndo_gains_from_params(new), trn_gains_from_params(new)  # may raise: before any change
        lead = self._rotor_lag_lead(new)
        if lead is not None and self.lead is not None and lead.a == self.lead.a and lead.gain == self.lead.gain:
            lead = self.lead  # unchanged: keep the modelled rotor state
        self.lead = lead
        self.params = new
        self.model.__init__(nominal_vehicle_from_params(new))
        self.inner.set_gains(gains)
        self.guidance.gains = self._guidance_gains()
        self.trans.set_gains(trn_gains)
        self.command_filter.set_bandwidth(float(new["TRN_FLT_BW"]))
        self._trn_divider = divider
        self._q_tol = float(new.get("FS_Q_TOL", DEFAULT_Q_TOL))
        translational = bool(new["TRN_EN"])
        if translational != self.translational:  # a mode change: the new outer loop starts fresh
            self._reset_translational()
            self.translational = translational

    def reset(self) -> None:
        """Forget everything learned (on disarm, landing, mode change)."""
        self.inner.reset(u_prev=self.model.trim_input())
        self._reset_translational()
        self._yaw = None
        self._last_output = None  # the command filter restarts on the reference, as a new controller's
        if self.lead is not None:
            self.lead.reset()

    def _reset_translational(self) -> None:
        """The next step starts the observer on the measured state and the filter on the command."""
        self.trans.reset(u_prev=self.trans_model.trim_input())
        self.command_filter.reset()
        self._trn_phase = 0
        self._trn_saturated = False

    def status(self) -> ControllerStatus:
        """Both NN + DO instances after the last step (the translational one while it flies)."""
        return ControllerStatus(self.kind, _loop_status(self.inner),
                                _loop_status(self.trans) if self.translational else None,
                                self._trn_updates, self.rejected_measurements)

    def state_is_finite(self) -> bool:
        """Every state of both NN + DO instances and of the command filter a finite number (the
        translational ones while they fly: switched on, they start afresh, _reset_translational)."""
        return self.inner.finite and (not self.translational
                                      or (self.trans.finite and self.command_filter.is_finite()))

    def _continuous_yaw(self, psi: float) -> float:
        """Unwrap the measured yaw so the error never sees the +-pi seam."""
        if self._yaw is not None:
            psi = self._yaw + math.remainder(psi - self._yaw, 2.0 * math.pi)
        self._yaw = psi
        return psi

    @staticmethod
    def xi_of(measurement: Measurement):
        """xi = [z, phi, theta, psi] and its rate from the measured state."""
        phi, theta, psi = quat_to_euler(measurement.quaternion)
        dphi, dtheta, dpsi = body_rates_to_euler_rates(phi, theta, measurement.rates)
        return (measurement.position[2], phi, theta, psi), (measurement.velocity[2], dphi, dtheta, dpsi)

    def step(self, measurement: Measurement, reference: Reference, dt: float,
             freeze: bool = False) -> ControlOutput:
        """One control step toward ``reference``.  ``freeze`` holds the adaptation of both loops
        for this step (the flight loop sets it while the vehicle is on the ground), as rotor
        saturation does (NDO_SAT_FRZ, TRN_SAT_FRZ)."""
        if not (measurement.checked or measurement_is_valid(measurement, self._q_tol)):
            return self._hold(reference)  # a bad sample changes nothing (checked: the guard applied this rule)
        xi, xi_dot = self.xi_of(measurement)
        psi = self._continuous_yaw(xi[3])
        xi = (xi[0], xi[1], xi[2], psi)
        if self.translational:
            att = self._translational_update(reference, measurement, psi, dt, freeze)
        else:
            att = self.guidance.update(reference, measurement.position, measurement.velocity, psi)
        xi_des = att.xi
        yaw_des = psi + math.remainder(xi_des[3] - psi, 2.0 * math.pi)  # the short way round
        if yaw_des != xi_des[3]:
            att.xi = xi_des = (xi_des[0], xi_des[1], xi_des[2], yaw_des)
        thrusts = self.inner.step(xi, xi_dot, xi_des, att.xi_dot, att.xi_ddot, dt, freeze=freeze)
        motor = self.model.motor
        commands = motor.commands(thrusts)
        saturated = self.inner.status.saturated
        if self.lead is not None:  # MOT_TAU: lead the rotors' lag (the thrusts reported are the commanded)
            commands, clipped = self.lead.command(commands)
            thrusts = [motor.thrust(u) for u in commands]
            saturated = saturated or clipped
        out = ControlOutput(thrusts, commands, reference, att, xi, xi_dot, saturated)
        self._last_output = out
        return out

    def _translational_update(self, reference: Reference, measurement: Measurement, psi: float,
                              dt: float, freeze: bool = False) -> AttitudeReference:
        """x, y by the translational NN + DO (eq 25 with F = 0, B = I), then the command filter.

        The NN + DO runs every ``TRN_RATE_HZ`` divider-th control step and its command is held in
        between; the filter runs at every control step.  Adaptation freezes while the tilt clamp
        acts (the model's saturation) or when a rotor saturated since the outer loop last ran (the
        inner loop's limit, seen from here as an external one), or when the flight loop asks
        (``freeze``)."""
        p, v = measurement.position, measurement.velocity
        rp, rv, ra = reference.position, reference.velocity, reference.acceleration
        vertical = vertical_specific_force(ra[2])
        limit = vertical * self._tan_tilt_max
        model, f = self.trans_model, self.command_filter
        model.limit = limit
        if not f.started:
            # start on the last commanded acceleration (the guidance's, after a mode change) or,
            # on the first step, the reference's, with the reference's jerk: a trim start has no
            # transient (e = 0 and nothing learned yet give a command equal to a_ref)
            last = self._last_output
            a0 = last.attitude_reference.acceleration if last is not None else ra
            f.reset((a0[0], a0[1]), (reference.jerk[0], reference.jerk[1]))
        self._trn_saturated = self._trn_saturated or self.inner.status.saturated or freeze
        if self._trn_phase == 0:  # the outer loop's step, covering the next divider control steps
            self._trn_command = self.trans.step(
                (p[0], p[1]), (v[0], v[1]), (rp[0], rp[1]), (rv[0], rv[1]), (ra[0], ra[1]),
                dt * self._trn_divider, freeze=self._trn_saturated)
            self._trn_saturated = False
            self._trn_updates += 1
        self._trn_phase = (self._trn_phase + 1) % self._trn_divider
        command = self._trn_command
        (ax, ay), jerk, snap = f.step(command, limit, dt)
        return attitude_reference(reference, ax, ay, vertical, psi, jerk, snap,
                                  self.trans.status.saturated)

    def _hold(self, reference: Reference) -> ControlOutput:
        """A rejected sample: repeat the last command (trim before the first) and change nothing."""
        self.rejected_measurements += 1
        return hold_output(self._last_output, reference, self.model, 0.0)


def _loop_status(ndo: CompositeLearningNdo) -> LearningLoopStatus:
    st = ndo.status
    return LearningLoopStatus(tuple(st.observer_error), tuple(st.filtered_error),
                              tuple(st.filtered_observer_error), tuple(st.nn_estimate),
                              tuple(st.disturbance_estimate), ndo.weight_norm(), st.saturated, st.frozen)
