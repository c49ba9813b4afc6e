"""A real PX4 SITL on sim_bridge (tools/px4_sitl.py): only where a PX4 build is given
(PX4_SITL_DIR = a px4_sitl_default build directory); skipped, with the reason, elsewhere (CI).
PX4 binds UDP ports on every interface: PX4_SITL_ISOLATE=1 runs it in its own network namespace."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parent.parent
PX4 = os.environ.get("PX4_SITL_DIR")


def test_help_and_a_missing_build_are_one_line_errors():
    out = subprocess.run([sys.executable, "tools/px4_sitl.py", "--help"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0 and "--px4" in out.stdout
    env = {k: v for k, v in os.environ.items() if k not in ("PX4_SITL_DIR", "PX4_SITL_ISOLATE", "PX4_SITL_WRAP")}
    out = subprocess.run([sys.executable, "tools/px4_sitl.py"], cwd=ROOT, capture_output=True, text=True, env=env)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "PX4_SITL_DIR" in out.stderr
    out = subprocess.run([sys.executable, "tools/px4_sitl.py", "--px4", "/nonexistent"], cwd=ROOT, capture_output=True,
                         text=True, env=env)
    assert out.returncode == 2 and "not a PX4 SITL build" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.skipif(not PX4, reason="no PX4 build: set PX4_SITL_DIR to a px4_sitl_default build directory")
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_real_px4_boots_arms_takes_off_holds_lands_and_disarms(tmp_path, mode):
    cmd = [sys.executable, "tools/px4_sitl.py", "--px4", PX4, "--quiet", "--json", str(tmp_path / "r.json"),
           "--out", str(tmp_path / "run")]
    if mode == "realtime":
        cmd.append("--realtime")
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["hold_error_p95_m"] <= 0.5 and r["disarmed_by_itself"]


def test_ekf2_compare_never_reads_an_earlier_runs_results(tmp_path, monkeypatch):
    """tools/ekf2_compare.py run again into the same --out: a flight that fails this time is an
    error, not the earlier run's figures (its summaries removed before each flight; the earlier
    log directory removed too, which flightctl would refuse to overwrite)."""
    sys.path.insert(0, str(ROOT / "tools"))
    import ekf2_compare
    work = tmp_path / "flightctl_seed1"
    (work / "log").mkdir(parents=True)
    (work / "log" / "controller.csv").write_text("t,mode\n")
    (work / "summary.json").write_text("{}")
    (tmp_path / "px4_seed1.json").write_text("{}")
    seen = []

    def failing_run(cmd, **kwargs):
        seen.append((work / "log").exists())
        return subprocess.CompletedProcess(cmd, 1, "", "a flight that failed\n")
    monkeypatch.setattr(ekf2_compare.subprocess, "run", failing_run)
    args = ekf2_compare.argparse.Namespace(px4="/nonexistent", hold=1.0, alt=2.5, no_isolate=True, timeout=10, sensors="raw")
    with pytest.raises(RuntimeError, match="flightctl flight of seed 1 failed"):
        ekf2_compare.fly_flightctl(args, 1, tmp_path)
    with pytest.raises(RuntimeError, match="PX4 flight of seed 1 failed"):
        ekf2_compare.fly_px4(args, 1, tmp_path)
    assert seen == [False, False]  # flightctl got an empty --log directory to write


def test_ekf2_compare_takes_flightctls_latency_from_the_same_flight_without_its_log(tmp_path, monkeypatch):
    """tools/ekf2_compare.py flies flightctl twice: with --log (the estimate over the hold) and
    without it (the round trip); the second must be the same flight (its RMSE to the digit), and
    the table's round trip is the unlogged one's, the logged one kept beside it."""
    sys.path.insert(0, str(ROOT / "tools"))
    import ekf2_compare
    calls = []

    def fake_run(cmd, rmse_again, **kwargs):
        calls.append(cmd)
        logged = "--log" in cmd
        summary = Path(cmd[cmd.index("--summary-json") + 1])
        sim_summary = Path(cmd[len(cmd) - 1 - cmd[::-1].index("--summary-json") + 1])
        if logged:
            log = Path(cmd[cmd.index("--log") + 1])
            log.mkdir(parents=True)
            rows = ["t,mode,est_err_h,est_err_v,est_err_tilt_deg,est_err_heading_deg"]
            rows += [f"{0.1 * k:.1f},{'mission' if k else 'takeoff'},0.01,0.02,0.5,1.0" for k in range(40)]
            (log / "controller.csv").write_text("\n".join(rows) + "\n")
        summary.write_text(json.dumps({"rmse_position": 0.05 if logged else rmse_again, "end": "completed"}))
        sim_summary.write_text(json.dumps({"roundtrip_us": {"p50": 300.0 if logged else 200.0,
                                                            "p99": 700.0 if logged else 400.0}}))
        return subprocess.CompletedProcess(cmd, 0, "", "")

    args = ekf2_compare.argparse.Namespace(px4="/nonexistent", hold=1.0, alt=2.5, no_isolate=True, timeout=10, sensors="raw")
    monkeypatch.setattr(ekf2_compare.subprocess, "run", lambda cmd, **kw: fake_run(cmd, 0.05, **kw))
    r = ekf2_compare.fly_flightctl(args, 1, tmp_path / "same")
    assert len(calls) == 2 and "--log" in calls[0] and "--log" not in calls[1]
    at = calls[0].index("--log")
    expected = [a.replace("summary.json", "summary_unlogged.json") for a in calls[0][:at] + calls[0][at + 2:]]
    assert calls[1] == expected  # the same command, without the log, into summaries of its own
    assert (r["roundtrip_p50_us"], r["roundtrip_p99_us"]) == (200.0, 400.0)
    assert (r["roundtrip_logged_p50_us"], r["roundtrip_logged_p99_us"]) == (300.0, 700.0)
    monkeypatch.setattr(ekf2_compare.subprocess, "run", lambda cmd, **kw: fake_run(cmd, 0.0500001, **kw))
    with pytest.raises(RuntimeError, match="not the same flight"):
        ekf2_compare.fly_flightctl(args, 1, tmp_path / "other")
