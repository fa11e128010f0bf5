"""PCA at several neighbourhood sizes from one kNN query: the scales the calibration chooses
``k*`` from, and the fits of the score and the transfer."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ...neighbours import KNNIndex, batch_slices
from ..classical import variation_of

#: PCA neighbourhood sizes the calibration chooses ``k*`` from
SCALES = (12, 24, 48, 96, 160, 320, 448)
#: from this k* on, the classical fit is noise-limited: carry the network's corrections
NOISE_LIMITED_K = 160


def unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(norm > 1e-300, norm, 1.0)


def abs_cos(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.einsum("...i,...i->...", a, b))


def neighbour_sums(index: KNNIndex, rows: np.ndarray, scales: Sequence[int], workers: int):
    """One kNN query at the largest of ``scales`` (ascending) for the local ``rows``: each
    row's own position (B, 3) and, per scale, the sums of its k nearest neighbours' offsets from
    it, s1 (B, 3) and s2 (B, 3, 3), each neighbour entering the sums once."""
    _, nb = index.query_local(rows, scales[-1], workers=workers)
    loc = np.take(index.local_points, nb, axis=0)
    origin = loc[:, :1, :].copy()
    loc -= origin
    s1 = np.zeros((len(loc), 3))
    s2 = np.zeros((len(loc), 3, 3))
    sums, done = [], 0
    for k in scales:
        seg = loc[:, done:k]
        s1 = s1 + seg.sum(axis=1)
        s2 = s2 + np.matmul(seg.transpose(0, 2, 1), seg)
        sums.append((s1, s2))
        done = k
    return origin[:, 0], sums


def multiscale_pca(index: KNNIndex, idx: np.ndarray, scales: Sequence[int] = SCALES,
                   workers: int = -1):
    """PCA normals and surface variation at each scale for ``idx`` (cloud indices).

    One kNN query at the largest scale; each smaller scale uses the nearest prefix of it.
    Returns normals (S, Q, 3) float64, variation (S, Q) = lambda_min / sum(lambda) and the mean
    squared distance of the neighbours to their plane (S, Q) = lambda_min / k.
    """
    scales = [min(int(k), index.n_points) for k in scales]
    kmax = max(scales)
    q = len(idx)
    normals = np.empty((len(scales), q, 3))
    variation = np.empty((len(scales), q))
    height2 = np.empty((len(scales), q))
    order = np.argsort(scales, kind="stable")
    step = max(256, (1 << 20) // kmax)
    for sl in batch_slices(q, step):
        _, sums = neighbour_sums(index, index.rank[idx[sl]], [scales[i] for i in order],
                                 workers)
        for i, (s1, s2) in zip(order, sums):
            k = scales[i]
            mean = s1 / k
            cov = s2 - k * mean[:, :, None] * mean[:, None, :]
            val, vec = np.linalg.eigh(cov)
            normals[i, sl] = vec[:, :, 0]
            height2[i, sl] = np.clip(val[:, 0], 0, None) / k
            variation[i, sl] = variation_of(val)
    return normals, variation, height2
