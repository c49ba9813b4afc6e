"""The quadrotor flight controller: trajectory -> guidance -> composite-learning NN + DO -> rotors.

Pure: ``step(measurement, t, dt)`` in, rotor commands out; no I/O, no clock.  Built from a
parameter mapping (the ``flightctl`` parameter declarations); ``apply_params`` is the one point
where parameter changes are turned into gains and models.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.rotations import body_rates_to_euler_rates, quat_to_euler

from .guidance import AttitudeReference, Guidance, GuidanceGains
from .model import AttitudeAltitudeModel, NominalVehicle
from .ndo import CompositeLearningNdo, NdoGains

CHANNELS = ("Z", "PHI", "THE", "PSI")
FRAMES_BY_CODE = ("plus", "x")

# ablation variants (issue 2): each a set of switches over the same controller
VARIANTS = {
    "full": {},
    "nn_off": {"NDO_NN_EN": 0},
    "do_off": {"NDO_DO_EN": 0},
    "k3_off": {"NDO_CL_EN": 0},
    "pid": {"NDO_NN_EN": 0, "NDO_DO_EN": 0},
    "pd": {"NDO_NN_EN": 0, "NDO_DO_EN": 0, "NDO_INT_EN": 0},
}


@dataclass(slots=True)
class Measurement:
    """The vehicle state the controller acts on, in the paper's frames (NWU / FLU)."""

    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]  # body FLU -> NWU, scalar first
    rates: tuple[float, float, float]              # body FLU, rad/s


@dataclass(slots=True)
class ControlOutput:
    thrusts: list            # N per rotor, wire order, in [0, T_max]
    rotor_commands: list     # normalised u = sqrt(T / T_max) in [0, 1]
    reference: object        # the trajectory sample (position, velocity, ...)
    attitude_reference: AttitudeReference
    xi: tuple
    xi_dot: tuple
    saturated: bool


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


def nominal_vehicle_from_params(params) -> NominalVehicle:
    return NominalVehicle(
        mass=float(params["VEH_MASS"]),
        inertia=(float(params["VEH_IXX"]), float(params["VEH_IYY"]), float(params["VEH_IZZ"])),
        arm_length=float(params["VEH_ARM"]), yaw_moment_coeff=float(params["VEH_KM"]),
        thrust_max=float(params["MOT_T_MAX"]), frame=FRAMES_BY_CODE[int(params["MOT_FRAME"])])


class QuadController:
    """Altitude/attitude NN + DO inner loop under a horizontal PD guidance (the paper's design)."""

    def __init__(self, params, trajectory):
        self.trajectory = trajectory
        self.params = dict(params)
        self.model = AttitudeAltitudeModel(nominal_vehicle_from_params(self.params))
        self.inner = CompositeLearningNdo(self.model, ndo_gains_from_params(self.params),
                                          n_hidden=int(self.params["NN_HIDDEN"]),
                                          seed=int(self.params["NN_SEED"]))
        self.guidance = Guidance(self._guidance_gains())
        self._yaw = None
        self.rejected_measurements = 0
        self._last_output: ControlOutput | None = None

    def _guidance_gains(self) -> GuidanceGains:
        p = self.params
        return GuidanceGains(kp=float(p["GDN_KP_XY"]), kd=float(p["GDN_KD_XY"]),
                             tilt_max=float(p["GDN_TILT_MAX"]), feedforward=bool(p["GDN_FF_EN"]))

    def apply_params(self, params) -> None:
        """The one place parameter changes become gains and models (takes effect next step)."""
        new = dict(params)
        structural = ("NN_HIDDEN", "NN_SEED")
        if any(new[k] != self.params[k] for k in structural):
            raise ValueError("the network size and seed cannot change on a running controller")
        self.params = new
        self.model.__init__(nominal_vehicle_from_params(new))
        self.inner.set_gains(ndo_gains_from_params(new))
        self.guidance.gains = self._guidance_gains()

    def reset(self) -> None:
        """Forget everything learned (on disarm, landing, mode change)."""
        self.inner.reset(u_prev=self.model.trim_input())
        self._yaw = None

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

    def step(self, measurement: Measurement, t: float, dt: float) -> ControlOutput:
        reference = self.trajectory.sample(t)
        if not _finite_measurement(measurement):
            return self._hold(reference)  # never let a bad sample into the estimator
        xi, xi_dot = self.xi_of(measurement)
        psi = self._continuous_yaw(xi[3])
        xi = (xi[0], xi[1], xi[2], psi)
        att = self.guidance.update(reference, measurement.position, measurement.velocity, psi)
        xi_des = att.xi
        yaw_des = psi + math.remainder(xi_des[3] - psi, 2.0 * math.pi)  # the short way round
        if yaw_des != xi_des[3]:
            att.xi = xi_des = (xi_des[0], xi_des[1], xi_des[2], yaw_des)
        thrusts = self.inner.step(xi, xi_dot, xi_des, att.xi_dot, att.xi_ddot, dt)
        t_max = self.model.thrust_max
        commands = [math.sqrt(tt / t_max) for tt in thrusts]  # T = T_max u^2 (DESIGN.md 4)
        out = ControlOutput(thrusts, commands, reference, att, xi, xi_dot, self.inner.status.saturated)
        self._last_output = out
        return out

    def _hold(self, reference) -> ControlOutput:
        """A rejected sample: repeat the last command (trim before the first) and change nothing."""
        self.rejected_measurements += 1
        last = self._last_output
        if last is None:
            thrusts = list(self.model.trim_input())
            commands = [math.sqrt(tt / self.model.thrust_max) for tt in thrusts]
            att = AttitudeReference((reference.position[2], 0.0, 0.0, reference.yaw), (0.0,) * 4,
                                    (0.0,) * 4, (0.0, 0.0, 0.0), 0.0, False)
            return ControlOutput(thrusts, commands, reference, att, att.xi, (0.0,) * 4, False)
        return ControlOutput(list(last.thrusts), list(last.rotor_commands), reference,
                             last.attitude_reference, last.xi, last.xi_dot, last.saturated)


def _finite_measurement(m: Measurement) -> bool:
    try:
        values = (*m.position, *m.velocity, *m.quaternion, *m.rates)
    except TypeError:
        return False
    if not all(math.isfinite(v) for v in values):
        return False
    qn = m.quaternion[0] ** 2 + m.quaternion[1] ** 2 + m.quaternion[2] ** 2 + m.quaternion[3] ** 2
    return abs(qn - 1.0) < 1e-3
