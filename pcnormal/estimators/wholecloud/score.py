"""The score (how much the network would change the classical answer at a point), its
threshold, and the refinement's test (network normals around a point that disagree)."""
from __future__ import annotations

from typing import Optional

import numpy as np

from ...neighbours import KNNIndex, batch_slices
from .multiscale import SCALES, abs_cos, multiscale_pca, unit
from .widefit import WideFit

SCORE_FLOOR = 1e-5     # below this score (a plane, or a sphere of 100k points) no network


def upper_quantile(score: np.ndarray, share: float) -> float:
    """The score above which ``share`` of the sample lies (inf for share 0, -inf for 1)."""
    if share <= 0:
        return np.inf
    if share >= 1:
        return -np.inf
    return max(float(np.quantile(score, 1.0 - share)), SCORE_FLOOR)


def _score(normals: np.ndarray, variation: np.ndarray, ks: int) -> np.ndarray:
    """How much the network is expected to change the answer: the angle (as 1 - |cos|) between
    the k*-scale normal and the next smaller scale's (the next larger for the smallest), plus
    the surface variation at k*. Scales below k* are noise-dominated, so they are not used."""
    if ks == 0:
        return variation[0]
    return (1.0 - abs_cos(normals[ks - 1], normals[ks])) + variation[ks]


def features(index: KNNIndex, idx: np.ndarray, ks: int, workers: int, progress=None,
             wide: Optional[WideFit] = None, rims: bool = False):
    """The k*-scale PCA normal and the score at ``idx``, in batches: (Q, 3), (Q,); from
    ``wide``'s centre moments where given (a noise-limited k*), else each point's own fit.
    With ``rims`` (two sheets at a noise-limited k*: a thin plate, whose k*-scale fit does not
    see its rim), the score adds how far the nearest centres' means lie from the point along
    the surface (:attr:`.widefit.WideFitResult.offset`: about 0.4 on the rim, 0.14 on the sides)."""
    normals = np.empty((len(idx), 3))
    score = np.empty(len(idx))
    lo = max(ks - 1, 0)
    scales = SCALES[lo:ks + 1] if ks > 0 else SCALES[:1]
    for sl in batch_slices(len(idx), 65536):
        rim = 0.0                                # with ``rims``: the centres' offsets
        if wide is not None:
            fit = wide.fit(idx[sl], offsets=rims)
            nrm, var = fit.normals, fit.variation
            rim = fit.offset if rims else 0.0
        else:
            nrm, var, _ = multiscale_pca(index, idx[sl], scales=scales, workers=workers)
        normals[sl] = nrm[-1]
        score[sl] = _score(nrm, var, len(scales) - 1) + rim
        if progress is not None:
            progress(sl.stop - sl.start)
    return normals, score


def disagreement(index: KNNIndex, rows: np.ndarray, k: int, have: np.ndarray,
                 netn: np.ndarray, workers: int) -> np.ndarray:
    """Per row, the smallest |cos| between a network normal among its ``k`` nearest neighbours
    and their (sign-aligned) mean; 1 where fewer than two of them are network points."""
    out = np.ones(len(rows))
    for sl in batch_slices(len(rows), 65536):
        _, nb = index.query(rows[sl], k, workers=workers)
        mask = have[nb]                                          # (B, k)
        v = netn[nb] * mask[:, :, None]
        first = np.argmax(mask, axis=1)
        ref = v[np.arange(len(nb)), first]                       # (B, 3)
        v = v * np.where(np.einsum("bki,bi->bk", v, ref) < 0, -1.0, 1.0)[:, :, None]
        mean = unit(v.sum(axis=1))
        cos = np.abs(np.einsum("bki,bi->bk", v, mean))
        cos = np.where(mask, cos, 1.0).min(axis=1)
        out[sl] = np.where(mask.sum(axis=1) >= 2, cos, 1.0)
    return out
