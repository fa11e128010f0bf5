"""Time and score ``orient(..., mode="mst")`` on closed shapes, clean and noisy, at 100k and 1M \
points.

Shapes (area-uniform samples with exact outward normals, fixed seeds):
  torus  R = 1, r = 0.4 (smooth, bbox diagonal 2.97)
  box    1 x 0.8 x 0.6 (six faces, sharp 90-degree edges and corners)
Noise: isotropic Gaussian, sigma = 0.6% of the bounding-box diagonal (the PCPNet "medium" level);
the reference normals stay those of the clean surface.

For each cloud the script estimates PCA normals (pcnormal's default k, and k = 18, a small
neighbourhood like the ones CGAL's examples use, which gives much noisier normals), scrambles their
signs, then times ``orient(points, normals, "mst")`` from scratch (the kd-tree build included;
wall-clock, and CPU seconds summed over threads, which is steadier on a shared machine) and reports:
  outward %  the fraction of points whose oriented normal agrees in sign with the true outward
             normal -- the global sign counts, so a perfectly consistent but inward result is 0%;
  flip-free %  the same, up to one global flip (pure consistency, what CGAL's figure measures).
The mean unoriented angle error of the input normals is shown too: where it is large, some normals
are nearly perpendicular to the surface and no sign is "right" for them.

Usage::

    python benchmarks/orient_bench.py                 # 100k and 1M (a few minutes)
    python benchmarks/orient_bench.py --sizes 100000  # quick
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from pcnormal.estimators.classical import DEFAULT_PCA_K, pca_normals
from pcnormal.neighbours import build_tree
from pcnormal.orientation.orient import DEFAULT_MST_K, orient
from pcnormal.data.synthetic import box, torus

SHAPES = {"torus": torus, "box": box}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100000,1000000")
    ap.add_argument("--shapes", default="torus,box")
    ap.add_argument("--pca-k", default=f"{DEFAULT_PCA_K},18", help="PCA neighbourhood sizes")
    ap.add_argument("--noise", type=float, default=0.006,
                    help="sigma as a fraction of the bbox diagonal")
    ap.add_argument("--k", type=int, default=DEFAULT_MST_K, help="mst graph neighbours")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    pca_ks = [int(s) for s in args.pca_k.split(",")]

    print(f"# orient mst benchmark: {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, numpy {np.__version__}; mst k = {args.k}\n")
    print("| shape | points | noise | PCA k | input error (°) | mst s | mst CPU s | outward % "
          "| flip-free % |")
    print("|---|---|---|---|---|---|---|---|---|")
    t_all = time.time()
    for name in args.shapes.split(","):
        for n in sizes:
            for noise in (0.0, args.noise):
                rng = np.random.default_rng(2024)
                p, gt = SHAPES[name](n, seed=rng)
                if noise:
                    diag = np.linalg.norm(p.max(axis=0) - p.min(axis=0))
                    p = p + rng.normal(scale=noise * diag, size=p.shape)
                index = build_tree(p)
                for k in pca_ks:
                    est = pca_normals(p, k=k, index=index)
                    err = np.degrees(np.arccos(np.clip(np.abs(np.sum(est * gt, axis=1)), 0, 1)))
                    est *= np.where(rng.random(n) < 0.5, -1.0, 1.0)[:, None]  # scramble signs
                    t, c = time.perf_counter(), time.process_time()
                    out = orient(p, est, "mst", k=args.k)
                    sec, cpu = time.perf_counter() - t, time.process_time() - c
                    ok = float(np.mean(np.sum(out * gt, axis=1) > 0))
                    label = f"{100 * noise:.1f}%" if noise else "clean"
                    print(f"| {name} | {n:,} | {label} | {k} | {err.mean():.1f} | {sec:.2f} | "
                          f"{cpu:.2f} | {100 * ok:.2f} | {100 * max(ok, 1 - ok):.2f} |", flush=True)
    print(f"\n# total {time.time() - t_all:.0f} s")


if __name__ == "__main__":
    main()
