"""Which parts of the fast training step to compile: an interleaved A/B in one process.

Two training steps on two copies of the model, one per set of compiled parts, take turns
(A B, B A, ...) on the same batch, so that the drift of a shared machine hits both alike; the
medians are compared. Parts: see ``pcnormal.fastpath.FastMambaHFit.PARTS``.

    python benchmarks/train_parts_ab.py --n 700 --batch 64 --rounds 8 \
        --a encode_net,pssm,heads --b encode_net,fusion,fitting,pssm,heads
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _patches import synthetic_patches  # noqa: E402

from pcnormal.fastpath import TrainStep  # noqa: E402
from pcnormal.models import build_model, load_weights  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="ours-l")
    ap.add_argument("--weights", default=None, help="weights file [default: random init]")
    ap.add_argument("--n", type=int, default=700)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--precision", default="bf16")
    ap.add_argument("--a", default="encode_net,pssm,heads")
    ap.add_argument("--b", default="encode_net,fusion,fitting,pssm,heads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    pos = synthetic_patches(args.batch, args.n).numpy().astype(np.float32)
    gt = np.tile(np.array([[0, 0, 1]], np.float32), (args.batch, 1))
    steps = {}
    for name, parts in (("A", args.a), ("B", args.b)):
        torch.manual_seed(0)
        net = (load_weights(args.weights) if args.weights
               else build_model(args.variant, patch_size=args.n)).train()
        opt = torch.optim.Adam(net.parameters(), lr=1e-6)
        steps[name] = TrainStep(net, opt, precision=args.precision, compile=True,
                                compiled_parts=tuple(p for p in parts.split(",") if p))
        t0 = time.perf_counter()
        steps[name](pos, gt)                                            # compiles
        print(f"{name} = {parts}: first step (compile) {time.perf_counter() - t0:.0f} s",
              flush=True)
        steps[name](pos, gt)
    times = {k: [] for k in steps}
    for r in range(args.rounds):
        for k in (("A", "B") if r % 2 == 0 else ("B", "A")):
            t0 = time.perf_counter()
            steps[k](pos, gt)
            times[k].append(time.perf_counter() - t0)
    med = {}
    for k, v in times.items():
        v = sorted(v)
        med[k] = v[len(v) // 2]
        print(f"{k}: median step {med[k]:.2f} s (min {v[0]:.2f}), "
              f"{args.batch / med[k]:.1f} patches/s")
    print(f"B / A speed: {med['A'] / med['B']:.2f}x")


if __name__ == "__main__":
    main()
