"""The interleaved heap-policy A/B shared by train_heap_ab.py and infer_heap_ab.py: one piece of
work runs under glibc's default heap and under pcnormal.runtime.heap.keep_freed_memory in turns (A
B, B A, ...), in one process, so that the drift of a shared machine hits both alike."""
import resource
import statistics
import sys
import time
from typing import Callable

from pcnormal.runtime.heap import keep_freed_memory, restore_default_heap


def heap_ab(work: Callable[[], object], rounds: int, units: int, unit: str) -> None:
    """Run ``work`` 2 x ``rounds`` times, alternating the policies; print wall, user and system
    time and minor page faults (getrusage) per run, then the medians and ``units / wall``."""
    runs = {"default": [], "keep": []}
    for r in range(rounds):
        for name in (("default", "keep") if r % 2 == 0 else ("keep", "default")):
            if not (keep_freed_memory() if name == "keep" else restore_default_heap()):
                sys.exit("the heap policy did not apply (not glibc, or MALLOC_* is set)")
            a = resource.getrusage(resource.RUSAGE_SELF)
            t0 = time.perf_counter()
            work()
            wall = time.perf_counter() - t0
            b = resource.getrusage(resource.RUSAGE_SELF)
            runs[name].append((wall, b.ru_utime - a.ru_utime, b.ru_stime - a.ru_stime,
                               b.ru_minflt - a.ru_minflt))
            print(f"round {r} {name:7s} wall {wall:6.2f} s  user {runs[name][-1][1]:6.2f} s  "
                  f"sys {runs[name][-1][2]:5.2f} s  faults {runs[name][-1][3]}", flush=True)
    for name, v in runs.items():
        wall, user, sys_, faults = (statistics.median(x[i] for x in v) for i in range(4))
        print(f"{name}: median wall {wall:.2f} s ({units / wall:.1f} {unit}/s), "
              f"user {user:.2f} s, sys {sys_:.2f} s, faults {faults:.0f}")
