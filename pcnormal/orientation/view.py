"""The single view a cloud was seen from, estimated from its normals, and what it decides.

An object scanned from one side in an object-centred frame (a turntable, a structured-light
scanner, photogrammetry) has no sensor to face (:mod:`pcnormal.orientation.sensor` rejects an
origin inside or just below the object), so its open parts keep the propagation's own signs with
one global sign by their rule. The propagation can cross between two sheets where an object
rests on a floor or a turntable, and then flips the whole object against the floor (``bear`` on
a floor: 82 % right, the bear inside out).

A single view has a structure to use instead: every surface it returns faces one position, the
sensor's. The spanning tree cut where an edge leaves either end's tangent plane
(:func:`pcnormal.orientation.sensor.smooth_pieces`) splits the cloud into smooth pieces whose
signs are right relative to each other only within a piece. :func:`single_view` scores
positions by the share of the points seen at a clear angle (:data:`CLEAR_COS`) that face it
with their piece's majority (sign-free per piece), over :data:`VIEW_DIRECTIONS` directions at
:data:`VIEW_RADII` times the cloud's diagonal from its centre (the last one far away: an
orthographic view). Many positions tie (a ball's visible cap is one-sided from in front and
from behind it), so of those within :data:`VIEW_TIE` of the best share (less those that see
:data:`VIEW_HIDDEN_GAP` more of the points hidden behind others than the least of them: from
close below a floor the object is seen through it, and those the terrain-like parts would face
downwards from: a scanner sees the top of the floor it stands over) it takes the one whose
image of the cloud has the fewest holes (:func:`_holes`, after a short local search: the
scanner's own image has none, while from behind an object its shadow on the floor shows up as
a hole), then the one with the largest share, then the one the propagated signs already agree
with most (re-signing only what the view demands); :attr:`View.holes` keeps that image's hole
share, and :func:`image_holes` gives another position's on the same sample (the caller
compares the views of two ways of cutting the pieces by it). The view is **in front**
(:attr:`View.front`) when its mirror image through the cloud's centre sees at least
:data:`FRONT_HOLES` more of its image as holes: then the normals face it, not away from it.

Two uses:

- **No sensor.** When the best share is at least :data:`MIN_VIEW_SHARE`, the cloud is taken for
  a single view and :func:`resign` signs each piece that is one-sided from there
  (:data:`SURE_SHARE` of at least :data:`SURE_POINTS` clear points) to face it; the other
  pieces follow the sign the sure ones needed, size-weighted, within their part, except their
  points seen at :data:`POINT_COS` or more from the view, which face it one by one (a small
  piece cut off at a crease, a piece the propagation split). Relative signs only: each part's
  global sign is still its rule's (:mod:`pcnormal.orientation.parts`), since a position's
  mirror image behind the object sees the same pieces one-sided, unless the view is in front.
- **A guessed sensor** (the origin of a cloud that looks like it is in its sensor's frame):
  :func:`confirms_view` rejects it when a position found from the cloud sees more than
  :data:`MAX_SHARE_GAP` more of the points head-on and one-sided than it does
  (:data:`MAX_SHARE_GAP_AROUND` where the cloud lies around the origin on more sides than a
  camera's cone or a LiDAR's band). An origin just below a convex object on a small floor sees
  every piece one-sided (from behind) and the floor edge-on; an origin inside an object, a
  little above its centre, sees every piece from behind; a real sensor sees its cloud head-on
  as well as any position can.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
from scipy.ndimage import binary_fill_holes
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from .sensor import CLEAR_COS, MIN_PIECE, fibonacci_sphere, hidden_share

__all__ = ["MAX_SHARE_GAP", "MAX_SHARE_GAP_AROUND", "MIN_VIEW_SHARE", "VIEW_DIRECTIONS",
           "VIEW_RADII", "SURE_SHARE", "SURE_POINTS", "VIEW_TIE", "HOLE_POINTS", "HOLE_TIE",
           "POINT_COS", "FRONT_HOLES", "VIEW_HIDDEN_GAP", "View", "confirms_view", "cosines",
           "image_holes", "resign", "single_view"]

#: a guessed sensor is not taken when a view found from the cloud sees more than this share of
#: its points head-on and one-sided beyond what the sensor does; MAX_SHARE_GAP_AROUND where the
#: cloud lies around the guessed sensor on more sides than a camera's cone or a LiDAR's band
#: (:func:`pcnormal.orientation.sensor.opposite_cones` is false)
MAX_SHARE_GAP = 0.1
MAX_SHARE_GAP_AROUND = 0.01
#: a cloud is a single view when at least this share of its points face the best position with
#: their piece's majority, at a clear angle
MIN_VIEW_SHARE = 0.95
VIEW_DIRECTIONS = 256
#: views whose share is within this of the best count as equally good; of those, the ones with
#: the fewest holes in their image, then the one the propagated signs agree with most
VIEW_TIE = 0.02
#: candidate distances from the cloud's centre, in bounding-box diagonals
VIEW_RADII = (0.6, 1.0, 2.0, 4.0, 8.0, 1000.0)
#: a piece is signed by the view when this share of its clear points agree, and at least
#: SURE_POINTS of them
SURE_SHARE = 0.9
SURE_POINTS = 20
#: holes in a view's image (:func:`_holes`): a grid of about HOLE_POINTS points an occupied cell;
#: views whose hole share is within HOLE_TIE of the least count as equally whole
HOLE_POINTS = 8
HOLE_TIE = 0.0005
#: points of unsure pieces seen at |cos| of at least this from the view face it one by one (the
#: view is only near the sensor: 15-35 degrees off as seen from the points)
POINT_COS = 0.3
#: the view is in front when its mirror image has at least this much more of its image as holes
FRONT_HOLES = 0.01
#: of the equally good views, those from which more than this share of the points beyond the
#: least of them lie behind others on their line of sight
#: (:func:`pcnormal.orientation.sensor.hidden_share`) are out: from below a floor the object is
#: behind it (13-22 % on a held-out CAD part whose view was taken there), while the coarse
#: grid's positions near a camera but not at it see a few per cent hidden (2-7 % in the tests'
#: two-ball scene, the camera itself 0.4 %)
VIEW_HIDDEN_GAP = 0.05
_SAMPLE = 20_000
_MAX_TIED = 256
_REFINE = 4
_BATCH = 64


@dataclass
class View:
    """A position a cloud looks seen from: ``share`` of the sampled points face it one-sided per
    piece (sign-free), ``position`` in the frame of the points it was found from."""
    position: np.ndarray
    share: float
    also: Optional[float] = None   # the share of another position asked for, on the same sample
    #: the view is in front: its mirror image through the cloud's centre sees clearly more holes
    #: (what the object hid from it), so the normals face the view, not away from it
    front: bool = False
    #: the share of its image of the sample that is a hole (:func:`_holes`; ranked views only)
    holes: Optional[float] = None


def cosines(points: np.ndarray, guide: np.ndarray, position: np.ndarray) -> np.ndarray:
    """(P,) the cosine between each signed ``guide`` normal and its line of sight to
    ``position`` (> 0: it faces the position; at least :data:`CLEAR_COS` in magnitude: seen
    at a clear angle)."""
    w = position - points
    return np.einsum("ij,ij->i", guide, w) / np.maximum(np.linalg.norm(w, axis=1), 1e-300)


def single_view(points: np.ndarray, guide: np.ndarray, piece: np.ndarray, n_pieces: int,
                labels: Optional[np.ndarray] = None, eligible: Optional[np.ndarray] = None,
                rng: Optional[np.random.Generator] = None,
                also: Optional[np.ndarray] = None, rank: bool = True,
                up: Optional[np.ndarray] = None) -> Optional[View]:
    """The best position of the module doc for the ``eligible`` points (bool mask, default all)
    in pieces of at least :data:`~pcnormal.orientation.sensor.MIN_PIECE` points, or ``None``
    when none is left. ``rng`` draws the evenly spread sample the candidates are scored on.
    ``also``: a position (3,) scored on the same sample, its share in ``View.also``;
    ``rank=False``: the first candidate with the best share, without the holes and the
    refinement that choose among equally good ones (enough when only the share matters).
    ``up``: (P,) bool, the points of parts whose global sign is up (terrain-like: the floor an
    object stands on): positions those points would face downwards from, on the whole, are out
    when any are left (:func:`_above`)."""
    got = _sample(points, guide, piece, n_pieces, labels, eligible, rng)
    if got is None:
        return None
    p, g, pc, lab, idx = got
    on_up = None if up is None else np.asarray(up, dtype=bool)[idx]
    if on_up is not None and not on_up.any():
        on_up = None
    lo, hi = p.min(axis=0), p.max(axis=0)
    centre, diag = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)), 1e-300)
    cand = np.concatenate([centre + r * diag * fibonacci_sphere(VIEW_DIRECTIONS)
                           for r in VIEW_RADII])  # (C, 3)
    share, kept = _scores(p, g, pc, lab, cand)
    other = None if also is None else float(_scores(p, g, pc, lab, np.reshape(also, (1, 3)))[0][0])
    if not rank:
        best = int(np.argmax(share))
        return View(cand[best], float(share[best]), other)
    # of the (nearly) best views, those whose image of the cloud has (nearly) no holes; of
    # those, the one that asks for the fewest re-signed pieces
    top = share.max() - VIEW_TIE
    tied = np.nonzero(share >= top)[0]
    tied = tied[np.argsort(-share[tied], kind="stable")[:_MAX_TIED]]
    # a sensor sees every point it returns: positions that see clearly more of them hidden
    # behind others than the best of the tied do are out (a floor between them and the object)
    spacing = cKDTree(p).query(p, 2)[0][:, 1]
    seeing, limit = _seeing(p, cand[tied], spacing)
    tied = tied[seeing]
    if on_up is not None:   # a scanner sees the top of the terrain it stands over
        above = np.array([_above(p[on_up], g[on_up], cand[i]) for i in tied])
        if above.any():
            tied = tied[above]
        else:
            on_up = None
    holes = np.array([_holes(p, cand[i], centre) for i in tied])
    # the grid of candidates is coarse: walk the few with the fewest holes downhill
    walked = []
    for j in np.argsort(holes, kind="stable")[:_REFINE]:
        v, h = cand[tied[j]], float(holes[j])
        for step in (0.25, 0.1):
            near = _around(v, centre, step)
            for u in near[_scores(p, g, pc, lab, near)[0] >= top]:
                hu = _holes(p, u, centre)
                if (hu < h and hidden_share(p, u, spacing) <= limit
                        and (on_up is None or _above(p[on_up], g[on_up], u))):
                    v, h = u, hu
        walked.append((v, h))
    extra = np.array([v for v, _ in walked]).reshape(-1, 3)
    more_share, more_kept = _scores(p, g, pc, lab, extra)
    cand = np.vstack([cand[tied], extra])
    share, kept = np.r_[share[tied], more_share], np.r_[kept[tied], more_kept]
    holes = np.r_[holes, [h for _, h in walked]]
    whole = np.flatnonzero(holes <= holes.min() + HOLE_TIE)
    best = int(whole[np.lexsort((kept[whole], share[whole]))[-1]])
    mirror = _holes(p, 2 * centre - cand[best], centre)
    return View(cand[best], float(share[best]), other,
                front=bool(mirror > holes[best] + FRONT_HOLES), holes=float(holes[best]))


def image_holes(points: np.ndarray, guide: np.ndarray, piece: np.ndarray, n_pieces: int,
                position: np.ndarray, labels: Optional[np.ndarray] = None,
                eligible: Optional[np.ndarray] = None) -> Optional[float]:
    """The hole share of the image from ``position`` of the sample :func:`single_view` scores
    with the same arguments (so it compares with that call's ``View.holes``); None when no
    point is left."""
    got = _sample(points, guide, piece, n_pieces, labels, eligible, None)
    if got is None:
        return None
    p = got[0]
    return _holes(p, np.asarray(position, dtype=np.float64), (p.min(axis=0) + p.max(axis=0)) / 2)


def confirms_view(view: Optional[View], around: bool = False) -> Tuple[bool, str]:
    """Whether a guessed sensor whose share is ``view.also`` (:func:`single_view` with
    ``also``) stands up to the best view found, and why not (a phrase for the report);
    ``around``: the cloud lies around the sensor (:data:`MAX_SHARE_GAP_AROUND` applies)."""
    gap = MAX_SHARE_GAP_AROUND if around else MAX_SHARE_GAP
    if view is None or view.also is None or view.also >= view.share - gap:
        return True, ""
    return False, (f"from it {100 * view.also:.0f} % of the normals are seen head-on and "
                   f"one-sided, from another position {100 * view.share:.0f} % (a sensor sees "
                   "what it returns head-on)")


def _sample(points, guide, piece, n_pieces, labels, eligible, rng):
    """(points, guide, piece, part, index) of the eligible points in large pieces, at most
    :data:`_SAMPLE` of them drawn by ``rng``, pieces and parts renumbered from 0; or None."""
    idx = np.arange(len(points)) if eligible is None else np.nonzero(eligible)[0]
    size = np.bincount(piece, minlength=n_pieces)
    idx = idx[size[piece[idx]] >= MIN_PIECE]
    if len(idx) == 0:
        return None
    if len(idx) > _SAMPLE:
        rng = np.random.default_rng(0) if rng is None else rng
        idx = np.sort(rng.choice(idx, _SAMPLE, replace=False))
    # pieces renumbered among the sample, so that each candidate's counts are short
    _, pc = np.unique(piece[idx], return_inverse=True)
    _, lab = np.unique(np.zeros(len(idx), np.int64) if labels is None else labels[idx],
                       return_inverse=True)
    return points[idx], guide[idx], pc, lab, idx


def _above(p: np.ndarray, g: np.ndarray, v: np.ndarray) -> bool:
    """Whether the normals ``g`` at ``p``, each signed to face the position ``v`` (those seen
    at a clear angle), point up on the whole: ``v`` is above the terrain they make."""
    c = cosines(p, g, v)
    clear = np.abs(c) >= CLEAR_COS
    return float(np.sum(np.sign(c[clear]) * g[clear, 2])) > 0


def _seeing(p: np.ndarray, positions: np.ndarray, spacing: np.ndarray):
    """(mask, limit): which ``positions`` (C, 3) see at most ``limit`` of the points ``p``
    hidden behind others (:func:`pcnormal.orientation.sensor.hidden_share`, ``spacing``: each
    point's distance to its nearest neighbour), the least of them plus :data:`VIEW_HIDDEN_GAP`."""
    hidden = np.array([hidden_share(p, v, spacing) for v in positions])
    limit = float(hidden.min()) + VIEW_HIDDEN_GAP
    return hidden <= limit, limit


def _around(v: np.ndarray, centre: np.ndarray, step: float) -> np.ndarray:
    """Positions near ``v``: its direction from ``centre`` turned by ``step`` radians four
    ways, and its distance from ``centre`` times 0.7 and 1.4."""
    r = v - centre
    dist = max(float(np.linalg.norm(r)), 1e-300)
    a = r / dist
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    turned = [np.cos(step) * a + np.sin(step) * e for e in (e1, -e1, e2, -e2)]
    return centre + np.array([dist * t for t in turned] + [0.7 * r, 1.4 * r])


def _scores(p: np.ndarray, g: np.ndarray, pc: np.ndarray, lab: np.ndarray, cand: np.ndarray):
    """(share, kept) per candidate position (C, 3): the share of the points seen at a clear
    angle on their piece's majority side (``pc``: piece, 0..m-1), and how much of each part
    (``lab``) already faces it with one sign (1: no piece to re-sign), both over all points."""
    n = len(p)
    rows = np.arange(n)
    # per piece and per part, the sum of a per-point column: a sparse one-hot product (the
    # counts are whole numbers, exact in float64)
    piece_of = csr_matrix((np.ones(n), (pc, rows)), shape=(int(pc.max()) + 1, n))
    part_of = csr_matrix((np.ones(n), (lab, rows)), shape=(int(lab.max()) + 1, n))
    gp = np.einsum("ij,ij->i", g, p)[:, None]
    pp = np.einsum("ij,ij->i", p, p)[:, None]
    share, kept = np.empty(len(cand)), np.empty(len(cand))
    for s in range(0, len(cand), _BATCH):
        v = cand[s:s + _BATCH]  # (B, 3): cosines of all sampled points at once, (n, B)
        dist = p @ v.T                           # in place: pp - 2 p.v + v.v, then its root
        dist *= -2.0
        dist += pp
        dist += np.einsum("ij,ij->i", v, v)
        np.sqrt(np.maximum(dist, 1e-300, out=dist), out=dist)
        c = g @ v.T
        c -= gp
        c /= dist
        clear = (np.abs(c) >= CLEAR_COS).astype(np.float64)
        faces = clear * (c > 0)
        f = piece_of @ faces                     # (m, B): per piece, points facing v
        t = piece_of @ clear                     # seen at a clear angle
        share[s:s + len(v)] = np.maximum(f, t - f).sum(axis=0) / n
        kept[s:s + len(v)] = np.abs(part_of @ (2.0 * faces - clear)).sum(axis=0) / n
    return share, kept


def _holes(p: np.ndarray, v: np.ndarray, centre: np.ndarray) -> float:
    """The share of the image of ``p`` seen from ``v`` (gnomonic, about the direction to
    ``centre``; every point must lie ahead) that is a hole: empty cells of a grid with about
    :data:`HOLE_POINTS` points an occupied cell that occupied cells enclose. A scanner's own
    view has none (each ray returns a point or leaves the scene); from elsewhere, what the
    object hid from the scanner (its shadow on a floor) shows up as a hole."""
    a = centre - v
    a /= max(float(np.linalg.norm(a)), 1e-300)
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    w = p - v
    ahead = w @ a
    if not np.all(ahead > 0):
        return 1.0
    xy = np.stack([w @ e1, w @ e2], axis=1) / ahead[:, None]
    xy -= xy.min(axis=0)
    xy /= max(float(xy.max()), 1e-300)
    side = max(2, int(np.sqrt(len(p) / HOLE_POINTS)))
    for refine in (True, False):   # once more with the cell size the occupied area asks for
        ij = np.minimum((xy * side).astype(np.int64), side - 1)
        occupied = np.zeros((side, side), dtype=bool)
        occupied[ij[:, 0], ij[:, 1]] = True
        if refine:
            per = len(p) / max(int(occupied.sum()), 1)
            side = max(2, int(side * np.sqrt(per / HOLE_POINTS)))
    filled = binary_fill_holes(occupied)
    return float((filled & ~occupied).sum()) / max(int(filled.sum()), 1)


def resign(guide: np.ndarray, points: np.ndarray, piece: np.ndarray, n_pieces: int,
           labels: np.ndarray, n_comp: int, view: View,
           eligible: Optional[np.ndarray] = None) -> np.ndarray:
    """The signs that make each eligible piece of ``guide`` face ``view`` as the module doc
    says, relative to its part: (P,) +1 / -1 to multiply ``guide`` by, +1 outside ``eligible``
    and on most of each part (the part's global sign is its rule's). ``labels``: each point's
    part (the pieces lie within parts)."""
    P = len(points)
    ok = np.ones(P, dtype=bool) if eligible is None else np.asarray(eligible, dtype=bool)
    c = cosines(points, guide, view.position)
    clear = ok & (np.abs(c) >= CLEAR_COS)
    faces = clear & (c > 0)
    f = np.bincount(piece, weights=faces, minlength=n_pieces)
    t = np.bincount(piece, weights=clear, minlength=n_pieces)
    sure = (t >= SURE_POINTS) & (np.maximum(f, t - f) >= SURE_SHARE * t)
    sign = np.where(f >= t - f, 1.0, -1.0)
    # a piece's part: that of any of its points
    part = np.zeros(n_pieces, dtype=np.int64)
    part[piece] = labels
    size = np.bincount(piece, minlength=n_pieces)
    bulk = np.bincount(part, weights=np.where(sure, size * sign, 0.0), minlength=n_comp)
    sign = np.where(sure, sign, np.where(bulk >= 0, 1.0, -1.0)[part])
    out = np.where(ok, sign[piece], 1.0)
    # here every sure piece faces the view; a point of another piece seen clearly faces it too
    one_by_one = ok & ~sure[piece] & (np.abs(c) >= POINT_COS)
    out = np.where(one_by_one, np.sign(c), out)
    # the global sign is the part's rule's: keep the propagated sign of most of each part
    keep = np.bincount(labels, weights=out, minlength=n_comp) >= 0
    return np.where(keep[labels], out, -out)
