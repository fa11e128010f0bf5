"""glibc's default heap against pcnormal.heap.keep_freed_memory for inference: an interleaved A/B.

The shipped Ours-L file estimates normals at the same queries of a synthetic torus under the two
heap policies in turn (A B, B A, ...), in one process, so that the drift of a shared machine hits
both alike. Per run it reports wall time, user and system CPU time and minor page faults
(getrusage), then the medians. glibc only (mallopt).

    python benchmarks/infer_heap_ab.py --queries 2000 --rounds 3 --threads 2
"""
import argparse
import resource
import statistics
import sys
import time

import numpy as np
import torch

from pcnormal.estimate import resolve_weights
from pcnormal.heap import keep_freed_memory, restore_default_heap
from pcnormal.inference import mambahfit_normals
from pcnormal.models import load_weights
from pcnormal.patches import build_index
from pcnormal.synthetic import torus


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="ours-l")
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    pts, _ = torus(args.points, seed=0)
    index = build_index(pts)
    query = np.random.default_rng(0).choice(len(pts), args.queries, replace=False)
    net = load_weights(resolve_weights(args.variant, None), variant=args.variant)

    def run():
        return mambahfit_normals(pts, net, query_idx=query, index=index, compile=True)

    run()                                                               # compiles, warms up
    runs = {"default": [], "keep": []}
    for r in range(args.rounds):
        for name in (("default", "keep") if r % 2 == 0 else ("keep", "default")):
            if not (keep_freed_memory() if name == "keep" else restore_default_heap()):
                sys.exit("the heap policy did not apply (not glibc, or MALLOC_* is set)")
            a = resource.getrusage(resource.RUSAGE_SELF)
            t0 = time.perf_counter()
            run()
            wall = time.perf_counter() - t0
            b = resource.getrusage(resource.RUSAGE_SELF)
            runs[name].append((wall, b.ru_utime - a.ru_utime, b.ru_stime - a.ru_stime,
                               b.ru_minflt - a.ru_minflt))
            print(f"round {r} {name:7s} wall {wall:6.2f} s  user {runs[name][-1][1]:6.2f} s  "
                  f"sys {runs[name][-1][2]:5.2f} s  faults {runs[name][-1][3]}", flush=True)
    for name, v in runs.items():
        wall, user, sys_, faults = (statistics.median(x[i] for x in v) for i in range(4))
        print(f"{name}: median wall {wall:.2f} s ({args.queries / wall:.0f} queries/s), "
              f"user {user:.2f} s, sys {sys_:.2f} s, faults {faults:.0f}")


if __name__ == "__main__":
    main()
