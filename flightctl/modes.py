"""The flight-mode state machine: the one place that decides mode transitions (explicit modes, a
defined action for each input's loss).  Pure: no I/O, no clock; the loop hands in the facts.

Modes (``Mode``; each has PX4's custom mode, so ground stations name it, see :func:`px4_mode`):

    DISARMED  motors off                                           (PX4 AUTO.LOITER, disarmed)
    GROUND    armed on the ground, motors idle, waiting for takeoff (AUTO.LOITER: QGroundControl's Hold)
    TAKEOFF   climbing from the ground to the mission's first point (AUTO.TAKEOFF)
    MISSION   flying the mission                                   (AUTO.MISSION)
    HOLD      hovering: where the hold began, or at the mission's last point when it ended
              in the air (PX4 loiters at the last waypoint)        (AUTO.LOITER, "Hold")
    LAND      descending where the landing began until the land detector says landed, then
              disarmed after COM_DISARM_LAND                       (AUTO.LAND)
    FAILSAFE  no vehicle state: equal rotor thrusts at hover, then an open-loop descent
                                                                   (AUTO.LAND, status CRITICAL)

Transitions (each one reported through ``on_change(old, new, reason)``; the flight loop logs it,
sends it as STATUSTEXT and carries out the new mode's effects):

    DISARMED --arm (checks pass: fresh state, landed, parameters, level and still)--> GROUND
    DISARMED --first sample clearly in the air (by design)----------------------------> MISSION
    GROUND   --takeoff / mission start, after COM_SPOOLUP_TIME armed--> TAKEOFF --climb done--> MISSION
             (a mission that starts on the ground climbs itself: TAKEOFF lasts one step)
    GROUND   --no takeoff for COM_DISARM_PRFLT--------------------------------------> DISARMED
    TAKEOFF, MISSION --hold / GCS lost (FS_GCS_ACT 1)--> HOLD --mission start--> TAKEOFF or MISSION
    MISSION  --mission ended: on the ground, after a --duration limit or ``then`` land--> LAND
    MISSION  --mission ended in the air (``then`` hold, PX4's default)------------------> HOLD
    TAKEOFF, MISSION, HOLD --land / GCS lost (2) / signal-------------------------------> LAND
    LAND     --landed for COM_DISARM_LAND-------------------------------------------------> DISARMED
    any armed --state lost, in the air--> FAILSAFE (FS_STATE_ACT 0: hover thrust, then descend;
               1: descend at once); landed --> DISARMED
    FAILSAFE --state back--> LAND (in the air) or DISARMED (landed)
    any --disarm while landed, forced disarm (21196)--> DISARMED

No path puts zero commands on the rotors in the air except a forced disarm and the loop's
FS_LOST_T cut (the vehicle lost for good).  "On the ground" is the land detector's verdict
(flightctl.land_detector), never a height.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable

from flightctl.constants import GRAVITY_MPS2
from flightctl.control.rates import translational_divider

EULER_LIMIT = 1.2             # explicit Euler of the controller states needs k1 dt <= about 1.2
MIN_THRUST_TO_WEIGHT = 1.2    # below this the rotors cannot hover with a margin to control
N_ROTORS = 4
AIRBORNE_START_M = 0.5        # a first sample this high (m) or this fast (m/s) is an airborne start
AIRBORNE_START_MPS = 0.5

# PX4's custom modes (px4_custom_mode.h): main mode AUTO with its sub modes
PX4_MAIN_AUTO = 4
PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION, PX4_AUTO_LAND = 2, 3, 4, 6


FORCED_IN_AIR = "disarmed by the ground station (forced, in the air: the motors cut)"

class Mode(Enum):
    DISARMED = 0
    GROUND = 1
    TAKEOFF = 2
    MISSION = 3
    HOLD = 4
    LAND = 5
    FAILSAFE = 6

    def __str__(self) -> str:
        return self.name.lower()

    # members are singletons: hash them by identity (C), not Enum's hash of the name (Python), as
    # the loop asks ``mode in SCORED`` on every step
    __hash__ = object.__hash__


ARMED = frozenset({Mode.GROUND, Mode.TAKEOFF, Mode.MISSION, Mode.HOLD, Mode.LAND, Mode.FAILSAFE})
FLYING = frozenset({Mode.TAKEOFF, Mode.MISSION, Mode.HOLD, Mode.LAND})  # closed loop on the controller
SCORED = frozenset({Mode.TAKEOFF, Mode.MISSION})  # the planned flight, which the summary's RMSE scores
PX4_SUB_MODE = {Mode.DISARMED: PX4_AUTO_LOITER, Mode.GROUND: PX4_AUTO_LOITER, Mode.TAKEOFF: PX4_AUTO_TAKEOFF,
                Mode.MISSION: PX4_AUTO_MISSION, Mode.HOLD: PX4_AUTO_LOITER, Mode.LAND: PX4_AUTO_LAND,
                Mode.FAILSAFE: PX4_AUTO_LAND}
# plain module globals for the per-step checks: an Enum member's attribute access (Mode.GROUND)
# costs 0.2 us on Python 3.11, a global 20 ns
_DISARMED, _GROUND, _TAKEOFF, _MISSION, _HOLD, _LAND = (Mode.DISARMED, Mode.GROUND, Mode.TAKEOFF, Mode.MISSION,
                                                        Mode.HOLD, Mode.LAND)
STATE_ACT_HOLD_DESCEND, STATE_ACT_DESCEND = 0, 1
GCS_ACT_NONE, GCS_ACT_HOLD, GCS_ACT_LAND = 0, 1, 2
TERM_ACT_LAND, TERM_ACT_HOLD = 0, 1
MISSION_END = ("hold", "land")


def px4_mode(mode: Mode) -> int:
    """HEARTBEAT.custom_mode as PX4 encodes it: main mode << 16 | sub mode << 24."""
    return (PX4_MAIN_AUTO << 16) | (PX4_SUB_MODE[mode] << 24)


def requested_mode(main_mode: int, sub_mode: int) -> str | None:
    """The request a MAV_CMD_DO_SET_MODE (PX4's main and sub mode) stands for, or None."""
    if int(main_mode) != PX4_MAIN_AUTO:
        return None
    return {PX4_AUTO_LOITER: "hold", PX4_AUTO_MISSION: "mission_start", PX4_AUTO_LAND: "land",
            PX4_AUTO_TAKEOFF: "takeoff"}.get(int(sub_mode))


@dataclass
class Facts:
    """What the loop knows when it asks for a decision."""

    has_state: bool = False          # a sample has been accepted
    state_age_s: float = math.inf    # seconds (the loop's clock) since the newest accepted sample
    landed: bool = True              # the land detector's verdict (flightctl.land_detector)
    not_level_or_still: str = ""     # why the vehicle is not level and still ("" if it is)
    param_problems: list = field(default_factory=list)
    fresh_limit_s: float = 1.0       # FS_STATE_T
    estimator_problem: str = ""      # why the state estimate is not fit to fly on ("" if it is)
    mission_problem: str = ""        # why the mission cannot be flown from here ("" if it can)


def tilt_rad(quaternion) -> float:
    """Angle between the body's up axis and the world's (q body -> world, scalar first)."""
    w, x, y, z = quaternion
    n = w * w + x * x + y * y + z * z
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y) / n)))


def is_airborne_start(measurement) -> bool:
    """The first sample of a vehicle flying already (the paper's start in trim on its reference):
    at least AIRBORNE_START_M above the local origin or moving at AIRBORNE_START_MPS.  A vehicle
    resting on legs, or on a box, is a ground start: it is armed with the checks and takes off."""
    speed = math.sqrt(sum(v * v for v in measurement.velocity))
    return measurement.position[2] >= AIRBORNE_START_M or speed >= AIRBORNE_START_MPS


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
    if params["MPC_LAND_SPEED"] < 1.1 * params["LNDMC_Z_VEL_MAX"]:
        problems.append("MPC_LAND_SPEED is below 1.1 LNDMC_Z_VEL_MAX: the land detector would not see a landing")
    if params["LND_MIN_THR"] > params["LND_LOW_THR"]:
        problems.append("LND_MIN_THR is above LND_LOW_THR (maybe-landed would need less thrust than ground contact)")
    try:
        translational_divider(rate_hz, params["TRN_RATE_HZ"])
    except ValueError as exc:
        problems.append(str(exc))
    from flightctl.control.model import AttitudeAltitudeModel, nominal_vehicle_from_params
    try:  # the rotor layout (MOT_FRAME, CA_ROTORn_): an allocation the controller can invert
        AttitudeAltitudeModel(nominal_vehicle_from_params(params))
    except ValueError as exc:
        problems.append(str(exc))
    return problems


def arming_refusal(facts: Facts) -> str:
    """'' when arming is allowed, else why not."""
    if not facts.has_state or facts.state_age_s > facts.fresh_limit_s:
        return "no fresh vehicle state"
    if not facts.landed:
        return "refusing to arm: not landed (the land detector says the vehicle moves or flies)"
    if facts.param_problems:
        return "parameters: " + "; ".join(facts.param_problems)
    if facts.mission_problem:
        return f"mission: {facts.mission_problem}"
    if facts.estimator_problem:
        return f"estimator: {facts.estimator_problem}"
    return facts.not_level_or_still


class ModeMachine:
    """The flight mode and every decision to change it; see the module docstring.
    ``then``: what a mission that ends in the air does, "hold" (PX4's default) or "land"."""

    def __init__(self, on_change: Callable[[Mode, Mode, str], None], then: str = "hold"):
        if then not in MISSION_END:
            raise ValueError(f"then must be one of {', '.join(MISSION_END)}, not {then!r}")
        self.mode = Mode.DISARMED
        self.then = then
        self._on_change = on_change
        self.resume_mode = Mode.MISSION  # what a hold returns to
        self.history: list[tuple[Mode, Mode, str]] = []
        self.mission_completed = False
        self.takeoff_pending = False     # a takeoff asked for in GROUND, waiting for the spool-up
        self.final_failsafe = False      # the state lost again in the landing after a loss: no more closed loop
        self._landing_after_loss = False

    @property
    def mode(self) -> Mode:
        return self._mode

    @mode.setter
    def mode(self, mode: Mode) -> None:
        """Also sets ``armed``, ``flying``, ``scored`` and ``in_failsafe``, which the loop reads
        every step."""
        self._mode = mode
        self.armed = mode in ARMED
        self.flying = mode in FLYING
        self.scored = mode in SCORED
        self.in_failsafe = mode is Mode.FAILSAFE

    def _go(self, new: Mode, reason: str) -> None:
        """The only place the mode changes."""
        old = self.mode
        if new is old:
            return
        self.mode = new
        self.takeoff_pending = False
        if new is not Mode.LAND and new is not Mode.FAILSAFE:
            self._landing_after_loss = False  # a landing after a loss is over (or left on command)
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
        if command == "arm":
            if self.armed:
                return True, "already armed"
            why = arming_refusal(facts)
            if why:
                return False, f"arming refused: {why}"
            self._go(Mode.GROUND, "armed on the ground")
            return True, "armed"
        if command == "disarm":
            if self.armed and not facts.landed and mode is not Mode.GROUND:
                return False, "refusing to disarm: not landed (force with param2 = 21196)"
            self._go(Mode.DISARMED, "disarmed by the ground station")
            return True, "disarmed"
        if command == "force_disarm":
            in_air = self.armed and not facts.landed and mode is not Mode.GROUND
            self._go(Mode.DISARMED, FORCED_IN_AIR if in_air else "disarmed by the ground station (forced)")
            return True, "disarmed (forced)"
        if command in ("takeoff", "mission_start"):
            if mode is Mode.GROUND:  # after the spool-up (COM_SPOOLUP_TIME since arming): on_step
                self.takeoff_pending = True
                return True, "taking off after the spool-up"
            elif mode is Mode.HOLD:
                self._go(self.resume_mode, "hold ended: resuming the mission")
            elif mode not in (Mode.TAKEOFF, Mode.MISSION):
                return False, "not armed" if mode is Mode.DISARMED else f"no mission from {mode}"
            return True, "flying the mission"
        if command == "hold":
            if mode in (Mode.TAKEOFF, Mode.MISSION) or (mode is Mode.LAND and not self._landing_after_loss):
                self.resume_mode = mode  # a landing on command or at the mission's end may be paused, as in PX4
                self._go(Mode.HOLD, "holding position")
            elif mode is Mode.FAILSAFE or mode is Mode.LAND:
                return False, f"cannot hold in {mode}: the state was lost, the vehicle lands"
            elif mode is not Mode.HOLD:
                return False, f"cannot hold in {mode}: not flying"
            return True, "holding"
        if command == "land":
            if mode is Mode.LAND:
                return True, "landing"
            if mode is Mode.FAILSAFE:
                return False, "the failsafe's descent is landing already (no state to land on)"
            if mode not in FLYING:
                return False, "not flying"
            self._go(Mode.LAND, "landing")
            return True, "landing"
        return False, f"unknown request {command!r}"

    def on_step(self, takeoff_done: bool, trajectory_done: bool, ends_on_ground: bool,
                truncated: bool, landed_for_s: float, idle_for_s: float, params) -> None:
        """After a control step: the spool-up after arming is over (COM_SPOOLUP_TIME, PX4's: the
        motors idle that long before a takeoff); the climb reached the mission; the mission
        ended (on the ground, cut by a --duration limit, or in the air); a landing is over
        (landed for COM_DISARM_LAND); the vehicle waited armed on the ground too long
        (COM_DISARM_PRFLT).  ``idle_for_s``: time since the vehicle was armed on the ground."""
        mode = self._mode
        if mode is _GROUND and self.takeoff_pending:
            if idle_for_s >= float(params["COM_SPOOLUP_TIME"]):
                self._go(_TAKEOFF, "taking off")
        elif mode is _TAKEOFF and trajectory_done and truncated:
            self.mission_completed = True  # as far as the --duration limit lets it
            self._go(_LAND, "mission complete (duration limit, in the takeoff): landing")
        elif mode is _TAKEOFF and takeoff_done:
            self._go(_MISSION, "takeoff complete")
        elif mode is _MISSION and trajectory_done:
            self.mission_completed = True
            if ends_on_ground:
                self._go(_LAND, "mission complete: landing")
            elif truncated:
                self._go(_LAND, "mission complete (duration limit): landing")
            elif self.then == "land":
                self._go(_LAND, "mission complete: landing (then land)")
            else:
                self._go(_HOLD, "mission complete: holding at its last point")
        elif mode is _LAND and landed_for_s >= float(params["COM_DISARM_LAND"]):
            self._go(_DISARMED, "landed")
        elif mode is _GROUND and 0.0 < float(params["COM_DISARM_PRFLT"]) <= idle_for_s:
            self._go(_DISARMED, f"no takeoff for {float(params['COM_DISARM_PRFLT']):g} s (COM_DISARM_PRFLT): disarmed")

    def on_state_lost(self, facts: Facts, action: int) -> None:
        """No state sample for FS_STATE_T (FS_STATE_ACT is ``action``)."""
        if not self.armed or self.mode is Mode.FAILSAFE:
            return
        if facts.landed or self.mode is Mode.GROUND:
            self._go(Mode.DISARMED, "state lost on the ground: disarmed")
        else:
            if self.mode is Mode.LAND and self._landing_after_loss:
                self.final_failsafe = True
            if action == STATE_ACT_DESCEND:
                self._go(Mode.FAILSAFE, "state lost: open-loop descent (FS_STATE_ACT 1)")
            else:
                self._go(Mode.FAILSAFE, "state lost: hover thrust, then descend")

    def on_state_back(self, facts: Facts) -> bool:
        """The state is back after a loss: landed, disarmed; in the air, a landing on it, but when
        the state was lost again in that landing the failsafe's descent goes on to the ground (a
        controller that loses the state it was just given back cannot be trusted with it: a
        vehicle flown on the wrong parameters, say); True when it does."""
        if self.mode is Mode.FAILSAFE:
            if facts.landed:
                self._go(Mode.DISARMED, "state back, landed: disarmed")
            elif self.final_failsafe:
                return True
            else:
                self._landing_after_loss = True
                self._go(Mode.LAND, "state back after a loss: landing")
        return False

    def on_failsafe_landed(self, how: str = "") -> None:
        """The failsafe's descent landed: the land detector says so on a state that came back, or
        the accelerometer (``how``) on the samples without one."""
        if self.mode is Mode.FAILSAFE:
            self._go(Mode.DISARMED, "landed in the failsafe's descent: disarmed" + (f" ({how})" if how else ""))

    def on_gcs_lost(self, action: int) -> None:
        """No ground-station heartbeat for FS_GCS_T (FS_GCS_ACT is ``action``)."""
        if action == GCS_ACT_HOLD and self.mode in (Mode.TAKEOFF, Mode.MISSION):
            self.resume_mode = self.mode
            self._go(Mode.HOLD, "ground station lost: holding")
        elif action == GCS_ACT_LAND and self.mode in (Mode.TAKEOFF, Mode.MISSION, Mode.HOLD):
            self._go(Mode.LAND, "ground station lost: landing")

    def force_disarm(self, reason: str) -> None:
        """The loop's own end of a flight (flightctl.loop.FlightLoop._finish): disarmed."""
        self._go(Mode.DISARMED, reason)

    def on_terminate(self, facts: Facts, signal_name: str, action: int = TERM_ACT_LAND) -> None:
        """SIGINT/SIGTERM: in the air land (FS_TERM_ACT 0) or hold (1); on the ground disarm."""
        if self.mode in FLYING and not facts.landed:
            if action == TERM_ACT_HOLD and self.mode in (Mode.TAKEOFF, Mode.MISSION):
                self.resume_mode = self.mode
                self._go(Mode.HOLD, f"{signal_name}: holding (FS_TERM_ACT 1); a second signal lands")
            elif self.mode is not Mode.LAND:
                self._go(Mode.LAND, f"{signal_name}: landing before exit")
        elif self.mode is Mode.FAILSAFE:
            pass  # already descending with no state to land on
        else:
            self._go(Mode.DISARMED, f"{signal_name}: disarmed")
