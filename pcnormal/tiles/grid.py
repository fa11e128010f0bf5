"""The tile grid: cubic cells over the cloud's box, the first halo guess, and the halo check's
geometry (:mod:`pcnormal.tiles`)."""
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
    cloud's), so that every coordinate the estimators see is the untiled run's, bit for bit."""

    def __init__(self, points: np.ndarray, centre: np.ndarray):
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


@dataclass
class Tile:
    """One tile: its grid cell (code and box) and its own points' count; ``own`` holds their
    cloud indices (ascending) when the cloud is in memory."""
    code: int
    lo: np.ndarray                # (3,) cell box
    hi: np.ndarray
    n_own: int
    own: Optional[np.ndarray] = field(default=None, repr=False)


@dataclass
class Tiling:
    """The tiles of a cloud (every point is own in exactly one) and the grid they come from."""
    tiles: list
    cell: float                   # cell side
    lo: np.ndarray                # the cloud's box
    hi: np.ndarray
    counts: np.ndarray            # cells per axis

    @property
    def centre(self) -> np.ndarray:
        """The frame every tile works in: the centre of the cloud's box."""
        return 0.5 * (self.lo + self.hi)

    def codes(self, points: np.ndarray) -> np.ndarray:
        """The cell code of each point (the cell's flat index in the grid)."""
        ijk = np.clip(((points - self.lo) / self.cell).astype(np.int64), 0, self.counts - 1)
        return (ijk[:, 0] * self.counts[1] + ijk[:, 1]) * self.counts[2] + ijk[:, 2]

    def cell_box(self, code: int):
        """(lo, hi) of the cell ``code``."""
        c1, c2 = int(self.counts[1]), int(self.counts[2])
        ijk = np.array([code // (c1 * c2), (code // c2) % c1, code % c2], dtype=np.float64)
        lo = self.lo + self.cell * ijk
        return lo, lo + self.cell

    def cells_near(self, code: int, halo: float) -> np.ndarray:
        """Codes of the cells that meet the cell ``code``'s box grown by ``halo`` (itself
        included)."""
        c1, c2 = int(self.counts[1]), int(self.counts[2])
        ijk = np.array([code // (c1 * c2), (code // c2) % c1, code % c2])
        r = int(min(self.counts.max(), math.ceil(halo / self.cell - 1e-12))) if halo > 0 else 0
        ranges = [np.arange(max(0, ijk[a] - r), min(int(self.counts[a]), ijk[a] + r + 1))
                  for a in range(3)]
        i, j, k = np.meshgrid(*ranges, indexing="ij")
        return ((i * c1 + j) * c2 + k).ravel()


def plan_grid(sample: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int,
              tile_points: int = DEFAULT_TILE_POINTS):
    """(cell side, cells per axis) of a grid over [lo, hi] with about ``tile_points`` of the
    ``n`` points per occupied cell, judged on ``sample`` (a uniform subsample); one cell when
    ``n <= tile_points``."""
    tile_points = max(1, int(tile_points))
    ext = hi - lo
    if n <= tile_points or not np.any(ext > 0):
        side = float(max(ext.max(), 1.0)) * (1 + 1e-9)
        return side, np.ones(3, dtype=np.int64)
    want = n / tile_points                           # occupied cells wanted
    a, b = float(ext.max()) * 1e-6, float(ext.max())  # cell side: bisection in log space
    for _ in range(30):
        mid = math.sqrt(a * b)
        if _occupied(sample, lo, ext, mid) > want:
            a = mid
        else:
            b = mid
    counts = np.maximum(1, np.ceil(ext / b - 1e-9)).astype(np.int64)
    return float(b), counts


def make_tiling(points: np.ndarray, tile_points: int = DEFAULT_TILE_POINTS) -> Tiling:
    """The tiles of an in-memory cloud: a regular grid of cubic cells over the box of
    ``points``, with about ``tile_points`` points per occupied cell (one tile when it has at
    most ``tile_points`` points)."""
    points = np.asarray(points, dtype=np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    cell, counts = plan_grid(sample_of(points), lo, hi, len(points), tile_points)
    tiling = Tiling([], cell, lo, hi, counts)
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


def _occupied(sample: np.ndarray, lo: np.ndarray, ext: np.ndarray, cell: float) -> int:
    counts = np.maximum(1, np.ceil(ext / cell - 1e-9)).astype(np.int64)
    if float(np.prod(counts.astype(np.float64))) > 2.0 ** 62:
        return len(sample)
    ijk = np.minimum(((sample - lo) / cell).astype(np.int64), counts - 1)
    return len(np.unique((ijk[:, 0] * counts[1] + ijk[:, 1]) * counts[2] + ijk[:, 2]))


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
