"""Pinning a real-time loop to CPUs (LOOP_CPU_MASK for flightctl, SIM_CPU_MASK for sim_bridge).

On a small machine the operating system often runs the flight controller and the simulator on the
same CPU: the simulator wakes flightctl with its sample and goes on running (its busy-poll for the
answer, SIM_SPIN_US) while flightctl computes that answer.  In real time at 250 Hz on this project's
2-core VM that adds about half to flightctl's latency (README "Loop timing").  Each program pins
only itself, at start, to the CPUs of its mask (bit i: CPU i, as ``taskset``'s masks); 0 leaves
the choice to the operating system.
"""
from __future__ import annotations

import os

MASK_BITS = 24  # a mask travels as a parameter value: below 2**24 (flightctl.params)


def cpus_of(mask: int) -> set[int]:
    """The CPUs a mask names (bit i: CPU i)."""
    return {i for i in range(MASK_BITS) if (int(mask) >> i) & 1}


def pin_to_cpus(mask: int, name: str) -> None:
    """Run this process on ``mask``'s CPUs only (nothing for 0); ValueError naming ``name`` when
    it cannot (the process's CPUs then unchanged)."""
    cpus = cpus_of(mask)
    if not cpus:
        return
    if not hasattr(os, "sched_setaffinity"):
        raise ValueError(f"{name} {mask}: this system cannot pin a process to a CPU (use 0)")
    try:
        os.sched_setaffinity(0, cpus)
    except OSError:
        raise ValueError(f"{name} {mask} (CPU {', '.join(map(str, sorted(cpus)))}): not CPUs this process"
                         f" may use ({os.cpu_count()} CPUs, numbered from 0; 0: any)") from None


def check_cpus(mask: int, name: str) -> None:
    """:func:`pin_to_cpus` tried and undone: ValueError naming ``name`` when this process cannot
    be pinned to ``mask``'s CPUs, the process's CPUs as they were either way."""
    if not cpus_of(mask) or not hasattr(os, "sched_setaffinity"):
        pin_to_cpus(mask, name)  # nothing to pin, or the error of a system without affinity
        return
    before = os.sched_getaffinity(0)
    try:
        pin_to_cpus(mask, name)
    finally:
        os.sched_setaffinity(0, before)
