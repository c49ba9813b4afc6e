"""The harness's free loopback ports (sim_bridge.harness.ports), for the tests."""
from sim_bridge.harness.ports import free_port  # noqa: F401
