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
import time


#: seconds over which the CPUs' busy time is measured before choosing the threads, and for how
#: long a choice is reused (many small network calls in a row measure once)
BUSY_WINDOW = 0.2
REUSE_SECONDS = 5.0
_last: list = []            # [(monotonic time, threads)] of the last measurement


def network_threads() -> int:
    """The CPUs this process may use, less those other jobs keep busy now (at least 1).

    "Now" is the CPUs' busy time over :data:`BUSY_WINDOW` seconds (Linux ``/proc/stat``, this
    process's own time taken out), not the load average: a load average still counts a job that
    has just ended (it decays over a minute), so the second of two runs in a shell loop would
    get one thread after the first had used them all. Where ``/proc/stat`` cannot be read, the
    1-minute load average stands in."""
    if _last and time.monotonic() - _last[0][0] < REUSE_SECONDS:
        return _last[0][1]
    cpus = _allowed_cpus()
    busy = _busy_cpus(cpus, BUSY_WINDOW)
    if busy is None:
        try:
            busy = os.getloadavg()[0]
        except (AttributeError, OSError):
            busy = 0.0
    n = len(cpus)
    threads = max(1, min(n, n - int(busy + 0.5)))
    _last[:] = [(time.monotonic(), threads)]
    return threads


def worker_count(workers: int) -> int:
    """Threads for a ``workers`` argument as scipy takes it: -1 (or any negative) is every CPU
    this process may use, else at least 1."""
    return len(_allowed_cpus()) if int(workers) < 0 else max(1, int(workers))


def _allowed_cpus() -> list:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return list(range(os.cpu_count() or 1))


def _cpu_ticks(text: str) -> dict:
    """Per CPU of a ``/proc/stat`` text: (busy, total) clock ticks since boot (idle and iowait
    are not busy; guest time is already in user)."""
    out = {}
    for line in text.splitlines():
        name, _, rest = line.partition(" ")
        if not (name.startswith("cpu") and name[3:].isdigit()):
            continue
        ticks = [int(v) for v in rest.split()[:8]]     # user nice system idle iowait irq ...
        total = sum(ticks)
        out[int(name[3:])] = (total - sum(ticks[3:5]), total)
    return out


def _read_proc_stat() -> str:
    with open("/proc/stat", encoding="ascii") as fh:
        return fh.read()


def _busy_cpus(cpus, window: float):
    """How many of ``cpus`` other processes kept busy over ``window`` seconds (a float), or None
    where the CPUs' times cannot be read."""
    try:
        before, own0 = _cpu_ticks(_read_proc_stat()), _own_seconds()
        time.sleep(window)
        after, own1 = _cpu_ticks(_read_proc_stat()), _own_seconds()
        hz = os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, AttributeError):
        return None
    seen = [c for c in cpus if c in before and c in after]
    busy = sum(after[c][0] - before[c][0] for c in seen)
    total = sum(after[c][1] - before[c][1] for c in seen)
    if total <= 0 or not seen:
        return None
    elapsed = total / len(seen) / hz                  # seconds the window took, by the ticks
    return max(0.0, (busy / hz - (own1 - own0)) / elapsed)


def _own_seconds() -> float:
    times = os.times()
    return times.user + times.system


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
