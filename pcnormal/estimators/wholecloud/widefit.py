"""PCA at a noise-limited scale from moments at a sparse cover of centres (:class:`WideFit`)."""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from ...neighbours import KNNIndex, batch_slices
from ..classical import variation_of
from .cover import voxel_seeds
from .multiscale import SCALES, neighbour_sums

#: the wide fit's centres: a voxel cover with edge this share of the k*-neighbourhood's radius
WIDE_EDGE = 0.5
#: the centres whose moments a point's wide fit blends
WIDE_CENTRES = 8


def _centred_weights(g: np.ndarray, e: np.ndarray, normal: np.ndarray,
                     scale: float) -> np.ndarray:
    """Weights (Q, m) near ``g`` (which sum to one) that centre the blend on the point: the
    least-squares change of ``g`` (relative to it) after which the offsets ``e`` (Q, m, 3) of
    the centres' means, projected on the plane across ``normal`` (Q, 3), average to zero,
    clipped at zero and renormalised. The point's noise along the normal is left alone;
    negative weights would extrapolate the centres' noise instead of averaging it."""
    e = e - np.einsum("qmi,qi->qm", e, normal)[:, :, None] * normal[:, None, :]
    x = np.concatenate([np.ones(e.shape[:2] + (1,)), e / scale], axis=2)    # (Q, m, 4)
    a = np.einsum("qm,qmi,qmj->qij", g, x, x)
    a[:, 1:, 1:] += 1e-3 * np.eye(3) * g.sum(axis=1)[:, None, None]       # the normal axis
    rhs = np.zeros(a.shape[:2])
    rhs[:, 0] = 1.0
    coef = np.linalg.solve(a, rhs[:, :, None])[:, :, 0]                   # (Q, 4)
    w = np.clip(g * np.einsum("qmi,qi->qm", x, coef), 0, None)
    return w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)


def _blend(w: np.ndarray, cov: np.ndarray):
    """The weighted mean of covariances ``cov`` (Q, m, 3, 3) with weights ``w`` (Q, m):
    eigenvalues and eigenvectors (ascending). Not the mixture's covariance: under noise the
    centres' means scatter across the surface, and their spread would add to the normal's
    variance (at 0.6 % noise on a 1M-point CAD cloud it cost 2 degrees)."""
    return np.linalg.eigh(np.einsum("qm,qmij->qij", w, cov))


class WideFitResult(NamedTuple):
    """:meth:`WideFit.fit`'s answer at Q points for S scales."""

    normals: np.ndarray           # (S, Q, 3)
    variation: np.ndarray         # (S, Q) surface variation
    height2: np.ndarray           # (S, Q) mean squared height about each plane
    offset: Optional[np.ndarray]  # (Q,) how far the nearest centres' means lie from the point
    #                               along the surface, over the k*-radius (about 0.4 at a
    #                               boundary of the surface, where every centre lies to one side)


class WideFit:
    """PCA at a noise-limited k* (and the scale below it) from moments at a sparse set of
    centres, instead of a k*-neighbour query at every point.

    At k* = 448 the neighbourhood's radius is about ten point spacings, so the fits of points a
    few spacings apart share most of their neighbours and differ by their noise, not their
    geometry. The centres are a voxel cover (edge :data:`WIDE_EDGE` of that radius: about 1
    in 30 points at k* = 448, 1 in 12 at 160); each keeps the mean and covariance of its k
    nearest neighbours, and a point's covariance is the mean of its :data:`WIDE_CENTRES`
    nearest centres' covariances, weighted by a Gaussian of the distance and re-weighted so
    that the centres' means average to the point along the surface (:func:`_centred_weights`;
    without it a curved surface's normal is that of a spot beside the point). Centres'
    moments are computed when first needed, so a partial run (``targets``) computes those
    around its points only, with the same answer.
    """

    def __init__(self, index: KNNIndex, ks: int, spacing: float, workers: int = -1,
                 below: bool = True):
        from scipy.spatial import cKDTree

        self.index, self.workers = index, workers
        lo = max(ks - 1, 0) if below else ks     # without ``below``: k* alone
        self.scales = tuple(min(k, index.n_points) for k in SCALES[lo:ks + 1])
        radius = 2.0 * spacing * np.sqrt(self.scales[-1] / 16.0)   # 16 neighbours: 2 spacings
        self.edge = max(WIDE_EDGE * radius, 1e-12)
        self.centres = voxel_seeds(index, self.edge)
        self.tree = cKDTree(index.local_points[index.rank[self.centres]])
        c, s = len(self.centres), len(self.scales)
        self.means = np.zeros((s, c, 3))           # of each scale's neighbourhoods
        self.mean = self.means[-1]                 # of the k*-neighbourhoods (a view)
        self.cov = np.zeros((s, c, 3, 3))
        self.done = np.zeros(c, dtype=bool)

    def _moments(self, j: np.ndarray) -> None:
        """Covariance and mean of each scale's neighbourhood at centres ``j``."""
        j = j[~self.done[j]]
        index = self.index
        j = j[np.argsort(index.rank[self.centres[j]])]                 # compact batches
        for sl in batch_slices(len(j), max(256, (1 << 20) // self.scales[-1])):
            jj = j[sl]
            origin, sums = neighbour_sums(index, index.rank[self.centres[jj]], self.scales,
                                          self.workers)
            for i, (k, (s1, s2)) in enumerate(zip(self.scales, sums)):
                mu = s1 / k
                self.cov[i, jj] = s2 / k - mu[:, :, None] * mu[:, None, :]
                self.means[i, jj] = mu + origin
        self.done[j] = True

    def fit(self, idx: np.ndarray, offsets: bool = False) -> "WideFitResult":
        """The fits at cloud indices ``idx`` for the scales (k* and the one below it, or k*
        alone): :class:`WideFitResult`, its ``offset`` with ``offsets`` only."""
        index = self.index
        m = min(WIDE_CENTRES, len(self.centres))
        at = index.local_points[index.rank[idx]]
        dist, j = self.tree.query(at, m, workers=self.workers)
        dist, j = dist.reshape(len(idx), m), j.reshape(len(idx), m)
        self._moments(np.unique(j))
        w = np.exp(-(dist / self.edge) ** 2)
        w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
        across = _blend(w, self.cov[-1][j])[1][:, :, 0]
        e = self.mean[j] - at[:, None, :]
        if offsets:
            off = np.einsum("qm,qmi->qi", w, e)
            off -= np.einsum("qi,qi->q", off, across)[:, None] * across
            offset = np.linalg.norm(off, axis=1) * (WIDE_EDGE / self.edge)
        w = _centred_weights(w, e, across, self.edge)
        normals = np.empty((len(self.scales), len(idx), 3))
        variation = np.empty((len(self.scales), len(idx)))
        height2 = np.empty((len(self.scales), len(idx)))
        for i in range(len(self.scales)):
            val, vec = _blend(w, self.cov[i][j])
            normals[i] = vec[:, :, 0]
            variation[i] = variation_of(val)
            height2[i] = np.clip(val[:, 0], 0, None)
        return WideFitResult(normals, variation, height2, offset if offsets else None)
