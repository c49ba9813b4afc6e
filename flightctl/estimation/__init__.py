"""flightctl's state estimator: raw IMU, GPS, barometer and magnetometer samples in, a current
state with its uncertainty and health out (issue 16).  Pure, like the control core: no I/O, no
clock; times and samples are handed in (tests/test_layering.py holds it to that).

Modules: :mod:`.types` (the input samples and the :class:`Estimate`), :mod:`.params` (the
EKF2_ / EST_ declarations), :mod:`.ekf` (the error-state filter), :mod:`.buffers` (IMU
down-sampling, the delayed-horizon buffers, the output predictor), :mod:`.alignment` (rest
detection, tilt and heading at rest), :mod:`.gps` (quality checks, the origin),
:mod:`.estimator` (the :class:`Estimator` a flight loop calls).

Design, against PX4's EKF2
--------------------------
**What is the same.**  One error-state EKF over attitude error (earth frame, as EKF2 since v1.14),
velocity, position, gyro bias and accelerometer bias, predicted from down-sampled IMU deltas every
EKF2_PREDICT_US (round half up of 10 ms over the IMU period: 3 samples, 12 ms, at 250 Hz) and
running at a delayed horizon of EKF2_DELAY_MAX (at least the largest sensor delay).  Every
measurement is stamped with its receipt time minus its EKF2_*_DELAY and half a filter period and
fused when the horizon reaches it, against the state of that time; an output predictor integrates
every IMU sample at the present and is pulled to the filter with EKF2's complementary filter
(EKF2_TAU_VEL / TAU_POS, attitude gain 0.5 dt_imu / delay).  GPS: EKF2_GPS_CHECK quality checks
that must pass for EKF2_REQ_GPS_H, the origin from the first good fix (initReference), velocity
(3-D), horizontal position and height fused with EKF2's variances (max of the receiver accuracy and
EKF2_GPS_*_NOISE) and gates, a reset to GPS after PX4's 7 s / 14 s of rejection, fusion stopped
after 7 s of bad quality or no data.  At rest on the ground, PX4's zero-velocity and zero-rate
updates; without horizontal aiding, its fake position hold.  Bias and variance limits as EKF2.
Parameter names, meanings and defaults are EKF2's (flightctl/estimation/params.py lists the few
departures).

**What is different, and why.**
- 16 states, not EKF2's 24: no earth and body magnetic field states (EKF2_MAG_TYPE 1, heading
  fusion, always: the field is tilt-compensated with the estimated attitude and its heading, plus
  EKF2_MAG_DECL, observes the yaw error; no hard-iron learning), no wind states (no airspeed or
  drag fusion on a multicopter without an airspeed sensor).  One extra state, the offset of the
  height sensor that is not the reference (EKF2_HGT_REF): EKF2 runs a separate one-state bias
  filter per height sensor beside the EKF; inside the EKF the offset is correlated properly with
  the height.
- The height reference is EKF2's default, GPS (EKF2_HGT_REF 1), the barometer fused through its
  offset state; on a single-frequency receiver whose vertical error wanders 0.3-1.5 m over minutes
  the barometer (EKF2_HGT_REF 0) is the better reference.
- Alignment is explicit: the filter starts only after EST_ALIGN_T of rest (never shorter than the
  horizon), with the tilt from the averaged accelerometer, the heading from the averaged
  magnetometer and the gyro bias from the averaged rate (EKF2 starts at zero bias and lets its
  zero-rate update converge).  No EKF-GSF yaw estimator: without a magnetometer we do not align.
- The rest detector is ours (IMU stillness, and a GPS speed check); EKF2 takes at_rest from the
  land detector.  The caller says whether the vehicle is landed (``set_landed``), as EKF2's in_air.
- The output history stores entries relative to a running correction, so EKF2's per-step loop over
  the history is O(1) here (the same result).
- Pure Python floats for 3- and 4-vectors and numpy only for the 16 x 16 covariance, to stay near
  40 us per IMU sample in CPython (tools/bench.py ``estimator_step_us``).

**Why one EKF, not an attitude filter plus a position/velocity filter.**  With GPS at 10 Hz and an
accelerometer bias of 0.2 m/s^2, attitude and velocity errors are coupled: a tilt error of 1 mrad
is 0.01 m/s^2 of horizontal acceleration, and heading becomes observable from GPS velocity during
accelerations.  A cascade would have to throw that coupling away (or model it twice); the full
error-state filter keeps it, at the price of one 16 x 16 covariance, which numpy handles in about
15 us per filter step here.

- The magnetometer heading row carries its tilt terms (d heading = dtheta_D - tan(I) (cos d
  dtheta_N + sin d dtheta_E)) with the tilt gains zeroed (PX4's update_tilt = false): the heading
  knows that a tilt error turns it, the magnetometer never tilts the vehicle.

What the sensors allow (tests/test_estimation.py, the synthetic paper flight at 8 m, Gazebo's iris
IMU with turn-on biases, GPS 10 Hz 120 ms late, p95 over 64 s, seeds 1-3):
- A level vehicle at constant heading cannot tell a horizontal accelerometer bias b from a tilt
  of b / g (Gazebo's turn-on sigma 0.196 m/s^2: 1.1 deg per axis), and the tilt-compensated
  magnetometer turns that into tan(I) times as much heading error: tilt p95 1.3-2.8 deg, heading
  0.8-4.2 deg on the paper's (yaw 0) flight.  A yaw rotation separates them: yawing +-86 deg,
  tilt 0.28-0.66 deg and heading 0.33-0.64 deg p95.  EKF2 has the same limitation.
- Horizontal position follows the receiver's error wherever it is slower than the filter: with
  Gazebo's own GPS model (a few mm) 0.033-0.048 m p95 (EKF2 on Gazebo is reported at 5-7.5 cm);
  with a 0.5 m Gauss-Markov error of 10 s 0.83-1.16 m, within 10 % of the receiver's own p95.  No
  filter reaches 0.10 m there: the optimal linear filter for exactly that sensor model (GPS error
  as a state) reaches 0.44 m (tests/synthetic_sensors.gauss_markov_floor); any error slower than
  about 1 s or larger than about 0.1 m rules 0.10 m out.
- Height with the barometer as reference follows its drift: 0.079-0.102 m p95 with the barometer
  noise set to the sensor's (EKF2_BARO_NOISE 0.15); with PX4's 3.5 m the short-term height comes
  from the GPS, 0.12-0.18 m on Gazebo's GPS and 0.29-0.34 m on the 0.5 m one.
- estimator_step_us (tools/bench.py, this 2-core VM, CPython 3.11, numpy 2.4): p50 14-23 us per
  IMU sample (two samples in three run only the output predictor), p99 170-320 us (a filter step
  with a GPS fix), mean 43-75 us, depending on what else the machine runs.

Not done (see the issue): optical flow, range finder, vision, airspeed, drag, 3-axis magnetometer
fusion with field states (EKF2_MAG_TYPE 0's in-flight mode, EKF2_MAG_NOISE / EKF2_MAG_GATE: we
declare EKF2_HEAD_NOISE / EKF2_HDG_GATE, which heading fusion uses), the EKF-GSF yaw emergency
estimator, the WMM declination lookup (EKF2_DECL_TYPE), IMU and antenna position offsets
(EKF2_IMU_POS_*, EKF2_GPS_POS_*), multiple IMUs and EKF instances, accelerometer clipping, bias
learning inhibition (EKF2_ABL_ACCLIM / GYRLIM), the barometer ground-effect dead zone, GPS
position-error states (which would halve the error above, still far from 0.10 m), earth rotation
(7e-5 rad/s, below the gyro bias noise).
"""
from flightctl.estimation.estimator import Estimator
from flightctl.estimation.params import EST_DECLARATIONS, EstimatorConfig, estimator_params
from flightctl.estimation.types import (BaroSample, Estimate, EstimatorCounters, EstimatorFlags, GpsFix, ImuSample,
                                        MagSample)

__all__ = ["Estimator", "EST_DECLARATIONS", "EstimatorConfig", "estimator_params", "BaroSample", "Estimate",
           "EstimatorCounters", "EstimatorFlags", "GpsFix", "ImuSample", "MagSample"]
