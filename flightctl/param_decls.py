"""flightctl's parameters, each declared once (name, type, default, range, unit, description).

Files, the MAVLink parameter protocol and params/README.md all read these declarations.  The
defaults are our best tuning; ``params/paper.params`` holds the paper's Table 1-2 values.
"""
from __future__ import annotations

from flightctl.geometry import CA_ROTOR_COUNT
from flightctl.estimation.params import EST_DECLARATIONS
from flightctl.params import Param, ParamSet
from flightctl.params import int_param as _int
from flightctl.params import real_param as _real

CHANNEL_NAMES = {"Z": "z", "PHI": "roll phi", "THE": "pitch theta", "PSI": "yaw psi"}
AXIS_NAMES = {"X": "x (north)", "Y": "y (west)"}


def _per_channel(prefix, defaults, lo, hi, unit, what, eq):
    return [_real(f"{prefix}_{c}", d, lo, hi, unit, f"{what}, {CHANNEL_NAMES[c]} channel ({eq})")
            for c, d in zip(CHANNEL_NAMES, defaults)]


def _per_axis(prefix, default, lo, hi, unit, what, eq):
    return [_real(f"{prefix}_{a}", default, lo, hi, unit, f"{what}, {AXIS_NAMES[a]} axis ({eq})")
            for a in AXIS_NAMES]


DECLARATIONS: tuple[Param, ...] = tuple([
    # --- NDO: the composite-learning NN + disturbance-observer inner loop (Table 2) ---------
    *_per_channel("NDO_LAM1", (2.5, 10.0, 10.0, 2.0), 0.0, 1000.0, "1/s",
                  "Filtered-error gain lambda1", "eq 17, 21"),
    *_per_channel("NDO_LAM2", (0.875, 3.0, 3.0, 0.4), 0.0, 10000.0, "1/s^2",
                  "Filtered-error integral gain lambda2", "eq 17, 21"),
    *_per_channel("NDO_K1", (10.0, 30.0, 30.0, 20.0), 0.0, 2000.0, "1/s",
                  "Sliding-surface and observer gain k1", "eq 22, 25"),
    *_per_channel("NDO_K2", (5.0, 8.0, 8.0, 10.0), 0.0, 1000.0, "-",
                  "Tracking-error learning gain k2", "eq 26, 28"),
    *_per_channel("NDO_K3", (2.5, 3.0, 3.0, 5.0), 0.0, 1000.0, "-",
                  "Composite (observer-error) learning gain k3", "eq 26, 28"),
    *_per_channel("NDO_K4", (0.3, 0.6, 0.6, 0.3), 0.0, 100.0, "-",
                  "Disturbance-observer gain k4", "eq 28-29"),
    _real("NDO_GAMMA", 1.8, 0.0, 10000.0, "-", "Network learning rate Gamma (eq 26)"),
    _real("NDO_SIGMA_W", 0.001, 0.0, 100.0, "-", "Sigma-modification leakage of the weights (eq 26)"),
    _real("NDO_W_MAX", 100.0, 0.0, 1.0e6, "-", "Bound on the Frobenius norm of the network weights",
          "Projection keeps |W| <= NDO_W_MAX; unbounded adaptation is how adaptive controllers fly away."),
    _int("NDO_NN_EN", 1, 0, 1, "-", "Network estimate Delta_hat on (1) or off (0)"),
    _int("NDO_DO_EN", 1, 0, 1, "-", "Disturbance observer D_hat on (1) or off (0)"),
    _int("NDO_CL_EN", 1, 0, 1, "-", "Composite learning: the k3 s_D terms of eq 26, 28 on (1)"),
    _int("NDO_INT_EN", 1, 0, 1, "-", "Integral term lambda2 int(e) in s on (1); 0 gives a PD law"),
    _int("NDO_SAT_FRZ", 1, 0, 1, "-", "Freeze W, eta and the integral while a rotor saturates (1)"),
    # --- NN: the extreme learning machine ------------------------------------------------
    _int("NN_HIDDEN", 20, 1, 200, "-", "Hidden sigmoid units of the ELM (eq 23)", reboot=True),
    _int("NN_SEED", 1, 0, 1000000, "-", "Seed of the ELM's fixed random input weights", reboot=True),
    # --- GDN: guidance --------------------------------------------------------------------
    _real("GDN_KP_XY", 4.0, 0.0, 100.0, "1/s^2", "Horizontal position gain of the guidance PD"),
    _real("GDN_KD_XY", 4.0, 0.0, 100.0, "1/s", "Horizontal velocity gain of the guidance PD"),
    _real("GDN_TILT_MAX", 0.6, 0.05, 1.2, "rad", "Largest commanded tilt (horizontal acceleration clamp)"),
    _int("GDN_FF_EN", 1, 0, 1, "-", "Reference acceleration, jerk and snap fed forward (1)"),
    # --- TRN: beyond the paper, the same NN + DO on the translational loop (issue 7) ----------
    _int("TRN_EN", 1, 0, 1, "-", "Translational NN + DO loop (1) or the paper's guidance PD (0)",
         "On: x and y are a second instance of the composite-learning controller (p_ddot = v +"
         " Delta_t + D_t, F = 0, B = I) with a command filter before the attitude loop; the GDN_"
         " PD gains are then unused (GDN_TILT_MAX still clamps).  Off: the paper's architecture."),
    *_per_axis("TRN_LAM1", 4.0, 0.0, 100.0, "1/s", "Filtered-error gain lambda1", "eq 17, 21"),
    *_per_axis("TRN_LAM2", 4.0, 0.0, 1000.0, "1/s^2", "Filtered-error integral gain lambda2",
               "eq 17, 21"),
    *_per_axis("TRN_K1", 5.5, 0.0, 100.0, "1/s", "Sliding-surface and observer gain k1", "eq 22, 25"),
    *_per_axis("TRN_K2", 1.0, 0.0, 1000.0, "1/s^2", "Tracking-error learning gain k2", "eq 26, 28"),
    *_per_axis("TRN_K3", 10.0, 0.0, 1000.0, "1/s^2", "Composite (observer-error) learning gain k3",
               "eq 26, 28"),
    *_per_axis("TRN_K4", 4.0, 0.0, 100.0, "1/s", "Disturbance-observer gain k4 (its bandwidth)",
               "eq 28-29"),
    _real("TRN_GAMMA", 3.0, 0.0, 10000.0, "-", "Network learning rate Gamma (eq 26)",
          "Gamma k2 |mu|^2 acts as an integral gain on s: about 5 times Gamma k2 for 20 units; "
          "the composite term k3 is what keeps a fast network stable (k3 = 0 at Gamma = 20 "
          "oscillates)."),
    _real("TRN_SIGMA_W", 0.001, 0.0, 100.0, "-", "Sigma-modification leakage of the weights (eq 26)"),
    _real("TRN_W_MAX", 10.0, 0.0, 1.0e6, "-", "Bound on the Frobenius norm of the network weights",
          "Projection keeps |W| <= TRN_W_MAX; the harder_wind flight peaks near 2.4."),
    _int("TRN_NN_EN", 1, 0, 1, "-", "Network estimate Delta_hat on (1) or off (0)"),
    _int("TRN_DO_EN", 1, 0, 1, "-", "Disturbance observer D_hat on (1) or off (0)"),
    _int("TRN_CL_EN", 1, 0, 1, "-", "Composite learning: the k3 s_D terms of eq 26, 28 on (1)"),
    _int("TRN_SAT_FRZ", 1, 0, 1, "-",
         "Freeze W, eta and the integral while the tilt clamp acts or a rotor saturates (1)"),
    _real("TRN_RATE_HZ", 250.0, 50.0, 4000.0, "Hz",
          "Rate of the translational NN + DO: a whole divider of the control rate LOOP_RATE_HZ",
          "The outer loop (k1 = 5.5 rad/s) runs every LOOP_RATE_HZ / TRN_RATE_HZ control steps, as"
          " position loops do; the command filter and the attitude loop run at the full control rate."
          " A value that does not divide the rate flown is refused at start (250 divides the 250 Hz of"
          " lockstep and the 1 kHz in process)."),
    _real("TRN_FLT_BW", 15.0, 1.0, 200.0, "rad/s",
          "Bandwidth of the critically damped command filter before the attitude loop"),
    _int("TRN_HIDDEN", 20, 1, 200, "-", "Hidden sigmoid units of the translational ELM", reboot=True),
    _int("TRN_SEED", 2, 0, 1000000, "-", "Seed of the translational ELM's input weights", reboot=True),
    # --- VEH: the controller's nominal vehicle model (Table 1) -----------------------------
    _real("VEH_MASS", 0.58, 0.05, 20.0, "kg", "Nominal mass m"),
    _real("VEH_IXX", 0.01, 1e-5, 10.0, "kg m^2", "Nominal roll inertia Ixx"),
    _real("VEH_IYY", 0.01, 1e-5, 10.0, "kg m^2", "Nominal pitch inertia Iyy"),
    _real("VEH_IZZ", 0.02, 1e-5, 10.0, "kg m^2", "Nominal yaw inertia Izz"),
    _real("VEH_ARM", 0.25, 0.01, 5.0, "m", "Nominal arm length l (hub to centre)"),
    _real("VEH_KM", 0.6059, 0.0, 5.0, "m", "Nominal yaw-moment coefficient k_m of eq 4",
          "Table 1 calls it 'K_m thrust factor 0.6059 m'; real quadrotors have 0.01-0.03 m."),
    # --- MOT: motor command model -----------------------------------------------------------
    _real("MOT_T_MAX", 4.0, 0.1, 100.0, "N", "Thrust of one rotor at full command (T = T_max u^2)"),
    _int("MOT_FRAME", 0, 0, 2, "-",
         "Rotor geometry and wire order: 0 plus (paper), 1 PX4 quad-X, 2 the CA_ROTORn_ parameters",
         "0 and 1 place the rotors from VEH_ARM and take the yaw moment from VEH_KM; 2 takes each"
         " rotor's position and moment ratio from CA_ROTOR0..3_PX / PY / KM, as PX4's control"
         " allocator does (VEH_ARM and VEH_KM then unused), the rotors on the wire in that order.",
         reboot=True),
    *[p for i in range(CA_ROTOR_COUNT) for p in (
        _real(f"CA_ROTOR{i}_PX", 0.0, -100.0, 100.0, "m",
              f"Position of rotor {i} along the body X axis (front) from the CoG (MOT_FRAME 2)",
              "PX4's control allocator (body FRD); a quadrotor's four rotors are CA_ROTOR0..3.",
              reboot=True),
        _real(f"CA_ROTOR{i}_PY", 0.0, -100.0, 100.0, "m",
              f"Position of rotor {i} along the body Y axis (right) from the CoG (MOT_FRAME 2)",
              "PX4's control allocator (body FRD: positive to the right).", reboot=True),
        _real(f"CA_ROTOR{i}_KM", 0.05, -1.0, 1.0, "m",
              f"Moment ratio of rotor {i}: yaw torque = KM x thrust; > 0 counter-clockwise (MOT_FRAME 2)",
              "PX4's sign: positive for a rotor spinning counter-clockwise seen from above, whose"
              " reaction yaws the body clockwise; negative for a clockwise rotor.", reboot=True))],
    _real("MOT_TAU", 0.05, 0.0, 0.5, "s", "Rotor time constant the command lead compensates (0: no lead)",
          "The rotors' first-order lag (on the command, as the simulator's SIM_MOT_TAU and Gazebo's"
          " motor model): the NN + DO controller's rotor commands lead it so the rotors respond with"
          " MOT_TAU_RESP instead (flightctl.control.model.RotorLagLead).  The lead multiplies the"
          " high-frequency command change by MOT_TAU / MOT_TAU_RESP."),
    _real("MOT_TAU_RESP", 0.025, 0.001, 0.5, "s", "Rotor time constant the command lead leaves (MOT_TAU > 0)",
          "At most MOT_TAU."),
    _int("MOT_DESAT", 1, 0, 1, "-",
         "Saturated rotors: 0 clip each rotor; 1 PX4's sequential desaturation (yaw given up first)",
         "1 (PX4's ControlAllocationSequentialDesaturation with MC_AIRMODE 0): when a rotor thrust is"
         " out of its range, the collective thrust is lowered (never raised), then the roll and the"
         " pitch torque reduced, and the yaw torque is allocated last, into what is left (15 % above"
         " full thrust allowed, then the collective lowered again); what remains out of range is"
         " clipped.  0: each rotor clipped on its own, which loses roll and pitch with the yaw."),
    _int("MOT_CURVE", 0, 0, 1, "-", "Motor curve: 0 T = MOT_T_MAX u^2, 1 rotor speed affine in u (Gazebo)",
         "1: omega = MOT_W_SLOPE u + MOT_W_OFS and T = MOT_K_T omega^2, the motor model of Gazebo's"
         " iris as PX4 SITL drives it (omega = 1000 u + 100 rad/s, k = 5.84e-6 N/(rad/s)^2); set"
         " MOT_T_MAX to MOT_K_T (MOT_W_SLOPE + MOT_W_OFS)^2 so the thrust clamps agree.",
         reboot=True),
    _real("MOT_W_SLOPE", 1000.0, 1.0, 100000.0, "rad/s", "Rotor speed per unit command (MOT_CURVE 1)",
          reboot=True),
    _real("MOT_W_OFS", 100.0, 0.0, 100000.0, "rad/s", "Rotor speed at zero command, armed (MOT_CURVE 1)",
          reboot=True),
    _real("MOT_K_T", 5.84e-6, 1e-9, 1.0, "N/(rad/s)^2", "Rotor thrust coefficient k, T = k omega^2 (MOT_CURVE 1)",
          reboot=True),
    # --- MPC: the vehicle's envelope a mission may use (PX4's names and defaults) -----------
    _real("MPC_XY_VEL_MAX", 12.0, 0.1, 30.0, "m/s", "Largest horizontal speed a mission may ask for"),
    _real("MPC_Z_VEL_MAX_UP", 3.0, 0.1, 10.0, "m/s", "Largest climb rate a mission may ask for"),
    _real("MPC_Z_VEL_MAX_DN", 1.5, 0.1, 10.0, "m/s", "Largest descent rate a mission may ask for"),
    _real("MPC_ACC_HOR", 3.0, 0.1, 20.0, "m/s^2", "Largest horizontal acceleration of a mission",
          "Also bounded by the tilt limit: g tan(GDN_TILT_MAX)."),
    _real("MPC_ACC_UP_MAX", 4.0, 0.1, 20.0, "m/s^2", "Largest upward acceleration of a mission"),
    _real("MPC_ACC_DOWN_MAX", 3.0, 0.1, 20.0, "m/s^2", "Largest downward acceleration of a mission"),
    _real("MPC_LAND_SPEED", 0.7, 0.3, 3.0, "m/s", "Descent rate of a landing (commanded, at a mission's end, after a failsafe)"),
    _real("MPC_JERK_AUTO", 4.0, 0.1, 100.0, "m/s^3", "Largest jerk of a mission's legs"),
    _real("MPC_YAWRAUTO_MAX", 45.0, 5.0, 360.0, "deg/s", "Largest yaw rate a mission may ask for"),
    _real("MIS_DIST_1WP", 900.0, 0.0, 100000.0, "m", "Farthest a mission's first point may be from the vehicle at arming",
          "PX4's name and default (0: no check).  Read where the mission is placed about a known home"
          " (README 'Where a mission is'): a .plan whose plannedHomePosition is far from the vehicle."),
    # --- LOOP: rates ------------------------------------------------------------------------
    _real("LOOP_RATE_HZ", 1000.0, 170.0, 4000.0, "Hz", "Control rate (k1 dt <= 1.2 needs >= 170 Hz)",
          "The rate the controller is stepped at.  flightctl sets it to the rate it flies (--rate, or"
          " 250 Hz in lockstep), so the controller and a ground station read the truth; in real time"
          " without --rate it is the rate asked of the simulator.",
          reboot=True),
    _real("LOOP_SPIN_US", 300.0, 0.0, 5000.0, "us",
          "Busy-wait window for the next state sample; 0 always sleeps in select()",
          "Lockstep: the loop busy-polls this long after each command, where the simulator's next"
          " sample comes, instead of sleeping and being woken (with SIM_SPIN_US: lockstep 1.5-1.7"
          " times faster on a 2-core VM, tools/bench.py).  Real time: from this long before the"
          " next sample is due (the last one's receipt plus 1 / rate) to this long after; that gains"
          " little, since what a sleep costs is the cache it loses, not the wake-up.  CPU: up to"
          " 2 x LOOP_SPIN_US per sample."),
    _int("LOOP_CPU_MASK", 0, 0, 2 ** 24 - 1, "bitmask", "CPUs the flight loop runs on (bit i: CPU i); 0 any",
         "flightctl pins itself there at start, after starting a bundled sim_bridge (which pins itself"
         " with SIM_CPU_MASK).  Real time on a 2-core VM, with the simulator on the other CPU: the"
         " 250 Hz latency about a third lower (README \"Loop timing\").", reboot=True),
    # --- FS: failsafes, input guards and arming checks (README "Failsafes") -------------------
    _real("FS_STATE_T", 1.0, 0.05, 30.0, "s", "No state sample for this long (wall clock): state-loss failsafe",
          "Wall clock in every mode: in lockstep the simulated clock stops with the stream, so it cannot"
          " time its own loss."),
    _int("FS_STATE_ACT", 0, 0, 1, "-",
         "State-loss action in the air: 0 hover thrust for FS_HOLD_T, then descend; 1 descend at once",
         "On the ground (landed) a state loss disarms.  No state-loss action cuts the motors in the air;"
         " only FS_LOST_T does, when the vehicle is lost for good."),
    _real("FS_HOLD_T", 2.0, 0.0, 60.0, "s", "State loss in the air: equal hover thrusts this long, then descend"),
    _real("FS_DESC_THR", 0.9, 0.5, 0.98, "-", "Open-loop descent thrust after FS_HOLD_T, fraction of hover",
          "Below 1: at 1 the descent would be a hover that never comes down."),
    _real("FS_LOST_T", 5.0, 0.1, 600.0, "s", "No sample at all for this long: vehicle lost, flightctl exits (3)",
          "Samples that keep arriving without a usable state (refused, or the estimator without an"
          " output) are not a lost vehicle: each is answered and the state-loss failsafe goes on."),
    _real("FS_GCS_T", 5.0, 0.5, 300.0, "s", "No heartbeat from a connected ground station this long: GCS lost"),
    _int("FS_GCS_ACT", 0, 0, 2, "-", "GCS-loss action: 0 none (reported), 1 hold position, 2 land"),
    _int("FS_TERM_ACT", 0, 0, 1, "-", "On SIGINT/SIGTERM in the air: 0 land, then exit; 1 hold (a second signal lands)",
         "On the ground the vehicle is disarmed and flightctl exits.  While landing, a further signal makes"
         " flightctl exit without a last command (the vehicle's own command-loss failsafe then acts)."),
    _real("FS_POS_JUMP", 1.0, 0.01, 1000.0, "m",
          "Largest position step between samples beyond velocity x time; more is rejected"),
    _real("FS_GYRO_MAX", 34.9, 1.0, 100.0, "rad/s", "Gyro range: a sample with a body rate beyond it is rejected"),
    _real("FS_Q_TOL", 0.01, 1e-6, 0.1, "-", "Largest | |q| - 1 | of an accepted attitude quaternion"),
    _real("FS_ARM_TILT", 0.2, 0.01, 1.0, "rad", "Arming on the ground: largest tilt (level check)"),
    _real("FS_ARM_RATE", 0.2, 0.01, 5.0, "rad/s", "Arming on the ground: largest body rate (still check)"),
    _real("FS_ARM_VEL", 0.3, 0.01, 5.0, "m/s", "Arming on the ground: largest speed (still check)"),
    # --- LNDMC / LND: the land detector (PX4's names and defaults where they mean the same) -----
    _real("LNDMC_Z_VEL_MAX", 0.25, 0.0, 5.0, "m/s", "Land detector: largest vertical speed that counts as still"),
    _real("LNDMC_XY_VEL_MAX", 1.5, 0.0, 10.0, "m/s", "Land detector: largest horizontal speed that counts as still"),
    _real("LNDMC_ROT_MAX", 20.0, 0.1, 360.0, "deg/s", "Land detector: largest roll/pitch rate that counts as not rotating"),
    _real("LNDMC_TRIG_TIME", 1.0, 0.1, 10.0, "s", "Land detector: ground contact, maybe landed, landed each take a third of this"),
    _real("LND_LOW_THR", 0.3, 0.0, 1.0, "-", "Land detector: thrust below this fraction of hover is low (ground contact)",
          "PX4's 30 % of the range from MPC_THR_MIN to hover, our controllers' minimum thrust being zero."),
    _real("LND_MIN_THR", 0.1, 0.0, 1.0, "-", "Land detector: thrust below this fraction of hover is minimal (maybe landed)"),
    _real("COM_DISARM_LAND", 2.0, 0.0, 20.0, "s", "Disarm this long after landing"),
    _real("COM_SPOOLUP_TIME", 1.0, 0.0, 30.0, "s", "Motors idle this long after arming before a takeoff (PX4's spool-up)"),
    _real("COM_DISARM_PRFLT", 10.0, 0.0, 600.0, "s", "Disarm when armed on the ground this long without taking off (0: never)"),
    # --- FLT: what a flight must stay within to count as completed -----------------------------
    _real("FLT_ERR_MAX", 2.0, 0.01, 1000.0, "m", "Largest position error of the mission (measured) for a completed flight"),
    _real("FLT_RMSE_MAX", 1.0, 0.001, 1000.0, "m", "Largest position RMSE of the mission (measured) for a completed flight"),
    _real("FLT_SAT_MAX", 0.05, 0.0, 1.0, "-", "Largest fraction of the mission's steps with a saturated rotor"),
    # --- GCS: who may command ------------------------------------------------------------------
    _int("GCS_SYSID_ALLOW", 0, 0, 255, "-",
         "Ground station allowed to command and set parameters: 0 any id but ours, else only it",
         "As PX4: by default any system id but the vehicle's own (QGroundControl and MAVProxy use 255,"
         " MAVSDK 245).  Messages from other ids are ignored and counted."),
    # --- EKF2_ / EST_: the state estimator (flightctl/estimation/params.py declares them) --------
    *EST_DECLARATIONS,
])


def default_params() -> ParamSet:
    return ParamSet(DECLARATIONS)
