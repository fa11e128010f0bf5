"""Tiled estimation: a cloud cut into tiles with halos, each estimated alone, the results joined.

Split a cloud into spatial tiles with halos, estimate each tile on its own (in this process, or as
tasks on a Dask cluster), and put the per-tile results back.

Tiles
    The leaves of a k-d split of the cloud's bounding box, balanced by count on a uniform
    sample: each holds about ``tile_points`` points (n / ceil(n / tile_points) of them). Every
    point is the *own* point of exactly one tile (its leaf); a tile is sent with a *halo*: the
    points within ``H`` of its box (per axis, the box grown by ``H``). Only the own points'
    normals come back.

Halo check (correctness is checked, not assumed)
    A neighbourhood of ``k`` points (PCA and jet: their ``k``; MambaH-Fit per point: the model's
    patch size N, e.g. 700 for Ours-L) is complete in a tile when the own point's k-th neighbour
    distance within the tile is at most its distance to the edge of the halo region (the grown box;
    a face beyond the cloud's box is no edge: nothing lies outside it). Every point outside the
    halo region is then farther than the k-th neighbour, so the tile's k nearest neighbours are the
    whole cloud's. Each task checks this for all its own points after it estimated them, on the
    neighbourhoods the estimator itself queried (:class:`~pcnormal.tiles.grid.FrameIndex`
    records each point's farthest neighbour; no second kNN query); a tile with a failing point
    is sent again with a halo at least twice as wide and wider than the farthest neighbour it
    lacked (at the latest the halo covers the whole cloud, where the check always holds).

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
      run on its points plus halo (:mod:`pcnormal.estimators.wholecloud`, answered at the own
      points); no halo check applies. A ``time_budget`` is the whole job's: converted into patches
      once (one rate, on the client), each tile spends the share of them its own points hold (plus
      the network its halo's neighbours need); a budget for every point is the network at every own
      point, as ``exact``.
    - Orientation: ``viewpoint`` and ``up`` are per point: equal to the untiled run's.
      ``mst``/``outward`` propagate over each tile's region (own points + an orientation halo
      of about :data:`~pcnormal.tiles.run.ORIENT_HALO_K` neighbours' radius), then choose one
      sign per tile component from the overlaps and each part's global sign by the rules of
      :mod:`pcnormal.orientation.parts` (:mod:`pcnormal.tiles.stitch`); where a part's rule is a
      guess, the untiled orientation of a sample decides whether the cloud is one view and the
      points follow it (:mod:`pcnormal.tiles.view`). Nothing is exact here: the
      tiles' graphs differ from the whole cloud's near their edges; measured on noisy tori and boxes
      in ``tests/test_tiles.py`` (consistency within 0.5 % of the untiled run's).

Engines
    ``workers=1`` and no ``scheduler``: tiles run one after another in this process (no Dask).
    ``workers=N > 1``: a ``distributed.LocalCluster`` of N worker processes, one thread each,
    started and closed by the call. ``scheduler="ADDRESS"``: a ``distributed.Client`` on an
    existing cluster. Each task receives only its tile's points (own + halo), never the cloud;
    at most two tasks per worker are out at once (:mod:`pcnormal.tiles.engine`).

Stores
    :func:`estimate_tiled` takes an array; :func:`estimate_files` reads LAS/LAZ and binary PLY
    files in chunks into a scratch folder, one pair of files per tile
    (:mod:`pcnormal.tiles.cells`), and writes each input's output in chunks with every
    dimension kept, so no process holds the cloud: the client holds a chunk, a tile in flight
    per worker, per-node numbers, and where a part's sign is a guess the single view's sample
    (up to :data:`~pcnormal.tiles.view.VIEW_SAMPLE` points).

Modules: :mod:`~pcnormal.tiles.grid` (tiles, halos), :mod:`~pcnormal.tiles.cells` (stores),
:mod:`~pcnormal.tiles.tasks` (what a worker does), :mod:`~pcnormal.tiles.stitch` (signs across
tiles), :mod:`~pcnormal.tiles.view` (the single view), :mod:`~pcnormal.tiles.engine` (Dask),
:mod:`~pcnormal.tiles.run` (the pipeline).
"""
from .engine import missing_dask
from .grid import DEFAULT_TILE_POINTS, Tile, Tiling, first_halo, make_tiling
from .run import ORIENT_HALO_K, estimate_files, estimate_tiled, neighbourhood_size, orient_tiled

__all__ = ["DEFAULT_TILE_POINTS", "ORIENT_HALO_K", "Tile", "Tiling", "estimate_files",
           "estimate_tiled", "first_halo", "make_tiling", "missing_dask", "neighbourhood_size",
           "orient_tiled"]
