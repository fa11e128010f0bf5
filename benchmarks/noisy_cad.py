"""Noise at sharp edges (issue 53, part 2): a noisy cube, the default against PCA and the network.

    python benchmarks/noisy_cad.py [--points 200000] [--noise 0.003] [--queries 400 2000]
        [--quality balanced] [--face-planes] [--cache DIR] [--threads 2] [--json out.json]

The cloud: ``--points`` area-uniform samples of a unit cube's surface (each with its face's exact
normal), moved by isotropic Gaussian noise of ``--noise`` × the diagonal (0.003: the issue's
0.3 %). In one process, one after the other: PCA at k = 150 over every point (the timing
baseline) and at k = 12 … 448 (tuned PCA: the best k for the cloud, chosen on the truth), the
default whole-cloud MambaH-Fit over every point (``pcnormal.estimate(..., quality=Q)`` with the
time budget ``pcnormal estimate`` buys; with ``--face-planes`` also with ``estimate(...,
face_planes=True)``, :mod:`pcnormal.estimators.wholecloud.faceplanes`), and the network at
the largest of ``--queries`` random points (per-point inference: what the default is meant to
match; each smaller set is the first of those). Printed, unoriented, in degrees:

- at each set of random points: RMSE of PCA, the default and the network (the issue: default <=
  network + 0.5 at 400; a few edge points decide a set that small);
- over every point: RMSE; on the flat faces (farther than 8 % of the side from an edge) median and
  RMSE of PCA and the default (the issue: no worse than PCA); the share more than 80° off
  (the issue: <= 0.05 %);
- wall seconds of PCA and of the default, and their ratio (the issue: <= 40);
- two oracles that know the cube exactly (not estimators: what the noise leaves to any): each
  point given the normal of the face most likely to have produced it (the Bayes rule for a hard
  choice), and given the answer of least expected squared angle between its two likeliest faces
  (turned from the likelier towards the other by 90° times the other's share of their posterior,
  :func:`oracle_normals`). Beside an edge the noise moves points across the edge's bisector: the
  hard oracle puts about 1.1 % of the points more than 80° off, the hedged one about 0.1 %.

``--cache DIR`` keeps the cloud's network normals
(:class:`pcnormal.estimators.netcache.NetworkCache`) so that repeated runs (design variants)
compute each patch once; timings of a run that read patches from the cache are not the
default's cost (the script says so).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcnormal import estimate  # noqa: E402
from pcnormal.data.evaluate import angle_errors, rmse  # noqa: E402
from pcnormal.data.synthetic import box  # noqa: E402
from pcnormal.estimators import wholecloud as wc  # noqa: E402
from pcnormal.estimators.classical import pca_normals  # noqa: E402
from pcnormal.neighbours import build_tree  # noqa: E402

TUNED_K = (12, 24, 48, 96, 150, 224, 320, 448)
FLAT = 0.08          # farther than this share of the side from every edge: a flat face
FAR = 80.0           # degrees: a point that took the other face's normal


def noisy_cube(points: int, noise: float, seed: int):
    """(points, exact normals, distance to the nearest edge) of the noisy unit cube."""
    pts, nrm = box(points, size=(1.0, 1.0, 1.0), seed=seed)
    gap = np.sort(0.5 - np.abs(pts), axis=1)[:, 1]          # to the nearest edge (before noise)
    rng = np.random.default_rng(seed + 1)
    pts = pts + rng.normal(0.0, noise * np.sqrt(3.0), pts.shape)
    return pts, nrm, gap


def oracle_normals(pts: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """(hard, hedged) normals of the noisy unit cube's points for a per-coordinate noise
    ``sigma``, from the exact posterior over the six faces (area-uniform origins, Gaussian
    noise): the likeliest face's normal, and the least-squares angle between the two likeliest
    faces (on the arc between their normals, 90° x the second's share from the first)."""
    from scipy.special import expit
    from scipy.stats import norm

    logl = np.empty((len(pts), 6))
    normals = np.zeros((6, 3))
    for f in range(6):
        axis, sign = f // 2, 1.0 if f % 2 == 0 else -1.0
        normals[f, axis] = sign
        ll = norm.logpdf((pts[:, axis] - 0.5 * sign) / sigma)
        for j in (j for j in range(3) if j != axis):        # the origin within the face
            inside = norm.cdf((0.5 - pts[:, j]) / sigma) - norm.cdf((-0.5 - pts[:, j]) / sigma)
            ll = ll + np.log(np.maximum(inside, 1e-300))
        logl[:, f] = ll
    top = np.argsort(-logl, axis=1)[:, :2]
    rows = np.arange(len(pts))
    first, second = normals[top[:, 0]], normals[top[:, 1]]
    share = expit(logl[rows, top[:, 1]] - logl[rows, top[:, 0]])
    angle = np.radians(90.0) * share[:, None]                 # the two are 90 degrees apart
    hedged = np.cos(angle) * first + np.sin(angle) * second
    return first, hedged


def stats(err: np.ndarray, flat: np.ndarray, q: np.ndarray, sets: dict) -> dict:
    return {"rmse": rmse(err), "at_queries": {c: rmse(err[q][s]) for c, s in sets.items()},
            "flat_median": float(np.median(err[flat])),
            "flat_rmse": rmse(err[flat]), "far_share": float(np.mean(err > FAR)),
            "far_sq_share": float(np.sum(err[err > FAR] ** 2) / max(np.sum(err ** 2), 1e-300))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=200_000)
    ap.add_argument("--noise", type=float, default=0.003)
    ap.add_argument("--queries", type=int, nargs="+", default=[400])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quality", default="balanced")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--rate", type=float, default=None,
                    help="patches/s for the time budget (default: this machine's stored rate)")
    ap.add_argument("--no-tuned", action="store_true", help="skip the PCA k sweep")
    ap.add_argument("--face-planes", action="store_true",
                    help="also the default with face planes (experimental), in the same run")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()

    pts, nrm, gap = noisy_cube(a.points, a.noise, a.seed)
    perm = np.random.default_rng(a.seed + 2).choice(len(pts), max(a.queries), replace=False)
    sets = {c: np.searchsorted(np.sort(perm), np.sort(perm[:c])) for c in a.queries}
    q = np.sort(perm)
    flat = gap > FLAT
    out = {"points": a.points, "noise": a.noise, "queries": a.queries, "seed": a.seed}

    t0 = time.perf_counter()
    pca = estimate(pts, "pca", k=150, threads=a.threads)
    out["pca_seconds"] = time.perf_counter() - t0
    out["pca"] = stats(angle_errors(pca, nrm), flat, q, sets)
    if not a.no_tuned:
        index = build_tree(pts)
        tuned = {k: rmse(angle_errors(pca_normals(pts, k=k, index=index), nrm)) for k in TUNED_K}
        out["pca_k"] = tuned
        out["tuned_pca_k"] = min(tuned, key=tuned.get)

    cache = None if a.cache is None else a.cache / f"cube-{a.points}-{a.noise}-{a.seed}.npz"
    variants = [("default", False)] + ([("face planes", True)] if a.face_planes else [])
    for name, planes in variants:
        rep = wc.WholeCloudReport()
        t0 = time.perf_counter()
        dflt = estimate(pts, "mambahfit", quality=a.quality, threads=a.threads, report=rep,
                        network_cache=cache, network_rate=a.rate, face_planes=planes,
                        time_budget=wc.DEFAULT_TIME_BUDGET.get(a.quality))
        out[f"{name}_seconds"] = time.perf_counter() - t0
        out[name] = stats(angle_errors(dflt, nrm), flat, q, sets)
        out[name].update(network=rep.n_network, k_star=rep.k_star, planes=rep.face_planes,
                         phases={k: round(v, 1) for k, v in rep.phases.items()})

    net_cache = None if a.cache is None else a.cache / f"cube-{a.points}-{a.noise}-{a.seed}-q.npz"
    t0 = time.perf_counter()
    net = estimate(pts, "mambahfit", query_indices=q, threads=a.threads, network_cache=net_cache)
    out["network_seconds"] = time.perf_counter() - t0
    nerr = angle_errors(net, nrm[q])
    out["network_at_queries"] = {c: rmse(nerr[s]) for c, s in sets.items()}
    out["cached"] = cache is not None
    hard, hedged = oracle_normals(pts, a.noise * np.sqrt(3.0))
    out["oracle hard"] = stats(angle_errors(hard, nrm), flat, q, sets)
    out["oracle hedged"] = stats(angle_errors(hedged, nrm), flat, q, sets)

    p = out["pca"]
    print(f"noisy cube: {a.points} points, noise {a.noise:.2%} of the diagonal, seed {a.seed}")
    for c in a.queries:
        nq = out["network_at_queries"][c]
        print(f"  at {c} random points: PCA(150) {p['at_queries'][c]:.2f}  network {nq:.2f}  "
              + "  ".join(f"{name} {out[name]['at_queries'][c]:.2f} "
                          f"({out[name]['at_queries'][c] - nq:+.2f})" for name, _ in variants)
              + f"  oracle hedged {out['oracle hedged']['at_queries'][c]:.2f}")
    if "pca_k" in out:
        sweep = "  ".join(f"{k}: {v:.2f}" for k, v in out["pca_k"].items())
        print(f"  PCA over every point by k: {sweep}")
    for name in ["pca"] + [v for v, _ in variants] + ["oracle hard", "oracle hedged"]:
        s = out[name]
        print(f"  {name:13s} every point {s['rmse']:.2f}; flat faces median "
              f"{s['flat_median']:.2f} RMSE {s['flat_rmse']:.2f}; > {FAR:.0f} deg: "
              f"{s['far_share']:.3%} of the points ({s['far_sq_share']:.0%} of the squared error)")
    for name, _ in variants:
        d = out[name]
        out[f"{name}_ratio"] = out[f"{name}_seconds"] / out["pca_seconds"]
        print(f"  {name}: network at {d['network']} points ({d['network'] / a.points:.1%}), "
              f"k* {d['k_star']}, face planes {'on' if d['planes'] else 'off'}, "
              f"{out[f'{name}_seconds']:.1f} s = {out[f'{name}_ratio']:.0f}x PCA's "
              f"{out['pca_seconds']:.1f} s, phases {d['phases']}"
              + ("  (network from the cache: not its cost)" if cache is not None else ""))
    if a.json is not None:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
