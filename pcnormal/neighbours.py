"""k-nearest-neighbour search on centred float64 coordinates, in bounded-memory batches.

:func:`build_tree` copies the cloud to float64 and subtracts the centre of its bounding box before
building a scipy ``cKDTree`` (leafsize 10, as PCPNet/HSurf-Net do). Clouds far from the origin
(LiDAR in UTM, offsets of 1e6-1e7 m) therefore keep their full local precision in every later step:
estimators read :attr:`KNNIndex.centred_points`, never the raw coordinates.

Conventions
-----------
- ``KNNIndex.query(q, k)`` returns ``(dist, idx)`` of shape ``(Q, k)``, sorted nearest-first.
  ``q`` is either an integer array of cloud indices (query *at* those points; the query point itself
  is then always column 0, even among duplicates) or a ``(Q, 3)`` array of world coordinates.
- ``k`` larger than the cloud is clamped to the number of points; the caller decides whether to warn
  (see :meth:`KNNIndex.effective_k`).
- Points are stored internally in Z-order (:attr:`KNNIndex.local_points`), so batches of queries
  and their neighbours are compact in memory; ``query_batches(..., local=True)`` gives positions
  in that array, which estimators gather from directly.
- Big clouds are processed in batches of at most :data:`DEFAULT_BATCH` queries (fewer for large k),
  so that the (batch, k, 3) neighbourhood arrays stay in the tens of MiB: 10 M points fit in 24 GiB.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from typing import Optional, Tuple

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["DEFAULT_BATCH", "LEAFSIZE", "KNNIndex", "batch_size_for", "batch_slices", "build_tree"]

LEAFSIZE = 10
DEFAULT_BATCH = 65536
# Upper bound on batch * k (neighbour slots per batch): 2**22 slots ~ 100 MiB of (B, k, 3) float64.
_MAX_SLOTS = 1 << 22


def batch_size_for(k: int, batch_size: Optional[int] = None) -> int:
    """Queries per batch for neighbourhoods of ``k`` points (at most :data:`DEFAULT_BATCH`)."""
    if batch_size is not None:
        return max(1, int(batch_size))
    return int(min(DEFAULT_BATCH, max(1024, _MAX_SLOTS // max(1, int(k)))))


def batch_slices(n: int, batch_size: int) -> Iterator[slice]:
    """Yield ``slice(start, stop)`` covering ``range(n)`` in chunks of ``batch_size``."""
    batch_size = max(1, int(batch_size))
    for start in range(0, int(n), batch_size):
        yield slice(start, min(int(n), start + batch_size))


class KNNIndex:
    """A kd-tree over a point cloud, in a frame centred on the cloud's bounding-box centre.

    Internally the points are stored in a spatially coherent order (Morton / Z-order of the
    coordinates), and the tree is built on that copy: neighbours are then close in memory, which
    makes the kd-tree search and every gather of neighbour coordinates several times faster on
    clouds stored in random order (synthetic samples, shuffled files). Public methods speak
    *cloud indices*; the ``local`` variants speak positions in :attr:`local_points`.

    Attributes
    ----------
    centre : (3,) float64
        Bounding-box centre subtracted from every point (world = centred + centre).
    centred_points : (P, 3) float64
        The cloud in the centred frame, in cloud order; estimators compute in this frame.
        Made from :attr:`local_points` on first use and kept (the patch pipeline and the
        classical estimators never need it, so a training set of many clouds holds one copy).
    local_points : (P, 3) float64
        ``centred_points[order]``: the same points in the index's internal order.
    order : (P,) int64
        Cloud index of each local position; ``rank`` is its inverse (local position of each point).
    tree : scipy.spatial.cKDTree
        Built on ``local_points`` with leafsize 10 (its indices are local positions).
    """

    def __init__(self, points: np.ndarray):
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
        if pts.shape[0] == 0:
            raise ValueError("cannot build a neighbour index on an empty point cloud")
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        self.centre = 0.5 * (lo + hi)
        centred = pts - self.centre
        self.order = np.argsort(_morton_codes(centred, hi - lo), kind="stable")
        self.rank = np.empty_like(self.order)
        self.rank[self.order] = np.arange(len(self.order))
        self.local_points = np.ascontiguousarray(centred[self.order])
        self.tree = cKDTree(self.local_points, leafsize=LEAFSIZE)

    @functools.cached_property
    def centred_points(self) -> np.ndarray:
        return np.ascontiguousarray(self.local_points[self.rank])

    @property
    def n_points(self) -> int:
        return int(self.local_points.shape[0])

    def __len__(self) -> int:
        return self.n_points

    def effective_k(self, k: int) -> int:
        """``k`` clamped to ``[1, n_points]``."""
        return int(max(1, min(int(k), self.n_points)))

    def to_centred(self, world_points: np.ndarray) -> np.ndarray:
        """World coordinates -> this index's centred frame (float64)."""
        return np.asarray(world_points, dtype=np.float64) - self.centre

    def query(self, q: np.ndarray, k: int, workers: int = -1) -> Tuple[np.ndarray, np.ndarray]:
        """k nearest neighbours of ``q``.

        Parameters
        ----------
        q : int array (Q,) of cloud indices, or float array (Q, 3) of world coordinates.
        k : neighbours per query; clamped to the cloud size.
        workers : threads for the kd-tree query (-1: all cores).

        Returns
        -------
        dist : (Q, k) float64, Euclidean distances, ascending.
        idx : (Q, k) int64 cloud indices; for index queries ``idx[:, 0] == q``.
        """
        q = np.asarray(q)
        if np.issubdtype(q.dtype, np.integer):
            dist, idx = self.query_local(self.rank[q.reshape(-1)], k, workers=workers)
        else:
            dist, idx = self.query_local(q, k, workers=workers)
        return dist, self.order[idx]

    def query_local(self, q: np.ndarray, k: int,
                    workers: int = -1) -> Tuple[np.ndarray, np.ndarray]:
        """Like :meth:`query`, but ``q`` (if integer) and the returned ``idx`` are local
        positions."""
        k = self.effective_k(k)
        q = np.asarray(q)
        at_points = np.issubdtype(q.dtype, np.integer)
        if at_points:
            qi = q.reshape(-1).astype(np.int64, copy=False)
            coords = self.local_points[qi]
        else:
            coords = self.to_centred(q).reshape(-1, 3)
        if coords.shape[0] == 0:
            return np.zeros((0, k)), np.zeros((0, k), dtype=np.int64)
        dist, idx = self.tree.query(coords, k=k, workers=workers)
        if k == 1:
            dist = dist[:, None]
            idx = idx[:, None]
        idx = idx.astype(np.int64, copy=False)
        if at_points:
            _query_first(dist, idx, qi)
        return dist, idx

    def query_batches(
        self, q: np.ndarray, k: int, workers: int = -1, batch_size: Optional[int] = None,
        local: bool = False,
    ) -> Iterator[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Yield ``(rows, dist, idx)`` for batches of the queries ``q`` until all are answered.

        ``q`` holds cloud indices (or (Q, 3) world coordinates). ``rows`` is an int64 array of the
        positions in ``q`` the batch answers (write results with ``out[rows] = ...``); ``idx`` holds
        cloud indices, or local positions (rows of :attr:`local_points`) with ``local=True``.
        Index queries are visited in the index's spatial order, so that each batch is compact.
        Memory per batch is bounded by :func:`batch_size_for`.
        """
        q = np.asarray(q)
        n = q.shape[0]
        bs = batch_size_for(self.effective_k(k), batch_size)
        at_points = np.issubdtype(q.dtype, np.integer)
        lq = self.rank[q.reshape(-1)] if at_points else q
        order = np.argsort(lq, kind="stable") if (at_points and n > bs) else None
        for sl in batch_slices(n, bs):
            rows = order[sl] if order is not None else np.arange(sl.start, sl.stop)
            dist, idx = self.query_local(lq[rows], k, workers=workers)
            yield rows, dist, (idx if local else self.order[idx])


def _morton_codes(x: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """Z-order codes (uint64, 21 bits per axis) of centred points ``x`` in a box of size
    ``extent``."""
    scale = (2**21 - 1) / np.where(extent > 0, extent, 1.0)
    q = np.clip((x + 0.5 * extent) * scale, 0, 2**21 - 1).astype(np.uint64)  # (P, 3)
    code = np.zeros(len(x), dtype=np.uint64)
    for axis in range(3):
        v = q[:, axis]
        v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
        v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
        v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
        code |= v << np.uint64(axis)
    return code


def _query_first(dist: np.ndarray, idx: np.ndarray, qi: np.ndarray) -> None:
    """Make the query point column 0 in place (ties among duplicate points may order it later)."""
    bad = np.nonzero(idx[:, 0] != qi)[0]
    if bad.size == 0:
        return
    sub = idx[bad]
    hit = sub == qi[bad, None]
    has = hit.any(axis=1)
    # Rows where the query is among the k: swap it to the front. Rows where it is not (more than k
    # exact duplicates): overwrite column 0, which is an exact duplicate at distance 0 anyway.
    pos = np.where(has, hit.argmax(axis=1), 0)
    rows = bad
    first = idx[rows, 0].copy()
    idx[rows, pos] = first
    idx[rows, 0] = qi[rows]
    dfirst = dist[rows, 0].copy()
    dist[rows, pos] = np.where(has, dfirst, dist[rows, pos])
    dist[rows, 0] = 0.0


def build_tree(points: np.ndarray) -> KNNIndex:
    """Build a :class:`KNNIndex` on ``points`` ((P, 3), any float dtype; copied to float64)."""
    return KNNIndex(points)
