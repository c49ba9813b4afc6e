#!/usr/bin/env python3
"""Flights on flightctl's own estimate against the same flights on the truth, in process.

On sim_bridge's raw sensors (``--sensors raw``, the default: Gazebo Classic's iris IMU with
turn-on biases as PX4 v1.15 simulates it, barometer, magnetometer, GPS at 5 Hz arriving 120 ms
late; ``--sensors raw-gz``: today's Gazebo, white noise and no IMU bias) the flight loop flies on its estimator
(EST_SOURCE ekf) from a ground start: it aligns at rest, waits for its GPS checks, arms, takes
off, flies the mission and lands.  The same scenario is flown on the truth (the perfect-sensor
ODOMETRY: what the paper's figures fly on).  For each scenario and seed the table gives the
estimation error against the truth (p95: horizontal, vertical, tilt, heading, over the steps the
estimate was paired with the simulator's HIL_STATE_QUATERNION), the true position RMSE of the
planned flight (takeoff and mission) and the rotor saturation.

Variants: ``ekf`` (the declared defaults: PX4's EKF2 noise parameters), ``ekf_matched`` (the noise
told what the raw sensors are: params/gazebo_sensors.params, EKF2_GPS_P_NOISE 0.05 m,
EKF2_GPS_V_NOISE 0.05 m/s, EKF2_BARO_NOISE 0.15 m), ``ekf_lag50``
(the defaults on rotors that lag the command by 50 ms, SIM_MOT_TAU 0.05) and ``truth``
(the same controller on the perfect state).  Scenarios: ``paper`` (the paper's trajectory and
landing, in its wind) and ``hover_gusts`` (a 20 s hover at 2.5 m in the 5 m/s design wind with its
gusts, SIM_WIND strong).

  python tools/estimated_flights.py --json out/estimated.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from flightctl import cli_args
from flightctl.param_decls import default_params
from flightctl.trajectory import Hover, PaperTrajectory
from sim_bridge.harness.runner import run_flight
from sim_bridge.param_decls import default_sim_params, sensor_preset_params
from sim_bridge.wind import WIND_MODELS

PROJECT = Path(__file__).resolve().parent.parent
VARIANTS = {  # name: (controller parameters, simulator parameters, state source)
    "ekf": ({}, {}, "ekf"),
    "ekf_matched": (PROJECT / "params" / "gazebo_sensors.params", {}, "ekf"),
    "ekf_lag50": ({}, {"SIM_MOT_TAU": 0.05}, "ekf"),
    "truth": ({}, {}, "odometry"),
}
SCENARIOS = ("paper", "hover_gusts")
RATE_HZ = 250.0


RAW_PRESETS = ("raw", "raw-light", "raw-gz")


def fly(task):
    scenario, variant, seed, sensors = task
    ctrl = default_params()
    ctrl_over, sim_over, source = VARIANTS[variant]
    if isinstance(ctrl_over, Path):
        ctrl.load(str(ctrl_over), compid=1)
    else:
        ctrl.update(ctrl_over)
    sim = default_sim_params()
    if source == "ekf":
        sim.update(sensor_preset_params(sensors))
    sim.update(sim_over)
    sim.update({"SIM_SEED": seed})
    if scenario == "hover_gusts":
        sim.update({"SIM_WIND": WIND_MODELS.index("strong")})
        mission = Hover((0.0, 0.0, 2.5), 20.0)
    else:
        mission = PaperTrajectory()
    start = time.perf_counter()
    r = run_flight(ctrl.as_dict(), sim.as_dict(), mission, control_rate_hz=RATE_HZ, start="ground", then="land",
                   state_source=source)
    s = r.loop_summary
    e = s["estimation_error"] or {}
    return task, {"estimation_error": {k: v for k, v in e.items() if k != "paired_steps"},
                  "rmse_position_true": r.rmse_position, "saturation_fraction": r.saturation_fraction,
                  "diverged": r.diverged, "end": r.end, "wall_s": time.perf_counter() - start}


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=cli_args.positive_count, default=3, help="seeds 1..N (default 3)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma list of {', '.join(SCENARIOS)}")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {', '.join(VARIANTS)}")
    ap.add_argument("--sensors", default="raw", choices=RAW_PRESETS,
                    help="sim_bridge's raw sensor preset (default raw: Gazebo Classic's iris as PX4 v1.15 "
                         "flies it; raw-gz: today's Gazebo, white noise and no IMU bias)")
    ap.add_argument("--jobs", type=cli_args.positive_count, default=2, help="worker processes (default 2)")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = ap.parse_args(argv)
    cli_args.check_paths(ap, output_files=[("--json", args.json)])
    scenarios, variants = args.scenarios.split(","), args.variants.split(",")
    for name, items, known in (("scenario", scenarios, SCENARIOS), ("variant", variants, tuple(VARIANTS))):
        for item in items:
            if item not in known:
                ap.error(f"unknown {name} {item!r}; allowed: {', '.join(known)}")
    tasks = [(sc, v, seed, args.sensors) for sc in scenarios for v in variants for seed in range(1, args.seeds + 1)]
    results = {}
    with ProcessPoolExecutor(args.jobs) as pool:
        for i, (task, result) in enumerate(pool.map(fly, tasks), 1):
            results[task] = result
            print(f"[{i:2d}/{len(tasks)}] {task[0]:<12} {task[1]:<12} seed {task[2]}: true RMSE "
                  f"{result['rmse_position_true']:.4f} m ({result['wall_s']:.1f} s)", file=sys.stderr, flush=True)
    print(f"\n{'scenario':<12} {'variant':<12} {'seed':>4} {'horiz p95':>10} {'vert p95':>9} {'tilt p95':>9} "
          f"{'head p95':>9} {'true RMSE':>10} {'saturation':>10}")
    for (sc, v, seed, _), r in results.items():
        e = r["estimation_error"]
        cells = [f"{e[k]:.3f}" if e.get(k) is not None else "-" for k in
                 ("horizontal_p95_m", "vertical_p95_m", "tilt_p95_deg", "heading_p95_deg")]
        print(f"{sc:<12} {v:<12} {seed:>4} {cells[0]:>10} {cells[1]:>9} {cells[2]:>9} {cells[3]:>9} "
              f"{r['rmse_position_true']:>10.4f} {100 * r['saturation_fraction']:>9.2f}%"
              + ("  DIVERGED" if r["diverged"] else ""))
    if args.json:
        cli_args.write_text_atomically(args.json, json.dumps(
            [{"scenario": sc, "variant": v, "seed": seed, "sensors": sensors, **r}
             for (sc, v, seed, sensors), r in results.items()], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
