#!/usr/bin/env python3
"""Loop-timing benchmark: prints one table (and writes it as JSON with --json PATH).

Figures, measured with params/paper.params (flightctl) and params/sim_paper.params (sim_bridge):
  controller_step_us         controller + guidance per step (the setpoint handed in), in process, on the paper's flight
  controller_step_trn_us     the same with the translational NN + DO loop on (TRN_EN = 1, issue 7's
                             extra cost) and the declared defaults (what flightctl flies by default)
  plant_step_us              one RK4 physics step with the disturbance model
  inprocess_realtime_factor  simulated s per wall s of the whole in-process flight (1 kHz)
  lockstep_realtime_factor   the same over MAVLink lockstep (both processes, 250 Hz)
  latency_us                 flightctl: state received -> command sent, real time at 1 kHz
  roundtrip_us               sim_bridge: state sent -> its command received, real time at 1 kHz
  missed_deadline_fraction   sim_bridge steps with no fresh command, real time at 1 kHz
  echo_floor_us              a bare pymavlink ping-pong on loopback with the same datagrams, busy-polling
  roundtrip_over_floor       roundtrip p50 / echo floor p50
  nospin_*                   latency, round trip, missed deadlines with LOOP_SPIN_US = SIM_SPIN_US = 0
  estimator_step_us          flightctl.estimation per IMU sample (the sample's GPS / baro / mag fusion calls,
                             predict and output), 250 Hz IMU, 10 Hz GPS, 50 Hz baro, 100 Hz mag, on the
                             synthetic paper flight of tests/synthetic_sensors.py, from alignment on
Timings on a shared 2-core machine are noisy: compare the ratios of one run.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("MAVLINK20", "1")

from flightctl.control.quad import QuadController  # noqa: E402
from flightctl.control.types import Measurement  # noqa: E402
from flightctl.param_decls import default_params  # noqa: E402
from flightctl.trajectory import PaperTrajectory  # noqa: E402
from sim_bridge.param_decls import default_sim_params  # noqa: E402
from sim_bridge.harness.runner import run_flight  # noqa: E402
from sim_bridge.simulation import Simulation, trim_on_reference  # noqa: E402
from flightctl import cli_args  # noqa: E402
from sim_bridge.harness.ports import free_port  # noqa: E402

PAPER = ROOT / "params" / "paper.params"
SIM_PAPER = ROOT / "params" / "sim_paper.params"


def percentiles(values_us) -> dict:
    a = np.asarray(values_us, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def log(msg: str) -> None:
    print(f"bench: {msg}", file=sys.stderr, flush=True)


def load_params(ctrl_file=PAPER, sim_file=SIM_PAPER):
    ctrl, sim = default_params(), default_sim_params()
    ctrl.load(ctrl_file)
    sim.load(sim_file)
    return ctrl.as_dict(), sim.as_dict()


def bench_steps(ctrl, sim_params, seconds: float = 10.0):
    """Time controller.step and one physics step separately along the paper's flight."""
    trajectory = PaperTrajectory()
    sim = Simulation(sim_params, trim_on_reference(trajectory.sample(0.0)))
    ctrl = {**ctrl, "LOOP_RATE_HZ": 1.0 / sim.dt}  # the rate it is stepped at
    controller = QuadController(ctrl)
    dt = sim.dt
    clock = time.perf_counter_ns
    ctrl_ns, plant_ns = [], []
    for k in range(int(seconds / dt)):
        m = Measurement(*sim.measure())
        reference = trajectory.sample(k * dt)  # handed in (before issue 13 the step sampled it itself)
        t0 = clock()
        out = controller.step(m, reference, dt)
        t1 = clock()
        sim.step(out.rotor_commands)
        t2 = clock()
        ctrl_ns.append(t1 - t0)
        plant_ns.append(t2 - t1)
    return percentiles(np.array(ctrl_ns) * 1e-3), percentiles(np.array(plant_ns) * 1e-3)


def bench_estimator(seconds: float = 84.0) -> dict:
    """Time one IMU sample of the estimator as a flight loop calls it: the sample's GPS, baro and mag
    messages (queued), predict (output predictor every sample, the filter every 12 ms with the
    fusions due) and output(); the synthetic paper flight (tests/synthetic_sensors.py, Gazebo's
    iris IMU, GPS 10 Hz 120 ms late, baro 50 Hz, mag 100 Hz), every sample from alignment on."""
    sys.path.insert(0, str(ROOT))
    from flightctl.estimation import BaroSample, Estimator, GpsFix, estimator_params
    from tests.synthetic_sensors import FIELD, Flight, Scenario, generate
    scenario = Scenario(Flight(), seconds, seed=1)
    samples = generate(scenario)
    params = estimator_params()
    params.set("EKF2_MAG_DECL", FIELD[2])
    est = Estimator(params)
    clock = time.perf_counter_ns
    takeoff_us = int(scenario.motion.takeoff * 1e6)
    step_ns = []
    for s in samples:
        est.set_landed(s.time_usec < takeoff_us)
        t0 = clock()
        for m in s.messages:
            if type(m) is GpsFix:
                est.fuse_gps(m)
            elif type(m) is BaroSample:
                est.fuse_baro(m)
            else:
                est.fuse_mag(m)
        est.predict(s.imu, s.dt)
        est.output()
        t1 = clock()
        if est.aligned:
            step_ns.append(t1 - t0)
    result = percentiles(np.array(step_ns) * 1e-3)
    result["mean"] = float(np.mean(step_ns) * 1e-3)
    result["samples"] = len(step_ns)
    return result


def bench_inprocess(ctrl, sim_params) -> float:
    start = time.perf_counter()
    result = run_flight(ctrl, sim_params, PaperTrajectory())
    # every simulated second the flight loop flew (the landing after the mission too), not only
    # the scored ones
    return result.loop_summary["duration_s"] / (time.perf_counter() - start)


def fly(extra, tmp: Path, timeout: float = 300.0, ctrl_file=PAPER, sim_file=SIM_PAPER, est: str = "odometry"):
    fc_json, sim_json = tmp / "fc.json", tmp / "sim.json"
    files = (["--params", str(ctrl_file)] if ctrl_file else []) + (["--sim-params", str(sim_file)] if sim_file else [])
    cmd = [sys.executable, "-m", "flightctl.cli", "--est", est, "--udp", str(free_port()), "--with-sim", "--gcs", "0",
           "--quiet", *files, "--summary-json", str(fc_json), *extra, "--", "--summary-json", str(sim_json)]
    start = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"flight failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return json.loads(fc_json.read_text()), json.loads(sim_json.read_text()), wall


def without_spin(tmp: Path) -> tuple[Path, Path]:
    """paper.params and sim_paper.params with the busy-poll windows off."""
    ctrl, sim = default_params(), default_sim_params()
    ctrl.load(PAPER)
    sim.load(SIM_PAPER)
    ctrl.set("LOOP_SPIN_US", 0.0)
    sim.set("SIM_SPIN_US", 0.0)
    paths = tmp / "nospin.params", tmp / "sim_nospin.params"
    ctrl.save_qgc(paths[0])
    sim.save_qgc(paths[1], compid=200)
    return paths


def bench_echo_floor(count: int = 3000, spin: bool = False) -> dict:
    """Round trip of one sample as sim_bridge sends it (the sensors' datagram, ODOMETRY and
    HIL_SENSOR, then the truth's, HIL_STATE_QUATERNION) -> its HIL_ACTUATOR_CONTROLS, answered as
    flightctl answers (the command, then POSITION_TARGET_LOCAL_NED in a datagram of its own) and
    timed as sim_bridge times its round trip (until the command), against
    a peer that only parses and answers (no physics, no controller).  ``spin``: both ends
    busy-poll, as flightctl and sim_bridge do with LOOP_SPIN_US and SIM_SPIN_US."""
    from pymavlink.dialects.v20 import common as mavlink
    port = free_port()
    peer = subprocess.Popen([sys.executable, str(ROOT / "tools" / "echo_peer.py"), "--port", str(port),
                             "--count", str(count), *(["--spin"] if spin else [])])
    try:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.0 if spin else 2.0)

        class Sink:
            def write(self, data):
                pass
        mav = mavlink.MAVLink(Sink(), srcSystem=1, srcComponent=200)
        time.sleep(0.3)
        samples = []
        for k in range(count):
            t_usec = k * 1000
            sensor = mav.hil_sensor_encode(t_usec, *([0.0] * 13), 0x1FFF, 0)
            state = mav.hil_state_quaternion_encode(t_usec, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            odom = mav.odometry_encode(t_usec, 1, 12, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                       [float("nan")] + [0.0] * 20, [float("nan")] + [0.0] * 20, 0, 0, 0)
            sensors = odom.pack(mav) + sensor.pack(mav)
            t0 = time.perf_counter_ns()
            sock.sendto(sensors, ("127.0.0.1", port))
            sock.sendto(state.pack(mav), ("127.0.0.1", port))
            got = []  # the command, then the target
            give_up = time.monotonic() + 2.0
            while len(got) < 2 and time.monotonic() < give_up:
                try:
                    data = sock.recv(2048)
                except BlockingIOError:
                    continue
                for msg in mav.parse_buffer(data) or []:
                    got.append(msg)
                    if msg.get_type() == "HIL_ACTUATOR_CONTROLS":
                        samples.append((time.perf_counter_ns() - t0) * 1e-3)
        return percentiles(samples[100:])
    finally:
        peer.wait(timeout=10)


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    ap.add_argument("--realtime-seconds", type=cli_args.positive, default=10.0, help="length of the real-time flight (default 10)")
    args = ap.parse_args(argv)
    cli_args.check_paths(ap, output_files=[("--json", args.json)])
    import pymavlink
    ctrl, sim_params = load_params()
    results = {"params": {"controller": str(PAPER.relative_to(ROOT)), "simulator": str(SIM_PAPER.relative_to(ROOT))}}
    log("controller and plant steps (10 s of the paper's flight)")
    results["controller_step_us"], results["plant_step_us"] = bench_steps(ctrl, sim_params)
    log("controller steps with the translational loop (declared defaults, 10 s)")
    results["controller_step_trn_us"], _ = bench_steps(default_params().as_dict(), sim_params)
    log("estimator steps (84 s of the synthetic paper flight)")
    results["estimator_step_us"] = bench_estimator()
    log("in-process flight (50 s)")
    results["inprocess_realtime_factor"] = bench_inprocess(ctrl, sim_params)
    with tempfile.TemporaryDirectory() as tmp:
        log("lockstep flight over MAVLink (50 s at 250 Hz)")
        fc, sim, wall = fly(["--lockstep"], Path(tmp))
        results["lockstep_realtime_factor"] = fc["duration_s"] / wall
        results["lockstep_wall_s"] = wall
        log("lockstep flight on our estimator (raw sensors, ground start, declared defaults)")
        fc, sim, wall = fly(["--lockstep"], Path(tmp), ctrl_file=None, sim_file=None, est="ekf")
        results["lockstep_ekf_realtime_factor"] = fc["duration_s"] / wall
        results["lockstep_ekf_estimation_error"] = fc["estimation_error"]
        log(f"real-time flight at 1 kHz ({args.realtime_seconds:g} s)")
        fc, sim, wall = fly(["--duration", f"{args.realtime_seconds:g}"], Path(tmp))
        results["latency_us"] = fc["loop"]["latency_us"]
        results["realtime_compute_us"] = fc["loop"]["compute_us"]
        results["roundtrip_us"] = sim.get("roundtrip_us")
        results["missed_deadline_fraction"] = sim["missed_deadlines"] / max(sim["steps"], 1)
        results["realtime_rmse_position"] = fc["rmse_position"]
        log("the same with both sides sleeping until data arrives (LOOP_SPIN_US = SIM_SPIN_US = 0)")
        ctrl_file, sim_file = without_spin(Path(tmp))
        fc, sim, wall = fly(["--duration", f"{args.realtime_seconds:g}"], Path(tmp), ctrl_file=ctrl_file,
                            sim_file=sim_file)
        results["nospin_latency_us"] = fc["loop"]["latency_us"]
        results["nospin_roundtrip_us"] = sim.get("roundtrip_us")
        results["nospin_missed_deadline_fraction"] = sim["missed_deadlines"] / max(sim["steps"], 1)
    log("bare pymavlink echo floor, both ends busy-polling (as our defaults), and both sleeping")
    results["echo_floor_us"] = bench_echo_floor(spin=True)
    results["nospin_echo_floor_us"] = bench_echo_floor(spin=False)
    rt, rt0 = results["roundtrip_us"], results["nospin_roundtrip_us"]
    results["roundtrip_over_floor"] = (rt["p50"] / results["echo_floor_us"]["p50"]) if rt else None
    results["nospin_roundtrip_over_floor"] = (rt0["p50"] / results["nospin_echo_floor_us"]["p50"]) if rt0 else None
    results["machine"] = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                          "cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                          "pymavlink": getattr(pymavlink, "__version__", "?")}
    results["targets"] = target_verdicts(results)
    print_table(results)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        cli_args.write_text_atomically(args.json, json.dumps(results, indent=2))
    return 0


# The hard speed targets (README "Loop timing"): figure -> (statistic or None, "<=" / ">=", bound)
TARGETS = {
    "controller_step_us": [("p50", "<=", 20.0), ("p99", "<=", 60.0)],
    "plant_step_us": [("p50", "<=", 15.0)],
    "estimator_step_us": [("p50", "<=", 40.0)],
    "inprocess_realtime_factor": [(None, ">=", 20.0)],
    "lockstep_realtime_factor": [(None, ">=", 5.0)],
    "lockstep_ekf_realtime_factor": [(None, ">=", 5.0)],
    "latency_us": [("p99", "<=", 300.0)],
    "missed_deadline_fraction": [(None, "<=", 0.01)],
    "roundtrip_over_floor": [(None, "<=", 3.0)],
}


def target_verdicts(r: dict) -> dict:
    """figure -> 'met' / 'not met (...)' for each figure with a target."""
    out = {}
    for key, checks in TARGETS.items():
        v = r.get(key)
        if v is None:
            continue
        verdicts = []
        for stat, op, bound in checks:
            x = v[stat] if stat else v
            ok = x <= bound if op == "<=" else x >= bound
            verdicts.append(f"{stat + ' ' if stat else ''}{op} {bound:g}: {'met' if ok else 'NOT met'}")
        out[key] = "; ".join(verdicts)
    return out


def print_table(r: dict) -> None:
    def fmt(v):
        if isinstance(v, dict) and "p50" in v:
            return f"p50 {v['p50']:8.1f}  p99 {v['p99']:8.1f}  max {v['max']:9.1f}"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)
    verdicts = target_verdicts(r)
    print(f"\n{'figure':<30} {'value':<44} target")
    for key in ("controller_step_us", "controller_step_trn_us", "plant_step_us", "estimator_step_us",
                "inprocess_realtime_factor", "lockstep_realtime_factor", "lockstep_ekf_realtime_factor",
                "lockstep_wall_s", "latency_us", "realtime_compute_us", "roundtrip_us", "missed_deadline_fraction",
                "echo_floor_us", "roundtrip_over_floor", "realtime_rmse_position", "nospin_latency_us",
                "nospin_roundtrip_us", "nospin_missed_deadline_fraction", "nospin_echo_floor_us",
                "nospin_roundtrip_over_floor"):
        print(f"{key:<30} {fmt(r.get(key)):<44} {verdicts.get(key, '')}")
    m = r["machine"]
    print(f"{'machine':<30} {m['processor']}, {m['cpus']} cpus, Python {m['python']}, numpy {m['numpy']}, "
          f"pymavlink {m['pymavlink']}")


if __name__ == "__main__":
    sys.exit(main())
