"""A fixed pseudo-random order of the points and the voxel cover it picks: the seeds, the wide
fit's centres, the statistics sample."""
from __future__ import annotations

import numpy as np

from ...neighbours import KNNIndex


def hash01(idx: np.ndarray) -> np.ndarray:
    """A fixed pseudo-random number in [0, 1) per point index (splitmix64)."""
    z = idx.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def voxel_seeds(index: KNNIndex, h: float) -> np.ndarray:
    """One point per occupied voxel of edge ``h``: the one with the smallest fixed hash."""
    pts = index.local_points
    cell = np.floor((pts - pts.min(axis=0)) / h).astype(np.int64)
    key = (cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)
    pri = hash01(index.order)
    order = np.lexsort((pri, key))
    first = np.ones(len(order), dtype=bool)
    first[1:] = key[order[1:]] != key[order[:-1]]
    return np.sort(index.order[order[first]])
