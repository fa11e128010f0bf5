"""glibc's default heap against pcnormal.runtime.heap.keep_freed_memory: an interleaved A/B per \
training step.

One compiled training step takes turns under the two heap policies (A B, B A, ...) on the same
batch, in one process, so that the drift of a shared machine hits both alike. Per step it reports
wall time, user and system CPU time and minor page faults (getrusage), then the medians. glibc
only (mallopt); switching back to the defaults trims the heap, as a fresh process would start.

    python benchmarks/train_heap_ab.py --batch 32 --rounds 8       # one rank of the campaign
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _heap_ab import heap_ab  # noqa: E402
from _patches import synthetic_patches  # noqa: E402

from pcnormal.fastpath import TrainStep  # noqa: E402
from pcnormal.models import build_model  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="ours-l")
    ap.add_argument("--n", type=int, default=700)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--precision", default="fp32")
    args = ap.parse_args()
    torch.set_num_threads(1)
    pos = synthetic_patches(args.batch, args.n).numpy().astype(np.float32)
    gt = np.tile(np.array([[0, 0, 1]], np.float32), (args.batch, 1))
    torch.manual_seed(0)
    net = build_model(args.variant, patch_size=args.n).train()
    step = TrainStep(net, torch.optim.Adam(net.parameters(), lr=1e-6),
                     precision=args.precision, compile=True)
    step(pos, gt)                                                       # compiles
    step(pos, gt)
    heap_ab(lambda: step(pos, gt), args.rounds, args.batch, "patches")


if __name__ == "__main__":
    main()
