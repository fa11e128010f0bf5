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
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

__all__ = ["Sensor", "find_sensor", "file_viewpoint", "EMPTY_CONE_DEG"]

#: half-angle of the cone of directions from the origin that must hold no point for the origin
#: to count as the sensor of a cloud in its sensor frame
EMPTY_CONE_DEG = 60.0
_SAMPLE = 20_000
_N_DIRECTIONS = 200


@dataclass(frozen=True)
class Sensor:
    position: np.ndarray  # (3,) world coordinates
    source: str  # "given", "file" or "sensor frame"

    def describe(self) -> str:
        xyz = ",".join(f"{v:g}" for v in self.position)
        return {"given": f"the viewpoint {xyz}",
                "file": f"the file's viewpoint {xyz}",
                "sensor frame": "the origin (the cloud is in its sensor's frame)"}[self.source]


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


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def in_sensor_frame(points: np.ndarray) -> bool:
    """Whether the origin looks like the sensor of ``points`` (rule 3 of the module doc)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    outside = np.maximum(np.maximum(lo, 0.0), np.maximum(-hi, 0.0))  # origin to the box
    if not diag > 0 or float(np.linalg.norm(outside)) > diag:
        return False
    step = max(1, len(points) // _SAMPLE)
    p = points[::step]
    r = np.linalg.norm(p, axis=1)
    u = p[r > 1e-9 * diag] / r[r > 1e-9 * diag, None]
    if len(u) == 0:
        return False
    cos_cone = np.cos(np.radians(EMPTY_CONE_DEG))
    nearest = np.full(_N_DIRECTIONS, -np.inf)
    dirs = _fibonacci_sphere(_N_DIRECTIONS)
    for s in range(0, len(u), 4096):
        nearest = np.maximum(nearest, (u[s:s + 4096] @ dirs.T).max(axis=0))
    return bool(np.any(nearest < cos_cone))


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
