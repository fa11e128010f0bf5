"""Where the sensor was: told, from the file, or the origin of a cloud in its sensor's frame.

A single-view scan (a depth frame, one LiDAR sweep) sees every surface from the sensor's side,
so its normals should face the sensor. :func:`find_sensor` decides where that is, in this order:

1. ``given``: the position the caller passes (``--viewpoint``).
2. ``file``: the file's own acquisition viewpoint: a PCD ``VIEWPOINT`` whose translation is not
   zero (PCL writes ``0 0 0 1 0 0 0`` by default, which says nothing; that case goes to rule 3).
3. ``sensor frame``: the origin, when the cloud looks like it is in its sensor's frame: the
   origin lies within one bounding-box diagonal of the box, and the directions from the origin
   to the points leave an empty cone of at least :data:`EMPTY_CONE_DEG` half-angle (a camera
   sees a cone in front of it; a spinning LiDAR sees nothing straight up or down). An object
   merely centred on the origin is seen from it in every direction and does not qualify.

Otherwise there is no sensor (``None``).

A sensor of rule 3 is a guess (:data:`GUESSED`), and the cloud must confirm it after the
consistent propagation (:func:`sensor_evidence`, :func:`confirms`; applied by
:func:`pcnormal.orientation.parts.decide_rules`), since an object merely placed near the origin (a
turntable or photogrammetry scan, a CAD export, a registered scan in the object's frame) can pass
the empty-cone test too. A sensor sees the front of every surface it returns, from a clear angle:

- it stands off the surface: at least :data:`MIN_CLEAR` of the points are seen from it at a
  clear angle (the sign-free guide normal at least :data:`CLEAR_COS` from perpendicular to the
  line of sight). An origin just below an object's base lies nearly in the plane of the floor
  or turntable, and sees most of the cloud edge-on (measured: 13-18 % clear; real frames and
  LiDAR sweeps 97-100 %);
- it sees one side: within each smooth piece of the propagated orientation, the points seen at
  a clear angle face it with one sign; size-weighted over the pieces, at least
  :data:`MIN_ONE_SIDED` (measured: 98.6-100 % on real frames, LiDAR sweeps and camera views;
  67-93 % from inside or just beside an object, whose normals split both ways). The pieces are
  the spanning tree cut where an edge leaves either end's tangent plane by more than
  asin(:data:`TANGENT_CUT`): there the propagation may cross between two sheets (an object
  resting on the floor, a thin gap) and flip a whole subtree, which says nothing about the
  sensor (the whole parts of a real frame are only 82-95 % one-sided for that reason); and
  where the input normals of an edge's ends are more than acos(:data:`FOLD_COS`) apart: a fold
  that the sign-free guide smoothing may have turned the short way round. At an acute wedge
  (the underside of a ball or an overhanging face meeting the floor) the blended guide crosses
  with the wrong relative sign; sharp normals (exact, or the network's) show such folds where
  a wide PCA blurs them (measured: with exact normals the camera's own frame of a ball on a
  ball, or of a ball on a box, was 90-93 % one-sided and the camera was rejected); and at
  creases, points whose neighbourhood is far from a plane (:func:`creases`): a wide PCA or jet
  fit blurs the fold where an object meets its floor, so that its normals turn smoothly the
  short way round and show no fold, while the points there are still far from a plane at a
  small scale.

- it sees every point it returns: a ray stops at the first surface, so no point of a single view
  lies behind another on its line of sight (:func:`hidden_share`: at most :data:`MAX_HIDDEN`
  of them; measured on exact camera views, LiDAR sweeps and the real frames: 0.04-0.69 %).
  From inside a hollow part (the bore of a coupling), from beside an object or below its base,
  lines of sight cross two surfaces, or the floor edge-on (measured on the dev views:
  4.4-87 %; on 11 held-out meshes' views the true sensors 0.42 % at most, the object-centred
  origins 3.8 % at least). A cloud merged from several views fails it too, and is then
  oriented by the rules without a sensor; so does a LiDAR sweep that keeps second returns (pass
  ``--viewpoint 0,0,0``).

The decision is for the whole cloud, not per part: the origin is the sensor of all of it or of
none. A ``given`` viewpoint is never checked (the user's word), nor a ``file`` one (a
non-default PCD ``VIEWPOINT`` is written on purpose by whoever acquired or registered the scan).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

__all__ = ["Sensor", "find_sensor", "file_viewpoint", "sensor_evidence", "confirms",
           "first_failing", "fibonacci_sphere", "smooth_pieces", "opposite_cones",
           "EMPTY_CONE_DEG", "GUESSED", "CLEAR_COS", "MIN_CLEAR", "MIN_ONE_SIDED", "TANGENT_CUT",
           "FOLD_COS", "hidden_share", "sees_all", "MAX_HIDDEN", "creases", "crease_points",
           "CREASE_K",
           "CREASE_VARIATION", "CREASE_NOISE"]

#: half-angle of the cone of directions from the origin that must hold no point for the origin
#: to count as the sensor of a cloud in its sensor frame
EMPTY_CONE_DEG = 60.0
#: sensors that are guesses, which the cloud must confirm (:func:`confirms`)
GUESSED = ("sensor frame",)
#: a point is seen at a clear angle when |cos| between its normal and its line of sight is this
CLEAR_COS = 0.1
#: a sensor sees at least this share of its points at a clear angle
MIN_CLEAR = 0.5
#: ... and at least this share (size-weighted over the smooth pieces) face it with one sign
MIN_ONE_SIDED = 0.95
#: the pieces: tree edges leaving either end's tangent plane by more than asin(this) are cut
TANGENT_CUT = 0.7
#: ... and where the input normals of its two ends are more than acos(this) (45 degrees) apart
FOLD_COS = 0.7
#: ... and at creases: points whose CREASE_K-neighbourhood has a surface variation above
#: CREASE_VARIATION, or above CREASE_NOISE times the cloud's median (noise spreads every
#: neighbourhood off its plane: a real depth frame's median is 0.01-0.03)
CREASE_K, CREASE_VARIATION, CREASE_NOISE = 16, 0.05, 4.0
#: at most this share of the points may lie behind another one on their line of sight ...
MAX_HIDDEN = 0.02
#: ... behind: farther by HIDDEN_GAP of the nearer one's range and by HIDDEN_SPACINGS times the
#: point's distance to its nearest neighbour, within one bin of directions HIDDEN_BIN times the
#: median angular spacing of the points wide
HIDDEN_GAP, HIDDEN_SPACINGS, HIDDEN_BIN = 0.1, 5.0, 2.0
#: pieces smaller than this do not count (as pcnormal.orientation.parts.MIN_PART)
MIN_PIECE = 64
#: two empty directions count as opposite when their cosine is below minus this
OPPOSITE_COS = 0.9
_SAMPLE = 20_000
_N_DIRECTIONS = 200
_N_OPPOSITE = 2000


@dataclass(frozen=True)
class Sensor:
    position: np.ndarray  # (3,) world coordinates
    source: str  # "given", "file" or "sensor frame"

    def describe(self, guess: bool = False) -> str:
        """The sensor in words; ``guess``: as a candidate (a guessed sensor not taken)."""
        xyz = ",".join(f"{v:g}" for v in self.position)
        return {"given": f"the viewpoint {xyz}",
                "file": f"the file's viewpoint {xyz}",
                "sensor frame": "the origin" if guess else
                "the origin (the cloud is in its sensor's frame)"}[self.source]


def file_viewpoint(meta: dict) -> Optional[np.ndarray]:
    """The acquisition position a file records, if any: a PCD ``VIEWPOINT`` translation other
    than zero (from :class:`pcnormal.io.PointCloud` ``meta``)."""
    text = meta.get("pcd_viewpoint") if meta else None
    if not text:
        return None
    try:
        values = [float(v) for v in str(text).split()]
    except ValueError:
        return None
    if len(values) < 3 or not np.all(np.isfinite(values[:3])) or not any(values[:3]):
        return None
    return np.asarray(values[:3], dtype=np.float64)


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit directions spread nearly evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _empty_directions(points: np.ndarray, n_directions: Optional[int] = None) -> np.ndarray:
    """The directions (of ``n_directions``, default :data:`_N_DIRECTIONS`, evenly spread) from
    the origin whose cone of :data:`EMPTY_CONE_DEG` half-angle holds none of (a sample of)
    ``points``."""
    n_directions = _N_DIRECTIONS if n_directions is None else n_directions
    step = max(1, len(points) // _SAMPLE)
    p = points[::step]
    r = np.linalg.norm(p, axis=1)
    scale = max(float(r.max()), 1e-300) if len(r) else 1.0
    u = p[r > 1e-9 * scale] / r[r > 1e-9 * scale, None]
    dirs = fibonacci_sphere(n_directions)
    if len(u) == 0:
        return dirs[:0]
    cos_cone = np.cos(np.radians(EMPTY_CONE_DEG))
    nearest = np.full(n_directions, -np.inf)
    for s in range(0, len(u), 4096):
        nearest = np.maximum(nearest, (u[s:s + 4096] @ dirs.T).max(axis=0))
    return dirs[nearest < cos_cone]


def in_sensor_frame(points: np.ndarray) -> bool:
    """Whether the origin looks like the sensor of ``points`` (rule 3 of the module doc)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    outside = np.maximum(np.maximum(lo, 0.0), np.maximum(-hi, 0.0))  # origin to the box
    if not diag > 0 or float(np.linalg.norm(outside)) > diag:
        return False
    return len(_empty_directions(points)) > 0


def opposite_cones(points: np.ndarray) -> bool:
    """Whether two opposite directions from the origin both see none of ``points`` within
    :data:`EMPTY_CONE_DEG`: the cloud lies in a cone in front of the origin (a camera: nothing
    behind it or beside it) or in a band around it (a spinning LiDAR: nothing straight up or
    down). From inside or just beside an object in an object-centred frame, the object and its
    floor fill every such pair but for the side the scanner never saw."""
    e = _empty_directions(points, _N_OPPOSITE)   # finer: a LiDAR's band nearly fills 60 degrees
    return bool(len(e) > 1 and float((e @ e.T).min()) < -OPPOSITE_COS)


def find_sensor(points: np.ndarray, viewpoint: Optional[Sequence[float]] = None,
                meta: Optional[dict] = None) -> Optional[Sensor]:
    """The sensor of ``points`` by the rules of the module doc, or ``None``."""
    if viewpoint is not None:
        return Sensor(np.asarray(viewpoint, dtype=np.float64).reshape(3), "given")
    vp = file_viewpoint(meta or {})
    if vp is not None:
        return Sensor(vp, "file")
    if len(points) and in_sensor_frame(np.asarray(points, dtype=np.float64)):
        return Sensor(np.zeros(3), "sensor frame")
    return None


def smooth_pieces(points: np.ndarray, guide: np.ndarray, parent: np.ndarray,
                  normals: Optional[np.ndarray] = None, crease: Optional[np.ndarray] = None):
    """``(n_pieces, piece)``: the spanning forest cut where an edge leaves either end's tangent
    plane by more than 44 degrees (|g . e| > :data:`TANGENT_CUT`), where the propagation can
    cross between two sheets, and (given the input ``normals``, sign-free, before the guide's
    smoothing) where they are more than 45 degrees apart (|n_i . n_j| < :data:`FOLD_COS`), a
    fold the smoothing may have turned the short way round, and (given ``crease``, (P,) bool,
    :func:`creases`) at either end's crease; ``parent``: each point's parent (a root is its
    own)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    P = len(points)
    e = points[parent] - points
    e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-300)
    off = np.maximum(np.abs(np.einsum("ij,ij->i", guide, e)),
                     np.abs(np.einsum("ij,ij->i", guide[parent], e)))
    keep = (off <= TANGENT_CUT) & (parent != np.arange(P))
    if normals is not None:
        n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
        keep &= np.abs(np.einsum("ij,ij->i", n, n[parent])) >= FOLD_COS
    if crease is not None:
        keep &= ~(crease | crease[parent])
    i = np.nonzero(keep)[0]
    return connected_components(csr_matrix((np.ones(len(i)), (i, parent[i])), shape=(P, P)),
                                directed=False)


def creases(variation: np.ndarray) -> np.ndarray:
    """(P,) bool: the points at a crease, from each point's surface ``variation`` at
    :data:`CREASE_K` neighbours (:func:`pcnormal.estimators.classical.surface_variation`): above
    :data:`CREASE_VARIATION`, and above :data:`CREASE_NOISE` times the median (the noise's)."""
    v = np.asarray(variation, dtype=np.float64)
    if v.size == 0:
        return np.zeros(0, dtype=bool)
    return v > max(CREASE_VARIATION, CREASE_NOISE * float(np.median(v)))


def crease_points(index, query_idx: Optional[np.ndarray] = None, workers: int = -1) -> np.ndarray:
    """:func:`creases` of the points of ``index`` (a :class:`pcnormal.neighbours.KNNIndex`;
    ``query_idx``: which, in that order, as
    :func:`pcnormal.estimators.classical.surface_variation` takes them; default all)."""
    from ..estimators.classical import surface_variation

    return creases(surface_variation(None, CREASE_K, query_idx=query_idx, index=index,
                                     workers=workers))


def sensor_evidence(points: np.ndarray, guide: np.ndarray, parent: np.ndarray,
                    position: np.ndarray, count: Optional[np.ndarray] = None,
                    pieces=None, normals: Optional[np.ndarray] = None,
                    crease: Optional[np.ndarray] = None) -> np.ndarray:
    """What the cloud says about a sensor at ``position``: ``[points, seen at a clear angle,
    of those in smooth pieces, of those the one-sided share of their piece]`` (counts, summable
    over tiles; :func:`confirms` decides).

    ``points``, ``guide`` (consistently signed along the spanning tree) and ``position`` in one
    frame; ``parent``: each point's parent in the spanning forest (a root is its own parent).
    ``count``: bool mask of the points to count (a tile's own points); the pieces are found
    over all points (``pieces``: :func:`smooth_pieces` of these, when the caller has them;
    else found here, with the fold cut when the input ``normals`` are given and the crease cut
    when ``crease`` is).
    """
    P = len(points)
    if P == 0:
        return np.zeros(4)
    v = np.asarray(position, dtype=np.float64) - points
    c = np.einsum("ij,ij->i", guide, v) / np.maximum(np.linalg.norm(v, axis=1), 1e-300)
    n_piece, piece = (smooth_pieces(points, guide, parent, normals, crease) if pieces is None
                      else pieces)
    size = np.bincount(piece, minlength=n_piece)
    mask = np.ones(P, dtype=bool) if count is None else np.asarray(count, dtype=bool)
    clear = mask & (np.abs(c) >= CLEAR_COS)
    inside = clear & (size[piece] >= MIN_PIECE)
    seen = np.bincount(piece[inside], minlength=n_piece)
    facing = np.bincount(piece[inside], weights=c[inside] > 0, minlength=n_piece)
    return np.array([mask.sum(), clear.sum(), seen.sum(), np.maximum(facing, seen - facing).sum()],
                    dtype=np.float64)


def confirms(evidence: np.ndarray) -> Tuple[bool, str]:
    """Whether ``evidence`` (:func:`sensor_evidence`, summed) confirms a guessed sensor, and
    why not (a phrase for the report; empty when it does)."""
    n, clear, seen, one_sided = (float(x) for x in evidence)
    if n == 0:
        return True, ""
    if clear < MIN_CLEAR * n:
        return False, (f"from it {100 * (1 - clear / n):.0f} % of the normals are seen edge-on "
                       "(a sensor stands off what it sees)")
    if seen > 0 and one_sided < MIN_ONE_SIDED * seen:
        share = one_sided / seen
        return False, (f"from it the normals split {100 * share:.0f} % / {100 * (1 - share):.0f} %"
                       " (a sensor sees the front of every surface)")
    return True, ""


def first_failing(*checks) -> Tuple[bool, str]:
    """A guessed sensor's verdict from its checks in order (each a verdict ``(ok, why)``, a
    callable that returns one, evaluated only while the earlier ones pass, or None: skipped):
    the first that fails, else ``(True, "")``."""
    for check in checks:
        verdict = check() if callable(check) else check
        if verdict is not None and not verdict[0]:
            return verdict
    return True, ""


def hidden_share(points: np.ndarray, position: np.ndarray, spacing: Optional[np.ndarray] = None,
                 tree=None, sample: int = _SAMPLE) -> float:
    """The share of ``points`` (an even sample of at most ``sample`` of them) that lie behind
    another point on their line of sight from ``position``: in the same bin of directions
    (about :data:`HIDDEN_BIN` times the median angular spacing of the points wide), farther than
    the nearest point of the bin by :data:`HIDDEN_GAP` of its range and by
    :data:`HIDDEN_SPACINGS` times the point's ``spacing`` (its distance to its nearest
    neighbour; else found for the sample with ``tree``, a ``cKDTree`` over ``points``): the same
    surface seen at a grazing angle spans a range of depths within a bin, too little for both."""
    v = np.asarray(points, dtype=np.float64) - np.asarray(position, dtype=np.float64)
    r = np.linalg.norm(v, axis=1)
    ok = r > 1e-9 * max(float(r.max(initial=0.0)), 1e-300)
    if ok.sum() < 2:
        return 0.0
    k = np.arange(0, int(ok.sum()), max(1, int(ok.sum()) // sample))   # the sample, among ok
    at = np.nonzero(ok)[0][k]
    d = (tree.query(points[at], 2)[0][:, 1] if spacing is None
         else np.asarray(spacing, dtype=np.float64)[at])
    delta = HIDDEN_BIN * float(np.median(d / r[at]))
    if not delta > 0:
        return 0.0
    u = v[ok] / r[ok, None]
    row = np.floor((np.arcsin(np.clip(u[:, 2], -1.0, 1.0)) + np.pi / 2) / delta).astype(np.int64)
    per_row = np.maximum(1, np.floor(2 * np.pi * np.cos((row + 0.5) * delta - np.pi / 2)
                                     / delta)).astype(np.int64)   # bins about square
    col = np.floor((np.arctan2(u[:, 1], u[:, 0]) + np.pi) / (2 * np.pi) * per_row)
    col = col.astype(np.int64) % per_row
    _, bin_of = np.unique(row * (int(per_row.max()) + 1) + col, return_inverse=True)
    nearest = np.full(int(bin_of.max()) + 1, np.inf)
    np.minimum.at(nearest, bin_of, r[ok])
    front = nearest[bin_of[k]]
    behind = (r[at] > front * (1 + HIDDEN_GAP)) & (r[at] - front > HIDDEN_SPACINGS * d)
    return float(np.mean(behind))


def sees_all(points: np.ndarray, tree, position: np.ndarray) -> Tuple[bool, str]:
    """Whether a guessed sensor at ``position`` sees every point of ``points`` (at most
    :data:`MAX_HIDDEN` of them hidden, :func:`hidden_share`; ``tree``: a ``cKDTree`` over
    ``points``), and why not (a phrase for the report; empty when it does)."""
    h = hidden_share(points, position, tree=tree)
    if h > MAX_HIDDEN:
        return False, (f"from it {100 * h:.0f} % of the points lie behind others on their line "
                       "of sight (a sensor sees every point it returns)")
    return True, ""
