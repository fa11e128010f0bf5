"""Write the example clouds shipped in examples/ (deterministic; run from the repo root).

torus.ply: 6,000 points on a torus (ring radius 0.35, tube radius 0.12), Gaussian noise of
0.1% of the bounding-box diagonal, per-point RGB colours and a float "intensity", no normals.
The exact normals are in torus_gt.xyz (x y z nx ny nz, outward) for checking results.

    python examples/make_examples.py                         # the shipped files
    python examples/make_examples.py --points 200000 --out /tmp/torus200k.ply
                                         # a scan-sized torus the same way (not shipped)
"""
import argparse
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

ap = argparse.ArgumentParser(description="write the example torus")
ap.add_argument("--points", type=int, default=6_000)
ap.add_argument("--out", default="examples/torus.ply")
args = ap.parse_args()
rng = np.random.default_rng(2026)
n, big, small = args.points, 0.35, 0.12
u, v = rng.random(4 * n) * 2 * np.pi, rng.random(4 * n) * 2 * np.pi
keep = rng.random(4 * n) < (big + small * np.cos(v)) / (big + small)  # area-uniform
u, v = u[keep][:n], v[keep][:n]
normal = np.stack([np.cos(u) * np.cos(v), np.sin(u) * np.cos(v), np.sin(v)], 1)
points = np.stack([big * np.cos(u), big * np.sin(u), np.zeros(n)], 1) + small * normal
diag = np.linalg.norm(points.max(0) - points.min(0))
noisy = points + rng.normal(scale=0.001 * diag, size=points.shape)

vertex = np.empty(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"),
                            ("green", "u1"), ("blue", "u1"), ("intensity", "f4")])
for i, c in enumerate("xyz"):
    vertex[c] = noisy[:, i]
rgb = (255 * (0.5 + 0.5 * normal)).astype(np.uint8)
vertex["red"], vertex["green"], vertex["blue"] = rgb.T
vertex["intensity"] = (np.cos(u) ** 2).astype(np.float32)
PlyData([PlyElement.describe(vertex, "vertex")], comments=["pcnormal example torus"]).write(
    args.out)
stored = np.stack([vertex["x"], vertex["y"], vertex["z"]], 1).astype(np.float64)
gt = Path(args.out).with_name(Path(args.out).stem + "_gt.xyz")
np.savetxt(gt, np.hstack([stored, normal]), fmt="%.6f")
