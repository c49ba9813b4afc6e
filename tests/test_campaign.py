"""Monte Carlo campaigns (sim_bridge.harness.campaign): spec validation, seed derivation and order
independence, resume after an interruption, and small campaigns on Dask (a LocalCluster the
command starts, and an existing cluster through --scheduler)."""
import csv
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flightctl.param_decls import default_params
from sim_bridge.harness import campaign
from sim_bridge.harness.campaign_run import ResultStore, fly
from sim_bridge.harness.campaign_inputs import SpecError, sim_seed, unit_samples
from sim_bridge.harness.campaign_plan import plan
from sim_bridge.harness.campaign_spec import load_spec

pytestmark = pytest.mark.closed_loop

ROOT = Path(__file__).resolve().parent.parent
PARAMS = ROOT / "params/paper.params"
SIM_PARAMS = ROOT / "params/sim_paper.params"

# 10 samples x 2 variants = 20 short flights (2 s at 250 Hz: about 0.15 s of CPU each)
SPEC = f"""
variants = ["full", "pid"]

[campaign]
name = "ci"
seed = 1234

[flight]
params = "{PARAMS}"
sim_params = "{SIM_PARAMS}"
trajectory = "paper"
trajectory_options = {{ z0 = 2.0 }}
duration = 2.0
control_rate_hz = 250

[sampling]
samples = 10
method = "lhs"

[inputs]
wind_model = "dryden"
wind_speed = {{ grid = [0.0, 4.0, 8.0, 12.0, 16.0] }}
wind_toward_deg = {{ uniform = [0, 360] }}
turbulence = {{ choice = ["light", "moderate"] }}
mass_factor = {{ normal = [1.0, 0.1], min = 0.8, max = 1.2 }}
drag_factor = {{ uniform = [0.7, 1.3] }}
offset_x_m = {{ normal = [0.0, 0.05], min = -0.2, max = 0.2 }}
SIM_NOISE_EN = 1

[metrics]
failure = {{ max_error = 0.5 }}

[report]
worst = 1
"""


def write_spec(tmp_path, text=SPEC, name="spec.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def edited(old, new, text=SPEC):
    assert old in text, old
    return text.replace(old, new)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --- spec validation -----------------------------------------------------------------------------
BAD_SPECS = [
    (("samples = 10", "sample = 10"), "sampling.sample: unknown key; did you mean 'samples'?"),
    (("[report]", "[reports]"), "reports: unknown key"),
    (("wind_toward_deg = {", "wind_sped = 3.0\nwind_toward_deg = {"),
     "inputs.wind_sped: unknown input; did you mean 'wind_speed'?"),
    (("uniform = [0.7, 1.3]", "uniform = [1.3, 0.7]"), "inputs.drag_factor.uniform: impossible range"),
    (("uniform = [0.7, 1.3]", "uniform = [-0.5, 1.3]"),
     "inputs.drag_factor: impossible range: uniform(-0.5, 1.3) reaches -0.5"),
    (("[0.0, 4.0, 8.0, 12.0, 16.0]", "[-4.0, 4.0]"), "inputs.wind_speed: impossible range"),
    ((", min = 0.8, max = 1.2", ""), "inputs.mass_factor: impossible range"),
    (("min = 0.8, max = 1.2", "min = 1.2, max = 0.8"), "inputs.mass_factor: impossible range"),
    (("[1.0, 0.1]", "[1.0, 0.0]"), "inputs.mass_factor.normal: std must be > 0"),
    (("choice = [\"light\", \"moderate\"]", "choice = [\"light\", \"stormy\"]"),
     "inputs.turbulence: 'stormy' is not allowed"),
    (("SIM_NOISE_EN = 1", "SIM_SEED = 3"), "inputs.SIM_SEED: not an input"),
    (("SIM_NOISE_EN = 1", "SIM_NOISE_EN = { uniform = [0, 1] }"),
     "inputs.SIM_NOISE_EN: an integer parameter takes choice or grid values"),
    (("SIM_NOISE_EN = 1", "SIM_DRAG_C = { uniform = [0.0, 2.0] }"),
     "inputs.SIM_DRAG_C: impossible range: uniform(0.0, 2.0) reaches 2.0, but the value must be at most 1.0"),
    (("{ normal = [1.0, 0.1], min = 0.8, max = 1.2 }", "{ uniform = [30.0, 40.0] }"),
     "gives SIM_MASS: value"),  # mass_factor x 0.58 kg above SIM_MASS's 20 kg
    (("wind_model = \"dryden\"", "wind_model = \"gust\"\ngust_period_s = 1.0\ngust_length_s = 2.0"),
     "inputs: sample 0 (wind_model = gust, "),
    (("samples = 10", "samples = 4"), "sampling.samples: 4 samples cannot cover the 5 grid points"),
    (("method = \"lhs\"", "method = \"sobol\""), "sampling.method: 'sobol' is not one of random, lhs"),
    (("variants = [\"full\", \"pid\"]", "variants = [\"full\", \"pidd\"]"),
     "variants.pidd.variant: unknown controller variant 'pidd'"),
    (("variants = [\"full\", \"pid\"]", "[variants]\nfast = { variant = \"full\", set = { GDN_KP_XY = 500.0 } }"),
     "variants.fast.set:"),
    (("control_rate_hz = 250", "control_rate_hz = 300"), "flight.control_rate_hz: control rate 300 Hz does not divide"),
    (("control_rate_hz = 250", "control_rate_hz = 100"), "flight.control_rate_hz: expected 170"),
    (("seed = 1234", "seed = -1"), "campaign.seed: expected an integer >= 0"),
    (("failure = {", "summary = [\"rmse_pos\"]\nfailure = {"), "metrics.summary: 'rmse_pos' is not one of"),
    (("name = \"ci\"", "name = \"ci\"\nvariants = [\"full\"]"), "campaign.variants: unknown key; variants belongs at the top level"),
    ((f"params = \"{PARAMS}\"", "params = \"no/such.params\""), "flight.params"),
    (("variants = [\"full\", \"pid\"]", "[variants]\nx = { controller = \"px4\" }"),
     "variants.x.controller: 'px4' is not one of ndo, px4_pid"),
    (("variants = [\"full\", \"pid\"]", "[variants]\nx = { controller = \"px4_pid\", px4_gains = \"best\" }"),
     "variants.x.px4_gains: 'best' is not one of"),
    (("variants = [\"full\", \"pid\"]", "[variants]\nx = { variant = \"full\", px4_gains = \"px4\" }"),
     "variants.x.px4_gains: only for controller"),
    (("variants = [\"full\", \"pid\"]", "[variants]\nx = { variant = \"full\", set = { LOOP_RATE_HZ = 500.0 } }"),
     "variants.x.set.LOOP_RATE_HZ: flight.control_rate_hz sets the loop rate"),
]


@pytest.mark.parametrize("change, message", BAD_SPECS)
def test_bad_spec_fails_with_file_and_key_before_any_flight(tmp_path, capsys, change, message):
    path = write_spec(tmp_path, edited(*change))
    with pytest.raises(SpecError) as error:
        plan(load_spec(path))
    assert str(error.value).startswith(f"{path}: ")
    assert message in str(error.value)
    out = tmp_path / "out"
    assert campaign.main([str(path), "--out", str(out)]) == campaign.EXIT_SPEC
    assert message in capsys.readouterr().err
    assert not out.exists()  # nothing flown, nothing written


def test_toml_syntax_error_names_the_file(tmp_path):
    path = write_spec(tmp_path, SPEC + "\n[broken\n")
    with pytest.raises(SpecError, match=f"{path}: TOML syntax"):
        load_spec(path)


def test_example_specs_check():
    envelope = load_spec(ROOT / "campaigns/envelope.toml")
    flights, _ = plan(envelope)
    assert len(flights) >= 500
    assert {f.variant: (f.controller, f.ctrl["NDO_NN_EN"], f.ctrl["TRN_EN"]) for f in flights} == {
        "paper": ("ndo", 1, 0), "pid": ("ndo", 0, 0), "trans": ("ndo", 1, 1), "px4_pid": ("px4_pid", 1, 0)}
    # the flight's control rate is the rate every controller is told (TRN_RATE_HZ divides it)
    assert {f.ctrl["LOOP_RATE_HZ"] for f in flights} == {f.control_rate_hz for f in flights} == {250}
    speeds = sorted({f.inputs["wind_speed"] for f in flights})
    assert speeds[0] == 0.0 and speeds[-1] == 12.0
    search = load_spec(ROOT / "campaigns/guidance_gain_search.toml")
    flights, gains = plan(search, tune=True)
    assert set(gains) >= {"base"} and len(gains) == search.tune.candidates + 1
    assert {f.ctrl["GDN_KP_XY"] for f in flights if f.variant == "base"} == {4.0}
    # --samples / --candidates: a smaller run of the same spec, with its own fingerprint
    small = load_spec(ROOT / "campaigns/guidance_gain_search.toml", samples=4, candidates=2)
    flights, gains = plan(small, tune=True)
    assert len(gains) == 3 and len(flights) == 3 * 4
    assert small.fingerprint("tune") != search.fingerprint("tune")
    assert len(plan(load_spec(ROOT / "campaigns/envelope.toml", samples=13))[0]) == 4 * 13


# --- seeds and order independence ------------------------------------------------------------------
def test_seed_derivation_is_documented_formula():
    for i in (0, 1, 17):
        expect = np.random.SeedSequence(99, spawn_key=(i, 1)).generate_state(1)[0] % 1_000_001
        assert sim_seed(99, i) == expect
    assert len({sim_seed(99, i) for i in range(200)}) > 195
    assert sim_seed(99, 3) != sim_seed(100, 3)


def test_every_variant_flies_the_same_disturbances(tmp_path):
    flights, _ = plan(load_spec(write_spec(tmp_path)))
    by_sample = {}
    for f in flights:
        by_sample.setdefault(f.sample, []).append(f)
    for pair in by_sample.values():
        a, b = pair
        assert a.variant != b.variant
        assert (a.inputs, a.sim, a.wind_options, a.sim_seed, a.initial_offset) == \
               (b.inputs, b.sim, b.wind_options, b.sim_seed, b.initial_offset)
    # grid inputs cycle: sample i takes grid point i mod 5
    assert [by_sample[i][0].inputs["wind_speed"] for i in range(10)] == [0.0, 4.0, 8.0, 12.0, 16.0] * 2


def test_inputs_are_a_pure_function_of_spec_and_index(tmp_path):
    spec = load_spec(write_spec(tmp_path))
    first, _ = plan(spec)
    again, _ = plan(load_spec(write_spec(tmp_path, name="copy.toml")))
    assert [(f.key, f.inputs, f.sim, f.wind_options) for f in first] == \
           [(f.key, f.inputs, f.sim, f.wind_options) for f in again]
    # random sampling: sample i does not depend on how many samples there are
    dists = spec.inputs
    short = unit_samples(dists, 10, "random", 5)
    long = unit_samples(dists, 40, "random", 5)
    assert long[:10] == short
    # Latin hypercube: each non-grid input has exactly one sample in each of the n strata
    rows = unit_samples(dists, 10, "lhs", 5)
    strata = sorted(int((r["drag_factor"] - 0.7) / 0.06) for r in rows)
    assert strata == list(range(10))


def test_results_do_not_depend_on_order(tmp_path):
    flights, _ = plan(load_spec(write_spec(tmp_path)))
    chosen = [flights[0], flights[3], flights[12], flights[17]]
    forward = {f.key: fly(f)["metrics"] for f in chosen}
    backward = {f.key: fly(f)["metrics"] for f in reversed(chosen)}
    assert forward == backward
    assert len({m["rmse_position"] for m in forward.values()}) == 4


# --- results file ------------------------------------------------------------------------------------
def test_result_store_resumes_and_drops_a_cut_line(tmp_path):
    path = tmp_path / "results.jsonl"
    header = {"fingerprint": "abc", "campaign": "t"}
    store = ResultStore(path, header)
    for i in range(3):
        store.add({"variant": "v", "sample": i, "metrics": {}})
    store.close()
    with open(path, "a") as f:
        f.write('{"variant": "v", "sample": 3, "metr')  # killed mid-line
    again = ResultStore(path, header)
    assert sorted(again.done) == ["v/0", "v/1", "v/2"] and again.dropped == 1
    again.add({"variant": "v", "sample": 3, "metrics": {}})
    again.close()
    lines = path.read_text().splitlines()
    assert len(lines) == 5 and all(json.loads(line) for line in lines)
    with pytest.raises(RuntimeError, match="another spec"):
        ResultStore(path, {"fingerprint": "other"})


# --- campaigns on Dask ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The 20-flight campaign on the LocalCluster the command starts (2 worker processes)."""
    tmp = tmp_path_factory.mktemp("reference")
    spec = write_spec(tmp)
    out = tmp / "out"
    started = time.monotonic()
    code = campaign.main([str(spec), "--out", str(out), "--workers", "2", "--quiet"])
    return {"code": code, "spec": spec, "out": out, "wall": time.monotonic() - started}


@pytest.fixture(scope="module")
def cluster():
    """An existing Dask cluster (scheduler + 2 worker processes on loopback) for --scheduler."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", silence_logs=40) as c:
        yield c


def test_local_cluster_campaign(reference, tmp_path):
    assert reference["code"] == 0
    out = reference["out"]
    rows = read_csv(out / "flights.csv")
    assert len(rows) == 20
    assert [(r["variant"], int(r["sample"])) for r in rows] == \
           [(v, i) for v in ("full", "pid") for i in range(10)]
    assert {"wind_speed", "mass_factor", "rmse_position", "rmse_xi", "max_error",
            "saturation_fraction", "diverged", "touchdown_speed", "failed"} <= set(rows[0])
    summary = read_csv(out / "summary.csv")
    assert [r["variant"] for r in summary] == ["full", "pid"]
    assert {"failure_rate", "rmse_position_median", "rmse_position_p95", "rmse_position_max"} <= set(summary[0])
    for name in ("rmse_distributions.png", "envelope.png", "worst_flights.png", "summary.md"):
        assert (out / name).stat().st_size > 1000 or name == "summary.md"
    # failure rate: the 16 m/s samples leave the 0.5 m tube, the calm ones do not
    by_speed = {}
    for r in rows:
        by_speed.setdefault(float(r["wind_speed"]), []).append(r["failed"] == "1")
    assert not any(by_speed[0.0]) and all(by_speed[16.0])
    # placement independence: each row equals the same flight flown here, in this process
    flights, _ = plan(load_spec(reference["spec"]))
    for f in (flights[2], flights[15]):
        local = fly(f)["metrics"]
        row = next(r for r in rows if r["variant"] == f.variant and int(r["sample"]) == f.sample)
        assert float(row["rmse_position"]) == local["rmse_position"]
        assert float(row["max_error"]) == local["max_error"]


def test_local_cluster_listens_on_loopback_only():
    """The LocalCluster the command starts (scheduler, its HTTP routes, workers) binds 127.0.0.1."""
    import os

    import psutil

    from sim_bridge.harness.campaign_run import dask_client

    with dask_client(None, 1, log=lambda *a: None):
        me = psutil.Process(os.getpid())
        pids = {me.pid} | {c.pid for c in me.children(recursive=True)}
        bound = {c.laddr.ip for c in psutil.net_connections("inet")
                 if c.pid in pids and c.status == psutil.CONN_LISTEN}
    assert bound == {"127.0.0.1"}


def test_existing_scheduler_gives_the_same_table(reference, cluster, tmp_path):
    out = tmp_path / "out"
    code = campaign.main([str(reference["spec"]), "--out", str(out), "--scheduler",
                          cluster.scheduler_address, "--quiet", "--no-figures"])
    assert code == 0
    for name in ("flights.csv", "summary.csv"):
        assert (out / name).read_bytes() == (reference["out"] / name).read_bytes()
    assert len(cluster.scheduler_info["workers"]) == 2  # the command left the cluster running


def test_resume_after_limit_and_a_cut_line(reference, cluster, tmp_path):
    out = tmp_path / "out"
    args = [str(reference["spec"]), "--out", str(out), "--scheduler", cluster.scheduler_address,
            "--quiet", "--no-figures"]
    assert campaign.main(args + ["--limit", "7"]) == 0
    results = out / "results.jsonl"
    assert len(results.read_text().splitlines()) == 1 + 7
    assert not (out / "flights.csv").exists()
    with open(results, "a") as f:
        f.write('{"variant": "full", "sample"')  # a kill in the middle of a write
    assert campaign.main(args) == 0
    lines = results.read_text().splitlines()
    assert len(lines) == 1 + 20 and len({(json.loads(x)["variant"], json.loads(x)["sample"])
                                         for x in lines[1:]}) == 20
    for name in ("flights.csv", "summary.csv"):
        assert (out / name).read_bytes() == (reference["out"] / name).read_bytes()
    # a changed spec does not resume someone else's results
    changed = write_spec(tmp_path, edited("seed = 1234", "seed = 1235"), name="changed.toml")
    assert campaign.main([str(changed), "--out", str(out), "--scheduler", cluster.scheduler_address,
                          "--quiet"]) == campaign.EXIT_SPEC


def test_results_carry_the_code_version_and_a_mix_is_reported(reference, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(reference["out"], out)
    lines = (out / "results.jsonl").read_text().splitlines()
    [code] = {json.loads(x)["code"] for x in lines[1:]}
    # a hash of the modules that flew (before 2026-12-24 it hashed no file at all: sha256 of nothing)
    assert code != hashlib.sha256(b"").hexdigest()[:12]
    row = json.loads(lines[3])
    row["code"] = "0123456789ab"  # as if flown by a worker with other code
    lines[3] = json.dumps(row)
    (out / "results.jsonl").write_text("\n".join(lines) + "\n")
    assert campaign.main([str(reference["spec"]), "--out", str(out), "--quiet", "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "warning: the stored flights were flown by 2 versions of the code" in err
    assert "1 by 0123456789ab" in err


def test_changed_threshold_rewrites_the_report_without_flying(reference, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(reference["out"], out)
    stored = (out / "results.jsonl").read_text()
    spec = write_spec(tmp_path, edited("failure = { max_error = 0.5 }", "failure = { max_error = 0.3 }"))
    # every flight is stored and no figure is asked for: no cluster is even started
    assert campaign.main([str(spec), "--out", str(out), "--quiet", "--no-figures"]) == 0
    assert (out / "results.jsonl").read_text() == stored
    before = sum(r["failed"] == "1" for r in read_csv(reference["out"] / "flights.csv"))
    after = sum(r["failed"] == "1" for r in read_csv(out / "flights.csv"))
    assert after > before


@pytest.mark.e2e
def test_interrupted_command_resumes(reference, cluster, tmp_path):
    """SIGINT to the real command's process group while it flies, as a terminal's Ctrl-C sends it:
    it stops cleanly (its LocalCluster closed, no worker's traceback), and the same command started
    again finishes with the same table."""
    out = tmp_path / "out"
    results = out / "results.jsonl"
    cmd = [sys.executable, "-m", "sim_bridge.harness.campaign", str(reference["spec"]), "--out", str(out),
           "--workers", "1", "--quiet", "--no-figures"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            # at the first stored flight (a flight takes about 0.15 s here: the margin is the rest)
            if results.exists() and len(results.read_text().splitlines()) >= 1 + 1:
                break
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)  # the driver and its worker processes, as Ctrl-C does
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == campaign.EXIT_INTERRUPTED, err
    assert "run the same command again to resume" in err and "Traceback" not in err, err
    stored = len(results.read_text().splitlines()) - 1
    assert 1 <= stored < 20
    assert campaign.main([str(reference["spec"]), "--out", str(out), "--scheduler",
                          cluster.scheduler_address, "--quiet", "--no-figures"]) == 0
    for name in ("flights.csv", "summary.csv"):
        assert (out / name).read_bytes() == (reference["out"] / name).read_bytes()


def test_gain_search_writes_best_params(reference, cluster, tmp_path):
    text = SPEC.replace("samples = 10", "samples = 5") + """
[tune]
variant = "full"
method = "grid"
metric = "rmse_position"
statistic = "p95"
[tune.gains]
GDN_KP_XY = { grid = [2.0, 8.0] }
"""
    spec = write_spec(tmp_path, text)
    out = tmp_path / "out"
    code = campaign.main([str(spec), "--tune", "--out", str(out), "--scheduler",
                          cluster.scheduler_address, "--quiet"])
    assert code == 0
    ranked = read_csv(out / "tune.csv")
    assert {r["candidate"] for r in ranked} == {"base", "c0", "c1"}
    assert [int(r["rank"]) for r in ranked] == [1, 2, 3]
    best = ranked[0]
    values = [float(r["rmse_position_p95"]) for r in ranked]
    assert values == sorted(values)
    params = default_params()
    params.load(out / "best.params")
    assert params["GDN_KP_XY"] == float(best["GDN_KP_XY"])
    text = (out / "best.params").read_text()
    assert f"flightctl campaign {spec} --tune" in text and "ranked by the p95 of rmse_position" in text
    assert (out / "tune.png").stat().st_size > 1000


@pytest.mark.e2e
def test_help_says_what_it_does():
    out = subprocess.run([sys.executable, "-m", "flightctl.cli", "campaign", "--help"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert "Monte Carlo campaigns" in out.stdout and "--scheduler" in out.stdout
    assert "wind_speed" in out.stdout and "SeedSequence" in out.stdout
