"""Normal orientation, a separate step after estimation.

Modes of :func:`orient`:

``none``
    signs left as the estimator produced them (arbitrary for PCA and jet).
``viewpoint``
    each normal flipped to face ``viewpoint`` (default: the origin, i.e. the scanner for most
    scans).
``up``
    each normal flipped to have n_z >= 0 (terrain, aerial LiDAR).
``mst``
    consistent propagation over a neighbourhood graph (Hoppe et al. 1992), then a global sign per
    connected part by the part's kind (:mod:`pcnormal.orientation.parts`): closed parts outward,
    open parts (single-view scans) towards the sensor (:mod:`pcnormal.orientation.sensor`:
    ``viewpoint``, else the file's, else the origin of a cloud in its sensor's frame, if the
    propagated normals confirm it: seen from it at clear angles and one-sided), open terrain up.
``outward``
    the same propagation with every part outward (what ``mst`` did before it told parts apart).

How ``mst`` works (all steps vectorised; no Python loop over points):

1. **Graph.** kNN graph (k = :data:`DEFAULT_MST_K`); an edge joins i and j when either is among
   the other's k nearest (the MST treats the directed kNN lists as undirected edges).
2. **Guide normals.** A sign-free smoothing of the input normals over the (symmetrised) graph:
   passes of g_i <- unit(sum_{j in N(i)+i} (g_j . g_i) g_j), one power-iteration step of the
   local normal tensor sum_j g_j g_j^T, so it does not depend on the signs. Relative signs and
   weights are taken from the guide, which tames the odd wild normal that would otherwise flip a
   whole subtree. ``smooth="auto"``: 2 passes, more (up to 12) while neighbouring guide normals
   disagree (mean |g_i . g_j| over the edges below 0.95), so clean normals cost 2 passes and very
   noisy ones get a wider effective neighbourhood.
3. **MST.** Edge weight ``1 - |g_i . g_j|`` (Hoppe's),
   ``scipy.sparse.csgraph.minimum_spanning_tree``.
   The kNN graph already keeps edges short; adding an edge-length term to the weight only hurt
   (on a noisy torus with poor normals, 0.3 x length / mean length dropped 95.8% to 66.5%).
4. **Propagation.** One breadth-first traversal of the spanning forest (a virtual root joins one
   node per connected component); the sign of every node relative to its component's root is the
   product of the relative signs ``sign(g_i . g_parent)`` along its tree path, computed for all
   nodes at once by pointer jumping (log2(depth) vectorised steps).
5. **Global sign, per connected component.** Outward: for 26 directions d, the points within 2% of
   the component's extent from its extreme along d lie on the convex hull, where an outward normal
   has n . d > 0; each direction casts a vote sum(n . d) / sum|n . d| over its band and the
   component is flipped when the votes sum to less than zero. ``mst`` first decides each part's
   rule (:func:`pcnormal.orientation.parts.part_rules`): a part is closed when it has (nearly) no
   boundary points and its 26 votes agree; closed parts take the outward vote (or, around a given
   sensor, face it), open parts with a sensor the vote of facing it, open terrain-like parts that of
   n_z. A sensor guessed from the sensor frame is checked first, over the spanning tree cut
   into smooth pieces at folds and creases (:func:`pcnormal.orientation.sensor.sensor_evidence`,
   :func:`pcnormal.orientation.sensor.creases`), for what it sees (no point behind
   another on its line of sight, :func:`pcnormal.orientation.sensor.sees_all`), and no position
   found from the cloud may see it much better (:func:`pcnormal.orientation.view.confirms_view`):
   an origin inside or just below an object is no sensor, and the parts get the rules without
   one. Parts without a
   sensor (up, outward as a guess) that look like a single view first have their smooth pieces
   re-signed to face it (:mod:`pcnormal.orientation.view`): an object the propagation flipped
   against the floor it rests on comes back (the pieces whole across creases, or cut there
   too where the whole pieces' view shows the object's shadow as holes). The largest such part
   keeps its rule's sign (or, under the outward guess, faces a view known to be in front); the
   others face the view as it does (``view``, ``view (follows)``).
6. **Output.** Each *input* normal keeps its direction and takes the sign that agrees with its
   oriented guide normal; in an open part with a sensor, each normal then faces the sensor
   unless it is within 2.9 degrees of perpendicular to its line of sight (``GRAZING_COS``),
   since a single view sees every surface from the sensor's side.

Exact duplicate points are collapsed before all this (copies take their representative's sign).
Each connected component of the graph is its own part: the inner wall of a hollow shell, if it
is a separate component, is oriented away from its own centre, and a small fragment (a sparse
region the kNN graph does not reach, under :data:`pcnormal.orientation.parts.MIN_PART` points)
counts as open.

Measured (``python benchmarks/orient_bench.py``, 2 shared vCPUs, kd-tree build included): torus
and box, clean and sigma = 0.6% of the bbox diagonal, PCA normals at the default k = 150:
0.5-0.7 s at 100k and 5-11 s at 1M points, 100% outward-consistent clean and at 100k noisy,
99.8% on the noisy 1M torus and box (CGAL's MST: 1-1.4 s / 15-19 s, 84.6% on a noisy 1M torus).
With deliberately poor input normals (PCA k = 18, mean error 50 deg) the noisy 1M torus still
gets 85.4% (about 15 s, the rough field takes 12 smoothing passes).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Callable, Optional, Union

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import (
    breadth_first_order,
    connected_components,
    minimum_spanning_tree,
)

from ..neighbours import KNNIndex, batch_size_for, build_tree
from .parts import GRAZING_COS, PartReport, part_rules
from .sensor import (CLEAR_COS, GUESSED, Sensor, confirms, crease_points, find_sensor,
                     first_failing, opposite_cones, sees_all, sensor_evidence, smooth_pieces)
from .view import (HOLE_TIE, MIN_VIEW_SHARE, View, confirms_view, cosines, image_holes,
                   resign, single_view)

__all__ = ["DEFAULT_MST_K", "DEFAULT_SMOOTH", "ORIENT_MODES", "consistent_guide", "orient",
           "orient_mst"]

ORIENT_MODES = ("none", "viewpoint", "up", "mst", "outward")
DEFAULT_MST_K = 10
DEFAULT_SMOOTH = "auto"
#: "auto" smoothing: at least SMOOTH_MIN passes, more while the mean |g_i . g_j| over the graph's
#: edges is below SMOOTH_TARGET (a rough normal field), at most SMOOTH_MAX
SMOOTH_MIN, SMOOTH_TARGET, SMOOTH_MAX = 2, 0.95, 12

Progress = Optional[Callable[[int], None]]


def orient(
    points: np.ndarray,
    normals: np.ndarray,
    mode: str = "none",
    viewpoint: Optional[Sequence[float]] = None,
    k: int = DEFAULT_MST_K,
    index: Optional[KNNIndex] = None,
    progress: Progress = None,
    workers: int = -1,
    meta: Optional[dict] = None,
    report: Optional[PartReport] = None,
) -> np.ndarray:
    """Orient unit normals.

    Parameters
    ----------
    points : (P, 3) coordinates the normals belong to (world frame, any float dtype).
    normals : (P, 3) normals, signs arbitrary.
    mode : "none", "viewpoint", "up", "mst" or "outward" (see the module docstring).
    viewpoint : (3,) world position; for "viewpoint" the normals face it (default the origin); for
        "mst" it is the sensor that open parts face (:mod:`pcnormal.orientation.sensor`).
    k : neighbours per point in the "mst" graph.
    index : a prebuilt :class:`~pcnormal.neighbours.KNNIndex` of exactly ``points`` (for "mst").
    progress : optional ``progress(n)`` callable; "mst" advances it over P points.
    workers : kd-tree threads (-1: all cores).
    meta : the file's format data (:attr:`pcnormal.io.PointCloud.meta`), for "mst": a recorded
        acquisition viewpoint is the sensor when ``viewpoint`` is not given.
    report : a :class:`pcnormal.orientation.parts.PartReport`, filled in by "mst" with each part's
    rule.

    Returns
    -------
    (P, 3) float64 normals: the input directions with signs chosen by ``mode``.
    """
    if mode not in ORIENT_MODES:
        raise ValueError(f"unknown orientation mode {mode!r}; "
                         f"choose one of {', '.join(ORIENT_MODES)}")
    normals = np.array(normals, dtype=np.float64, copy=True)
    points = np.asarray(points, dtype=np.float64)
    if normals.shape != points.shape or points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points {points.shape} and normals {normals.shape} must both be (P, 3)")
    if mode == "none" or len(points) == 0:
        return normals
    if mode == "up":
        normals[normals[:, 2] < 0] *= -1.0
        return normals
    if mode == "viewpoint":
        vp = (np.zeros(3) if viewpoint is None
              else np.asarray(viewpoint, dtype=np.float64).reshape(3))
        facing = np.einsum("ij,ij->i", normals, vp - points)
        normals[facing < 0] *= -1.0
        return normals
    if mode == "outward":
        return orient_mst(points, normals, k=k, index=index, progress=progress, workers=workers,
                          rules="outward")
    return orient_mst(points, normals, k=k, index=index, progress=progress, workers=workers,
                      sensor=find_sensor(points, viewpoint, meta), report=report)


# --------------------------------------------------------------------------------------------------
# mst


def orient_mst(
    points: np.ndarray,
    normals: np.ndarray,
    k: int = DEFAULT_MST_K,
    index: Optional[KNNIndex] = None,
    viewpoint: Optional[Sequence[float]] = None,
    smooth: Union[int, str] = DEFAULT_SMOOTH,
    progress: Progress = None,
    workers: int = -1,
    sensor: Optional[Sensor] = None,
    rules: str = "parts",
    report: Optional[PartReport] = None,
) -> np.ndarray:
    """Consistent orientation by MST propagation, with each part's global sign by its rule.

    ``rules="parts"``: closed parts outward, open ones towards ``sensor`` (or ``viewpoint``,
    the same as a given sensor), see :mod:`pcnormal.orientation.parts`; ``rules="outward"``: every
    part outward. Exact duplicate points are collapsed first (a kNN graph over many copies of the
    same point falls apart into small pieces, each with a guessed global sign); every copy then
    takes the sign of its representative (the copy with the longest normal).
    """
    normals = np.array(normals, dtype=np.float64, copy=True)
    points = np.asarray(points, dtype=np.float64)
    if sensor is None and viewpoint is not None:
        sensor = Sensor(np.asarray(viewpoint, dtype=np.float64).reshape(3), "given")
    P = len(points)
    if P == 0:
        return normals
    if P == 1:
        return orient(points, normals, "viewpoint" if sensor is not None else "none",
                      None if sensor is None else sensor.position)
    if index is None or index.n_points != P:
        index = build_tree(points)
    unit = _unit(normals)
    kw = dict(k=k, sensor=sensor, rules=rules, smooth=smooth, workers=workers, report=report)
    got = _oriented_guide(index, unit, progress=progress, **kw)
    if got is None:  # exact duplicates: orient the distinct points, then spread to the copies
        first, inverse = _unique_rows(index.centred_points, -np.linalg.norm(normals, axis=1))
        guide, face = _oriented_guide(build_tree(points[first]), unit[first], progress=None,
                                      allow_duplicates=True, **kw)
        guide, face = guide[inverse], face[inverse]
    else:
        guide, face = got
    normals[np.einsum("ij,ij->i", normals, guide) < 0] *= -1.0
    if face.any():
        # open parts seen from the sensor: each normal faces it, unless nearly perpendicular to
        # its line of sight (there the propagated sign stands)
        v = sensor.position - points[face]
        n = unit[face]
        c = np.einsum("ij,ij->i", n, v) / np.maximum(np.linalg.norm(v, axis=1), 1e-300)
        sel = np.nonzero(face)[0][np.abs(c) > GRAZING_COS]
        flip = sel[np.einsum("ij,ij->i", normals[sel], sensor.position - points[sel]) < 0]
        normals[flip] *= -1.0
    return normals


def consistent_guide(points: np.ndarray, normals: np.ndarray, *, k: int = DEFAULT_MST_K,
                     index: Optional[KNNIndex] = None, smooth: Union[int, str] = DEFAULT_SMOOTH,
                     workers: int = -1, with_parent: bool = False):
    """Steps 1-4 of the module doc alone, with no global sign: ``(guide, labels, n_comp)``, the
    (P, 3) guide normals signed consistently within each connected component of the graph, each
    point's component and their number, in input order; ``with_parent``: and each point's
    parent in the spanning forest (input order; a root is its own). Tiles
    (:mod:`pcnormal.tiles.stitch`) propagate this way and choose the global signs over all
    tiles. Exact duplicate points take their representative's guide and component."""
    points = np.asarray(points, dtype=np.float64)
    P = len(points)
    if index is None or index.n_points != P:
        index = build_tree(points)
    unit = _unit(np.asarray(normals, dtype=np.float64))
    if P < 2:
        out = (unit.copy(), np.zeros(P, dtype=np.int64), P)
        return out + (np.arange(P),) if with_parent else out
    kw = dict(k=k, smooth=smooth, progress=None, workers=workers)
    got = _propagate(index, unit[index.order], **kw)
    if got is not None:
        guide, labels, n_comp, parent = got
        out_g, out_l, out_p = np.empty_like(guide), np.empty_like(labels), np.empty_like(parent)
        out_g[index.order], out_l[index.order] = guide, labels
        out_p[index.order] = index.order[parent]
        return (out_g, out_l, n_comp, out_p) if with_parent else (out_g, out_l, n_comp)
    first, inverse = _unique_rows(index.centred_points, -np.linalg.norm(normals, axis=1))
    got = consistent_guide(points[first], unit[first], k=k, smooth=smooth, workers=workers,
                           with_parent=True)
    g, lab, n_comp, par = got
    if with_parent:
        return g[inverse], lab[inverse], n_comp, first[par[inverse]]
    return g[inverse], lab[inverse], n_comp


def _unique_rows(x: np.ndarray, tiebreak: np.ndarray):
    """(first, inverse): one representative per distinct row of ``x`` (the one with the smallest
    ``tiebreak``), and for every row the position of its representative in ``first``."""
    order = np.lexsort((tiebreak, x[:, 2], x[:, 1], x[:, 0]))
    xs = x[order]
    new = np.ones(len(x), dtype=bool)
    new[1:] = np.any(xs[1:] != xs[:-1], axis=1)
    group = np.cumsum(new) - 1
    inverse = np.empty(len(x), dtype=np.int64)
    inverse[order] = group
    return order[new], inverse


def _oriented_guide(index: KNNIndex, unit: np.ndarray, *, k: int, sensor: Optional[Sensor],
                    rules: str, smooth, progress: Progress, workers: int,
                    report: Optional[PartReport], allow_duplicates: bool = False):
    """Steps 1-5 of the module doc: ((P, 3) consistently oriented guide normals, (P,) bool:
    the points of open parts that face the sensor), in input order; ``None`` when the cloud
    holds exact duplicate points (unless ``allow_duplicates``)."""
    P = index.n_points
    # Work in the index's spatial order (point r of the working arrays is cloud point perm[r]):
    # neighbours are then close in memory, which makes every gather below 2-3x faster on
    # shuffled clouds.
    perm = index.order
    pts = index.local_points
    u = unit[perm]   # the input normals in the index's order, as pts
    got = _propagate(index, u, k=k, smooth=smooth, progress=progress, workers=workers,
                     allow_duplicates=allow_duplicates)
    if got is None:
        return None
    guide, labels, n_comp, parent = got
    # 5. global sign per component, by its rule (pcnormal.orientation.parts)
    face = np.zeros(P, dtype=bool)
    votes = _outward_votes(pts, guide, labels, n_comp, per_direction=True)
    outward = votes.sum(axis=0)
    if rules == "outward":
        vote = outward
    else:
        agreement = np.divide(np.abs(outward), np.abs(votes).sum(axis=0),
                              out=np.zeros(n_comp), where=outward != 0)
        evidence = verdict = cut = None
        if sensor is not None and sensor.source in GUESSED:   # the cloud must confirm it
            at = np.asarray(sensor.position, dtype=np.float64) - index.centre
            cut = _crease_pieces(index, guide, parent, u, workers)
            evidence = sensor_evidence(pts, guide, parent, at, pieces=cut)
            verdict = first_failing(
                confirms(evidence),
                lambda: sees_all(pts, index.tree, at),   # it sees every point it returns
                lambda: confirms_view(                   # and no position sees it much better
                    single_view(pts, guide, cut[1], cut[0], labels, also=at, rank=False),
                    around=not opposite_cones(pts - at)))
        part = np.array(part_rules(index, guide, labels, n_comp, sensor, agreement, workers,
                                   report, evidence, verdict))
        guessed = np.isin(part, ("up", "outward (guess)"))
        found = None
        if guessed.any():  # no sensor: if the cloud is a single view, its pieces face one way
            pieces = smooth_pieces(pts, guide, parent, u)   # whole across creases
            found = _single_view_signs(
                pts, guide, pieces, labels, n_comp, guessed[labels], index.centre, report,
                up=(part == "up")[labels],
                cut=lambda: cut if cut is not None else _crease_pieces(index, guide, parent, u,
                                                                       workers))
            if found is not None:
                outward = _outward_votes(pts, guide, labels, n_comp)
        vote = outward.copy()
        towards = np.isin(part, ("inward", "sensor"))
        if towards.any():
            s = np.asarray(sensor.position, dtype=np.float64) - index.centre
            facing = np.bincount(labels, weights=np.sign(np.einsum("ij,ij->i", guide, s - pts)),
                                 minlength=n_comp)
            vote[towards] = facing[towards]
        up = part == "up"
        if up.any():
            vote[up] = np.bincount(labels, weights=guide[:, 2], minlength=n_comp)[up]
        if found is not None:   # every part of one view faces it as the largest one does
            by_view = _follow_view(pts, guide, labels, n_comp, guessed,
                                   part == "outward (guess)", vote, found)
            if report is not None:
                report.rules = [("view", "view (follows)")[v - 1] if v else r
                                for r, v in zip(report.rules, by_view)]
        face = (part == "sensor")[labels]
    guide[(vote < 0)[labels]] *= -1.0
    oriented = np.empty_like(guide)
    oriented[perm] = guide  # back in input order
    face_out = np.empty_like(face)
    face_out[perm] = face
    return oriented, face_out


def _crease_pieces(index: KNNIndex, guide: np.ndarray, parent: np.ndarray, unit: np.ndarray,
                   workers: int):
    """:func:`pcnormal.orientation.sensor.smooth_pieces` of the index's points (local order),
    cut at the input normals' folds and at the creases: for the sensor's evidence, and for the
    view search only where its whole pieces' view shows holes (:func:`_single_view_signs`; cut
    there, a box's faces are one-sided from nearly anywhere)."""
    crease = crease_points(index, index.order, workers)   # local order
    return smooth_pieces(index.local_points, guide, parent, unit, crease)


def _single_view_signs(pts: np.ndarray, guide: np.ndarray, pieces, labels: np.ndarray,
                       n_comp: int, eligible: np.ndarray, centre: np.ndarray,
                       report: Optional[PartReport], up: Optional[np.ndarray] = None,
                       cut: Optional[Callable[[], tuple]] = None) -> Optional[View]:
    """Sign the smooth pieces (``pieces``: :func:`pcnormal.orientation.sensor.smooth_pieces`)
    of the ``eligible`` points (parts with no sensor) to face the single view they look seen
    from (:mod:`pcnormal.orientation.view`), in place in ``guide``. ``pts`` in the index's local
    frame (``centre`` added back for the report). Returns the view (in ``pts``' frame), or
    ``None`` when the cloud does not look like one.

    ``cut()``: the same pieces cut at creases too (:func:`_crease_pieces`). Where the view of
    the whole pieces shows any hole in its image, the propagation may have crossed a crease it
    cannot see (an object meeting its floor at an overhang, with blurred normals): one piece
    then holds the floor and the object flipped against it, and the position that sees it
    one-sided is behind the object, whose shadow on the floor shows up as holes (as little as
    one cell of the hole grid). The cut pieces' view then decides, and its pieces are
    re-signed, when its image of the same sample has none, or clearly fewer holes
    (:data:`~pcnormal.orientation.view.HOLE_TIE`); the whole pieces stay first because, cut at
    creases, a box's faces are one-sided from nearly anywhere."""
    n_pieces, piece = pieces
    found = single_view(pts, guide, piece, n_pieces, labels, eligible, up=up)
    if found is None or found.share < MIN_VIEW_SHARE:
        return None
    if cut is not None and found.holes is not None and found.holes > 0:
        c_pieces, c_piece = cut()
        other = single_view(pts, guide, c_piece, c_pieces, labels, eligible, up=up)
        if other is not None and other.share >= MIN_VIEW_SHARE:
            holes = image_holes(pts, guide, piece, n_pieces, other.position, labels, eligible)
            if holes is not None and (holes == 0 or holes < found.holes - HOLE_TIE):
                found, n_pieces, piece = other, c_pieces, c_piece
    sign = resign(guide, pts, piece, n_pieces, labels, n_comp, found, eligible)
    flipped = sign < 0
    if report is not None:
        report.view = View(found.position + centre, found.share, front=found.front)
        report.view_flipped = int(flipped.sum())
    guide[flipped] *= -1.0
    return found


def _follow_view(pts: np.ndarray, guide: np.ndarray, labels: np.ndarray, n_comp: int,
                 guessed: np.ndarray, outward_guess: np.ndarray, vote: np.ndarray,
                 found: View) -> np.ndarray:
    """The global signs (``vote``, in place) of the ``guessed`` parts of a cloud seen from one
    view ``found``: the largest keeps its rule's sign, unless that rule is the outward guess
    and the view is known to be in front (``found.front``: then it faces the view); the others
    face the view as it does (a small part's own rule is a guess from a few points). Returns
    (n_comp,) int: 1 where the view in front decided the sign, 2 where a part followed the
    largest, 0 elsewhere."""
    by_view = np.zeros(n_comp, dtype=np.int64)
    size = np.bincount(labels, minlength=n_comp)
    anchor = int(np.argmax(np.where(guessed, size, -1)))
    c = cosines(pts, guide, found.position)
    facing = np.bincount(labels, weights=np.where(np.abs(c) >= CLEAR_COS, np.sign(c), 0.0),
                         minlength=n_comp)
    if facing[anchor] == 0:
        return by_view
    if found.front and outward_guess[anchor]:
        vote[anchor] = facing[anchor]
        by_view[anchor] = 1
    if vote[anchor] == 0:
        return by_view
    way = np.sign(vote[anchor]) * np.sign(facing[anchor])
    follow = guessed & (facing != 0)
    follow[anchor] = False
    vote[follow] = way * facing[follow]
    by_view[follow] = 2
    return by_view


def _propagate(index: KNNIndex, unit: np.ndarray, *, k: int, smooth, progress: Progress,
               workers: int, allow_duplicates: bool = False):
    """Steps 1-4 of the module doc on ``unit`` (the input normals in the index's local order):
    ((P, 3) guide normals signed consistently within each connected component, (P,) component
    labels, number of components, (P,) each point's parent in the spanning forest), all in
    local order; ``None`` when the cloud holds exact duplicate points (unless
    ``allow_duplicates``)."""
    P = index.n_points
    # 1. kNN graph: row i lists its k nearest other points; of a mutual pair only one entry is
    #    kept, so every undirected edge appears once (CSR: indptr, cols; row of each edge: rows)
    nbr, duplicates = _knn_graph(index, k, workers, progress)  # (P, k), bool
    if duplicates and not allow_duplicates:
        return None
    keep = _first_of_pair(nbr)  # (P, k) bool
    indptr = np.zeros(P + 1, dtype=np.int64)
    np.cumsum(keep.sum(axis=1), out=indptr[1:])
    cols = nbr[keep]  # (E,)
    rows = np.repeat(np.arange(P, dtype=cols.dtype), np.diff(indptr))  # (E,)
    del nbr, keep
    # 2. guide normals
    min_pass, max_pass = ((SMOOTH_MIN, SMOOTH_MAX) if smooth == "auto"
                          else (int(smooth), int(smooth)))
    guide = unit
    dot = _edge_dot(guide, rows, cols)  # (E,) g_i . g_j on every edge
    passes = 0
    while passes < min_pass or (passes < max_pass and np.abs(dot).mean() < SMOOTH_TARGET):
        guide = _smooth(guide, dot, cols, indptr)
        dot = _edge_dot(guide, rows, cols)
        passes += 1
    # 3. spanning forest (the MST treats each stored entry as an undirected edge)
    w = 1.0 - np.abs(dot)  # (E,)
    w = np.maximum(w, 0.0) + 1e-9  # explicit zeros would be dropped as non-edges
    graph = csr_matrix((w, cols, indptr), shape=(P, P))
    del w, rows, cols
    tree = minimum_spanning_tree(graph).tocoo()
    del graph
    # 4. propagation from one root per component
    labels, n_comp, parent = tree_parents(tree, P)
    rel = np.where(np.einsum("ij,ij->i", guide, guide[parent]) < 0, -1.0, 1.0)
    sign = _path_products(parent, rel)
    guide = guide * sign[:, None]
    return guide, labels, n_comp, parent


def tree_parents(tree, n: int):
    """(component labels, number of components, parent of each node) of the spanning forest
    ``tree`` (COO, ``n`` nodes): each component is rooted at its first node (its own parent)
    and traversed breadth first through a virtual node ``n`` joined to every root."""
    n_comp, labels = connected_components(tree, directed=False)
    roots = np.full(n_comp, n, dtype=np.int64)
    np.minimum.at(roots, labels, np.arange(n))  # first node of each component
    t_rows = np.concatenate([tree.row, np.full(len(roots), n)])
    t_cols = np.concatenate([tree.col, roots])
    forest = csr_matrix((np.ones(t_rows.size), (t_rows, t_cols)), shape=(n + 1, n + 1))
    _, pred = breadth_first_order(forest, n, directed=False, return_predecessors=True)
    parent = pred[:n].astype(np.int64)
    is_root = parent == n
    parent[is_root] = np.nonzero(is_root)[0]
    return labels, n_comp, parent


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def _edge_dot(x: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """x[rows[e]] . x[cols[e]] for every edge e, (E,), in chunks of bounded memory."""
    out = np.empty(rows.shape)
    step = 1 << 20
    for s in range(0, len(rows), step):
        e = min(len(rows), s + step)
        out[s:e] = np.einsum("ec,ec->e", x[rows[s:e]], x[cols[s:e]])
    return out


def _knn_graph(index: KNNIndex, k: int, workers: int, progress: Progress):
    """(P, k') graph in local labels: row r holds the local positions of the k' = min(k, P - 1)
    nearest other points of local point r; and whether any point has an exact duplicate."""
    P = index.n_points
    kk = index.effective_k(int(k) + 1)  # +1: the point itself comes back first
    itype = np.int32 if P < 2**31 - 1 else np.int64
    nbr = np.empty((P, kk - 1), dtype=itype)
    duplicates = False
    for s in range(0, P, batch_size_for(kk)):
        e = min(P, s + batch_size_for(kk))
        dist, idx = index.query_local(np.arange(s, e), kk, workers=workers)
        nbr[s:e] = idx[:, 1:]
        duplicates = duplicates or bool(np.any(dist[:, 1] == 0.0))
        if progress is not None:
            progress(e - s)
    return nbr, duplicates


_ROWS = 1 << 16  # rows per chunk (bounded temporary memory)


def _first_of_pair(nbr: np.ndarray) -> np.ndarray:
    """(P, k) bool: keep entry (i, j) unless j < i and i is also in j's list (then (j, i) is
    kept)."""
    P = nbr.shape[0]
    keep = np.ones(nbr.shape, dtype=bool)
    for s in range(0, P, _ROWS):
        e = min(P, s + _ROWS)
        j = nbr[s:e]  # (B, k)
        i = np.arange(s, e)[:, None]
        mutual = (nbr[j] == i[:, :, None]).any(axis=2)  # (B, k): i in N(j)
        keep[s:e] = ~((j < i) & mutual)
    return keep


def _smooth(g: np.ndarray, dot: np.ndarray, cols: np.ndarray, indptr: np.ndarray) -> np.ndarray:
    """One sign-free smoothing pass over the undirected graph (each edge stored once, CSR).

    g_i <- unit(g_i + sum_j (g_j . g_i) g_j) over every neighbour j of i: with D the sparse matrix
    of the g_i . g_j on the stored edges (``dot``), g + D g + D^T g.
    """
    P = len(g)
    D = csr_matrix((dot, cols, indptr), shape=(P, P))
    out = g + D @ g + D.T @ g
    res = _unit(out)
    bad = ~np.any(res != 0, axis=1)
    res[bad] = g[bad]
    return res


def _path_products(parent: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """Product of ``rel`` along each node's path to its root (roots: parent == self, rel == 1).

    Pointer jumping: after step s, ``parent`` points 2**s levels up and ``acc`` holds the product
    over those levels; about log2(depth) vectorised steps in all.
    """
    acc = rel.copy()
    parent = parent.copy()
    while True:
        grand = parent[parent]
        if np.array_equal(grand, parent):
            return acc
        acc *= acc[parent]
        parent = grand


def _path_products_reference(parent: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """Slow, obviously-correct reference for :func:`_path_products` (tests only)."""
    out = np.empty_like(rel)
    for i in range(len(parent)):
        s, j = 1.0, i
        while parent[j] != j:
            s *= rel[j]
            j = parent[j]
        out[i] = s
    return out


def _directions() -> np.ndarray:
    """The 26 unit directions of the 3x3x3 grid around the origin."""
    g = np.array([(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)
                  if (x, y, z) != (0, 0, 0)], dtype=np.float64)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def _outward_votes(pts: np.ndarray, n: np.ndarray, labels: np.ndarray, n_comp: int,
                   band: float = 0.02, per_direction: bool = False) -> np.ndarray:
    """Per-component outward vote (> 0: the normals already point outward); with
    ``per_direction`` the (26, n_comp) votes of the single directions (each in [-1, 1])."""
    votes = np.zeros((len(_directions()), n_comp))
    for i, d in enumerate(_directions()):
        proj = pts @ d  # (P,)
        nd = n @ d  # (P,)
        if n_comp == 1:
            hi, lo = proj.max(), proj.min()
            sel = proj >= hi - band * (hi - lo)
            den = np.abs(nd[sel]).sum()
            votes[i, 0] = nd[sel].sum() / den if den > 0 else 0.0
            continue
        hi = np.full(n_comp, -np.inf)
        lo = np.full(n_comp, np.inf)
        np.maximum.at(hi, labels, proj)
        np.minimum.at(lo, labels, proj)
        sel = proj >= (hi - band * (hi - lo))[labels]
        num = np.bincount(labels[sel], weights=nd[sel], minlength=n_comp)
        den = np.bincount(labels[sel], weights=np.abs(nd[sel]), minlength=n_comp)
        votes[i] = np.divide(num, den, out=np.zeros(n_comp), where=den > 0)
    return votes if per_direction else votes.sum(axis=0)
