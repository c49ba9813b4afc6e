"""The test layers and the suite's hygiene.

Layers (pytest markers, ``pytest -m "not e2e"`` runs the fast ones):
  unit         one module or function, no process started
  physics      physical facts of the plant, the sensors, the wind and the noise
  closed_loop  in-process flights of the controller on the simulation (the harness)
  e2e          real processes: flightctl and sim_bridge over MAVLink, the command lines

Hygiene: nothing in the code under test may use or change numpy's global random state (every
generator is passed in, seeded); a session fixture checks it is untouched at the end.
"""
from __future__ import annotations

import numpy as np
import pytest

LAYERS = {
    "unit": "one module or function, no process started",
    "physics": "physical facts of the plant, sensors, wind and noise",
    "closed_loop": "in-process flights on the simulation",
    "e2e": "real processes over MAVLink and the command lines",
}


def pytest_configure(config):
    for name, text in LAYERS.items():
        config.addinivalue_line("markers", f"{name}: {text}")


def pytest_collection_modifyitems(config, items):
    """Every test belongs to a layer: its module's mark, or its own (an e2e test in a unit
    module carries ``e2e``, so ``-m "not e2e"`` leaves it out)."""
    for item in items:
        if not any(m.name in LAYERS for m in item.iter_markers()):
            raise pytest.UsageError(f"{item.nodeid}: no test layer mark ({', '.join(LAYERS)})")


@pytest.fixture(scope="session", autouse=True)
def numpy_global_random_state_untouched():
    before = np.random.get_state()
    yield
    after = np.random.get_state()
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:], \
        "something used numpy's global random generator"
