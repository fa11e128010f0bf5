"""Sweep the neighbourhood size k of the classical estimators on a PCPNet-layout benchmark.

Prints, per method and k, the paper's table row (unoriented RMSE in degrees per category, Avg = mean
of the six category means) measured on the first ``--max-queries`` .pidx points of every shape.
This is how ``DEFAULT_PCA_K`` and ``DEFAULT_JET_K`` in ``pcnormal/estimators/classical.py`` were
chosen::

    python benchmarks/classical_k_sweep.py /work/data/devbench --max-queries 1000
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from pcnormal.estimators.classical import jet_normals, pca_normals
from pcnormal.neighbours import build_tree

CATEGORIES = [
    ("None", "testset_no_noise.txt"),
    ("Low", "testset_low_noise.txt"),
    ("Med", "testset_med_noise.txt"),
    ("High", "testset_high_noise.txt"),
    ("Stripe", "testset_vardensity_striped.txt"),
    ("Grad", "testset_vardensity_gradient.txt"),
]


def rmse_deg(pred: np.ndarray, gt: np.ndarray) -> float:
    gt = gt / np.linalg.norm(gt, axis=1, keepdims=True)
    cos = np.abs(np.clip(np.sum(pred * gt, axis=1), -1.0, 1.0))
    ang = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    return float(np.sqrt(np.mean(ang**2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path)
    ap.add_argument("--max-queries", type=int, default=1000)
    ap.add_argument("--ks", default="12,20,30,50,70,100")
    ap.add_argument("--methods", default="pca,jet")
    ap.add_argument("--jet-order", type=int, default=2)
    args = ap.parse_args()
    ks = [int(s) for s in args.ks.split(",")]
    methods = args.methods.split(",")

    shapes = {}
    for _, lst in CATEGORIES:
        for name in (args.root / lst).read_text().split():
            shapes.setdefault(name, None)
    # results[method][k][shape] = rmse
    results = {m: {k: {} for k in ks} for m in methods}
    t0 = time.time()
    for name in shapes:
        pts = np.loadtxt(args.root / f"{name}.xyz", dtype=np.float64)
        gt = np.loadtxt(args.root / f"{name}.normals", dtype=np.float64)
        pidx = np.loadtxt(args.root / f"{name}.pidx",
                          dtype=np.int64).reshape(-1)[: args.max_queries]
        index = build_tree(pts)
        for k in ks:
            for m in methods:
                if m == "pca":
                    n = pca_normals(pts, k=k, query_idx=pidx, index=index)
                else:
                    n = jet_normals(pts, k=k, order=args.jet_order, query_idx=pidx, index=index)
                results[m][k][name] = rmse_deg(n, gt[pidx])
    print(f"# {len(shapes)} shapes, first {args.max_queries} pidx each, {time.time() - t0:.0f} s\n")
    print("| method | k | " + " | ".join(c for c, _ in CATEGORIES) + " | Avg |")
    print("|---|---|" + "---|" * (len(CATEGORIES) + 1))
    for m in methods:
        label = m if m == "pca" else f"jet{args.jet_order}"
        for k in ks:
            cats = []
            for _, lst in CATEGORIES:
                names = (args.root / lst).read_text().split()
                cats.append(np.mean([results[m][k][s] for s in names]))
            row = " | ".join(f"{c:.2f}" for c in cats)
            print(f"| {label} | {k} | {row} | {np.mean(cats):.2f} |")


if __name__ == "__main__":
    main()
