"""Where the tiles' points are: in memory (an array) or spilled to disk cell by cell from
streamed files, so that no process ever holds a whole cloud that does not fit in memory.

Both stores answer the same two questions for the tile pipeline (:mod:`pcnormal.tiles.run`):
the own points of a tile, and its region (own points first, then the halo: the points of the
neighbouring cells within ``halo`` of its box), each with the points' cloud ids. A cloud id
numbers the kept points of all input files in order (file after file, row after row).
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from .grid import SAMPLE, Tile, Tiling, make_tiling, plan_tiles

#: rows per chunk when files are read or written piece by piece
CHUNK_ROWS = 1_000_000


class Cells:
    """The points of each tile (its leaf of the k-d split: a *cell* here), and the tiles'
    regions built from them."""

    tiling: Tiling
    n: int

    def cell(self, code: int):
        """(ids ascending, (m, 3) float64 points) of the cell ``code`` (empty if unoccupied)."""
        raise NotImplementedError

    def own(self, t: int):
        """(ids, points) of tile ``t``'s own points."""
        return self.cell(self.tiling.tiles[t].code)

    def region(self, t: int, halo: float):
        """(ids, points, n_own): tile ``t``'s own points, then every other point within
        ``halo`` of its box per axis (ascending ids)."""
        tile: Tile = self.tiling.tiles[t]
        ids, pts = self.own(t)
        lo, hi = tile.lo - halo, tile.hi + halo
        h_ids, h_pts = [], []
        for code in self.tiling.cells_near(tile.code, halo):
            if code == tile.code:
                continue
            ci, cp = self.cell(int(code))
            if len(ci):
                m = np.all((cp >= lo) & (cp <= hi), axis=1)
                h_ids.append(ci[m])
                h_pts.append(cp[m])
        if h_ids:
            hi_ids = np.concatenate(h_ids)
            order = np.argsort(hi_ids, kind="stable")
            ids = np.concatenate([ids, hi_ids[order]])
            pts = np.concatenate([pts, np.concatenate(h_pts)[order]])
        return ids, np.ascontiguousarray(pts), tile.n_own


class MemoryCells(Cells):
    """The cells of an in-memory cloud."""

    def __init__(self, points: np.ndarray, tile_points: int):
        self.points = points
        self.n = len(points)
        self.tiling = make_tiling(points, tile_points)
        self._by_code = {t.code: t for t in self.tiling.tiles}

    def cell(self, code: int):
        tile = self._by_code.get(code)
        if tile is None:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        return tile.own, self.points[tile.own]


class DiskCells(Cells):
    """The cells of one or more point files, spilled to ``folder`` in two streamed passes:
    the first finds the box, the count and a uniform sample (which size the grid), the second
    appends each chunk's points to their cell's files (``c<code>.ids``: int64 cloud ids,
    ``c<code>.xyz``: float64 points). Memory: a chunk at a time.

    ``sources``: :class:`pcnormal.io.Source` objects (:func:`pcnormal.io.open_source`).
    ``kept_rows(i)`` gives, for source i, the file rows of its kept points (all rows unless
    ``drop_invalid`` dropped some), and ``offsets[i]`` its first cloud id.
    """

    def __init__(self, sources: Sequence, folder: str, tile_points: int,
                 rows: int = CHUNK_ROWS, progress=None):
        self.sources = list(sources)
        self.folder = folder
        os.makedirs(folder, exist_ok=True)
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        total_rows = sum(s.n_rows for s in self.sources)
        p_sample = min(1.0, SAMPLE / max(total_rows, 1))
        rng = np.random.default_rng(0)
        sample, kept, self._rows = [], [], {}
        for i, src in enumerate(self.sources):
            n_kept, rows_of = 0, []
            for start, xyz, keep in src.chunks(rows):
                rows_of.append((start, len(xyz) if keep is None else keep))
                if keep is not None:
                    self._rows[i] = rows_of
                if len(xyz):
                    lo = np.minimum(lo, xyz.min(axis=0))
                    hi = np.maximum(hi, xyz.max(axis=0))
                    sample.append(xyz[rng.random(len(xyz)) < p_sample])
                n_kept += len(xyz)
                if progress is not None:
                    progress(len(xyz) if keep is None else len(keep))
            kept.append(n_kept)
        self.n = int(sum(kept))
        self.offsets = np.concatenate([[0], np.cumsum(kept)]).astype(np.int64)
        self.sample = np.concatenate(sample) if sample else np.zeros((0, 3))
        self.tiling = plan_tiles(self.sample, lo, hi, self.n, tile_points)
        n_cell: dict = {}
        for i, src in enumerate(self.sources):
            base = int(self.offsets[i])
            for start, xyz, keep in src.chunks(rows):
                ids = base + np.arange(len(xyz), dtype=np.int64)
                base += len(xyz)
                self._append(xyz, ids, n_cell)
        for code in sorted(n_cell):
            c_lo, c_hi = self.tiling.cell_box(code)
            self.tiling.tiles.append(Tile(code, c_lo, c_hi, n_cell[code]))

    def _append(self, xyz: np.ndarray, ids: np.ndarray, n_cell: dict) -> None:
        code = self.tiling.codes(xyz)
        order = np.argsort(code, kind="stable")
        codes, starts = np.unique(code[order], return_index=True)
        for c, sel in zip(codes, np.split(order, starts[1:])):
            c = int(c)
            with open(self._path(c, "ids"), "ab") as f:
                f.write(ids[sel].tobytes())
            with open(self._path(c, "xyz"), "ab") as f:
                f.write(np.ascontiguousarray(xyz[sel]).tobytes())
            n_cell[c] = n_cell.get(c, 0) + len(sel)

    def _path(self, code: int, what: str) -> str:
        return os.path.join(self.folder, f"c{code}.{what}")

    def cell(self, code: int):
        path = self._path(code, "ids")
        if not os.path.exists(path):
            return np.zeros(0, np.int64), np.zeros((0, 3))
        ids = np.fromfile(path, dtype=np.int64)
        pts = np.fromfile(self._path(code, "xyz"), dtype=np.float64).reshape(-1, 3)
        return ids, pts

    def kept_rows(self, i: int) -> np.ndarray:
        """File rows of source i's kept points, ascending."""
        if i not in self._rows:
            return np.arange(self.offsets[i + 1] - self.offsets[i], dtype=np.int64)
        return np.concatenate([start + (np.arange(kept) if np.ndim(kept) == 0
                                        else np.flatnonzero(kept))
                               for start, kept in self._rows[i]]).astype(np.int64)

    def remove(self) -> None:
        """Delete the spilled cell files."""
        for tile in self.tiling.tiles:
            for what in ("ids", "xyz"):
                try:
                    os.remove(self._path(tile.code, what))
                except FileNotFoundError:
                    pass
