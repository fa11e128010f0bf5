"""The work one tile does, on a worker: estimate its own normals (after the halo check),
propagate a consistent orientation over its region, and count the votes for the global signs.

Every task takes plain arrays (its region only, never the cloud) and returns plain arrays, so
that it runs the same in this process and on a Dask worker.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .grid import FrameIndex, edge_distance


def estimate_tile(points: np.ndarray, n_own: int, centre: np.ndarray, region_lo, region_hi,
                  open_lo, open_hi, k: Optional[int], method: str, kwargs: dict):
    """``points`` = own points (first ``n_own``) + halo, in world coordinates.

    The halo check (with ``k``, where the region has faces with points beyond them): every
    neighbourhood the estimator queried at an own point must lie inside the region, i.e. its
    farthest neighbour (:attr:`FrameIndex.reach`) no farther than the point's distance to an
    open face. Returns ``(normals of the own points, None)``, or ``(None, (n_failing, reach))``
    where the check fails (``reach``: the farthest neighbour a failing point needed; inf where
    the region holds fewer than ``k`` points): the tile must run again with a wider halo.
    """
    from ..estimate import estimate

    checking = k is not None and bool(np.any(open_lo) or np.any(open_hi))
    if checking and len(points) < k:
        return None, (n_own, float("inf"))
    index = FrameIndex(points, centre, record=checking)
    own = np.arange(n_own, dtype=np.int64)
    kw = dict(kwargs)
    if method == "mambahfit" and kw.get("quality", "balanced") != "exact":
        kw["whole_cloud"] = True          # the whole-cloud run on tile + halo, at the own points
    normals = estimate(points, method=method, query_indices=own, index=index, **kw)
    if checking:
        reach = index.reach[index.rank[own]]
        room = edge_distance(points[:n_own], region_lo, region_hi, open_lo, open_hi)
        failing = ~(reach <= room)
        if failing.any():
            return None, (int(np.count_nonzero(failing)), float(reach[failing].max()))
    return normals, None


def orient_tile(points: np.ndarray, normals: np.ndarray, n_own: int, centre: np.ndarray,
                sensor: Optional[np.ndarray], k: int, step: int, threads: Optional[int]) -> dict:
    """Consistent propagation over the tile's region
    (:func:`pcnormal.orientation.orient.consistent_guide`) and what the global signs need from it
    (:mod:`pcnormal.tiles.stitch`).

    Returns a dict of arrays: ``sign`` (int8, every region point: +1 where its normal agrees
    with the tile's propagated guide), ``label`` (int32, its component in the tile's graph),
    ``n_comp``; and per component, over the *own* points only: ``size``, ``tested`` and
    ``hits`` (the boundary test at every ``step``-th own point), ``vertical`` (guide within
    45 degrees of vertical), ``up`` (sum of the guide's z), ``facing``/``facing_sum`` (with a
    ``sensor``: the count and the sum of the signs of guide . (sensor - point)), and for the
    whole tile ``evidence`` (with a ``sensor``: :func:`pcnormal.orientation.sensor.sensor_evidence`
    over the own points, on the tile's spanning tree), ``proj_hi``/``proj_lo`` ((26, n_comp)
    extremes of the centred points along the 26 directions).
    """
    from ..orientation.orient import _directions, consistent_guide
    from ..orientation.parts import boundary_mask
    from ..orientation.sensor import crease_points, sensor_evidence

    workers = -1 if threads is None else int(threads)
    index = FrameIndex(points, centre)
    guide, label, n_comp, parent = consistent_guide(points, normals, k=k, index=index,
                                                    workers=workers, with_parent=True)
    unit_dot = np.einsum("ij,ij->i", normals, guide)
    sign = np.where(unit_dot < 0, -1, 1).astype(np.int8)
    lab = label[:n_own]
    g = guide[:n_own]
    pts = points[:n_own] - centre
    out = {"sign": sign, "label": label.astype(np.int32), "n_comp": int(n_comp)}
    out["size"] = np.bincount(lab, minlength=n_comp)
    # boundary test on an even sample of the own points (local order of the tile's index)
    rows = np.sort(index.rank[np.arange(0, n_own, max(1, int(step)))])
    if len(rows):
        local_guide = guide[index.order]
        hits = boundary_mask(index, local_guide, rows, workers)
        r_lab = label[index.order[rows]]
    else:
        hits, r_lab = np.zeros(0, bool), np.zeros(0, np.int64)
    out["tested"] = np.bincount(r_lab, minlength=n_comp)
    out["hits"] = np.bincount(r_lab, weights=hits, minlength=n_comp)
    out["vertical"] = np.bincount(lab, weights=np.abs(g[:, 2]) > np.cos(np.radians(45)),
                                  minlength=n_comp)
    out["up"] = np.bincount(lab, weights=g[:, 2], minlength=n_comp)
    if sensor is not None:
        f = np.einsum("ij,ij->i", g, np.asarray(sensor) - centre - pts)
        out["facing"] = np.bincount(lab, weights=f > 0, minlength=n_comp)
        out["facing_sum"] = np.bincount(lab, weights=np.sign(f), minlength=n_comp)
        own = np.zeros(len(points), dtype=bool)
        own[:n_own] = True
        out["evidence"] = sensor_evidence(points - centre, guide, parent,
                                          np.asarray(sensor) - centre, count=own,
                                          normals=normals,
                                          crease=crease_points(index, workers=workers))
    dirs = _directions()
    hi = np.full((len(dirs), n_comp), -np.inf)
    lo = np.full((len(dirs), n_comp), np.inf)
    for i, d in enumerate(dirs):
        proj = pts @ d
        np.maximum.at(hi[i], lab, proj)
        np.minimum.at(lo[i], lab, proj)
    out["proj_hi"], out["proj_lo"] = hi, lo
    return out


def vote_tile(points: np.ndarray, normals: np.ndarray, part: np.ndarray, centre: np.ndarray,
              threshold: np.ndarray):
    """The outward votes' sums over a tile's own points: ``normals`` signed as the stitched
    orientation has them, ``part`` each point's part (0..m-1 within this task), ``threshold``
    (26, m): a point is in its part's band along direction d when its projection reaches it.
    Returns ((26, m) sum of n . d, (26, m) sum of |n . d|) over the band points."""
    from ..orientation.orient import _directions

    pts = points - centre
    m = threshold.shape[1]
    num = np.zeros((26, m))
    den = np.zeros((26, m))
    for i, d in enumerate(_directions()):
        sel = pts @ d >= threshold[i, part]
        nd = normals[sel] @ d
        num[i] = np.bincount(part[sel], weights=nd, minlength=m)
        den[i] = np.bincount(part[sel], weights=np.abs(nd), minlength=m)
    return num, den
