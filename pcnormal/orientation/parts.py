"""The parts of a cloud for orientation: closed or open, and the rule that signs each.

A *part* is a connected component of the orientation graph (:mod:`pcnormal.orientation.orient`).
Outward is the right global sign for a part that encloses a volume and undefined for one that does
not (a depth frame, a LiDAR sweep, terrain). What tells them apart is a boundary: an open surface
has one, a closed one has none.

Boundary points (:func:`boundary_mask`): project a point's :data:`BOUNDARY_K` nearest neighbours
onto its tangent plane (the sign-free guide normal's); the point lies on a boundary when the
largest angular gap between consecutive neighbours exceeds :data:`BOUNDARY_GAP_DEG`. Inside a
uniformly sampled surface, neighbours' directions are spread evenly and a gap of 150 degrees
among 32 of them has a chance of about 1e-6; at a boundary half the circle is empty. A part is
*open* when more than :data:`OPEN_FRACTION` of its (sampled) points are boundary points, or when
it is too small to tell (fewer than :data:`MIN_PART` points).

Rules (:func:`part_rules`), for each part:

- closed: ``outward``; with a given or recorded sensor that the part encloses (a room scanned
  from inside: nearly no outward normal faces it) ``inward``, i.e. towards the sensor.
- open, with a sensor (:mod:`pcnormal.orientation.sensor`; a guessed one only when the cloud
confirms it,
  :func:`pcnormal.orientation.sensor.confirms`, else the rules without a sensor below, and the
  report says why): ``sensor``: every normal faces the sensor, since a single view sees each surface
  from the sensor's side; where a normal is nearly perpendicular to its line of sight
  (:data:`GRAZING_COS`), the sign comes from the consistent propagation instead, because the
  estimate's error decides the side there.
- open, no sensor, terrain-like (most guide normals within 45 degrees of vertical): ``up``.
- open, no sensor, otherwise: ``outward`` as a guess (said so on stderr by the CLI).

Before the last two vote, :mod:`pcnormal.orientation.view` may re-sign the smooth pieces of a
cloud that looks like a single view (:attr:`PartReport.view`). Then the largest of those parts
keeps its rule's sign (or, under the outward guess, faces the view when the view is known to be
in front of it: ``view``), and the other parts face the view as it does: ``view (follows)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from .sensor import GUESSED, confirms

__all__ = ["BOUNDARY_K", "BOUNDARY_GAP_DEG", "OPEN_FRACTION", "MIN_PART", "GRAZING_COS",
           "PartReport", "boundary_mask", "decide_rules", "part_rules", "RULES"]

BOUNDARY_K = 32
BOUNDARY_GAP_DEG = 150.0
OPEN_FRACTION = 0.002
MIN_PART = 64
GRAZING_COS = 0.05
#: a closed part's outward votes along the 26 directions agree at least this much
MIN_AGREEMENT = 0.7
#: points tested for the boundary per cloud (a spatially even subsample above this)
BOUNDARY_SAMPLE = 200_000
RULES = ("outward", "inward", "sensor", "up", "outward (guess)", "view", "view (follows)")


@dataclass
class PartReport:
    """What :func:`pcnormal.orientation.orient.orient` decided, part by part (filled in when
    passed)."""
    sensor: Optional[object] = None  # pcnormal.orientation.sensor.Sensor or None
    sizes: List[int] = field(default_factory=list)
    rules: List[str] = field(default_factory=list)
    boundary_fraction: List[float] = field(default_factory=list)
    agreement: List[float] = field(default_factory=list)
    rejected: Optional[object] = None  # a guessed sensor the cloud did not confirm
    why: str = ""  # ... and why not (pcnormal.orientation.sensor.confirms)
    view: Optional[object] = None  # pcnormal.orientation.view.View: a single view found
    view_flipped: int = 0  # points re-signed with their pieces to face it

    def summary(self) -> str:
        """One line: how many parts (and points) got each rule, and a guessed sensor that was
        not taken, with the reason."""
        total = max(1, sum(self.sizes))
        bits = []
        if self.rejected is not None:
            bits.append(f"{self.rejected.describe(guess=True)} is not taken as the sensor: "
                        f"{self.why}")
        if self.view is not None and self.view_flipped:
            where = ", ".join(f"{x:.3g}" for x in self.view.position)
            bits.append(f"the cloud looks like a single view from about ({where}): "
                        f"{self.view_flipped:,} points ({100 * self.view_flipped / total:.1f} %) "
                        "re-signed with their smooth pieces to face it")
        for rule in RULES:
            n = [s for s, r in zip(self.sizes, self.rules) if r == rule]
            if n:
                what = {"outward": "closed, outward", "inward": "closed around the sensor, "
                        "towards it", "sensor": "open, towards "
                        + (self.sensor.describe() if self.sensor is not None else "the sensor"),
                        "up": "open and terrain-like, up (+z)",
                        "outward (guess)": "open with no sensor known, outward as a guess "
                        "(give --viewpoint)",
                        "view": "open, facing the single view (in front: from its mirror "
                        "image the object's shadow shows)",
                        "view (follows)": "open, facing the single view as the largest part "
                        "does"}[rule]
                bits.append(f"{len(n)} part{'s' if len(n) > 1 else ''} "
                            f"({100 * sum(n) / total:.1f} % of points) {what}")
        return "; ".join(bits)


def boundary_mask(index, guide: np.ndarray, rows: np.ndarray, workers: int = -1) -> np.ndarray:
    """(len(rows),) bool: which of the local points ``rows`` of ``index`` lie on a boundary.

    ``guide``: (P, 3) unit normals in the index's local order (sign irrelevant).
    """
    k = index.effective_k(BOUNDARY_K + 1)
    out = np.zeros(len(rows), dtype=bool)
    if k < 4:
        out[:] = True
        return out
    pts = index.local_points
    cos_gap = np.radians(BOUNDARY_GAP_DEG)
    for s in range(0, len(rows), 1 << 15):
        r = rows[s:s + (1 << 15)]
        _, nb = index.query_local(r, k, workers=workers)
        d = pts[nb[:, 1:]] - pts[r][:, None, :]  # (B, k-1, 3)
        g = guide[r]
        # a tangent basis (e1, e2) per point
        a = np.where(np.abs(g[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]),
                     np.array([[0.0, 1.0, 0.0]]))
        e1 = np.cross(g, a)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(g, e1)
        ang = np.sort(np.arctan2(np.einsum("bkc,bc->bk", d, e2),
                                 np.einsum("bkc,bc->bk", d, e1)), axis=1)
        gaps = np.diff(ang, axis=1, append=ang[:, :1] + 2 * np.pi)
        out[s:s + len(r)] = gaps.max(axis=1) > cos_gap
    return out


def part_rules(index, guide: np.ndarray, labels: np.ndarray, n_comp: int, sensor,
               agreement: np.ndarray, workers: int = -1,
               report: Optional[PartReport] = None,
               evidence: Optional[np.ndarray] = None,
               verdict: Optional[Tuple[bool, str]] = None) -> List[str]:
    """One rule of :data:`RULES` per part (``labels``: local order, as ``guide``), and the
    ``report`` filled in. ``guide`` must be oriented consistently within each part (for the
    sensor-inside and terrain tests; the closed/open test ignores signs). ``agreement``: per
    part, how much the outward votes of the single directions agree (|sum| / sum of |votes|,
    1 for a closed surface). ``evidence``: :func:`pcnormal.orientation.sensor.sensor_evidence` for a
    guessed ``sensor``; ``verdict``: whether to take it and why not, when decided already
    (:func:`decide_rules`)."""
    P = len(labels)
    sizes = np.bincount(labels, minlength=n_comp)
    step = max(1, -(-P // BOUNDARY_SAMPLE))
    rows = np.arange(0, P, step)
    small = sizes < MIN_PART
    rows = rows[~small[labels[rows]]]
    hits = boundary_mask(index, guide, rows, workers) if len(rows) else np.zeros(0, bool)
    tested = np.bincount(labels[rows], minlength=n_comp)
    on_edge = np.bincount(labels[rows], weights=hits, minlength=n_comp)
    # per-part shares, one pass over the points each (no loop over parts: a cloud may have
    # thousands of fragments)
    vertical = np.bincount(labels, weights=np.abs(guide[:, 2]) > np.cos(np.radians(45)),
                           minlength=n_comp)
    facing = None
    if sensor is not None and sensor.source not in GUESSED:
        s = np.asarray(sensor.position, dtype=np.float64) - index.centre
        facing = np.bincount(labels, weights=np.einsum("ij,ij->i", guide,
                                                       s - index.local_points) > 0,
                             minlength=n_comp)
    return decide_rules(sizes, tested, on_edge, agreement, vertical, facing, sensor, report,
                        evidence, verdict)


def decide_rules(sizes: np.ndarray, tested: np.ndarray, on_edge: np.ndarray,
                 agreement: np.ndarray, vertical: np.ndarray, facing: Optional[np.ndarray],
                 sensor, report: Optional[PartReport] = None,
                 evidence: Optional[np.ndarray] = None,
                 verdict: Optional[Tuple[bool, str]] = None) -> List[str]:
    """The rules of :func:`part_rules` from per-part counts: ``sizes`` (points), ``tested`` and
    ``on_edge`` (boundary tests and hits), ``agreement`` of the outward votes, ``vertical``
    (points whose guide is within 45 degrees of vertical), ``facing`` (points whose
    consistently signed guide faces the sensor; None without a sensor, or for a sensor known
    only from the sensor frame), ``evidence`` (:func:`pcnormal.orientation.sensor.sensor_evidence`,
    for a guessed sensor: without it, or when it does not confirm the sensor, the parts get the
    rules without a sensor), ``verdict`` (``(take it, why not)``, decided already: replaces
    ``evidence``). Tiles (:mod:`pcnormal.tiles.stitch`) sum these over tiles."""
    sizes = np.asarray(sizes)
    rejected, why = None, ""
    if sensor is not None and sensor.source in GUESSED:
        if verdict is not None:
            ok, why = verdict
        else:
            ok, why = confirms(evidence) if evidence is not None else (False, "no evidence")
        if not ok:
            rejected, sensor = sensor, None
    n_comp = len(sizes)
    small = sizes < MIN_PART
    frac = np.divide(on_edge, tested, out=np.ones(n_comp), where=tested > 0)
    closed = (~small) & (tested > 0) & (frac <= OPEN_FRACTION) & (agreement >= MIN_AGREEMENT)
    vertical = np.asarray(vertical) / np.maximum(sizes, 1)
    encloses = np.zeros(n_comp, dtype=bool)
    if facing is not None and closed.any():
        share = np.asarray(facing) / np.maximum(sizes, 1)
        # seen from inside, an outward-signed closed surface faces away from the sensor nearly
        # everywhere (from outside, about half of it faces the sensor)
        encloses = np.minimum(share, 1 - share) < 0.1
    if sensor is not None:
        opened = np.full(n_comp, "sensor", dtype=object)
    else:
        opened = np.where(vertical > 0.5, "up", "outward (guess)").astype(object)
    rules = np.where(closed, np.where(encloses, "inward", "outward"), opened).tolist()
    if report is not None:
        report.sensor = sensor
        report.sizes = [int(s) for s in sizes]
        report.rules = rules
        report.boundary_fraction = [float(f) for f in frac]
        report.agreement = [float(a) for a in agreement]
        report.rejected, report.why = rejected, why
    return rules
