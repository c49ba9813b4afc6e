"""A PX4-style cascaded PID baseline: what a user would otherwise fly on this vehicle.

The structure is PX4's multicopter stack (mc_pos_control -> mc_att_control -> mc_rate_control ->
control allocation), written here from its documented behaviour, in the paper's frames (NWU
inertial, FLU body, quaternion body -> world, scalar first):

1. **Position P** (PositionControl::_positionControl): ``v_sp = v_ref + K_pos (p_ref - p)``, the
   horizontal part limited to MPC_XY_VEL_MAX (the position term keeps priority over the
   feed-forward), the vertical part to MPC_Z_VEL_MAX_UP / _DN.
2. **Velocity PID** (_velocityControl): ``a_sp = a_ref + K_p (v_sp - v) + i - K_d v_dot``, the
   derivative on the *measured* acceleration (the velocity's finite difference through a
   first-order MPC_VELD_LP low-pass), as PX4.  Anti-windup: vertically the integrator stops
   while the collective is at MPC_THR_MIN / MPC_THR_MAX pushing further; horizontally PX4's
   tracking anti-windup (gain 2 / K_p on the acceleration the saturated thrust cannot produce);
   the vertical integral is limited to g.
3. **Thrust vector and attitude setpoint** (_accelerationControl, ControlMath::limitTilt,
   bodyzToAttitude): body z along ``(a_x, a_y, g)`` (PX4's default MPC_ACC_DECOUPLE = 1: the
   vertical acceleration does not tilt) or along ``a_sp + g e3`` (MPC_ACC_DECOUPLE = 0, the
   exact inversion), tilted at most MPC_TILTMAX_AIR; collective ``T = m (a_z + g) / cos(tilt)``
   with the nominal mass in place of PX4's hover-thrust estimate, at least MPC_THR_MIN; vertical
   thrust prioritised with MPC_THR_XY_MARG kept for the horizontal; body x from the yaw
   setpoint (``x_b = y_C x z_b``, ``y_C = (-sin psi, cos psi, 0)``).
4. **Attitude P on the quaternion error** (AttitudeControl::update, the legacy law, i.e.
   MC_REF_FF = 0): the reduced attitude (shortest rotation of the body z onto the desired one)
   mixed with the full attitude by MC_YAW_WEIGHT, ``omega_sp = K_att (2 sign(q_e0) q_e,vec)``
   with the yaw gain divided by the yaw weight (so MC_YAW_P is the small-error yaw gain),
   the yaw-rate setpoint fed forward about world z, each component limited to MC_*RATE_MAX.
5. **Rate PID** (RateControl::update): ``u = P e + i - D omega_dot`` in PX4's normalised torque,
   the derivative on the measured angular acceleration (the gyro's finite difference through a
   first-order IMU_DGYRO_CUTOFF low-pass); the integral ``i += f(e) I e dt`` with PX4's
   rate-error attenuation ``f(e) = max(0, 1 - (e / 400 deg/s)^2)``, clamped to MC_*R_INT_LIM,
   and not integrated further in a direction in which the allocation saturated on the previous
   step (PX4's mixer saturation flags).  The output is clamped to [-1, 1].
6. **Allocation**: the same as the NDO controller (eq 4 geometry of MOT_FRAME, plus or X, the
   inverse of AttitudeAltitudeModel's allocation), each rotor clipped to [0, T_max].

**Mapping of PX4's normalised torque to this vehicle.**  PX4's rate loop outputs a torque in
[-1, 1] that its control allocation scales to the airframe.  Here a normalised torque ``u`` is
``tau = u * authority`` with

- roll and pitch: ``authority = l * T_max`` (N m; VEH_ARM * MOT_T_MAX, one rotor at full
  thrust at the arm: the whole single-axis authority of the plus frame, and 1/sqrt(2) of the X
  frame's, which keeps the loop's angular-acceleration gains the same on both frames);
- yaw: ``authority = 2 k_m T_max`` (N m; VEH_KM * MOT_T_MAX: rotors 1 and 3 at full thrust, 2 and 4
  off, the largest yaw moment of eq 4 on either frame).

So PX4's gains become angular-acceleration gains ``K / I * authority``: with the default vehicle
(l = 0.25 m, T_max = 4 N, k_m = 0.6059 m, I = 0.01, 0.01, 0.02 kg m^2), MC_ROLLRATE_P = 0.15
is 15 rad/s^2 per rad/s on roll and pitch, MC_YAWRATE_P = 0.2 is 48.5 on yaw.  The position
loop's gains are already in physical units (m/s^2 per m/s, the _ACC parameters) and PX4's
normalised collective maps as ``1 = 4 T_max`` (MPC_THR_MIN / MPC_THR_MAX).

Frames: PX4 writes the same laws in NED/FRD; the laws are covariant (each is a vector law in a
right-handed frame; the rotation by pi about x between the conventions maps one onto the other,
and the gains are equal on the axes it swaps sign on), so the NWU/FLU version here is the same
controller.  Not modelled: PX4's hover-thrust estimator (the nominal mass stands for it), its
land detector (integrators run until touchdown), the acro/manual paths, the attitude reference
model (MC_REF_FF = 0 is its default), the yaw-torque low-pass MC_YAW_TQ_CUTOFF, airmode and the
sequential desaturation of PX4's allocator (plain clipping, as the NDO controller).

Pure: ``step(measurement, reference, dt, freeze)`` in (the controller contract of
flightctl.control.types), rotor commands out; no I/O, no clock.  Plain floats (no numpy in the
step) to stay fast.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.constants import GRAVITY_MPS2
from flightctl.rotations import body_rates_to_euler_rates, quat_to_euler

from .model import AttitudeAltitudeModel, hold_output, nominal_vehicle_from_params
from .types import (DEFAULT_Q_TOL, AttitudeReference, ControlOutput, ControllerStatus, Measurement,
                    Reference, measurement_is_valid)

_DEG = math.pi / 180.0
_I_FACTOR_RATE = 400.0 * _DEG  # RateControl: the rate error at which the I gain fades to 0


@dataclass(frozen=True)
class Px4PidGains:
    """One gain set, field by field with its PX4 parameter (units as PX4 defines them)."""

    name: str
    # mc_pos_control
    xy_p: float              # MPC_XY_P, 1/s (m/s per m)
    z_p: float               # MPC_Z_P, 1/s
    xy_vel_p: float          # MPC_XY_VEL_P_ACC, 1/s (m/s^2 per m/s)
    xy_vel_i: float          # MPC_XY_VEL_I_ACC, 1/s^2
    xy_vel_d: float          # MPC_XY_VEL_D_ACC, - (m/s^2 per m/s^2)
    z_vel_p: float           # MPC_Z_VEL_P_ACC, 1/s
    z_vel_i: float           # MPC_Z_VEL_I_ACC, 1/s^2
    z_vel_d: float           # MPC_Z_VEL_D_ACC, -
    xy_vel_max: float        # MPC_XY_VEL_MAX, m/s
    z_vel_max_up: float      # MPC_Z_VEL_MAX_UP, m/s
    z_vel_max_dn: float      # MPC_Z_VEL_MAX_DN, m/s
    tilt_max: float          # MPC_TILTMAX_AIR, rad (PX4: deg)
    thr_min: float           # MPC_THR_MIN, normalised collective (1 = 4 T_max)
    thr_max: float           # MPC_THR_MAX, normalised collective
    thr_xy_margin: float     # MPC_THR_XY_MARG, normalised collective
    acc_decouple: bool       # MPC_ACC_DECOUPLE: body z from (a_x, a_y, g) instead of a_sp + g
    vel_deriv_cutoff: float  # MPC_VELD_LP, Hz (0: no filter)
    # mc_att_control
    att_p: tuple[float, float, float]     # MC_ROLL_P, MC_PITCH_P, MC_YAW_P, 1/s
    yaw_weight: float                     # MC_YAW_WEIGHT, -
    rate_max: tuple[float, float, float]  # MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX, rad/s
    # mc_rate_control (normalised torque per rad/s, per rad, per rad/s^2)
    rate_p: tuple[float, float, float]    # MC_ROLLRATE_P, MC_PITCHRATE_P, MC_YAWRATE_P
    rate_i: tuple[float, float, float]    # MC_ROLLRATE_I, MC_PITCHRATE_I, MC_YAWRATE_I
    rate_d: tuple[float, float, float]    # MC_ROLLRATE_D, MC_PITCHRATE_D, MC_YAWRATE_D
    rate_ff: tuple[float, float, float]   # MC_ROLLRATE_FF, MC_PITCHRATE_FF, MC_YAWRATE_FF
    rate_int_lim: tuple[float, float, float]  # MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM
    dgyro_cutoff: float      # IMU_DGYRO_CUTOFF, Hz (the D-term low-pass; 0: no filter)


# PX4's defaults (MC_*RATE_K = 1, i.e. the parallel form).  Values from the PX4-Autopilot
# parameter definitions: mc_rate_control_params.yaml (MC_ROLLRATE_P 0.15, _I 0.2, _D 0.003,
# MC_PITCHRATE_* the same, MC_YAWRATE_P 0.2, _I 0.1, _D 0, *_FF 0, MC_RR/PR/YR_INT_LIM 0.3),
# mc_att_control_params.c (MC_ROLL_P = MC_PITCH_P 6.5, MC_YAW_P 2.8, MC_ROLLRATE_MAX =
# MC_PITCHRATE_MAX 220 deg/s, MC_YAWRATE_MAX 200 deg/s) and mc_att_control_params.yaml
# (MC_YAW_WEIGHT 0.4), multicopter_position_control_gain_params.yaml (MPC_XY_P 0.95, MPC_Z_P 1,
# MPC_XY_VEL_P_ACC 1.8, _I 0.4, _D 0.2, MPC_Z_VEL_P_ACC 4, _I 2, _D 0),
# multicopter_position_control_limits_params.yaml (MPC_XY_VEL_MAX 12, MPC_Z_VEL_MAX_UP 3,
# MPC_Z_VEL_MAX_DN 1.5 m/s, MPC_TILTMAX_AIR 45 deg, MPC_THR_MIN 0.12, MPC_THR_MAX 1,
# MPC_ACC_DECOUPLE 1), mc_pos_control_params.c (MPC_THR_XY_MARG 0.3, MPC_VELD_LP 5 Hz) and the
# sensors module's IMU_DGYRO_CUTOFF (20 Hz in the versions read; older releases used 10 Hz).
# Every value was checked against PX4 v1.15.2's parameter files (module.yaml / *_params.c).
PX4_DEFAULT = Px4PidGains(
    name="px4",
    xy_p=0.95, z_p=1.0,
    xy_vel_p=1.8, xy_vel_i=0.4, xy_vel_d=0.2,
    z_vel_p=4.0, z_vel_i=2.0, z_vel_d=0.0,
    xy_vel_max=12.0, z_vel_max_up=3.0, z_vel_max_dn=1.5,
    tilt_max=45.0 * _DEG, thr_min=0.12, thr_max=1.0, thr_xy_margin=0.3,
    acc_decouple=True, vel_deriv_cutoff=5.0,
    att_p=(6.5, 6.5, 2.8), yaw_weight=0.4,
    rate_max=(220.0 * _DEG, 220.0 * _DEG, 200.0 * _DEG),
    rate_p=(0.15, 0.15, 0.2), rate_i=(0.2, 0.2, 0.1), rate_d=(0.003, 0.003, 0.0),
    rate_ff=(0.0, 0.0, 0.0), rate_int_lim=(0.3, 0.3, 0.3),
    dgyro_cutoff=20.0,
)

# Stiffer where this vehicle allows it (thrust-to-weight 2.8, no motor lag in the default
# simulator, 1 kHz loop): rate loop 2x (30 rad/s^2 per rad/s on roll/pitch), attitude P at
# PX4's upper bound, position and velocity loops at PX4's upper bounds for the proportional
# gains with more integral, and MPC_ACC_DECOUPLE = 0 (the exact inversion: PX4 documents it as
# the choice for accurate position tracking).  Every value is inside PX4's parameter ranges, so
# a user could set exactly these on a PX4 vehicle with this authority.
TUNED = Px4PidGains(
    name="tuned",
    xy_p=2.0, z_p=1.5,
    xy_vel_p=5.0, xy_vel_i=3.0, xy_vel_d=0.2,
    z_vel_p=8.0, z_vel_i=3.0, z_vel_d=0.0,
    xy_vel_max=12.0, z_vel_max_up=3.0, z_vel_max_dn=1.5,
    tilt_max=45.0 * _DEG, thr_min=0.12, thr_max=1.0, thr_xy_margin=0.3,
    acc_decouple=False, vel_deriv_cutoff=5.0,
    att_p=(12.0, 12.0, 5.0), yaw_weight=0.4,
    rate_max=(220.0 * _DEG, 220.0 * _DEG, 200.0 * _DEG),
    rate_p=(0.3, 0.3, 0.3), rate_i=(0.4, 0.4, 0.2), rate_d=(0.003, 0.003, 0.0),
    rate_ff=(0.0, 0.0, 0.0), rate_int_lim=(0.3, 0.3, 0.3),
    dgyro_cutoff=20.0,
)

PRESETS = {"px4": PX4_DEFAULT, "tuned": TUNED}


def torque_authority(vehicle) -> tuple[float, float, float]:
    """N m per unit of PX4's normalised torque (roll, pitch, yaw); see the module docstring.  With
    per-rotor positions (MOT_FRAME 2) l is the mean hub distance and k_m the mean |CA_ROTORn_KM|."""
    arm, k_m = vehicle.arm_length, vehicle.yaw_moment_coeff
    if vehicle.frame == "rotors":
        n = len(vehicle.rotors)
        arm = sum(math.hypot(px, py) for px, py, _ in vehicle.rotors) / n
        k_m = sum(abs(km) for _, _, km in vehicle.rotors) / n
    lt = arm * vehicle.thrust_max
    return (lt, lt, 2.0 * k_m * vehicle.thrust_max)


def _lowpass_alpha(cutoff_hz: float, dt: float) -> float:
    """Weight of the new sample in a first-order low-pass (1 when the filter is off)."""
    if cutoff_hz <= 0.0:
        return 1.0
    return dt / (dt + 1.0 / (2.0 * math.pi * cutoff_hz))


class Px4CascadedPid:
    """PX4's cascade (position P, velocity PID, thrust/attitude setpoint, attitude P, rate PID)
    under the controller contract of flightctl.control.types."""

    kind = "px4_pid"

    def __init__(self, params: dict, gains: str | Px4PidGains = "px4"):
        if isinstance(gains, Px4PidGains):
            self.gains = gains
        elif gains in PRESETS:
            self.gains = PRESETS[gains]
        else:
            raise ValueError(f"gains must be one of {', '.join(PRESETS)} or a Px4PidGains, "
                             f"not {gains!r}")
        self.rejected_measurements = 0
        self.apply_params(params)
        self.reset()

    # --- parameters and state --------------------------------------------------------------
    def apply_params(self, params) -> None:
        """The nominal vehicle (VEH_, MOT_) from the parameters; the gains are this module's."""
        self.params = dict(params)
        vehicle = nominal_vehicle_from_params(self.params)
        self._q_tol = float(self.params.get("FS_Q_TOL", DEFAULT_Q_TOL))
        self.vehicle = vehicle
        self.model = AttitudeAltitudeModel(vehicle)
        self.mass = vehicle.mass
        self.thrust_max = vehicle.thrust_max
        self.authority = torque_authority(vehicle)
        collective_max = 4.0 * vehicle.thrust_max  # PX4's normalised collective 1
        g = self.gains
        self._thr_min_n = g.thr_min * collective_max
        self._thr_max_n = g.thr_max * collective_max
        self._thr_margin_n = g.thr_xy_margin * collective_max
        self._att_gain = (g.att_p[0], g.att_p[1],
                          g.att_p[2] / g.yaw_weight if g.yaw_weight > 1e-4 else g.att_p[2])
        self._yaw_weight = min(max(g.yaw_weight, 0.0), 1.0)
        self._cos_tilt_max = math.cos(g.tilt_max)
        self._sin_tilt_max = math.sin(g.tilt_max)

    def reset(self) -> None:
        """Integrators, filters and history to zero (on disarm, landing, mode change)."""
        self.velocity_integral = [0.0, 0.0, 0.0]  # m/s^2, NWU
        self.rate_integral = [0.0, 0.0, 0.0]      # normalised torque, FLU
        self._vel_prev = None
        self._vel_dot = [0.0, 0.0, 0.0]
        self._rate_prev = None
        self._rate_dot = [0.0, 0.0, 0.0]
        self._sat_pos = [False, False, False]     # allocation saturation of the previous step
        self._sat_neg = [False, False, False]
        self._clipped = False
        self._yaw = None
        self._last_output: ControlOutput | None = None
        self.torque_normalised = (0.0, 0.0, 0.0)
        self.rate_setpoint = (0.0, 0.0, 0.0)

    def status(self) -> ControllerStatus:
        """No learning loops: only the rejected-sample count (the integrals are this object's)."""
        return ControllerStatus(self.kind, rejected_measurements=self.rejected_measurements)

    def state_is_finite(self) -> bool:
        """The integrators and the derivative filters finite."""
        return math.isfinite(sum(self.velocity_integral) + sum(self.rate_integral) + sum(self._vel_dot)
                             + sum(self._rate_dot))

    def _continuous_yaw(self, psi: float) -> float:
        if self._yaw is not None:
            psi = self._yaw + math.remainder(psi - self._yaw, 2.0 * math.pi)
        self._yaw = psi
        return psi

    # --- the step --------------------------------------------------------------------------
    def step(self, measurement: Measurement, reference: Reference, dt: float,
             freeze: bool = False) -> ControlOutput:
        """One step toward ``reference``; ``freeze`` stops both integrators for this step (the
        flight loop sets it on the ground, as PX4 stops them while landed)."""
        if not (measurement.checked or measurement_is_valid(measurement, self._q_tol)):
            return self._hold(reference)  # (checked: the loop's guard applied this rule)
        g = self.gains
        m = self.mass
        px, py, pz = measurement.position
        vx, vy, vz = measurement.velocity
        qw, qx, qy, qz = measurement.quaternion
        wx, wy, wz = measurement.rates
        rp, rv, ra = reference.position, reference.velocity, reference.acceleration

        # 1. position P with the reference velocity fed forward, velocity limits
        pvx = g.xy_p * (rp[0] - px)
        pvy = g.xy_p * (rp[1] - py)
        fvx, fvy = rv[0], rv[1]
        sx, sy = pvx + fvx, pvy + fvy
        vmax = g.xy_vel_max
        if sx * sx + sy * sy > vmax * vmax:  # ControlMath::constrainXY: position term first
            sx, sy = _constrain_xy(pvx, pvy, fvx, fvy, vmax)
        sz = g.z_p * (rp[2] - pz) + rv[2]
        sz = g.z_vel_max_up if sz > g.z_vel_max_up else (-g.z_vel_max_dn if sz < -g.z_vel_max_dn else sz)

        # 2. velocity PID (derivative on the measured acceleration)
        if self._vel_prev is None or dt <= 0.0:
            self._vel_prev = (vx, vy, vz)
        vd = self._vel_dot
        if dt > 0.0:
            a = _lowpass_alpha(g.vel_deriv_cutoff, dt)
            p0, p1, p2 = self._vel_prev
            vd[0] += a * ((vx - p0) / dt - vd[0])
            vd[1] += a * ((vy - p1) / dt - vd[1])
            vd[2] += a * ((vz - p2) / dt - vd[2])
        self._vel_prev = (vx, vy, vz)
        ex, ey, ez = sx - vx, sy - vy, sz - vz
        vi = self.velocity_integral
        ax = ra[0] + g.xy_vel_p * ex + vi[0] - g.xy_vel_d * vd[0]
        ay = ra[1] + g.xy_vel_p * ey + vi[1] - g.xy_vel_d * vd[1]
        az = ra[2] + g.z_vel_p * ez + vi[2] - g.z_vel_d * vd[2]

        # 3. thrust vector: direction, tilt limit, collective, vertical priority
        bz_z = GRAVITY_MPS2 if g.acc_decouple else az + GRAVITY_MPS2
        norm = math.sqrt(ax * ax + ay * ay + bz_z * bz_z)
        if norm < 1e-9:
            bx, by, bz = 0.0, 0.0, 1.0
        else:
            bx, by, bz = ax / norm, ay / norm, bz_z / norm
        tilt_clamped = False
        if bz < self._cos_tilt_max:  # ControlMath::limitTilt: rotate toward e3 onto the cone
            h = math.hypot(bx, by)
            if h > 1e-9:
                s = self._sin_tilt_max / h
                bx, by, bz = bx * s, by * s, self._cos_tilt_max
            else:  # pointing straight down: no horizontal direction to keep; level
                bx, by, bz = 0.0, 0.0, 1.0
            tilt_clamped = True
        collective = m * (az + GRAVITY_MPS2) / bz
        if collective < self._thr_min_n:
            collective = self._thr_min_n
        fx, fy, fz = bx * collective, by * collective, bz * collective  # N, NWU
        thr_max = self._thr_max_n
        if (fz <= self._thr_min_n and ez <= 0.0) or (fz >= thr_max and ez >= 0.0):
            ez = 0.0  # vertical anti-windup
        fxy = math.hypot(fx, fy)
        allocated_xy = fxy if fxy < self._thr_margin_n else self._thr_margin_n
        fz_max = math.sqrt(max(thr_max * thr_max - allocated_xy * allocated_xy, 0.0))
        if fz > fz_max:
            fz = fz_max
        fxy_max = math.sqrt(max(thr_max * thr_max - fz * fz, 0.0))
        if fxy > fxy_max:
            k = fxy_max / fxy
            fx *= k
            fy *= k
            tilt_clamped = True
        # horizontal tracking anti-windup on the acceleration the thrust does not produce
        prod_x, prod_y = fx / m, fy / m
        if ax * ax + ay * ay > prod_x * prod_x + prod_y * prod_y:
            arw = 2.0 / g.xy_vel_p
            ex -= arw * (ax - prod_x)
            ey -= arw * (ay - prod_y)
        if dt > 0.0 and not freeze:
            vi[0] += g.xy_vel_i * ex * dt
            vi[1] += g.xy_vel_i * ey * dt
            zi = vi[2] + g.z_vel_i * ez * dt
            vi[2] = GRAVITY_MPS2 if zi > GRAVITY_MPS2 else (-GRAVITY_MPS2 if zi < -GRAVITY_MPS2 else zi)

        # attitude setpoint from the thrust direction and the yaw setpoint (bodyzToAttitude)
        thrust = math.sqrt(fx * fx + fy * fy + fz * fz)
        if thrust > 1e-9:
            zx, zy, zz = fx / thrust, fy / thrust, fz / thrust
        else:
            zx, zy, zz = 0.0, 0.0, 1.0
        yaw_sp = reference.yaw
        cy, sy_ = math.cos(yaw_sp), math.sin(yaw_sp)
        # x_b = y_C x z_b with y_C = (-sin psi, cos psi, 0)
        xx, xy, xz = cy * zz, sy_ * zz, -sy_ * zy - cy * zx
        n = math.sqrt(xx * xx + xy * xy + xz * xz)
        xx, xy, xz = xx / n, xy / n, xz / n
        yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
        dw, dx, dy, dz = _quat_from_columns(xx, xy, xz, yx, yy, yz, zx, zy, zz)

        # 4. attitude P on the quaternion error, reduced attitude mixed by the yaw weight
        # current body z in the world (R e3) and world z in the body (R^T e3)
        ez_w = (2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy))
        # shortest rotation (world frame) of the current body z onto the desired one
        cw = 1.0 + ez_w[0] * zx + ez_w[1] * zy + ez_w[2] * zz
        if cw < 1e-5:  # thrust axes opposite: full attitude control (PX4's corner case)
            rw, rx, ry, rz = dw, dx, dy, dz
        else:
            cx = ez_w[1] * zz - ez_w[2] * zy
            cy_ = ez_w[2] * zx - ez_w[0] * zz
            cz = ez_w[0] * zy - ez_w[1] * zx
            n = math.sqrt(cw * cw + cx * cx + cy_ * cy_ + cz * cz)
            cw, cx, cy_, cz = cw / n, cx / n, cy_ / n, cz / n
            rw, rx, ry, rz = _qmul(cw, cx, cy_, cz, qw, qx, qy, qz)  # reduced desired attitude
        # the yaw left between the reduced and the full desired attitude, scaled by the weight
        mw, _, _, mz = _qmul(rw, -rx, -ry, -rz, dw, dx, dy, dz)
        if mw < 0.0:
            mw, mz = -mw, -mz
        mw = 1.0 if mw > 1.0 else mw
        mz = 1.0 if mz > 1.0 else (-1.0 if mz < -1.0 else mz)
        yw = self._yaw_weight
        tw, tz = math.cos(yw * math.acos(mw)), math.sin(yw * math.asin(mz))
        fw, fx_, fy_, fz_ = rw * tw - rz * tz, rx * tw + ry * tz, ry * tw - rx * tz, rz * tw + rw * tz
        ew, ex_, ey_, ez_ = _qmul(qw, -qx, -qy, -qz, fw, fx_, fy_, fz_)
        s = 2.0 if ew >= 0.0 else -2.0
        kr, kp, ky = self._att_gain
        yaw_rate = reference.yaw_rate
        rsx = kr * s * ex_ + yaw_rate * 2.0 * (qx * qz - qw * qy)
        rsy = kp * s * ey_ + yaw_rate * 2.0 * (qy * qz + qw * qx)
        rsz = ky * s * ez_ + yaw_rate * (1.0 - 2.0 * (qx * qx + qy * qy))
        lim = g.rate_max
        rsx = lim[0] if rsx > lim[0] else (-lim[0] if rsx < -lim[0] else rsx)
        rsy = lim[1] if rsy > lim[1] else (-lim[1] if rsy < -lim[1] else rsy)
        rsz = lim[2] if rsz > lim[2] else (-lim[2] if rsz < -lim[2] else rsz)

        # 5. rate PID (derivative on the measured angular acceleration)
        if self._rate_prev is None or dt <= 0.0:
            self._rate_prev = (wx, wy, wz)
        wd = self._rate_dot
        if dt > 0.0:
            a = _lowpass_alpha(g.dgyro_cutoff, dt)
            p0, p1, p2 = self._rate_prev
            wd[0] += a * ((wx - p0) / dt - wd[0])
            wd[1] += a * ((wy - p1) / dt - wd[1])
            wd[2] += a * ((wz - p2) / dt - wd[2])
        self._rate_prev = (wx, wy, wz)
        errors = (rsx - wx, rsy - wy, rsz - wz)
        setpoints = (rsx, rsy, rsz)
        ri = self.rate_integral
        torque = [0.0, 0.0, 0.0]
        for i in range(3):
            u = g.rate_p[i] * errors[i] + ri[i] - g.rate_d[i] * wd[i] + g.rate_ff[i] * setpoints[i]
            torque[i] = 1.0 if u > 1.0 else (-1.0 if u < -1.0 else u)
        if dt > 0.0 and not freeze:
            lims = g.rate_int_lim
            for i in range(3):
                e = errors[i]
                if self._sat_pos[i] and e > 0.0:
                    e = 0.0
                if self._sat_neg[i] and e < 0.0:
                    e = 0.0
                f = e / _I_FACTOR_RATE
                f = 1.0 - f * f
                if f > 0.0:
                    v = ri[i] + f * g.rate_i[i] * e * dt
                    ri[i] = lims[i] if v > lims[i] else (-lims[i] if v < -lims[i] else v)
        self.torque_normalised = (torque[0], torque[1], torque[2])
        self.rate_setpoint = setpoints

        # 6. allocation (eq 4 geometry), clip to [0, T_max]
        au = self.authority
        wrench = (thrust, torque[0] * au[0], torque[1] * au[1], torque[2] * au[2])
        thrusts = self._allocate(wrench)

        # output: xi = [z, phi, theta, psi] measured and desired, like QuadController
        phi, theta, psi = quat_to_euler((qw, qx, qy, qz))
        dphi, dtheta, dpsi = body_rates_to_euler_rates(phi, theta, (wx, wy, wz))
        psi = self._continuous_yaw(psi)
        xi, xi_dot = (pz, phi, theta, psi), (vz, dphi, dtheta, dpsi)
        phi_d = math.atan2(yz, zz)
        theta_d = math.asin(-xz if -1.0 <= -xz <= 1.0 else math.copysign(1.0, -xz))
        psi_d = psi + math.remainder(yaw_sp - psi, 2.0 * math.pi)
        zero4 = (0.0, 0.0, 0.0, 0.0)
        att = AttitudeReference((rp[2], phi_d, theta_d, psi_d), zero4, zero4, (ax, ay, az),
                                thrust / m, tilt_clamped)
        command = self.model.motor.command
        commands = [command(tt) for tt in thrusts]
        out = ControlOutput(thrusts, commands, reference, att, xi, xi_dot, self._clipped)
        self._last_output = out
        return out

    def _allocate(self, wrench) -> list[float]:
        """Inverse allocation and clipping; sets the per-axis saturation flags the rate loop's
        anti-windup reads on the next step (PX4's mixer saturation status)."""
        ai = self.model.allocation_inverse
        w0, w1, w2, w3 = wrench
        t_max = self.thrust_max
        thrusts = []
        clipped = False
        for r in range(4):
            row = ai[r]
            tt = row[0] * w0 + row[1] * w1 + row[2] * w2 + row[3] * w3
            if not (0.0 <= tt <= t_max):  # also NaN
                clipped = True
                tt = t_max if tt > t_max else 0.0
            thrusts.append(tt)
        self._clipped = clipped
        sat_pos, sat_neg = self._sat_pos, self._sat_neg
        if clipped:
            a = self.model.allocation
            au = self.authority
            for axis in range(3):
                row = a[axis + 1]
                achieved = row[0] * thrusts[0] + row[1] * thrusts[1] + row[2] * thrusts[2] \
                    + row[3] * thrusts[3]
                demanded = wrench[axis + 1]
                tol = 1e-6 * au[axis]
                sat_pos[axis] = achieved < demanded - tol
                sat_neg[axis] = achieved > demanded + tol
        else:
            sat_pos[0] = sat_pos[1] = sat_pos[2] = False
            sat_neg[0] = sat_neg[1] = sat_neg[2] = False
        return thrusts

    def _hold(self, reference: Reference) -> ControlOutput:
        """A rejected sample: repeat the last command (trim before the first), change nothing."""
        self.rejected_measurements += 1
        return hold_output(self._last_output, reference, self.model, GRAVITY_MPS2)


def _qmul(aw, ax, ay, az, bw, bx, by, bz):
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _quat_from_columns(xx, xy, xz, yx, yy, yz, zx, zy, zz):
    """Unit quaternion (scalar first) of the rotation matrix with columns x, y, z (Shepperd)."""
    trace = xx + yy + zz
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        return (0.25 * s, (yz - zy) / s, (zx - xz) / s, (xy - yx) / s)
    if xx > yy and xx > zz:
        s = 2.0 * math.sqrt(1.0 + xx - yy - zz)
        q = ((yz - zy) / s, 0.25 * s, (yx + xy) / s, (zx + xz) / s)
    elif yy > zz:
        s = 2.0 * math.sqrt(1.0 + yy - xx - zz)
        q = ((zx - xz) / s, (yx + xy) / s, 0.25 * s, (zy + yz) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + zz - xx - yy)
        q = ((xy - yx) / s, (zx + xz) / s, (zy + yz) / s, 0.25 * s)
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


def _constrain_xy(pvx, pvy, fvx, fvy, vmax):
    """PX4's ControlMath::constrainXY: the position term v0 keeps priority, the feed-forward v1
    is scaled so that |v0 + s v1| = vmax; if v0 alone exceeds vmax it is scaled down."""
    n0 = math.hypot(pvx, pvy)
    if n0 >= vmax:
        k = vmax / n0
        return pvx * k, pvy * k
    a = fvx * fvx + fvy * fvy
    if a < 1e-12:
        return pvx, pvy
    b = 2.0 * (pvx * fvx + pvy * fvy)
    c = n0 * n0 - vmax * vmax
    s = (-b + math.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)
    return pvx + s * fvx, pvy + s * fvy
