"""The whole-cloud default at a random sample of a large cloud, for comparing design variants.

    python benchmarks/wholecloud_sample.py CLOUD.xyz [CLOUD2.xyz ...] [--targets 1000]
        [--quality balanced] [--k-star K] [--cache DIR]

Each CLOUD is a PCPNet-layout ``NAME.xyz`` with its exact ``NAME.normals`` beside it (as
`pcnormal make-dataset` writes them). The pipeline computes only what ``--targets`` random points
(fixed seed) depend on (``whole_cloud_normals(targets=...)``, whose answer there equals the full
run's), so a 1M-point cloud takes minutes, not the full run's half hour. Network normals are
cached per cloud under ``--cache``: a variant that moves the score threshold or k* runs the
network only at the points the earlier runs did not. Prints one JSON line per cloud: k*, the
network share the full run would have (estimated around the targets), the unoriented RMSE
(degrees) at the targets against the exact normals, and the every-point network's there.

``--k-star K`` forces the calibration's pick (one of ``wholecloud.SCALES``): how the lab notes
of ``docs/wholecloud.md`` measured what k* does downstream. Not a speed benchmark
(``wholecloud_speed.py`` times whole processes).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pcnormal  # noqa: E402
from pcnormal import io  # noqa: E402
from pcnormal.estimators import wholecloud as wc  # noqa: E402
from pcnormal.estimators.wholecloud import pipeline  # noqa: E402
from pcnormal.estimate import network_cache_key  # noqa: E402
from pcnormal.data.evaluate import angle_errors, rmse  # noqa: E402
from pcnormal.neighbours import build_tree  # noqa: E402
from pcnormal.estimators.netcache import NetworkCache  # noqa: E402


class CachedNetwork:
    """The shipped network at cloud indices, remembered in ``path`` across runs
    (:class:`pcnormal.estimators.netcache.NetworkCache`, as ``pcnormal benchmark --cache`` keeps
    it)."""

    def __init__(self, points: np.ndarray, index, path: Path, threads: int):
        self.seconds = 0.0

        def network(idx, bar=None):
            t0 = time.perf_counter()
            out = pcnormal.estimate(points, "mambahfit", query_indices=idx, index=index,
                                    threads=threads)
            self.seconds += time.perf_counter() - t0
            return out

        self.cache = NetworkCache(path, points, network_cache_key())
        self._call = self.cache.wrap(network)

    @property
    def computed(self) -> int:
        """Patches this run computed (the rest came from the file)."""
        return self.cache.computed

    def __call__(self, idx: np.ndarray, progress=None) -> np.ndarray:
        return self._call(idx, progress)


def measure(cloud: Path, quality: str, n_targets: int, cache: Path, threads: int,
            k_star: int | None = None) -> dict:
    points = io.read(cloud).points
    exact = np.loadtxt(cloud.with_suffix(".normals"))
    index = build_tree(points)
    net = CachedNetwork(points, index, cache / f"{cloud.stem}_{len(points)}.npz", threads)
    rng = np.random.default_rng(0)
    targets = np.sort(rng.choice(len(points), min(n_targets, len(points)), replace=False))
    choose = pipeline.choose_scale
    if k_star is not None:
        pipeline.choose_scale = lambda pca, network: wc.SCALES.index(k_star)
    try:
        rep = wc.WholeCloudReport()
        t0 = time.perf_counter()
        out = wc.whole_cloud_normals(points, net, wc.settings_for(quality), index=index,
                                     targets=targets, workers=threads, report=rep)
        wall = time.perf_counter() - t0
    finally:
        pipeline.choose_scale = choose
    every = net(targets)
    return {"cloud": cloud.stem, "points": len(points), "quality": quality,
            "k_star": rep.k_star, "forced": k_star is not None, "targets": len(targets),
            "network_share": round(rep.network_share, 4),
            "rmse": round(float(rmse(angle_errors(out, exact[targets]))), 3),
            "every_point_rmse": round(float(rmse(angle_errors(every, exact[targets]))), 3),
            "patches_computed": net.computed, "network_s": round(net.seconds, 1),
            "wall_s": round(wall, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("clouds", nargs="+", type=Path)
    ap.add_argument("--targets", type=int, default=1000)
    ap.add_argument("--quality", default="balanced", choices=list(wc.QUALITIES))
    ap.add_argument("--k-star", type=int, default=None, choices=list(wc.SCALES))
    ap.add_argument("--cache", type=Path, default=Path(".wholecloud_cache"))
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    for cloud in a.clouds:
        print(json.dumps(measure(cloud, a.quality, a.targets, a.cache, a.threads, a.k_star)),
              flush=True)


if __name__ == "__main__":
    main()
