"""Rotor order and placement: the wire convention both programs share (docs/frames.md).

This is a convention, not a model of the true plant: the controller allocates with its own nominal
arm length and yaw coefficient, the simulator places its rotors with the true ones.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.frames import rotor_frd_to_flu

FRAMES = ("plus", "x")  # geometries from an arm length (MOT_FRAME / SIM_FRAME 0, 1)
# flightctl's MOT_FRAME: the two above, and 2: each rotor from its CA_ROTORn_PX / PY / KM (PX4's
# control allocator, "MC rotors"), in the CA_ROTORn index order on the wire
MOT_FRAMES = FRAMES + ("rotors",)
CA_ROTOR_COUNT = 4  # the rotors of a quadrotor: CA_ROTOR0..3 (PX4 declares up to 12)


@dataclass(frozen=True, slots=True)
class RotorGeometry:
    """Rotor hub positions in body FLU (m) and yaw-moment signs, in wire order.

    ``yaw_sign[i] * k_m * T_i`` is rotor i's reaction torque about body z (up): a rotor spinning
    clockwise seen from above pushes the body counter-clockwise (+z).  ``yaw_moment``, when given
    (the PX4 rotors of :func:`rotor_geometry_from_px4`), is each rotor's own torque per N about
    body z (m), and the allocation uses it in place of ``yaw_sign * k_m``.
    """

    positions: tuple[tuple[float, float], ...]
    yaw_sign: tuple[float, ...]
    yaw_moment: tuple[float, ...] | None = None


def rotor_geometry(frame: str, arm_length: float) -> RotorGeometry:
    """plus: the paper's eq 4 / eq 12: rotor 1 front (+x), 2 left (+y), 3 back, 4 right; 1, 3 at +k_m.
    x: PX4 quad-X: M1 front-right CCW, M2 rear-left CCW, M3 front-left CW, M4 rear-right CW.
    """
    if frame == "plus":
        l = arm_length
        return RotorGeometry(((l, 0.0), (0.0, l), (-l, 0.0), (0.0, -l)), (1.0, -1.0, 1.0, -1.0))
    if frame == "x":
        a = arm_length / math.sqrt(2.0)
        return RotorGeometry(((a, -a), (-a, a), (a, a), (-a, -a)), (-1.0, -1.0, 1.0, 1.0))
    raise ValueError(f"frame must be one of {FRAMES}, not {frame!r}")


def rotor_geometry_from_px4(rotors) -> RotorGeometry:
    """The rotors of PX4's control allocator ("MC rotors"), in their CA_ROTORn index order (the wire
    order): ``rotors`` is (CA_ROTORn_PX, CA_ROTORn_PY, CA_ROTORn_KM) per rotor, positions in body
    FRD (m) and KM the moment ratio, positive for a counter-clockwise rotor seen from above.  Each is
    converted to body FLU by flightctl.frames.rotor_frd_to_flu; the thrust axis is the body's
    (PX4's CA_ROTORn_AX/AY/AZ default), the rotor's height (CA_ROTORn_PZ) does not enter a quad's
    allocation with vertical thrust axes, and every rotor's thrust coefficient is the same
    (CA_ROTORn_CT: flightctl's motor curve, MOT_)."""
    rotors = tuple(rotors)
    if len(rotors) != CA_ROTOR_COUNT:
        raise ValueError(f"a quadrotor has {CA_ROTOR_COUNT} rotors (CA_ROTOR0..3), not {len(rotors)}")
    positions, yaw_moment = [], []
    for px, py, km in rotors:
        position, moment = rotor_frd_to_flu(float(px), float(py), float(km))
        positions.append(position)
        yaw_moment.append(moment)
    return RotorGeometry(tuple(positions), tuple(math.copysign(1.0, m) for m in yaw_moment),
                         tuple(yaw_moment))


def allocation_matrix(geometry: RotorGeometry, yaw_moment_coeff: float) -> tuple[tuple[float, ...], ...]:
    """Eq 4 for any geometry: [T, tau_phi, tau_theta, tau_psi] = A [T_1 .. T_4].  A geometry with
    per-rotor yaw moments (:func:`rotor_geometry_from_px4`) ignores ``yaw_moment_coeff``."""
    yaw = (geometry.yaw_moment if geometry.yaw_moment is not None
           else tuple(s * yaw_moment_coeff for s in geometry.yaw_sign))
    return (tuple(1.0 for _ in geometry.positions),
            tuple(y for _, y in geometry.positions),
            tuple(-x for x, _ in geometry.positions),
            yaw)


def rotor_command(thrust_n: float, thrust_max_n: float) -> float:
    """The motor curve (docs/mavlink.md, "Motor command"): T = T_max u^2, so u = sqrt(T / T_max),
    clipped to [0, 1] (a non-finite or negative thrust gives 0).  The normalised command is what
    HIL_ACTUATOR_CONTROLS carries."""
    if not thrust_n > 0.0:  # also NaN
        return 0.0
    if thrust_n >= thrust_max_n:
        return 1.0
    return math.sqrt(thrust_n / thrust_max_n)


def rotor_thrust(command: float, thrust_max_n: float) -> float:
    """The inverse of :func:`rotor_command`: T = T_max u^2 for u in [0, 1]."""
    return thrust_max_n * command * command


MOTOR_CURVES = ("quadratic", "rotor_speed")


@dataclass(frozen=True, slots=True)
class MotorCurve:
    """The normalised command u in [0, 1] and the thrust of one rotor (docs/mavlink.md, "Motor
    command").

    ``quadratic`` (MOT_CURVE 0, the default): T = T_max u^2 (:func:`rotor_command`,
    :func:`rotor_thrust`, bit for bit).  ``rotor_speed`` (MOT_CURVE 1, Gazebo's motor model as
    PX4 SITL drives it): the rotor speed is affine in the command, omega = slope u + offset
    (Gazebo iris: 1000 u + 100 rad/s, armed), and T = k omega^2 (k = 5.84e-6 N/(rad/s)^2); so
    u = (sqrt(T / k) - offset) / slope, clipped to [0, 1], and T_max = k (slope + offset)^2.
    """

    thrust_max: float
    kind: str = "quadratic"
    omega_slope: float = 0.0      # rad/s per unit command
    omega_offset: float = 0.0     # rad/s at u = 0 (armed)
    thrust_coeff: float = 0.0     # N / (rad/s)^2

    def __post_init__(self) -> None:
        if self.kind not in MOTOR_CURVES:
            raise ValueError(f"motor curve must be one of {MOTOR_CURVES}, not {self.kind!r}")
        if self.kind == "rotor_speed" and not (self.omega_slope > 0.0 and self.thrust_coeff > 0.0
                                                and self.omega_offset >= 0.0):
            raise ValueError("rotor_speed motor curve needs slope > 0, k > 0 and offset >= 0")

    def command(self, thrust_n: float) -> float:
        """u for a thrust (N), clipped to [0, 1]; a non-finite or negative thrust gives 0."""
        if self.kind == "quadratic":
            return rotor_command(thrust_n, self.thrust_max)
        if not thrust_n > 0.0:  # also NaN
            return 0.0
        u = (math.sqrt(thrust_n / self.thrust_coeff) - self.omega_offset) / self.omega_slope
        if u >= 1.0:
            return 1.0
        return u if u > 0.0 else 0.0

    def commands(self, thrusts_n) -> list[float]:
        """:meth:`command` of each rotor's thrust (the controller's, every step)."""
        if self.kind != "quadratic":
            return [self.command(t) for t in thrusts_n]
        t_max = self.thrust_max
        if len(thrusts_n) == 4:  # the common case: four thrusts inside (0, T_max), unrolled
            t0, t1, t2, t3 = thrusts_n
            if 0.0 < t0 < t_max and 0.0 < t1 < t_max and 0.0 < t2 < t_max and 0.0 < t3 < t_max:
                sqrt = math.sqrt  # rotor_command's last line, bit for bit
                return [sqrt(t0 / t_max), sqrt(t1 / t_max), sqrt(t2 / t_max), sqrt(t3 / t_max)]
        return [rotor_command(t, t_max) for t in thrusts_n]

    def thrust(self, command: float) -> float:
        """The thrust (N) of a command u in [0, 1] (armed)."""
        if self.kind == "quadratic":
            return rotor_thrust(command, self.thrust_max)
        omega = self.omega_slope * command + self.omega_offset
        return self.thrust_coeff * omega * omega

    def total_thrust(self, commands) -> float:
        """The summed thrust (N) of the rotors' commands (the land detector's, every step)."""
        if self.kind == "quadratic":
            if len(commands) == 4:  # the common case, unrolled (a generator costs a microsecond)
                u0, u1, u2, u3 = commands
                return self.thrust_max * (u0 * u0 + u1 * u1 + u2 * u2 + u3 * u3)
            return self.thrust_max * sum(u * u for u in commands)
        thrust = self.thrust
        return sum(thrust(u) for u in commands)


def motor_curve_from_params(params) -> MotorCurve:
    """flightctl's motor curve from its MOT_ parameters (MOT_CURVE, MOT_T_MAX, MOT_W_SLOPE,
    MOT_W_OFS, MOT_K_T).  The rotor-speed curve's T_max is k (slope + offset)^2: MOT_T_MAX
    is then not used for the curve (set it to that value so the thrust clamps agree)."""
    try:
        kind = MOTOR_CURVES[int(params["MOT_CURVE"])]
    except KeyError:  # a parameter mapping from before MOT_CURVE: the default curve
        kind = "quadratic"
    if kind == "quadratic":
        return MotorCurve(float(params["MOT_T_MAX"]))
    slope, offset, k = float(params["MOT_W_SLOPE"]), float(params["MOT_W_OFS"]), float(params["MOT_K_T"])
    return MotorCurve(k * (slope + offset) ** 2, kind, slope, offset, k)
