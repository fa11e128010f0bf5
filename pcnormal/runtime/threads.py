"""How many CPU threads the network gets when the user names none (inference and training), and
the CPU's instruction-set flags (:func:`cpu_flags`, for the bf16 and build-cache decisions).

OpenMP teams wait for their slowest thread at every op, so a team larger than the cores other
jobs leave free runs far slower than a small one: on the project's 2-core machine, with a training
job on the other core, ``pcnormal estimate examples/torus.ply`` took 557 s with two threads
against 119 s with one, and a resumed training run with two threads took about 100 s a step
instead of 5 s.
"""
from __future__ import annotations

import functools
import os


def network_threads() -> int:
    """The CPUs this process may use, less those the 1-minute load average says other jobs keep
    busy (at least 1)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    try:
        busy = int(os.getloadavg()[0] + 0.5)
    except (AttributeError, OSError):
        busy = 0
    return max(1, min(cpus, cpus - busy))


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset:
    """The CPU's feature flags from /proc/cpuinfo (x86 ``flags``, Arm ``Features``); empty when
    unknown (not Linux)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith(("flags", "Features")):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()
