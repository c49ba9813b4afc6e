"""The import rules of the house (README "Layout"), checked on the source with ``ast``.

1. The pure cores, ``flightctl.control`` and ``flightctl.estimation``, import no I/O (``socket``,
   ``select``, ``time``, ``os``, ``sys``, ``subprocess``, ``threading``, ``pymavlink``) and none of
   flightctl's runtime (the loop, the transports, the link, the ground station, the modes, the
   guards, the log, the CLIs).
2. ``sim_bridge`` outside ``sim_bridge.harness`` imports nothing of ``flightctl.control`` (the
   vehicle emulator never loads the flight controller) and nothing of ``sim_bridge.harness``.
3. ``flightctl`` imports nothing of ``sim_bridge`` (the controller knows only its own model).
4. ``pymavlink`` is imported by ``flightctl.link`` only; everything else reaches MAVLink through it.
5. No import cycle among the packages' modules (module-level imports; a function may import late).

The checker runs on the package tree and, to show that it can fail, on small fixture trees that
break each rule once.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("flightctl", "sim_bridge")
IO_MODULES = ("socket", "select", "time", "os", "sys", "subprocess", "threading", "asyncio", "pymavlink")
RUNTIME = tuple(f"flightctl.{m}" for m in (
    "loop", "transport", "vehicle_io", "messages", "link", "signing", "gcs", "gcs_port", "modes", "guards",
    "flight_log", "cli", "params_cli", "missions"))
PURE_CORES = ("flightctl.control", "flightctl.estimation")
# (importer, imported) pairs allowed despite a rule, each with its reason
ALLOWED: dict[tuple[str, str], str] = {}


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, root: Path) -> list[tuple[str, int]]:
    """(absolute module imported, line) for every import statement of a module, relative
    imports resolved; ``from a import b`` counts as both ``a`` and ``a.b``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    nodes = [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]
    return list(imports_of_nodes(nodes, path, root))


def _within(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def violations(root: Path) -> list[str]:
    """Every import under ``root`` (which holds the packages) that breaks a rule, as
    'file:line: importer -> imported: rule'."""
    found = []
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            importer = module_name(path, root)
            for imported, line in imports_of(path, root):
                if (importer, imported) in ALLOWED:
                    continue
                rule = None
                if _within(importer, PURE_CORES) and (_within(imported, IO_MODULES) or _within(imported, RUNTIME)):
                    rule = "1: a pure core imports no I/O and no runtime"
                elif (_within(importer, ("sim_bridge",)) and not _within(importer, ("sim_bridge.harness",))
                      and _within(imported, ("flightctl.control", "sim_bridge.harness"))):
                    rule = "2: the vehicle emulator outside its harness imports no controller and no harness"
                elif _within(importer, ("flightctl",)) and _within(imported, ("sim_bridge",)):
                    rule = "3: flightctl imports nothing of sim_bridge"
                elif _within(imported, ("pymavlink",)) and importer != "flightctl.link":
                    rule = "4: pymavlink only through flightctl.link"
                if rule:
                    found.append(f"{path.relative_to(root)}:{line}: {importer} -> {imported}: rule {rule}")
    return found


def module_level_graph(root: Path) -> dict[str, set[str]]:
    """importer -> the package modules it imports at module level (function bodies excluded)."""
    modules = {module_name(p, root): p for package in PACKAGES for p in (root / package).rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
        targets = set()
        for node in top:
            for imported, _ in imports_of_nodes([node], path, root):
                while imported and imported not in modules:
                    imported = imported.rpartition(".")[0]
                if imported and imported != name and not name.startswith(imported + "."):
                    targets.add(imported)
        graph[name] = targets
    return graph


def imports_of_nodes(nodes, path: Path, root: Path):
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in nodes:
        if isinstance(node, ast.Import):
            yield from ((a.name, node.lineno) for a in node.names)
        else:
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            yield target, node.lineno
            yield from ((f"{target}.{a.name}", node.lineno) for a in node.names)


def import_cycles(root: Path) -> list[list[str]]:
    """The cycles of the module-level import graph (each once, as a list of modules)."""
    graph = module_level_graph(root)
    cycles, state = [], {}

    def visit(node, stack):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    return cycles


def test_the_house_keeps_its_import_rules():
    assert violations(ROOT) == []


def test_no_import_cycles():
    assert import_cycles(ROOT) == []


def test_the_cycle_finder_finds_a_cycle(tmp_path):
    (tmp_path / "flightctl").mkdir()
    (tmp_path / "flightctl" / "__init__.py").write_text("")
    (tmp_path / "flightctl" / "link.py").write_text("x = 1\nfrom flightctl.signing import load\n")
    (tmp_path / "flightctl" / "signing.py").write_text("from flightctl.link import LinkError\n")
    assert import_cycles(tmp_path) == [["flightctl.link", "flightctl.signing", "flightctl.link"]]


FIXTURES = {  # one file breaking one rule each: (path, source, the rule it breaks)
    "core_io": ("flightctl/control/bad.py", "import time\n", "rule 1"),
    "core_runtime": ("flightctl/control/bad.py", "from flightctl.loop import FlightLoop\n", "rule 1"),
    "core_relative": ("flightctl/control/bad.py", "from ..link import mavlink\n", "rule 1"),
    "sim_controller": ("sim_bridge/bad.py", "from flightctl.control.guidance import Guidance\n", "rule 2"),
    "sim_harness": ("sim_bridge/bad.py", "from .harness.runner import run_flight\n", "rule 2"),
    "controller_sim": ("flightctl/bad.py", "import sim_bridge.physics.plant\n", "rule 3"),
    "stray_pymavlink": ("sim_bridge/bad.py", "from pymavlink.dialects.v20 import common\n", "rule 4"),
}


@pytest.mark.parametrize("case", sorted(FIXTURES))
def test_the_checker_finds_each_kind_of_bad_import(tmp_path, case):
    for package in ("flightctl", "flightctl/control", "sim_bridge", "sim_bridge/harness"):
        (tmp_path / package).mkdir(parents=True, exist_ok=True)
        (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / "flightctl" / "link.py").write_text("from pymavlink.dialects.v20 import common\n")
    (tmp_path / "sim_bridge" / "harness" / "runner.py").write_text("from flightctl.control.quad import X\n")
    assert violations(tmp_path) == []  # the link and the harness are allowed what they do
    path, source, rule = FIXTURES[case]
    (tmp_path / path).write_text(source)
    found = violations(tmp_path)
    assert len(found) >= 1 and all(rule in v and path in v for v in found), found


@pytest.mark.e2e
def test_starting_the_vehicle_emulator_loads_no_controller():
    """At run time too: importing sim_bridge's program loads no controller module (the value types
    of flightctl.control.types, which the mission's trajectories produce, are not a controller)."""
    code = ("import sys, sim_bridge.cli; "
            "print(' '.join(m for m in sys.modules if m.startswith(('flightctl.control', 'sim_bridge.harness'))))")
    loaded = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert set(loaded.stdout.split()) <= {"flightctl.control", "flightctl.control.types"}, loaded.stdout
