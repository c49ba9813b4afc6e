"""Loop timing: the loop measures what it claims, real time keeps an absolute schedule, rates
must divide.  Bounds are loose on purpose (a busy 2-core machine); tools/bench.py has the numbers."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flightctl.link import MavLink
from flightctl.loop import FlightLoop, LoopOptions
from flightctl.missions import Truncated
from flightctl.loop_stats import RollingPercentiles
from flightctl.param_decls import default_params
from flightctl.trajectory import PaperTrajectory
from flightctl.vehicle_io import MavlinkVehicle
from sim_bridge.param_decls import default_sim_params
from sim_bridge.harness.runner import run_flight
from ports import free_port

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "params" / "paper.params"




def start_sim(port: int, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "--udp", str(port), "--quiet", *args],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def fly_in_process_loop(delay_s: float) -> dict:
    """flightctl's FlightLoop in this process against a real sim_bridge, 1 s of lockstep."""
    port = free_port()
    sim = start_sim(port, "--lockstep", "--duration", "1")
    params = default_params()
    params.load(PAPER)
    params.update({"FS_STATE_T": 0.2, "FS_LOST_T": 0.5,  # the simulator stops after 1 s: end soon after
                   "EST_SOURCE": 1})                   # on sim_bridge's ODOMETRY
    try:
        with MavLink.udp_client("127.0.0.1", port, expected_sysid=1) as link:
            loop = FlightLoop(MavlinkVehicle(link, lockstep=True), params.as_dict(), Truncated(PaperTrajectory(), 1.0),
                              LoopOptions(lockstep=True, rate_hz=250.0, quiet=True, artificial_delay_s=delay_s))
            return loop.run()
    finally:
        stop(sim)


def test_an_injected_compute_delay_shows_up_in_the_reported_latency():
    clean = fly_in_process_loop(0.0)
    delayed = fly_in_process_loop(0.003)
    assert clean["scored_steps"] == delayed["scored_steps"] == 250
    for key in ("compute_us", "latency_us"):
        assert delayed["loop"][key]["p50"] >= 3000.0 * 0.95  # histogram bins are 3.5 % wide
        assert delayed["loop"][key]["p50"] > clean["loop"][key]["p50"] + 2000.0
    # latency covers compute: receipt -> send is never shorter than the computation inside it
    assert delayed["loop"]["latency_us"]["p50"] >= delayed["loop"]["compute_us"]["p50"] * 0.95


def test_real_time_keeps_an_absolute_schedule(tmp_path):
    """A hover at 1 m for 3 s, its landing and disarm, at 1 kHz: every sample after the
    freewheeling start is stepped on a command, and the wall time is the simulated time, not
    simulated time plus the accumulated work of every step (what sleep(dt) pacing would give)."""
    fc_json, sim_json, plan = tmp_path / "fc.json", tmp_path / "sim.json", tmp_path / "hover.csv"
    plan.write_text("t,x,y,z\n0,0,0,1\n3,0,0,1\n")
    proc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim",
                           "--mission", str(plan), "--then", "land", "--gcs", "0", "--quiet", "--params", str(PAPER),
                           "--summary-json", str(fc_json), "--", "--summary-json", str(sim_json)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    fc, sim = json.loads(fc_json.read_text()), json.loads(sim_json.read_text())
    assert sim["mode"] == "realtime" and fc["scored_steps"] > 0.2 * 3000  # a loaded machine skips samples
    assert sim["commanded_steps"] == sim["steps"] - sim["freewheel_samples"]
    assert isinstance(sim["missed_deadlines"], int) and isinstance(fc["loop"]["missed_deadlines"], int)
    assert fc["loop"]["rate_hz"] > 200.0  # it acts on the newest sample; a loaded machine skips some
    simulated, stepping_wall = sim["duration_s"], sim["wall_s"]
    assert simulated <= stepping_wall < simulated * 1.1 + 1.0, (simulated, stepping_wall)
    assert sim["missed_deadlines"] < 0.5 * sim["steps"]  # loose: the figure itself is in tools/bench.py


def test_rates_that_do_not_divide_the_physics_rate_are_refused():
    with pytest.raises(ValueError, match="divide"):
        run_flight(default_params().as_dict(), default_sim_params().as_dict(), PaperTrajectory(),
                   control_rate_hz=300.0, duration=0.1)
    proc = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "--udp", str(free_port()), "--rate", "300"],
                          cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and "divide" in proc.stderr


def test_rolling_percentiles_match_numpy_within_a_bin():
    rng = np.random.default_rng(3)
    values = rng.lognormal(5.0, 0.7, 20000)
    stats = RollingPercentiles()
    start = time.perf_counter()
    for v in values:
        stats.add(float(v))
    per_add_us = (time.perf_counter() - start) / len(values) * 1e6
    s = stats.summary()
    p50, p99 = np.percentile(values, [50, 99])
    assert s["p50"] == pytest.approx(p50, rel=0.04)
    assert s["p99"] == pytest.approx(p99, rel=0.04)
    assert s["max"] == values.max()
    assert per_add_us < 50.0  # cheap enough for every control step (loose)


def test_the_loop_sleeps_until_the_spin_window_of_the_next_sample_and_polls_through_it():
    params = default_params()
    params.load(PAPER)
    values = params.as_dict()
    values["LOOP_SPIN_US"] = 300.0
    transport = SimpleNamespace(clock=time.monotonic, realtime=True, lockstep=False)
    loop = FlightLoop(transport, values, PaperTrajectory(), LoopOptions(rate_hz=1000.0, quiet=True))
    assert loop._wait_plan(5.0, 0.05) == (0.05, 0.0)  # no sample yet: plain sleep
    loop._next_sample_due = 10.0
    timeout, spin = loop._wait_plan(9.999, 0.05)       # before the window: sleep until it opens
    assert spin == 0.0 and timeout == pytest.approx(0.0007)
    timeout, spin = loop._wait_plan(9.9998, 0.05)      # inside: busy-poll to its end
    assert timeout == 0.05 and spin == pytest.approx(0.0005)
    assert loop._wait_plan(10.001, 0.05) == (0.05, 0.0)  # past it (a late or lost sample): sleep
    loop.params["LOOP_SPIN_US"] = 0.0
    assert loop._wait_plan(9.9998, 0.05) == (0.05, 0.0)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this system")
def test_a_cpu_mask_pins_the_process_and_a_cpu_it_cannot_use_is_refused_by_name():
    """flightctl.cpu_affinity (LOOP_CPU_MASK, SIM_CPU_MASK): a process pinned by mask 1 runs on CPU 0
    only, even one started on another CPU; mask 0 changes nothing; a CPU it cannot use is a
    ValueError naming the parameter, and the process's CPUs stay as they were."""
    from flightctl.cpu_affinity import check_cpus, cpus_of, pin_to_cpus
    assert cpus_of(0) == set() and cpus_of(1) == {0} and cpus_of(0b1010) == {1, 3}
    code = ("import os; from flightctl.cpu_affinity import pin_to_cpus; before = os.sched_getaffinity(0); "
            "pin_to_cpus(0, 'LOOP_CPU_MASK'); assert os.sched_getaffinity(0) == before; "
            "pin_to_cpus(1, 'LOOP_CPU_MASK'); print(sorted(os.sched_getaffinity(0)))")
    last = max(os.sched_getaffinity(0))
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                          preexec_fn=lambda: os.sched_setaffinity(0, {last}))  # started elsewhere
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[0]"
    if os.cpu_count() > 23:
        pytest.skip("a machine with 24 CPUs or more: no CPU of a mask is beyond it")
    before = os.sched_getaffinity(0)
    beyond = 1 << 23  # CPU 23: more than this machine has
    with pytest.raises(ValueError, match=r"^SIM_CPU_MASK 8388608 \(CPU 23\): not CPUs this process may use"):
        check_cpus(beyond, "SIM_CPU_MASK")
    with pytest.raises(ValueError, match=r"^LOOP_CPU_MASK 8388608 "):
        pin_to_cpus(beyond, "LOOP_CPU_MASK")
    assert os.sched_getaffinity(0) == before


def test_bench_against_runs_each_tree_on_its_own_code_and_refuses_a_bad_revision(tmp_path):
    """tools/bench_against.py (issue 13's same-run comparison): against HEAD, one pair flies the
    paper's flight in this checkout and in a worktree of HEAD, each process checking that it
    imported its own tree's flightctl, and on a clean checkout the two RMSEs are the same to the
    bit (the same code, deterministic); the worktree is gone afterwards.  A revision that is not
    a commit is refused by name before any work (exit 2)."""
    tool = ROOT / "tools" / "bench_against.py"
    bad = subprocess.run([sys.executable, str(tool), "--against", "no-such-revision"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert "argument --against: 'no-such-revision' is not a commit" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
    out = tmp_path / "ab.json"
    proc = subprocess.run([sys.executable, str(tool), "--against", "HEAD", "--pairs", "1", "--step-seconds", "1",
                           "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["rmse_position"]["other"] == pytest.approx(0.0516318534, rel=1e-8)  # HEAD's paper flight, in process
    if "uncommitted" not in r["here"]:  # a clean checkout is HEAD: the same flight to the bit
        assert r["rmse_position"]["here"] == r["rmse_position"]["other"]
        assert "the same to the bit" in proc.stdout
    for key in ("us_per_simulated_ms", "controller_step_p50_us"):  # one pair: a figure from each tree
        here, other = r[key]["here"], r[key]["other"]
        assert len(here) == len(other) == 1 and all(math.isfinite(v) and v > 0 for v in here + other)
        assert r[key]["pair_ratios"] == [here[0] / other[0]]
    listed = subprocess.run(["git", "worktree", "list"], cwd=ROOT, capture_output=True, text=True).stdout
    assert "bench_against_" not in listed
