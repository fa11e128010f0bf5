"""The tiles: a k-d split of the cloud's box balanced by count, the first halo guess, and the
halo check's geometry (:mod:`pcnormal.tiles`)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..neighbours import KNNIndex, _morton_codes

DEFAULT_TILE_POINTS = 1_000_000
SAMPLE = 200_000                  # points of the subsample that sizes the cells and first halo
_HALO_QUERIES = 2_000             # its queries
_HALO_MARGIN = 1.25               # first halo: this times the 99th percentile of the radii


class FrameIndex(KNNIndex):
    """A :class:`~pcnormal.neighbours.KNNIndex` of a tile in a given centred frame (the whole
    cloud's), so that every coordinate the estimators see is the untiled run's, bit for bit.

    With ``record``, :attr:`reach` holds for every local point the farthest neighbour any query
    at it returned: the halo check reads it after the estimator ran, instead of a second kNN
    query of its own."""

    def __init__(self, points: np.ndarray, centre: np.ndarray, record: bool = False):
        pts = np.asarray(points, dtype=np.float64)
        self.centre = np.asarray(centre, dtype=np.float64)
        centred = pts - self.centre
        lo, hi = centred.min(axis=0), centred.max(axis=0)
        # Z-order only for memory locality: codes on the tile's own box
        self.order = np.argsort(_morton_codes(centred - 0.5 * (lo + hi), hi - lo), kind="stable")
        self.rank = np.empty_like(self.order)
        self.rank[self.order] = np.arange(len(self.order))
        self.local_points = np.ascontiguousarray(centred[self.order])
        from scipy.spatial import cKDTree

        from ..neighbours import LEAFSIZE
        self.tree = cKDTree(self.local_points, leafsize=LEAFSIZE)
        self.reach = np.zeros(len(self.order)) if record else None

    def query_local(self, q, k, workers=-1):
        dist, idx = super().query_local(q, k, workers)
        q = np.asarray(q)
        if self.reach is not None and np.issubdtype(q.dtype, np.integer) and dist.size:
            np.maximum.at(self.reach, q.reshape(-1), dist[:, -1])
        return dist, idx


@dataclass
class Tile:
    """One tile: its box (``code``: its leaf in the tiling) and its own points' count; ``own``
    holds their cloud indices (ascending) when the cloud is in memory."""
    code: int
    lo: np.ndarray                # (3,) the tile's box
    hi: np.ndarray
    n_own: int
    own: Optional[np.ndarray] = field(default=None, repr=False)


@dataclass
class Tiling:
    """The tiles of a cloud: the leaves of a k-d split of its box (every point is own in
    exactly one), balanced by count on a sample.

    Internal node i splits along ``axis[i]`` at ``split[i]`` (points below go to ``below[i]``,
    the others to ``above[i]``); a node with ``axis == -1`` is leaf ``leaf[i]`` with the box
    ``boxes_lo[leaf]``, ``boxes_hi[leaf]``. ``tiles``: the occupied leaves.
    """
    tiles: list
    lo: np.ndarray                # the cloud's box
    hi: np.ndarray
    axis: np.ndarray
    split: np.ndarray
    below: np.ndarray
    above: np.ndarray
    leaf: np.ndarray
    boxes_lo: np.ndarray
    boxes_hi: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        """The frame every tile works in: the centre of the cloud's box."""
        return 0.5 * (self.lo + self.hi)

    def codes(self, points: np.ndarray) -> np.ndarray:
        """The leaf of each point."""
        node = np.zeros(len(points), dtype=np.int64)
        active = np.nonzero(self.axis[node] >= 0)[0]
        while len(active):
            nd = node[active]
            go_above = points[active, self.axis[nd]] >= self.split[nd]
            node[active] = np.where(go_above, self.above[nd], self.below[nd])
            active = active[self.axis[node[active]] >= 0]
        return self.leaf[node]

    def cell_box(self, code: int):
        """(lo, hi) of the leaf ``code``."""
        return self.boxes_lo[code].copy(), self.boxes_hi[code].copy()

    def cells_near(self, code: int, halo: float) -> np.ndarray:
        """The leaves whose boxes meet leaf ``code``'s box grown by ``halo`` (itself included)."""
        lo, hi = self.boxes_lo[code] - halo, self.boxes_hi[code] + halo
        meet = np.all(self.boxes_lo <= hi, axis=1) & np.all(self.boxes_hi >= lo, axis=1)
        return np.nonzero(meet)[0]


def plan_tiles(sample: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int,
               tile_points: int = DEFAULT_TILE_POINTS) -> Tiling:
    """A k-d split of the box [lo, hi] into leaves of at most about ``tile_points`` of the ``n``
    points each, judged on ``sample`` (a uniform subsample): a box with m = ceil(count /
    tile_points - 0.1) > 1 tiles' worth is cut across its longest side at the sample's floor(m/2)/m
    quantile, so the leaves come out nearly equal (n / m each). No tiles are filled in."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    tile_points = max(1, int(tile_points))
    scale = n / max(len(sample), 1)
    axis, split, below, above, leaf, b_lo, b_hi = [], [], [], [], [], [], []
    stack = [(0, lo, hi, np.arange(len(sample)))]
    axis.append(-1), split.append(0.0), below.append(-1), above.append(-1), leaf.append(-1)
    while stack:
        i, box_lo, box_hi, idx = stack.pop()
        # tiles' worth in this box (10 % over one tile is still one: no slivers)
        m = math.ceil(len(idx) * scale / tile_points - 0.1) if len(idx) else 0
        a = int(np.argmax(box_hi - box_lo))
        cut = None
        if m > 1 and len(idx) >= 2:
            cut = float(np.quantile(sample[idx, a], (m // 2) / m))
            if not box_lo[a] < cut < box_hi[a]:
                cut = None
        if cut is None:
            leaf[i] = len(b_lo)
            b_lo.append(box_lo)
            b_hi.append(box_hi)
            continue
        axis[i], split[i] = a, cut
        for side in (0, 1):
            j = len(axis)
            axis.append(-1), split.append(0.0), below.append(-1), above.append(-1)
            leaf.append(-1)
            c_lo, c_hi = box_lo.copy(), box_hi.copy()
            if side == 0:
                c_hi[a] = cut
                below[i] = j
                sel = idx[sample[idx, a] < cut]
            else:
                c_lo[a] = cut
                above[i] = j
                sel = idx[sample[idx, a] >= cut]
            stack.append((j, c_lo, c_hi, sel))
    return Tiling([], lo, hi, np.array(axis, np.int64), np.array(split), np.array(below),
                  np.array(above), np.array(leaf, np.int64), np.array(b_lo), np.array(b_hi))


def make_tiling(points: np.ndarray, tile_points: int = DEFAULT_TILE_POINTS) -> Tiling:
    """The tiles of an in-memory cloud (:func:`plan_tiles` on a sample of it), each with its
    own points (one tile when it has at most ``tile_points`` points)."""
    points = np.asarray(points, dtype=np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    tiling = plan_tiles(sample_of(points), lo, hi, len(points), tile_points)
    code = tiling.codes(points)
    order = np.argsort(code, kind="stable")
    codes, starts = np.unique(code[order], return_index=True)
    for c, own in zip(codes, np.split(order, starts[1:])):
        c_lo, c_hi = tiling.cell_box(int(c))
        tiling.tiles.append(Tile(int(c), c_lo, c_hi, len(own), np.sort(own).astype(np.int64)))
    return tiling


def sample_of(points: np.ndarray, size: int = SAMPLE) -> np.ndarray:
    """A uniform random subsample (a fixed seed) of at most ``size`` points."""
    n = len(points)
    if n <= size:
        return points
    return points[np.random.default_rng(0).choice(n, size, replace=False)]


def first_halo(sample: np.ndarray, n: int, k: int) -> float:
    """A first guess of the halo width for neighbourhoods of ``k`` points in a cloud of ``n``:
    the 99th percentile of k-th neighbour distances at a sample of points (from ``sample``, a
    uniform subsample, with k scaled down in proportion), times a margin. Only a guess: each
    tile checks it."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    ks = int(min(len(sample), max(2, math.ceil(k * len(sample) / max(n, 1)))))
    queries = sample[rng.choice(len(sample), min(len(sample), _HALO_QUERIES), replace=False)]
    dist, _ = cKDTree(sample).query(queries, k=[ks])
    return float(_HALO_MARGIN * np.quantile(dist[:, 0], 0.99))


def edge_distance(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray, open_lo: np.ndarray,
                  open_hi: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest face of the box [lo, hi] that has points beyond it
    (``open_lo``/``open_hi`` per axis); inf where no face has."""
    d = np.full(len(pts), np.inf)
    for a in range(3):
        if open_lo[a]:
            d = np.minimum(d, pts[:, a] - lo[a])
        if open_hi[a]:
            d = np.minimum(d, hi[a] - pts[:, a])
    return d
