"""The README's bad-input table, row by row: each command is run in a scratch directory that
holds the files the rows name; it must end with the row's exit status and a line containing the
row's message, print no traceback, and leave nothing new in the directory (no output file,
whole or half written).  The table is the test's only copy of the cases (README "Bad input")."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parent.parent
PROGRAMS = {"flightctl": ["-m", "flightctl.cli"], "sim_bridge": ["-m", "sim_bridge.cli"]}


def table_rows() -> list[tuple[str, str, int]]:
    """(command, message, exit status) of every row of README's "Bad input" table."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("\n## Bad input\n", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        m = re.fullmatch(r"\| `(.+?)` \| `(.+?)` \| (\d+) \|", line.strip())
        if m:
            rows.append((m.group(1), m.group(2), int(m.group(3))))
    return rows


ROWS = table_rows()


def scratch(tmp_path: Path) -> Path:
    """The files the table's rows name (README "Bad input")."""
    d = tmp_path / "scratch"
    d.mkdir()
    (d / "binary.params").write_bytes(bytes(range(128, 256)) * 2)
    (d / "nan.params").write_text("1\t1\tNDO_K1_Z\tnan\t9\n")
    (d / "sim.params").write_text("1\t200\tSIM_SEED\t1\t6\n")
    (d / "weak.params").write_text("1\t1\tMOT_T_MAX\t1.0\t9\n")
    (d / "empty.params").write_text("")
    (d / "columns.params").write_text("1\t1\tNDO_K1_Z\t3.0\n")
    (d / "below.csv").write_text("t,x,y,z\n0,0,0,-2\n5,0,0,-2\n")
    (d / "fast.csv").write_text("t,x,y,z\n0,0,0,1\n5,50000,0,1\n")
    (d / "huge.csv").write_text("t,x,y,z\n0,0,0,1e300\n8,0,0,1\n")
    (d / "binary.csv").write_bytes(bytes(range(128, 256)))
    (d / "bad.plan").write_text("{bad")
    (d / "long.csv").write_text("t,x,y,z\n0,0,0,2\n40,1,0,2\n1e80,1,0,2\n")
    (d / "short.csv").write_text("t,x,y,z\n0,0,0,2\n1e-200,1,0,2\n")
    (d / "skid.csv").write_text("t,x,y,z\n0,0,0,0\n20,5,0,0\n")
    (d / "binary.plan").write_bytes(bytes(range(128, 256)))
    (d / "deep.plan").write_text("[" * 100000 + "]" * 100000)
    (d / "home95.plan").write_text('{"fileType": "Plan", "mission": {"plannedHomePosition": [95, 8, 488], "items": '
                                   '[{"type": "SimpleItem", "command": 22, "frame": 3, "params": [0, 0, 0, 0, null, null, 5]}]}}')
    (d / "bad.toml").write_text("[campaign]\nseed = \n")
    (d / "open.key").write_bytes(os.urandom(32))
    (d / "open.key").chmod(0o644)
    (d / "existing_file").write_text("x")
    (d / "nonempty").mkdir()
    (d / "nonempty" / "a").write_text("")
    for name in ("campaigns", "params"):  # campaign specs name their parameter files relative to themselves
        (d / name).symlink_to(ROOT / name)
    return d


def listing(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*") if not p.is_relative_to(d / "campaigns")
            and not p.is_relative_to(d / "params")}


def test_the_table_has_at_least_30_rows_over_every_program():
    assert len(ROWS) >= 30
    programs = {command.split()[0] if command.split()[1] not in ("params", "campaign") else
                " ".join(command.split()[:2]) for command, _, _ in ROWS}
    assert {"flightctl", "flightctl params", "flightctl campaign", "sim_bridge"} <= programs
    assert any(p.startswith("tools/") for p in programs)


@pytest.mark.parametrize("command, message, status", ROWS, ids=[r[0] for r in ROWS])
def test_a_bad_input_is_one_clear_error(tmp_path, command, message, status):
    d = scratch(tmp_path)
    before = listing(d)
    words = shlex.split(command)
    program = PROGRAMS.get(words[0], [str(ROOT / words[0])])
    env = {**os.environ, "PX4_SITL_DIR": ""}
    proc = subprocess.run([sys.executable, *program, *words[1:]], cwd=d, capture_output=True, text=True,
                          timeout=60, env=env)
    err = proc.stderr
    assert proc.returncode == status, f"exit {proc.returncode}: {err}{proc.stdout}"
    assert "Traceback" not in err + proc.stdout, err
    lines = [line for line in err.splitlines() if message in line]
    assert lines, f"no line with {message!r} in:\n{err}"
    # beyond the line: only a parameter file's own lines, FILE:LINE or FILE: (params check's report)
    stray = [line for line in err.splitlines() if line.strip() and message not in line
             and not re.match(r"\S+:\d+: ", line) and "nothing applied" not in line
             and not any(line.startswith(f"{w}: ") for w in words[1:])]
    assert not stray, f"more than the one line:\n{err}"
    assert listing(d) == before, f"left behind: {listing(d) - before}"


def test_a_bundled_simulator_that_refuses_its_options_is_bad_input_and_nothing_is_flown(tmp_path):
    """A bad value after -- reaches sim_bridge, which refuses it (exit 2) before any sample:
    flightctl says so and exits 2 as well, without the summary of a flight that never happened
    (before: a 20-line summary ending vehicle_lost, exit 4)."""
    from ports import free_port
    proc = subprocess.run([sys.executable, "-m", "flightctl.cli", "--udp", str(free_port()), "--gcs", "0", "--with-sim",
                           "--lockstep", "--summary-json", str(tmp_path / "fc.json"), "--", "--sensors", "bogus"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "argument --sensors: invalid choice: 'bogus'" in proc.stderr and "nothing flown" in proc.stderr
    assert "flightctl summary" not in proc.stdout + proc.stderr and not (tmp_path / "fc.json").exists()
