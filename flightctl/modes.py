"""The flight-mode state machine: the one place that decides mode transitions (explicit modes, a defined action for each input's loss).

Modes (``Mode``; ``code`` is HEARTBEAT.custom_mode):

    DISARMED  motors off
    GROUND    armed on the ground, motors off, waiting for takeoff / mission start
    TAKEOFF   climbing from the ground to the mission's first point
    MISSION   flying the mission
    HOLD      hovering where the hold began (resumes the mission where it left it)
    LAND      descending where the landing began, then disarmed
    FAILSAFE  no vehicle state: equal rotor thrusts at hover, then an open-loop descent

Transitions (each one reported through ``on_change(old, new, reason)``; the flight loop logs it in
the events log and sends it as STATUSTEXT, then carries out the new mode's effects):

    DISARMED --arm (checks pass)----------------------> GROUND
    DISARMED --first sample in the air (by design)-----> MISSION
    GROUND   --takeoff / mission start-----------------> TAKEOFF --climb done--> MISSION
    TAKEOFF, MISSION --hold / GCS lost (FS_GCS_ACT 1)--> HOLD --mission start--> TAKEOFF or MISSION
    TAKEOFF, MISSION, HOLD --land / GCS lost (2) / signal with FS_TERM_ACT 1--> LAND
    TAKEOFF, MISSION, LAND --trajectory ended----------> DISARMED (the flight is over)
    any armed --state lost (FS_STATE_T), in the air, FS_STATE_ACT 0--> FAILSAFE
    any armed --state lost on the ground, or FS_STATE_ACT 1----------> DISARMED (motors cut)
    FAILSAFE --state back--> LAND (in the air) or DISARMED (on the ground)
    any --disarm on the ground, forced disarm, signal with FS_TERM_ACT 0--> DISARMED

Arming checks (:func:`arming_refusal`): a fresh state sample, a parameter set that passes
:func:`parameter_problems`, on the ground, level and still.  Pure: no I/O, no clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable

from flightctl.constants import GRAVITY_MPS2
from flightctl.control.quad import translational_divider

AIRBORNE_HEIGHT_M = 0.05      # at or below this height (m, up) the vehicle is on the ground
EULER_LIMIT = 1.2             # explicit Euler of the controller states needs k1 dt <= about 1.2
MIN_THRUST_TO_WEIGHT = 1.2    # below this the rotors cannot hover with a margin to control
N_ROTORS = 4


class Mode(Enum):
    DISARMED = 0
    GROUND = 1
    TAKEOFF = 2
    MISSION = 3
    HOLD = 4
    LAND = 5
    FAILSAFE = 6

    @property
    def code(self) -> int:
        return self.value

    def __str__(self) -> str:
        return self.name.lower()


ARMED = frozenset({Mode.GROUND, Mode.TAKEOFF, Mode.MISSION, Mode.HOLD, Mode.LAND, Mode.FAILSAFE})
FLYING = frozenset({Mode.TAKEOFF, Mode.MISSION, Mode.HOLD, Mode.LAND})  # closed loop on the controller
STATE_ACT_HOLD_DESCEND, STATE_ACT_CUT = 0, 1
GCS_ACT_NONE, GCS_ACT_HOLD, GCS_ACT_LAND = 0, 1, 2


@dataclass
class Facts:
    """What the loop knows when it asks for a decision."""

    has_state: bool = False          # a sample has been accepted
    state_age_s: float = math.inf    # wall seconds since the newest accepted sample
    on_ground: bool = True           # the newest sample at or below AIRBORNE_HEIGHT_M
    not_level_or_still: str = ""     # why the vehicle is not level and still ("" if it is)
    param_problems: list = field(default_factory=list)
    fresh_limit_s: float = 1.0       # FS_STATE_T


def tilt_rad(quaternion) -> float:
    """Angle between the body's up axis and the world's (q body -> world, scalar first)."""
    w, x, y, z = quaternion
    n = w * w + x * x + y * y + z * z
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y) / n)))


def level_and_still(measurement, params) -> str:
    """'' when tilt, body rates and speed are within FS_ARM_TILT, FS_ARM_RATE and FS_ARM_VEL;
    else the reason."""
    tilt = tilt_rad(measurement.quaternion)
    rate = math.sqrt(sum(r * r for r in measurement.rates))
    speed = math.sqrt(sum(v * v for v in measurement.velocity))
    if tilt > params["FS_ARM_TILT"]:
        return f"not level: tilt {tilt:.2f} rad > FS_ARM_TILT {params['FS_ARM_TILT']:g}"
    if rate > params["FS_ARM_RATE"]:
        return f"not still: body rate {rate:.2f} rad/s > FS_ARM_RATE {params['FS_ARM_RATE']:g}"
    if speed > params["FS_ARM_VEL"]:
        return f"not still: speed {speed:.2f} m/s > FS_ARM_VEL {params['FS_ARM_VEL']:g}"
    return ""


def parameter_problems(params, rate_hz: float) -> list[str]:
    """Preflight validation of the parameter set as a whole (each value is already checked
    against its declaration by the registry): every value declared and in range, the rotors
    able to hover with a margin, explicit Euler stable at the control rate, FS_ times consistent,
    the translational loop on a whole divider of the control rate."""
    from flightctl.param_decls import default_params
    from flightctl.params import ParamError
    problems = []
    try:
        default_params().update(dict(params))
    except ParamError as exc:
        problems += exc.errors
        return problems
    except KeyError as exc:
        return [f"undeclared parameter {exc}"]
    weight = params["VEH_MASS"] * GRAVITY_MPS2
    ratio = N_ROTORS * params["MOT_T_MAX"] / weight
    if ratio < MIN_THRUST_TO_WEIGHT:
        problems.append(f"thrust-to-weight {ratio:.2f} < {MIN_THRUST_TO_WEIGHT:g} (MOT_T_MAX, VEH_MASS)")
    dt = 1.0 / rate_hz
    for name in sorted(n for n in params if n.startswith("NDO_K1_")):
        if params[name] * dt > EULER_LIMIT:
            problems.append(f"{name} {params[name]:g} at {rate_hz:g} Hz: k1 dt {params[name] * dt:.2f} > {EULER_LIMIT:g}")
    if params["FS_LOST_T"] < params["FS_STATE_T"]:
        problems.append("FS_LOST_T is shorter than FS_STATE_T")
    try:
        translational_divider(rate_hz, params["TRN_RATE_HZ"])
    except ValueError as exc:
        problems.append(str(exc))
    return problems


def arming_refusal(facts: Facts) -> str:
    """'' when arming is allowed, else why not."""
    if not facts.has_state or facts.state_age_s > facts.fresh_limit_s:
        return "no fresh vehicle state"
    if not facts.on_ground:
        return "refusing to arm in the air"
    if facts.param_problems:
        return "parameters: " + "; ".join(facts.param_problems)
    return facts.not_level_or_still


class ModeMachine:
    """The flight mode and every decision to change it; see the module docstring."""

    def __init__(self, on_change: Callable[[Mode, Mode, str], None]):
        self.mode = Mode.DISARMED
        self._on_change = on_change
        self.resume_mode = Mode.MISSION  # what a hold returns to
        self.history: list[tuple[Mode, Mode, str]] = []

    @property
    def mode(self) -> Mode:
        return self._mode

    @mode.setter
    def mode(self, mode: Mode) -> None:
        """Also sets ``armed``, ``flying`` and ``in_failsafe``, which the loop reads every step."""
        self._mode = mode
        self.armed = mode in ARMED
        self.flying = mode in FLYING
        self.in_failsafe = mode is Mode.FAILSAFE

    def _go(self, new: Mode, reason: str) -> None:
        """The only place the mode changes."""
        old = self.mode
        if new is old:
            return
        self.mode = new
        self.history.append((old, new, reason))
        self._on_change(old, new, reason)

    # --- decisions ----------------------------------------------------------------------------
    def start(self, airborne: bool, facts: Facts, auto_arm: bool) -> None:
        """The first sample: an airborne start is armed in flight by design; a ground start arms
        (with the checks) and takes off when ``auto_arm``, else waits for a ground station."""
        if airborne:
            self._go(Mode.MISSION, "airborne start: armed in flight by design")
        elif auto_arm and self.request("arm", facts)[0]:
            self.request("takeoff", facts)

    def request(self, command: str, facts: Facts) -> tuple[bool, str]:
        """arm, disarm, force_disarm, takeoff, mission_start, hold, land: (accepted, reason)."""
        mode = self.mode
        in_air = not facts.on_ground
        if command == "arm":
            if self.armed:
                return True, "already armed"
            why = arming_refusal(facts)
            if why:
                return False, f"arming refused: {why}"
            self._go(Mode.GROUND, "armed on the ground")
            return True, "armed"
        if command == "disarm":
            if self.armed and in_air:
                return False, "refusing to disarm in flight (force with param2 = 21196)"
            self._go(Mode.DISARMED, "disarmed by the ground station")
            return True, "disarmed"
        if command == "force_disarm":
            self._go(Mode.DISARMED, "disarmed by the ground station (forced)")
            return True, "disarmed (forced)"
        if command in ("takeoff", "mission_start"):
            if mode is Mode.GROUND:
                self._go(Mode.TAKEOFF, "taking off")
            elif mode is Mode.HOLD:
                self._go(self.resume_mode, "hold ended: resuming the mission")
            elif mode not in (Mode.TAKEOFF, Mode.MISSION):
                return False, "not armed" if mode is Mode.DISARMED else f"not in {mode}"
            return True, "flying the mission"
        if command == "hold":
            if mode in (Mode.TAKEOFF, Mode.MISSION):
                self.resume_mode = mode
                self._go(Mode.HOLD, "holding position")
            elif mode is not Mode.HOLD:
                return False, f"cannot hold in {mode}"
            return True, "holding"
        if command == "land":
            if mode not in FLYING or not in_air:
                return False, "not flying"
            self._go(Mode.LAND, "landing")
            return True, "landing"
        return False, f"unknown request {command!r}"

    def on_step(self, takeoff_done: bool, trajectory_done: bool) -> None:
        """After a control step: the climb reached the mission; the mission or landing ended."""
        if not (takeoff_done or trajectory_done):
            return  # the common case
        if self.mode is Mode.TAKEOFF and takeoff_done:
            self._go(Mode.MISSION, "takeoff complete")
        elif self.mode in (Mode.TAKEOFF, Mode.MISSION, Mode.LAND) and trajectory_done:
            self._go(Mode.DISARMED, "landed" if self.mode is Mode.LAND else "mission complete")

    def on_state_lost(self, facts: Facts, action: int) -> None:
        """No state sample for FS_STATE_T (FS_STATE_ACT is ``action``)."""
        if not self.armed or self.mode is Mode.FAILSAFE:
            return
        if facts.on_ground or self.mode is Mode.GROUND:
            self._go(Mode.DISARMED, "state lost on the ground: motors cut")
        elif action == STATE_ACT_CUT:
            self._go(Mode.DISARMED, "state lost: motors cut (FS_STATE_ACT 1)")
        else:
            self._go(Mode.FAILSAFE, "state lost: hover thrust, then descend")

    def on_state_back(self, facts: Facts) -> None:
        if self.mode is Mode.FAILSAFE:
            if facts.on_ground:
                self._go(Mode.DISARMED, "state back, on the ground: disarmed")
            else:
                self._go(Mode.LAND, "state back after a loss: landing")

    def on_gcs_lost(self, action: int) -> None:
        """No ground-station heartbeat for FS_GCS_T (FS_GCS_ACT is ``action``)."""
        if action == GCS_ACT_HOLD and self.mode in (Mode.TAKEOFF, Mode.MISSION):
            self.resume_mode = self.mode
            self._go(Mode.HOLD, "ground station lost: holding")
        elif action == GCS_ACT_LAND and self.mode in (Mode.TAKEOFF, Mode.MISSION, Mode.HOLD):
            self._go(Mode.LAND, "ground station lost: landing")

    def on_terminate(self, land: bool, facts: Facts, signal_name: str) -> None:
        """SIGINT/SIGTERM: land first when ``land`` (FS_TERM_ACT 1) and flying, else cut."""
        if land and self.mode in FLYING and not facts.on_ground:
            self._go(Mode.LAND, f"{signal_name}: landing before exit")
        else:
            self._go(Mode.DISARMED, f"{signal_name}: motors to zero")
