"""glibc's default heap against pcnormal.runtime.heap.keep_freed_memory for inference: an
interleaved A/B.

The shipped Ours-L file estimates normals at the same queries of a synthetic torus under the two
heap policies in turn (A B, B A, ...), in one process, so that the drift of a shared machine hits
both alike. Per run it reports wall time, user and system CPU time and minor page faults
(getrusage), then the medians. glibc only (mallopt).

    python benchmarks/infer_heap_ab.py --queries 2000 --rounds 3 --threads 2
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _heap_ab import heap_ab  # noqa: E402

from pcnormal.shipped import resolve_weights  # noqa: E402
from pcnormal.estimators.inference import mambahfit_normals  # noqa: E402
from pcnormal.models import load_weights  # noqa: E402
from pcnormal.estimators.patches import build_index  # noqa: E402
from pcnormal.data.synthetic import torus  # noqa: E402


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
    heap_ab(run, args.rounds, args.queries, "queries")


if __name__ == "__main__":
    main()
