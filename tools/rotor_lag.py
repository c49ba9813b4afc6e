#!/usr/bin/env python3
"""The declared defaults on rotors that lag their command, against the tuning before the lag.

A real rotor reaches its commanded speed with a first-order lag (20-50 ms; Gazebo's iris 12.5 ms up,
25 ms down); sim_bridge models it with SIM_MOT_TAU (on the command, as Gazebo).  The paper's
rotors are instant.  This tool flies the paper's mission (its wind, seed 1, 250 Hz, in process
through the flight loop flightctl flies) for each rotor time constant and each state the
controller can be given, with three tunings:

- ``before``: the defaults before the rotor-lag retune (inner loop k1 60, lambda1 15, k2 50, k3 20
  on roll/pitch, z k1 20, k2 10, k3 5, TRN_FLT_BW 15, no command lead);
- ``defaults``: the declared defaults (the inner loop softened, the command lead MOT_TAU 0.05 s to
  MOT_TAU_RESP 0.015 s, flightctl.control.model.RotorLagLead);
- ``no_lead``: the declared defaults with the lead off (MOT_TAU 0);
- ``filter_12``: the declared defaults with the translational command filter at 12 rad/s
  (TRN_FLT_BW; 15 by default), what typical noise on 50 ms rotors wants.

States: ``truth`` (the perfect state, as the paper's figures), ``typical`` (the estimator-output
model at typical noise and 5 ms delay, SIM_EP_*), ``ekf`` (flightctl's own estimator on the raw
Gazebo-class sensors, from a ground start).  The table: true position RMSE of the planned flight
and the fraction of control steps with a rotor saturated.

  python tools/rotor_lag.py --json out/rotor_lag.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor

from flightctl import cli_args
from flightctl.param_decls import default_params
from flightctl.trajectory import PaperTrajectory
from sim_bridge.harness.runner import run_flight
from sim_bridge.param_decls import default_sim_params, sensor_preset_params

TUNINGS = {
    "before": {"NDO_LAM1_PHI": 15.0, "NDO_LAM1_THE": 15.0, "NDO_K1_Z": 20.0, "NDO_K1_PHI": 60.0, "NDO_K1_THE": 60.0,
               "NDO_K2_Z": 10.0, "NDO_K2_PHI": 50.0, "NDO_K2_THE": 50.0, "NDO_K3_Z": 5.0, "NDO_K3_PHI": 20.0,
               "NDO_K3_THE": 20.0, "TRN_FLT_BW": 15.0, "MOT_TAU": 0.0},
    "defaults": {},
    "no_lead": {"MOT_TAU": 0.0},
    "filter_12": {"TRN_FLT_BW": 12.0},
}
STATES = ("truth", "typical", "ekf")
TAUS_S = (0.0, 0.0125, 0.025, 0.05)
RATE_HZ = 250.0


def fly(task):
    tuning, state, tau = task
    ctrl = default_params()
    ctrl.update(TUNINGS[tuning])
    sim = default_sim_params()
    if state == "typical":
        sim.update(sensor_preset_params("typical"))
    elif state == "ekf":
        sim.update(sensor_preset_params("raw"))
    sim.update({"SIM_SEED": 1, "SIM_MOT_TAU": tau})
    start = time.perf_counter()
    r = run_flight(ctrl.as_dict(), sim.as_dict(), PaperTrajectory(), control_rate_hz=RATE_HZ,
                   start="ground" if state == "ekf" else "air", then="land",
                   state_source="ekf" if state == "ekf" else "odometry")
    return task, {"rmse_position_true": r.rmse_position, "saturation_fraction": r.saturation_fraction,
                  "diverged": r.diverged, "end": r.end, "wall_s": time.perf_counter() - start}


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tunings", default="before,defaults,no_lead", help=f"comma list of {', '.join(TUNINGS)} (default: the first three)")
    ap.add_argument("--states", default=",".join(STATES), help=f"comma list of {', '.join(STATES)}")
    ap.add_argument("--taus", default=",".join(f"{t:g}" for t in TAUS_S),
                    help="comma list of rotor time constants SIM_MOT_TAU in s (default 0,0.0125,0.025,0.05)")
    ap.add_argument("--jobs", type=cli_args.positive_count, default=2, help="worker processes (default 2)")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = ap.parse_args(argv)
    cli_args.check_paths(ap, output_files=[("--json", args.json)])
    tunings, states = args.tunings.split(","), args.states.split(",")
    for name, items, known in (("tuning", tunings, tuple(TUNINGS)), ("state", states, STATES)):
        for item in items:
            if item not in known:
                ap.error(f"unknown {name} {item!r}; allowed: {', '.join(known)}")
    try:
        taus = [float(t) for t in args.taus.split(",")]
    except ValueError:
        ap.error(f"--taus wants a comma list of seconds, not {args.taus!r}")
    if not all(0.0 <= t <= 0.5 for t in taus):
        ap.error(f"--taus: each time constant within 0 .. 0.5 s (SIM_MOT_TAU), not {args.taus!r}")
    tasks = [(tn, st, tau) for st in states for tn in tunings for tau in taus]
    results = {}
    with ProcessPoolExecutor(args.jobs) as pool:
        for i, (task, result) in enumerate(pool.map(fly, tasks), 1):
            results[task] = result
            print(f"[{i:2d}/{len(tasks)}] {task[1]:<8} {task[0]:<9} tau {1000 * task[2]:5.1f} ms: RMSE "
                  f"{result['rmse_position_true']:.4f} m, saturated {100 * result['saturation_fraction']:.2f} % "
                  f"({result['wall_s']:.1f} s)", file=sys.stderr, flush=True)
    print("\n| state | tuning | " + " | ".join(f"{1000 * t:g} ms" for t in taus) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in taus) + " |")
    for st in states:
        for tn in tunings:
            cells = []
            for tau in taus:
                r = results[(tn, st, tau)]
                cells.append(f"{r['rmse_position_true']:.4f} / {100 * r['saturation_fraction']:.2f} %"
                             + (" (diverged)" if r["diverged"] else
                                " (out of limits)" if r["end"] == "out_of_limits" else
                                f" ({r['end']})" if r["end"] != "completed" else ""))
            print(f"| {st} | {tn} | " + " | ".join(cells) + " |")
    if args.json:
        cli_args.write_text_atomically(args.json, json.dumps(
            [{"tuning": tn, "state": st, "tau_s": tau, **r} for (tn, st, tau), r in results.items()], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
