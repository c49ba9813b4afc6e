"""The ablation variants of the reproduction and the campaigns: each a set of parameter
overrides over the same controller (experiment configuration, kept out of the control core).

The paper's variants leave TRN_EN as the parameter file has it (params/paper.params: 0); the
translational variants switch it on and take the TRN_ gains from the file (paper.params holds
their declared defaults, i.e. our tuning).  stiff_pid is the same loop with NN and DO off and
a stiffer PID: a = a_ref - 18 e_dot - 81 e - 108 int(e) (poles 3, 3, 12 rad/s; lambda1 = 6,
lambda2 = 9, k1 = 12 give kd = lambda1 + k1, kp = lambda2 + k1 lambda1, ki = k1 lambda2), with
the 20 rad/s command filter it was designed with (at the defaults' 15 rad/s its 12 rad/s pole
sits too close to the filter's and it oscillates: 0.040 m ideal instead of 0.0011).
"""
from __future__ import annotations

AXES = ("X", "Y")

VARIANTS = {
    "full": {},
    "nn_off": {"NDO_NN_EN": 0},
    "do_off": {"NDO_DO_EN": 0},
    "k3_off": {"NDO_CL_EN": 0},
    "pid": {"NDO_NN_EN": 0, "NDO_DO_EN": 0},
    "pd": {"NDO_NN_EN": 0, "NDO_DO_EN": 0, "NDO_INT_EN": 0},
    "trans": {"TRN_EN": 1},
    "trans_pid": {"TRN_EN": 1, "TRN_NN_EN": 0, "TRN_DO_EN": 0},
    "stiff_pid": {"TRN_EN": 1, "TRN_NN_EN": 0, "TRN_DO_EN": 0, "TRN_FLT_BW": 20.0,
                  **{f"TRN_{g}_{a}": v for g, v in (("LAM1", 6.0), ("LAM2", 9.0), ("K1", 12.0))
                     for a in AXES}},
}
