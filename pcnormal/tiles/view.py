"""The single view across tiles: the untiled view search on a sample of the cloud, followed point
by point.

An object scanned from one side in an object-centred frame has no sensor to face; untiled,
:mod:`pcnormal.orientation.view` finds the view the cloud was seen from and re-signs its smooth
pieces to face it (the propagation can flip an object against the floor it stands on: ``bear``
on a floor, 82 % right). The tiles have no smooth pieces across their boundaries, so where the
tiled rules could only guess a part's sign (terrain-like ``up``, the ``outward`` guess) the
whole orientation is run untiled on a sample of at most :data:`VIEW_SAMPLE` of the cloud's
points (every point up to that), with their tiled normals; where that finds a single view,
every point of those parts takes the sign that makes it agree with its :data:`FOLLOW_K`
nearest sample points as the untiled run oriented them (the sum of the dot products; a point
of the sample is its own nearest). Elsewhere nothing changes: a sensor confirmed, closed
parts, a cloud that is not one view.
"""
from __future__ import annotations

from typing import Callable, Optional

import numpy as np
from scipy.spatial import cKDTree

from ..orientation.parts import PartReport

__all__ = ["VIEW_SAMPLE", "FOLLOW_K", "GUESSED_RULES", "ViewSample", "follow_sample_view"]

#: at most this many points of the cloud are oriented untiled: one tile's worth by default (the
#: memory a tile takes anyway); every point up to that. A sparser sample of a small cloud is
#: fragile: 10,000 of a 47k-point view oriented `rocker-arm-v0` 74.75 % right, 34k-95k of its
#: 169k-point view 99.99-100 % (docs/orientation.md, session 68)
VIEW_SAMPLE = 1_000_000
#: sample points each point's sign follows
FOLLOW_K = 4
#: the tiled rules that are guesses the view may overrule (as the untiled orientation's)
GUESSED_RULES = ("up", "outward (guess)")


class ViewSample:
    """The points drawn for the view search (each with probability ``VIEW_SAMPLE / n_points``),
    tile by tile as the caller reads them (:meth:`add`), so that no extra pass reads the tiles."""

    def __init__(self, n_points: int, seed: int = 0):
        self.p = min(1.0, VIEW_SAMPLE / max(1, n_points))
        self.rng = np.random.default_rng(seed)
        self.ids: list = []
        self.pts: list = []

    def add(self, ids: np.ndarray, pts: np.ndarray) -> None:
        keep = self.rng.random(len(ids)) < self.p
        self.ids.append(ids[keep])
        self.pts.append(pts[keep])


def follow_sample_view(sample: ViewSample, cells, get: Callable, put: Callable,
                       part_of: Callable, guessed: np.ndarray, *, viewpoint=None, meta=None,
                       report: Optional[PartReport] = None, workers: int = -1) -> int:
    """Re-sign the points of the ``guessed`` parts ((n_parts,) bool) to follow the single view
    the untiled orientation finds on ``sample`` (drawn from ``cells``' tiles; ``get(ids)``: the
    oriented normals, ``put(ids, normals)``, ``part_of(ids)``: each point's part); returns the
    points re-signed (0 where the sample is not one view). ``report`` gets the view and that
    count."""
    from ..orientation.orient import orient

    if not np.any(guessed) or not sample.ids:
        return 0
    ids_s = np.concatenate(sample.ids)
    if len(ids_s) < 2:
        return 0
    pts_s = np.concatenate(sample.pts)
    seen = PartReport()
    oriented = orient(pts_s, get(ids_s), mode="mst", viewpoint=viewpoint, meta=meta,
                      report=seen, workers=workers)
    if seen.view is None:
        return 0
    tree = cKDTree(pts_s)
    k = min(FOLLOW_K, len(pts_s))
    flipped = 0
    for t in range(len(cells.tiling.tiles)):
        ids, pts = cells.own(t)
        sel = np.flatnonzero(guessed[part_of(ids)])
        if not len(sel):
            continue
        normals = np.array(get(ids), dtype=np.float64)
        _, nb = tree.query(pts[sel], k=k, workers=workers)
        nb = nb.reshape(len(sel), k)
        agree = np.einsum("rki,ri->r", oriented[nb], normals[sel])
        flip = sel[agree < 0]
        if len(flip):
            normals[flip] *= -1.0
            put(ids, normals)
            flipped += len(flip)
    if report is not None:
        report.view, report.view_flipped = seen.view, flipped
        _follow_rules(report, guessed)
    return flipped


def _follow_rules(report: PartReport, guessed: np.ndarray) -> None:
    """As untiled: the largest guessed part keeps its rule's name, the other guessed parts
    face the view as it does (``view (follows)``)."""
    if len(report.rules) != len(guessed) or len(report.sizes) != len(guessed):
        return
    anchor = int(np.argmax(np.where(guessed, report.sizes, -1)))
    for i in np.flatnonzero(guessed):
        if i != anchor:
            report.rules[i] = "view (follows)"
