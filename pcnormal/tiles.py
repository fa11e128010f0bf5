"""Tiled estimation: split a cloud into spatial tiles with halos, estimate each tile on its own
(in this process, or as tasks on a Dask cluster), and put the per-tile results back.

Tiles
    A regular grid of cubic cells over the cloud's bounding box; the cell side is chosen so that
    the occupied cells hold ``tile_points`` points on average. Every point is the *own* point of
    exactly one tile (its cell); a tile is sent with a *halo*: the points within ``H`` of its
    cell's box (per axis, the box grown by ``H``). Only the own points' normals come back.

Halo check (correctness is checked, not assumed)
    A neighbourhood of ``k`` points (PCA and jet: their ``k``; MambaH-Fit per point: the model's
    patch size N, e.g. 700 for Ours-L) is complete in a tile when the own point's k-th neighbour
    distance within the tile is at most its distance to the edge of the halo region (the grown box;
    a face beyond the cloud's box is no edge: nothing lies outside it). Every point outside the
    halo region is then farther than the k-th neighbour, so the tile's k nearest neighbours are the
    whole cloud's. Each task checks this for all its own points before it estimates; a tile with a
    failing point is sent again with a doubled halo (at the latest the halo covers the whole cloud,
    where the check always holds).

What is guaranteed
    - ``pca``, ``jet`` and ``mambahfit`` with ``quality="exact"`` (the network at every point):
      each tile's index works in the whole cloud's centred frame (the same float64 coordinates as
      the untiled run), so the neighbourhoods and their arithmetic are the untiled run's: the
      normals are equal: bitwise for PCA and jet (``tests/test_tiles.py``); for the network the
      patches are the same but its float32 batches hold other points, so the normals agree to
      the network's batching (measured max 2e-7 to 1.1e-6 on CPU fp32, the tiny test model).
      Only an exact tie in distance between two neighbours can order them differently.
    - ``mambahfit`` with the whole-cloud default (``quality="balanced"`` or ``"fast"``): nothing
      exact. Its global statistics, seeds and calibration are per tile: each tile is a whole-cloud
      run on its points plus halo (:mod:`pcnormal.wholecloud`, answered at the own points); no
      halo check applies.
    - Orientation (``orient=...``) runs once on the assembled whole cloud with
      :func:`pcnormal.orient.orient`: ``mst``/``outward`` need the whole cloud's graph, so the
      client holds the cloud and its kd-tree for that step; it equals the untiled run's
      orientation of the same normals.

Engines
    ``workers=1`` and no ``scheduler``: tiles run one after another in this process (no Dask).
    ``workers=N > 1``: a ``distributed.LocalCluster`` of N worker processes, one thread each,
    started and closed by the call. ``scheduler="ADDRESS"``: a ``distributed.Client`` on an
    existing cluster. Each task receives only its tile's points (own + halo), never the cloud.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from .errors import PcnormalError
from .neighbours import KNNIndex, _morton_codes

__all__ = ["DEFAULT_TILE_POINTS", "Tile", "Tiling", "estimate_tiled", "make_tiling",
           "neighbourhood_size"]

DEFAULT_TILE_POINTS = 1_000_000
_HALO_SAMPLE = 200_000            # points of the subsample that sizes the first halo
_HALO_QUERIES = 2_000             # its queries
_HALO_MARGIN = 1.25               # first halo: this times the 99th percentile of the radii


class _FrameIndex(KNNIndex):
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

        from .neighbours import LEAFSIZE
        self.tree = cKDTree(self.local_points, leafsize=LEAFSIZE)


@dataclass
class Tile:
    """One tile: its own points (cloud indices, ascending) and its cell's box."""
    own: np.ndarray               # (n,) int64
    lo: np.ndarray                # (3,) cell box
    hi: np.ndarray


@dataclass
class Tiling:
    """The tiles of a cloud: every point is own in exactly one tile."""
    tiles: list
    cell: float                   # cell side
    lo: np.ndarray                # the cloud's box
    hi: np.ndarray


def make_tiling(points: np.ndarray, tile_points: int = DEFAULT_TILE_POINTS) -> Tiling:
    """A regular grid of cubic cells over the box of ``points``, with about ``tile_points``
    points per occupied cell (fewer tiles where the cloud is small: one tile when it has at most
    ``tile_points`` points)."""
    points = np.asarray(points, dtype=np.float64)
    tile_points = max(1, int(tile_points))
    lo, hi = points.min(axis=0), points.max(axis=0)
    ext = hi - lo
    n = len(points)
    if n <= tile_points or not np.any(ext > 0):
        return Tiling([Tile(np.arange(n, dtype=np.int64), lo, hi)], float(max(ext.max(), 1.0)),
                      lo, hi)
    rng = np.random.default_rng(0)
    sample = points if n <= _HALO_SAMPLE else points[rng.choice(n, _HALO_SAMPLE, replace=False)]
    want = n / tile_points                           # occupied cells wanted
    a, b = float(ext.max()) * 1e-6, float(ext.max())  # cell side: bisection in log space
    for _ in range(30):
        mid = math.sqrt(a * b)
        if _occupied(sample, lo, ext, mid) > want:
            a = mid
        else:
            b = mid
    cell = b
    counts = np.maximum(1, np.ceil(ext / cell - 1e-9)).astype(np.int64)
    ijk = np.minimum(((points - lo) / cell).astype(np.int64), counts - 1)
    code = (ijk[:, 0] * counts[1] + ijk[:, 1]) * counts[2] + ijk[:, 2]
    order = np.argsort(code, kind="stable")
    codes, starts = np.unique(code[order], return_index=True)
    tiles = []
    for c, own in zip(codes, np.split(order, starts[1:])):
        i, j, k = c // (counts[1] * counts[2]), (c // counts[2]) % counts[1], c % counts[2]
        cell_lo = lo + cell * np.array([i, j, k], dtype=np.float64)
        tiles.append(Tile(np.sort(own).astype(np.int64), cell_lo, cell_lo + cell))
    return Tiling(tiles, float(cell), lo, hi)


def _occupied(sample: np.ndarray, lo: np.ndarray, ext: np.ndarray, cell: float) -> int:
    counts = np.maximum(1, np.ceil(ext / cell - 1e-9)).astype(np.int64)
    if float(np.prod(counts.astype(np.float64))) > 2.0 ** 62:
        return len(sample)
    ijk = np.minimum(((sample - lo) / cell).astype(np.int64), counts - 1)
    return len(np.unique((ijk[:, 0] * counts[1] + ijk[:, 1]) * counts[2] + ijk[:, 2]))


def halo_points(points: np.ndarray, tile: Tile, halo: float) -> np.ndarray:
    """Cloud indices of the tile's halo: points within ``halo`` of its box (per axis) that are
    not its own, ascending."""
    inside = np.all((points >= tile.lo - halo) & (points <= tile.hi + halo), axis=1)
    inside[tile.own] = False
    return np.nonzero(inside)[0].astype(np.int64)


def first_halo(points: np.ndarray, k: int) -> float:
    """A first guess of the halo width for neighbourhoods of ``k`` points: the 99th percentile
    of k-th neighbour distances at a sample of points (from a subsample of the cloud, with k
    scaled down in proportion), times a margin. Only a guess: each tile checks it."""
    from scipy.spatial import cKDTree

    n = len(points)
    rng = np.random.default_rng(1)
    sub = points if n <= _HALO_SAMPLE else points[rng.choice(n, _HALO_SAMPLE, replace=False)]
    ks = int(min(len(sub), max(2, math.ceil(k * len(sub) / n))))
    queries = sub[rng.choice(len(sub), min(len(sub), _HALO_QUERIES), replace=False)]
    dist, _ = cKDTree(sub).query(queries, k=[ks])
    return float(_HALO_MARGIN * np.quantile(dist[:, 0], 0.99))


def neighbourhood_size(method: str, estimate_kwargs: dict) -> Optional[int]:
    """The k whose neighbourhoods must be complete in a tile: pca/jet's ``k`` (or its default),
    MambaH-Fit per point: the model's patch size N; None for the whole-cloud MambaH-Fit (no
    exact tiling, no check)."""
    from . import classical

    if method in ("pca", "jet"):
        k = estimate_kwargs.get("k")
        if k is None:
            k = classical.DEFAULT_PCA_K if method == "pca" else classical.DEFAULT_JET_K
        return int(k)
    if estimate_kwargs.get("quality", "balanced") != "exact":
        return None
    return _patch_size(estimate_kwargs)


def _patch_size(estimate_kwargs: dict) -> int:
    """The MambaH-Fit model's patch size N (the model is loaded once and cached)."""
    from .estimate import DEFAULT_VARIANT, _load_cached, resolve_weights

    variant = estimate_kwargs.get("model")
    path = resolve_weights(variant or DEFAULT_VARIANT, estimate_kwargs.get("weights"))
    return int(_load_cached(path, variant).cfg.patch_size)


def _edge_distance(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray, open_lo: np.ndarray,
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


def _estimate_tile(tile_points: np.ndarray, n_own: int, centre: np.ndarray, region_lo, region_hi,
                   open_lo, open_hi, k: Optional[int], method: str, kwargs: dict):
    """One task: ``tile_points`` = own points (first ``n_own``) + halo, in world coordinates.

    Returns ``(normals of the own points, None)``, or ``(None, n_failing)`` where the halo check
    fails (nothing is estimated then).
    """
    from .estimate import estimate

    index = _FrameIndex(tile_points, centre)
    own = np.arange(n_own, dtype=np.int64)
    if k is not None:
        whole = not (np.any(open_lo) or np.any(open_hi))
        if not whole:
            if len(tile_points) < k:
                return None, n_own
            # own points in the index's spatial order (compact queries), k-th distances only
            local = np.sort(index.rank[own])
            threads = kwargs.get("threads")
            qd, _ = index.tree.query(index.local_points[local], k=[k],
                                     workers=-1 if threads is None else int(threads))
            room = _edge_distance(tile_points[index.order[local]], region_lo, region_hi,
                                  open_lo, open_hi)
            failing = int(np.count_nonzero(~(qd[:, 0] <= room)))
            if failing:
                return None, failing
    kw = dict(kwargs)
    if method == "mambahfit" and kw.get("quality", "balanced") != "exact":
        kw["whole_cloud"] = True          # the whole-cloud run on tile + halo, at the own points
    normals = estimate(tile_points, method=method, query_indices=own, index=index, **kw)
    return normals, None


def _tile_args(points, tile, tiling, centre, halo, k):
    region_lo, region_hi = tile.lo - halo, tile.hi + halo
    open_lo = region_lo > tiling.lo
    open_hi = region_hi < tiling.hi
    idx = np.concatenate([tile.own, halo_points(points, tile, halo)])
    return (np.ascontiguousarray(points[idx]), len(tile.own), centre, region_lo, region_hi,
            open_lo, open_hi, k)


def _missing_dask() -> None:
    try:
        import dask  # noqa: F401
        import distributed  # noqa: F401
    except ImportError as exc:
        name = getattr(exc, "name", None) or "dask"
        raise PcnormalError(f"tiles on workers need the package {name!r}, which is not "
                            f"installed; pip install 'pcnormal[dask]'") from None


def estimate_tiled(points: np.ndarray, *, method: str, tile_points: int = DEFAULT_TILE_POINTS,
                   workers: int = 1, scheduler: Optional[str] = None, halo: Optional[float] = None,
                   orient: str = "none", viewpoint=None, meta: Optional[dict] = None,
                   orient_report=None, tile_done: Optional[Callable[[int, int], None]] = None,
                   stats: Optional[dict] = None, **estimate_kwargs) -> np.ndarray:
    """Normals of ``points`` estimated tile by tile (module docstring: tiles, halo check, what
    is guaranteed), as :func:`pcnormal.estimate` would give them.

    Args:
        points: (P, 3) coordinates.
        method: "pca", "jet" or "mambahfit" (as :func:`pcnormal.estimate`).
        tile_points: own points per tile, on average.
        workers: 1: in this process, no Dask; N > 1: a local Dask cluster of N processes.
        scheduler: address of an existing Dask scheduler (then ``workers`` is not used).
        halo: the first halo width (default: sized from the density by :func:`first_halo`);
            tiles whose check fails are run again with twice theirs.
        orient, viewpoint, meta, orient_report: orientation of the assembled cloud, once
            (:func:`pcnormal.orient.orient`; ``mst``/``outward`` need the whole cloud).
        tile_done: optional ``tile_done(n_done, n_tiles)``, called as each tile comes back.
        stats: optional dict, filled with ``tiles``, ``reruns`` (tiles sent again) and ``halo``.
        estimate_kwargs: the other :func:`pcnormal.estimate` options (k, order, model, weights,
            quality, threads, ...); not ``query_indices``, ``index`` or progress callables.

    Returns:
        (P, 3) float64 unit normals in input order.
    """
    from .estimate import METHODS, ORIENTATIONS, checked_points

    for bad in ("query_indices", "index", "progress", "phase", "report"):
        if estimate_kwargs.get(bad) is not None:
            raise PcnormalError(f"estimate_tiled does not take {bad}")
        estimate_kwargs.pop(bad, None)
    if method not in METHODS:
        raise PcnormalError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if orient not in ORIENTATIONS:
        raise PcnormalError(f"unknown orientation {orient!r}; "
                            f"choose one of {', '.join(ORIENTATIONS)}")
    points = checked_points(points)
    workers = int(workers)
    if workers < 1:
        raise PcnormalError(f"workers must be at least 1, got {workers}")
    if workers > 1 or scheduler is not None:
        _missing_dask()
    k = neighbourhood_size(method, estimate_kwargs)
    tiling = make_tiling(points, tile_points)
    if halo is None:
        # the whole-cloud MambaH-Fit: no check, a halo of one patch radius
        halo = first_halo(points, k if k is not None else _patch_size(estimate_kwargs))
    out = np.empty_like(points)
    n_tiles = len(tiling.tiles)
    info = {"tiles": n_tiles, "reruns": 0, "halo": float(halo)}

    def run_all(submit):
        """submit(list of (t, args)) -> iterator of (t, result) as tiles finish."""
        pending = {t: halo for t in range(n_tiles)}
        centre = 0.5 * (tiling.lo + tiling.hi)
        done = 0
        while pending:
            batch = ((t, _tile_args(points, tiling.tiles[t], tiling, centre, h, k))
                     for t, h in pending.items())          # made one at a time, as sent
            again = {}
            for t, (normals, failing) in submit(batch):
                if normals is None:
                    again[t] = 2.0 * pending[t]
                    info["reruns"] += 1
                    continue
                out[tiling.tiles[t].own] = normals
                done += 1
                if tile_done is not None:
                    tile_done(done, n_tiles)
            pending = again

    if workers == 1 and scheduler is None:
        run_all(lambda batch: ((t, _estimate_tile(*args, method, estimate_kwargs))
                               for t, args in batch))
    else:
        _on_dask(run_all, workers, scheduler, method, estimate_kwargs)
    if stats is not None:
        stats.update(info)
    if orient == "none":
        return out
    from .orient import orient as orient_normals

    vp = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
    threads = estimate_kwargs.get("threads")
    return orient_normals(points, out, mode=orient, viewpoint=vp, meta=meta,
                          report=orient_report, workers=-1 if threads is None else int(threads))


def _on_dask(run_all, workers: int, scheduler: Optional[str], method: str, kwargs: dict) -> None:
    """Run the tiles as Dask tasks: a LocalCluster of ``workers`` processes, or the cluster at
    ``scheduler``; each task is sent its tile's points only."""
    from distributed import Client, LocalCluster, as_completed

    kwargs = dict(kwargs)
    cluster = None
    if scheduler is None:
        if kwargs.get("threads") is None:
            kwargs["threads"] = 1                 # one thread per worker process
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="30s")
        except OSError as exc:
            raise PcnormalError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    try:
        def submit(batch):
            futures = {}
            for t, args in batch:
                data = client.scatter(args[0])      # the tile's points, to one worker
                fut = client.submit(_estimate_tile, data, *args[1:], method, kwargs,
                                    pure=False)
                futures[fut] = (t, data)
            for fut in as_completed(list(futures)):
                t, data = futures.pop(fut)
                result = fut.result()
                fut.release()
                data.release()
                yield t, result

        run_all(submit)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
