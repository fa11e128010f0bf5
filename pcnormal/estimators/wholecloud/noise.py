"""What a cloud's noise is: its height (with the curvature taken out) and whether a noise-limited
scale comes from noise or from two sheets a neighbourhood spans (a thin plate)."""
from __future__ import annotations

import numpy as np

from ...neighbours import KNNIndex
from ..classical import pca_frames
from .multiscale import NOISE_LIMITED_K, SCALES

#: the heights of a neighbourhood about its plane have a kurtosis of 3 under Gaussian noise and
#: of 1 where it spans two parallel sheets (a plate a few point spacings thick); below this
#: median over the calibration seeds at k = 160, a noise-limited k* is taken to come from such
#: sheets, not from noise (see :func:`.transfer.transfer`'s ``pool``), and the face planes stay
#: off (:func:`.faceplanes.confirmed_planes`). Uniform noise (1.8) counts as sheets: such a
#: cloud keeps the network's correction instead of pooling
TWO_SHEETS_KURTOSIS = 2.0
#: the noise height is this quantile over the sample (edges and corners only add to a point's
#: heights: on a clean CAD cloud most points' wide neighbourhoods lie on one face)
NOISE_QUANTILE = 0.25


def noise_height(h2: np.ndarray, n_points: int) -> float:
    """The noise alone in the mean squared plane heights ``h2`` (S, Q) of
    :func:`.multiscale.multiscale_pca` at a sample of a cloud of ``n_points``: at two wide
    scales (160 and 448; at small ones the nearest neighbours of a noisy point are biased
    towards its own height), with the curvature term, which grows as k² (the radius⁴), taken
    out; the lower quantile :data:`NOISE_QUANTILE` over the sample (so that a clean cloud's
    edges do not pass for noise), as a height. Unlike the heights at k*, a smooth curved
    surface without noise gives about 0."""
    i1, i2 = SCALES.index(NOISE_LIMITED_K), len(SCALES) - 1
    k1, k2 = (min(SCALES[i], n_points) for i in (i1, i2))
    a = h2[i1]
    if k2 > k1:
        a = a - (h2[i2] - a) * k1 ** 2 / (k2 ** 2 - k1 ** 2)
    return float(np.sqrt(max(float(np.quantile(a, NOISE_QUANTILE)), 0.0)))


def height_kurtosis(index: KNNIndex, idx: np.ndarray, k: int, workers: int) -> float:
    """The median over ``idx`` of the kurtosis (m4 / m2²) of the heights of each point's ``k``
    nearest neighbours about their plane (0 where they all lie on it)."""
    k = min(k, index.n_points)
    _, nb = index.query_local(index.rank[idx], k, workers=workers)
    loc = np.take(index.local_points, nb, axis=0)
    loc -= loc.mean(axis=1, keepdims=True)
    hgt = np.einsum("bki,bi->bk", loc, pca_frames(loc)[0][:, :, 2])
    m2 = np.mean(hgt ** 2, axis=1)
    m4 = np.mean(hgt ** 4, axis=1)
    return float(np.median(np.where(m2 > 0, m4 / np.maximum(m2 ** 2, 1e-300), 0.0)))
