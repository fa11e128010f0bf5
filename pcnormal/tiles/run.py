"""The tile pipeline: estimate every tile (halo-checked), orient across tiles, put the results
back; for an array in memory (:func:`estimate_tiled`) or for files read and written in chunks
(:func:`estimate_files`)."""
from __future__ import annotations

import math
import os
import shutil
import tempfile
from typing import Callable, Optional, Sequence

import numpy as np

from ..errors import InputError, PcnormalError
from .cells import CHUNK_ROWS, Cells, DiskCells, MemoryCells
from .engine import Engine
from .grid import DEFAULT_TILE_POINTS, first_halo, sample_of
from .stitch import Stitcher
from .tasks import estimate_tile, orient_tile, vote_tile
from .view import GUESSED_RULES, ViewSample, follow_sample_view

#: the orientation halo: this many neighbours' radius around each tile (the graph's 10-NN and
#: the boundary test's 32-NN stay complete, and neighbouring tiles share a band to compare)
ORIENT_HALO_K = 128
TileDone = Optional[Callable[[str, int, int], None]]


def neighbourhood_size(method: str, estimate_kwargs: dict) -> Optional[int]:
    """The k whose neighbourhoods must be complete in a tile: pca/jet's ``k`` (or its default),
    MambaH-Fit per point: the model's patch size N; None for the whole-cloud MambaH-Fit (no
    exact tiling, no check)."""
    from ..estimators import classical

    if method in ("pca", "jet"):
        k = estimate_kwargs.get("k")
        if k is None:
            k = classical.DEFAULT_PCA_K if method == "pca" else classical.DEFAULT_JET_K
        return int(k)
    if estimate_kwargs.get("quality", "balanced") != "exact":
        return None
    return patch_size(estimate_kwargs)


def patch_size(estimate_kwargs: dict) -> int:
    """The MambaH-Fit model's patch size N (the model is loaded once and cached)."""
    from ..estimate import _load_cached
    from ..shipped import DEFAULT_VARIANT, resolve_weights

    variant = estimate_kwargs.get("model")
    path = resolve_weights(variant or DEFAULT_VARIANT, estimate_kwargs.get("weights"))
    return int(_load_cached(path, variant).cfg.patch_size)


def _checked_options(method: str, orient: str, workers: int, estimate_kwargs: dict) -> None:
    from ..estimate import METHODS, ORIENTATIONS

    for bad in ("query_indices", "index", "progress", "phase", "report"):
        if estimate_kwargs.get(bad) is not None:
            raise PcnormalError(f"tiled estimation does not take {bad}")
        estimate_kwargs.pop(bad, None)
    if method not in METHODS:
        raise PcnormalError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if orient not in ORIENTATIONS:
        raise PcnormalError(f"unknown orientation {orient!r}; "
                            f"choose one of {', '.join(ORIENTATIONS)}")
    if int(workers) < 1:
        raise PcnormalError(f"workers must be at least 1, got {workers}")


def estimate_tiled(points: np.ndarray, *, method: str, tile_points: int = DEFAULT_TILE_POINTS,
                   workers: int = 1, scheduler: Optional[str] = None, halo: Optional[float] = None,
                   orient: str = "none", viewpoint=None, meta: Optional[dict] = None,
                   orient_report=None, tile_done: TileDone = None,
                   stats: Optional[dict] = None, **estimate_kwargs) -> np.ndarray:
    """Normals of ``points`` estimated tile by tile (:mod:`pcnormal.tiles`: tiles, halo check,
    orientation across tiles, what is guaranteed), as :func:`pcnormal.estimate` would give them.

    Args:
        points: (P, 3) coordinates.
        method: "pca", "jet" or "mambahfit" (as :func:`pcnormal.estimate`).
        tile_points: own points per tile, on average.
        workers: 1: in this process, no Dask; N > 1: a local Dask cluster of N processes.
        scheduler: address of an existing Dask scheduler (then ``workers`` is not used).
        halo: the first halo width (default: sized from the density by
            :func:`~pcnormal.tiles.grid.first_halo`); tiles whose check fails are run again
            with a halo at least twice theirs.
        orient, viewpoint, meta, orient_report: as :func:`pcnormal.estimate`; ``mst`` and
            ``outward`` propagate per tile and stitch the tiles' signs
            (:mod:`pcnormal.tiles.stitch`).
        tile_done: optional ``tile_done(phase, n_done, n_tiles)``, called when a phase
            ("estimate", "orient"; :func:`estimate_files` also "write", per output file) starts
            (``n_done`` 0) and as each of its tiles comes back.
        stats: optional dict, filled with ``tiles``, ``reruns`` (tiles sent again), ``halo``
            and, when oriented across tiles, ``orient_halo``, ``nodes`` and ``parts``.
        estimate_kwargs: the other :func:`pcnormal.estimate` options (k, order, model, weights,
            quality, threads, ...); not ``query_indices``, ``index`` or progress callables.

    Returns:
        (P, 3) float64 unit normals in input order.
    """
    from ..estimate import checked_points

    _checked_options(method, orient, workers, estimate_kwargs)
    points = checked_points(points)
    return _in_memory(points, np.empty_like(points), tile_points, method=method,
                      workers=workers, scheduler=scheduler, halo=halo, orient=orient,
                      viewpoint=viewpoint, meta=meta, orient_report=orient_report,
                      tile_done=tile_done, stats=stats, estimate_kwargs=estimate_kwargs)


def orient_tiled(points: np.ndarray, normals: np.ndarray, *, orient: str = "mst",
                 tile_points: int = DEFAULT_TILE_POINTS, workers: int = 1,
                 scheduler: Optional[str] = None, viewpoint=None, meta: Optional[dict] = None,
                 orient_report=None, tile_done: TileDone = None, stats: Optional[dict] = None,
                 threads: Optional[int] = None) -> np.ndarray:
    """Orient given ``normals`` of ``points`` tile by tile, as
    :func:`pcnormal.orientation.orient.orient` would on the whole cloud (``mst``/``outward``:
    stitched across tiles, see :mod:`pcnormal.tiles.stitch`; ``viewpoint``/``up``: per point).
    Returns (P, 3) float64."""
    from ..estimate import checked_points

    _checked_options("pca", orient, workers, {})
    points = checked_points(points)
    out = np.array(normals, dtype=np.float64, copy=True)
    if out.shape != points.shape:
        raise PcnormalError(f"normals {out.shape} and points {points.shape} must both be (P, 3)")
    return _in_memory(points, out, tile_points, method=None, workers=workers,
                      scheduler=scheduler, halo=0.0, orient=orient, viewpoint=viewpoint,
                      meta=meta, orient_report=orient_report, tile_done=tile_done,
                      stats=stats, estimate_kwargs={"threads": threads})


def _in_memory(points: np.ndarray, out: np.ndarray, tile_points: int, **options) -> np.ndarray:
    """:func:`_pipeline` on an array: the normals go to (and are read from) ``out``, the
    stitch's per-point arrays are in memory too."""
    n = len(points)

    def put(ids, values):
        out[ids] = values

    _pipeline(MemoryCells(points, tile_points), sample_of(points), lambda ids: out[ids], put,
              arrays=lambda: (np.zeros(n, dtype=np.int8), np.empty(n, dtype=np.int64)),
              **options)
    return out


def estimate_files(inputs: Sequence[str], outputs: Sequence[str], *, method: str,
                   input_format: Optional[str] = None, output_format: Optional[str] = None,
                   drop_invalid: bool = False, overwrite: bool = False,
                   work_dir: Optional[str] = None, tile_points: int = DEFAULT_TILE_POINTS,
                   workers: int = 1, scheduler: Optional[str] = None,
                   halo: Optional[float] = None, orient: str = "none", viewpoint=None,
                   orient_report=None, tile_done: TileDone = None,
                   read_progress: Optional[Callable[[int], Optional[Callable]]] = None,
                   stats: Optional[dict] = None, rows: int = CHUNK_ROWS,
                   **estimate_kwargs) -> int:
    """Estimate the files ``inputs`` as ONE cloud in tiles (halos cross files) and write each
    input's points with their normals to its ``outputs`` entry, every dimension kept
    (:func:`pcnormal.io.write_like`). LAS/LAZ and binary PLY are read and written in chunks
    of ``rows``: no process holds the cloud; its cells, normals and signs live in a scratch
    folder in ``work_dir`` (created if missing; default: beside the first output), removed at
    the end. Every output's folder must exist (nothing else is created). Other formats are read
    whole. ``read_progress(total_rows)``, if given, may return a ``progress(n)`` callable for
    the first pass over the files. Returns the number of points.
    Other options as :func:`estimate_tiled`.
    """
    from .. import io

    _checked_options(method, orient, workers, estimate_kwargs)
    if len(outputs) != len(inputs):
        raise PcnormalError("estimate_files needs one output per input")
    for out in outputs:               # the one output-folder rule: nothing is created
        if not os.path.isdir(os.path.dirname(os.path.abspath(out))):
            raise InputError(f"{out}: folder {os.path.dirname(out) or '.'!r} does not exist")
    sources = [io.open_source(p, input_format, drop_invalid=drop_invalid) for p in inputs]
    where = work_dir or os.path.dirname(os.path.abspath(outputs[0]))
    try:
        if work_dir:                  # scratch only: a given work_dir is made if missing
            os.makedirs(work_dir, exist_ok=True)
        folder = tempfile.mkdtemp(prefix=".pcnormal-tiles-", dir=where)
    except OSError as err:
        raise PcnormalError(f"{where}: cannot create the tiles' scratch folder "
                            f"({err.strerror})") from None
    try:
        progress = None if read_progress is None else \
            read_progress(sum(s.n_rows for s in sources))
        cells = DiskCells(sources, os.path.join(folder, "cells"), tile_points, rows=rows,
                          progress=progress)
        n = cells.n
        normals = np.lib.format.open_memmap(os.path.join(folder, "normals.npy"), "w+",
                                            np.float64, (max(n, 1), 3))

        def arrays():
            sign = np.lib.format.open_memmap(os.path.join(folder, "sign.npy"), "w+", np.int8,
                                             (max(n, 1),))
            node = np.lib.format.open_memmap(os.path.join(folder, "node.npy"), "w+",
                                             np.int64, (max(n, 1),))
            return sign, node

        def put(ids, values):
            normals[ids] = values

        meta = sources[0].meta if len(sources) == 1 else None
        _pipeline(cells, cells.sample, lambda ids: normals[ids], put,
                  method=method, workers=workers, scheduler=scheduler, halo=halo,
                  orient=orient, viewpoint=viewpoint, meta=meta, orient_report=orient_report,
                  tile_done=tile_done, stats=stats, arrays=arrays,
                  estimate_kwargs=estimate_kwargs)
        cells.remove()
        if tile_done is not None:
            tile_done("write", 0, len(outputs))
        for i, (src, out) in enumerate(zip(sources, outputs)):
            kept = cells.kept_rows(i)
            base = int(cells.offsets[i])

            def normals_of(start, stop, kept=kept, base=base):
                a, b = np.searchsorted(kept, [start, stop])
                block = np.zeros((stop - start, 3))
                block[kept[a:b] - start] = normals[base + a:base + b]
                return block

            io.write_like(src, out, output_format, normals_of, overwrite=overwrite, rows=rows)
            if tile_done is not None:
                tile_done("write", i + 1, len(outputs))
        return n
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _resolve_budget(kwargs: dict) -> None:
    """A time budget is the whole job's: turned into seconds and given the rate that converts it
    into patches here, once (:func:`pcnormal.estimate.budget_rate`), so that every tile (on any
    worker) converts it the same way; with ``cloud_points`` each tile then spends the share of
    the whole cloud's patches that its own points hold (its halo's network comes on top)."""
    from ..estimate import _budget_seconds, budget_rate

    seconds = _budget_seconds(kwargs.get("time_budget"))
    kwargs["time_budget"] = seconds
    if seconds and kwargs.get("network_rate") is None:
        rate = budget_rate(seconds, kwargs.get("views", 1), kwargs.get("model"),
                           kwargs.get("weights"), kwargs.get("device", "auto"),
                           kwargs.get("precision", "auto"), kwargs.get("threads"))
        kwargs["network_rate"] = None if rate is None else rate.patches_per_s


def _pipeline(cells: Cells, sample: np.ndarray, get, put, *, method, workers, scheduler, halo,
              orient, viewpoint, meta, orient_report, tile_done, stats, arrays,
              estimate_kwargs) -> None:
    """The phases on any store: estimate (halo-checked tiles), then orient."""
    kwargs = dict(estimate_kwargs)
    n = cells.n
    k = None if method is None else neighbourhood_size(method, kwargs)
    if halo is None:
        # the whole-cloud MambaH-Fit: no check, a halo of one patch radius
        halo = first_halo(sample, n, k if k is not None else patch_size(kwargs))
    info = {"tiles": len(cells.tiling.tiles), "reruns": 0, "halo": float(halo)}
    if method == "mambahfit" and kwargs.get("quality", "balanced") != "exact":
        kwargs["cloud_points"] = n            # the tiles' shares are the whole cloud's
        _resolve_budget(kwargs)
    with Engine(workers, scheduler) as engine:
        if engine.distributed and kwargs.get("threads") is None:
            kwargs["threads"] = 1                 # one thread per worker process
        if method is not None:              # None: orient the normals already there
            _estimate_phase(engine, cells, method, kwargs, k, float(halo), put, tile_done,
                            info)
        if orient in ("mst", "outward"):
            _orient_phase(engine, cells, sample, get, put, orient, viewpoint, meta,
                          orient_report, kwargs.get("threads"), tile_done, info, arrays)
    if orient in ("viewpoint", "up"):
        from ..orientation.orient import orient as orient_normals

        for t in range(len(cells.tiling.tiles)):
            ids, pts = cells.own(t)
            put(ids, orient_normals(pts, get(ids), mode=orient, viewpoint=viewpoint))
    if stats is not None:
        stats.update(info)


def tile_args(cells: Cells, t: int, halo: float, k: Optional[int]):
    """(own ids, the arguments of :func:`~pcnormal.tiles.tasks.estimate_tile` before method and
    options) for tile ``t`` with a halo of ``halo``: its region, the region's box and which of
    its faces have points beyond them, and the checked ``k``."""
    tiling = cells.tiling
    ids, pts, n_own = cells.region(t, halo)
    tile = tiling.tiles[t]
    r_lo, r_hi = tile.lo - halo, tile.hi + halo
    return ids[:n_own], (pts, n_own, tiling.centre, r_lo, r_hi, r_lo > tiling.lo,
                         r_hi < tiling.hi, k)


def _estimate_phase(engine: Engine, cells: Cells, method: str, kwargs: dict, k, halo: float,
                    put, tile_done: TileDone, info: dict) -> None:
    tiling = cells.tiling
    n_tiles = len(tiling.tiles)
    pending = {t: halo for t in range(n_tiles)}
    done = 0
    if tile_done is not None:
        tile_done("estimate", 0, n_tiles)
    while pending:
        def jobs(pending=pending):
            for t, h in pending.items():
                own, args = tile_args(cells, t, h, k)
                yield (t, own), (*args, method, kwargs)
        again = {}
        for (t, own), (normals, failing) in engine.map(estimate_tile, jobs()):
            if normals is None:
                # wide enough for the farthest neighbour a failing point needed (the region
                # edge is at least the halo away from any own point), at least twice the halo
                reach = failing[1]
                again[t] = max(2.0 * pending[t], 1.05 * reach if np.isfinite(reach) else 0.0)
                info["reruns"] += 1
                continue
            put(own, normals)
            done += 1
            if tile_done is not None:
                tile_done("estimate", done, n_tiles)
        pending = again


def _orient_phase(engine: Engine, cells: Cells, sample, get, put, orient, viewpoint, meta,
                  report, threads, tile_done: TileDone, info: dict, arrays) -> None:
    from ..orientation.orient import DEFAULT_MST_K
    from ..orientation.parts import BOUNDARY_SAMPLE
    from ..orientation.sensor import GUESSED, find_sensor, sees_all

    tiling = cells.tiling
    n_tiles = len(tiling.tiles)
    sensor = seen = None
    if orient == "mst":
        sensor = find_sensor(sample, viewpoint, meta)
    if sensor is not None and sensor.source in GUESSED:   # it must see every point it returns
        from scipy.spatial import cKDTree
        seen = sees_all(sample, cKDTree(sample), np.asarray(sensor.position, dtype=np.float64))
    halo = first_halo(sample, cells.n, ORIENT_HALO_K)
    step = max(1, math.ceil(cells.n / BOUNDARY_SAMPLE))
    sign, node = arrays()
    stitcher = Stitcher(sign, node, sensor, rules="parts" if orient == "mst" else "outward",
                        seen=seen)
    pos = None if sensor is None else np.asarray(sensor.position, dtype=np.float64)

    def jobs():
        for t in range(n_tiles):
            ids, pts, n_own = cells.region(t, halo)
            yield (ids, n_own), (pts, get(ids), n_own, tiling.centre, pos, DEFAULT_MST_K, step,
                                 threads)
    done = 0
    if tile_done is not None:
        tile_done("orient", 0, n_tiles)
    for (ids, n_own), result in engine.map(orient_tile, jobs()):
        stitcher.add(ids, n_own, result)
        done += 1
        if tile_done is not None:
            tile_done("orient", done, n_tiles)
    thresholds = stitcher.solve()
    for t in range(n_tiles):                       # the votes: a cheap pass, here
        ids, pts = cells.own(t)
        s, part = stitcher.part_signs(ids)
        parts, local = np.unique(part, return_inverse=True)
        num, den = vote_tile(pts, get(ids) * s[:, None], local, tiling.centre,
                             thresholds[:, parts])
        stitcher.add_votes(parts, num, den)
    stitcher.decide(report)
    # no sensor for some parts: is the cloud one view? (its sample drawn as the tiles are read)
    guessed = (None if stitcher.part_rules is None
               else np.isin(stitcher.part_rules, GUESSED_RULES))
    sample = ViewSample(cells.n) if guessed is not None and guessed.any() else None
    for t in range(n_tiles):
        ids, pts = cells.own(t)
        put(ids, stitcher.orient(ids, pts, get(ids)))
        if sample is not None:
            sample.add(ids, pts)
    if sample is not None:
        follow_sample_view(sample, cells, get, put, lambda ids: stitcher.part_signs(ids)[1],
                           guessed, viewpoint=viewpoint, meta=meta, report=report,
                           workers=threads or -1)
    info.update(orient_halo=float(halo), nodes=int(stitcher.n_nodes),
                parts=int(stitcher.n_parts))
