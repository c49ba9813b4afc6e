"""Parameters as files and over the MAVLink parameter protocol on a flying flightctl."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightctl.param_decls import default_params
from flightctl.params import ParamFileError
from sim_bridge.param_decls import default_sim_params
from ports import free_port

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parent.parent


def run(cmd, **kw):
    return subprocess.run([sys.executable, *cmd], cwd=ROOT, capture_output=True, text=True, timeout=60, **kw)


@pytest.mark.parametrize("factory", [default_params, default_sim_params])
def test_every_declaration_is_complete_and_its_default_in_range(factory):
    params = factory()
    assert len(params) > 10
    for p in params.decls:
        assert p.min <= p.default <= p.max, p.name
        assert p.unit.strip() and p.short.strip(), p.name
        assert len(p.name) <= 16 and p.name == p.name.upper()


@pytest.mark.e2e
def test_generated_files_are_in_step_with_the_declarations():
    proc = run(["tools/gen_params.py", "--check"])
    assert proc.returncode == 0, proc.stderr


def test_shipped_files_load_and_paper_file_is_the_paper_architecture():
    ctrl = default_params()
    ctrl.load(ROOT / "params" / "paper.params")
    assert ctrl["NDO_K1_Z"] == 200.0 and ctrl["NDO_GAMMA"] == 60.0 and ctrl["NDO_LAM1_PSI"] == 0.1
    sim = default_sim_params()
    sim.load(ROOT / "params" / "sim_paper.params")
    assert sim["SIM_MASS"] == 0.58 and sim["SIM_DRAG_C"] == 0.036


def test_a_saved_file_loads_back_identical(tmp_path):
    params = default_params()
    params.set("NDO_GAMMA", 1.8)
    params.set("GDN_KP_XY", 0.1 + 0.2)
    path = tmp_path / "tuned.params"
    params.save_qgc(path)
    again = default_params()
    again.load(path)
    assert again.as_dict() == params.as_dict()


def test_bad_file_is_rejected_with_file_line_and_changes_nothing(tmp_path):
    bad = tmp_path / "bad.params"
    bad.write_text("# header\n1\t1\tNDO_GAMMA\t5\t9\n1\t1\tNDO_K1_Z\t1e9\t9\n1\t1\tNO_SUCH\t1\t9\n1\t1\tNN_HIDDEN\t2.5\t6\n")
    params = default_params()
    before = params.as_dict()
    with pytest.raises(ParamFileError) as exc:
        params.load(bad)
    text = str(exc.value)
    for line in (3, 4, 5):
        assert f"{bad}:{line}:" in text
    assert f"{bad}:2:" not in text
    assert params.as_dict() == before


@pytest.mark.e2e
def test_params_cli_check_diff_export(tmp_path):
    ok = run(["-m", "flightctl.cli", "params", "check", "params/paper.params"])
    assert ok.returncode == 0 and "all valid" in ok.stdout
    bad = tmp_path / "bad.params"
    bad.write_text("NDO_GAMMA nan\n")
    proc = run(["-m", "flightctl.cli", "params", "check", str(bad)])
    assert proc.returncode == 1 and f"{bad}:1:" in proc.stderr
    exported = run(["-m", "flightctl.cli", "params", "export", "--format", "mavproxy"])
    assert exported.returncode == 0
    path = tmp_path / "exported.parm"
    path.write_text(exported.stdout)
    assert default_params().load_file(path) == default_params().as_dict()
    diff = run(["-m", "flightctl.cli", "params", "diff", str(path)])
    assert diff.returncode == 0 and diff.stdout.strip() == ""
    sim = run(["-m", "sim_bridge.cli", "params", "show", "SIM_DRAG_C"])
    assert sim.returncode == 0 and "s/m" in sim.stdout


# --- the MAVLink parameter protocol on a flying flightctl ------------------------------------



def _param_values(link, timeout=3.0, want=None):
    out = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for msg, _ in link.poll(0.05):
            if msg.get_type() in ("PARAM_VALUE", "STATUSTEXT"):
                out.append(msg)
        if want is not None and want(out):
            break
    return out


@pytest.mark.e2e
def test_ground_station_tunes_a_flying_controller(tmp_path):
    from flightctl.link import MavLink
    gcs_port = free_port()
    log = tmp_path / "log"
    proc = subprocess.Popen([sys.executable, "-m", "flightctl.cli", "--est", "odometry", "--udp", str(free_port()), "--with-sim",
                             "--mission", "hover", "--duration", "12", "--gcs", str(gcs_port), "--quiet",
                             "--log", str(log)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    declared = default_params()
    try:
        with MavLink.udp_client("127.0.0.1", gcs_port, source_system=255, source_component=190) as gcs:
            deadline = time.monotonic() + 20
            armed = False
            while time.monotonic() < deadline and not armed:  # wait until it flies
                gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 0))
                armed = any(m.get_type() == "HEARTBEAT" and m.base_mode & 128 for m, _ in gcs.poll(0.2))
            assert armed, "flightctl never reported armed"

            gcs.send(gcs.mav.param_request_list_encode(1, 1))
            values = _param_values(gcs, 5.0, want=lambda out: len({m.param_id for m in out if m.get_type() == "PARAM_VALUE"}) >= len(declared))
            listed = [m for m in values if m.get_type() == "PARAM_VALUE"]
            names = [m.param_id for m in listed]
            assert sorted(set(names)) == sorted(declared.names()) and len(names) == len(declared)
            assert {m.param_count for m in listed} == {len(declared)}
            assert sorted(m.param_index for m in listed) == list(range(len(declared)))

            gcs.send(gcs.mav.param_request_read_encode(1, 1, b"NDO_GAMMA", -1))
            by_name = [m for m in _param_values(gcs, 2.0, want=lambda o: o) if m.get_type() == "PARAM_VALUE"]
            assert by_name and by_name[0].param_id == "NDO_GAMMA" and by_name[0].param_value == pytest.approx(declared["NDO_GAMMA"], rel=1e-6)
            index = declared.index("GDN_KP_XY")
            gcs.send(gcs.mav.param_request_read_encode(1, 1, b"", index))
            by_index = [m for m in _param_values(gcs, 2.0, want=lambda o: o) if m.get_type() == "PARAM_VALUE"]
            assert by_index and by_index[0].param_id == "GDN_KP_XY" and by_index[0].param_index == index

            # a gain set in flight: echoed, and in effect from the next control step
            gcs.send(gcs.mav.param_set_encode(1, 1, b"NDO_DO_EN", 0.0, 6))
            echo = [m for m in _param_values(gcs, 2.0, want=lambda o: o) if m.get_type() == "PARAM_VALUE"]
            assert echo and echo[0].param_id == "NDO_DO_EN" and echo[0].param_value == 0.0

            # out of range: refused, the unchanged value echoed, with a reason
            gcs.send(gcs.mav.param_set_encode(1, 1, b"NDO_K1_Z", 1e9, 9))
            out = _param_values(gcs, 2.0, want=lambda o: {m.get_type() for m in o} >= {"PARAM_VALUE", "STATUSTEXT"})
            refused = [m for m in out if m.get_type() == "PARAM_VALUE"]
            assert refused and refused[0].param_value == pytest.approx(declared["NDO_K1_Z"], rel=1e-6)
            assert any(m.get_type() == "STATUSTEXT" for m in out)

            # unknown name: no change, a clear STATUSTEXT
            gcs.send(gcs.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, 9))
            out = _param_values(gcs, 2.0, want=lambda o: any(m.get_type() == "STATUSTEXT" for m in o))
            assert any(m.get_type() == "STATUSTEXT" and "NO_SUCH_PARAM" in m.text for m in out)
        code = proc.wait(timeout=60)
        assert code == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    notes = (log / "events.txt").read_text()
    t_change = float(notes.split("t=")[1].split()[0])
    import numpy as np
    data = np.genfromtxt(log / "controller.csv", delimiter=",", names=True)
    d_hat = np.abs(np.column_stack([data[f"d_hat_{c}"] for c in ("z", "phi", "theta", "psi")])).sum(axis=1)
    before, after = d_hat[data["t"] <= t_change + 1e-9], d_hat[data["t"] > t_change + 1e-9]
    assert len(after) > 0 and np.all(after == 0.0)       # off from the very next step
    assert np.any(before[-50:] != 0.0)                    # and it was on until then
    assert math.isfinite(t_change)


def test_repeated_params_files_load_in_order(tmp_path):
    """`flightctl --params A --params B`: a vehicle, then a sensor profile; the later file wins
    where both set a parameter, the earlier one stays where only it does."""
    from flightctl.cli import build_parser, prepare_flight
    vehicle, profile = tmp_path / "vehicle.params", tmp_path / "profile.params"
    vehicle.write_text("1\t1\tEKF2_GPS_P_NOISE\t0.3\t9\n1\t1\tEKF2_BARO_NOISE\t2.0\t9\n")
    profile.write_text("1\t1\tEKF2_GPS_P_NOISE\t0.05\t9\n")
    args = build_parser().parse_args(["--udp", "14999", "--params", str(vehicle), "--params", str(profile)])
    params, *_ = prepare_flight(args)
    assert params["EKF2_GPS_P_NOISE"] == pytest.approx(0.05) and params["EKF2_BARO_NOISE"] == pytest.approx(2.0)
    args = build_parser().parse_args(["--udp", "14999", "--params", str(profile), "--params", str(vehicle)])
    params, *_ = prepare_flight(args)
    assert params["EKF2_GPS_P_NOISE"] == pytest.approx(0.3)


def test_the_gazebo_sensor_profile_sets_only_the_estimator_noise():
    p = default_params()
    p.load(ROOT / "params" / "gazebo_sensors.params", compid=1)
    changed = {k for k, v in p.as_dict().items() if v != default_params()[k]}
    assert changed == {"EKF2_GPS_P_NOISE", "EKF2_GPS_V_NOISE", "EKF2_BARO_NOISE"}


def test_an_output_file_in_directories_still_to_be_made_is_written(tmp_path):
    """check_paths accepts an output file whose directories do not exist yet (make_parents):
    writing it makes them (a tool's --json after its whole run must not fail on that)."""
    from flightctl.cli_args import check_output_file, write_text_atomically
    target = tmp_path / "new" / "deeper" / "out.json"
    check_output_file("--json", target, make_parents=True)
    write_text_atomically(target, "{}")
    assert target.read_text() == "{}" and [p.name for p in target.parent.iterdir()] == ["out.json"]
