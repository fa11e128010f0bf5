"""Synthetic single-view scans with exact normals and an exact sensor (tests and benchmarks).

A real scan sees each surface from one side: every point it returns faces the sensor. These
scans reproduce that so that orientation can be scored against an exact truth:

- :func:`camera_rays` / :func:`lidar_rays`: the rays of a pinhole depth camera (a pixel grid) or a
  spinning LiDAR (rings of constant elevation, 360 degrees of azimuth).
- :func:`raycast`: the first hit of each ray on a scene of axis-aligned boxes and spheres
  (exact, analytic), with the surface normal there.
- :func:`zbuffer_scan`: the points of a densely sampled surface (e.g. a mesh) that a set of rays
  sees first: the nearest sample in each ray's angular bin, a z-buffer.
- :func:`street_scene`: a street with ground, house fronts, cars, posts and bushes.

Every scan returns ``(points, normals)`` with the normals of the surface flipped to face the
sensor, which is what a correctly oriented normal of a single-view scan does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["Scene", "camera_rays", "lidar_rays", "raycast", "zbuffer_scan", "street_scene",
           "face_sensor"]

Array = np.ndarray


def _unit(v: Array) -> Array:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def camera_rays(forward: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0),
                fov_deg: Tuple[float, float] = (60.0, 45.0),
                pixels: Tuple[int, int] = (320, 240)) -> Array:
    """(W*H, 3) unit ray directions of a pinhole camera looking along ``forward``."""
    f = _unit(np.asarray(forward, dtype=np.float64))
    right = np.cross(f, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-9:
        right = np.cross(f, [1.0, 0.0, 0.0])
    right = _unit(right)
    down = np.cross(f, right)
    w, h = pixels
    tx = np.tan(np.radians(fov_deg[0]) / 2) * np.linspace(-1, 1, w)
    ty = np.tan(np.radians(fov_deg[1]) / 2) * np.linspace(-1, 1, h)
    gx, gy = np.meshgrid(tx, ty)
    d = f + gx.reshape(-1, 1) * right + gy.reshape(-1, 1) * down
    return _unit(d)


def lidar_rays(rings: int = 64, elevation_deg: Tuple[float, float] = (-25.0, 3.0),
               azimuth_steps: int = 1800) -> Array:
    """(rings*azimuth_steps, 3) unit directions of a spinning LiDAR about +z."""
    el = np.radians(np.linspace(elevation_deg[0], elevation_deg[1], rings))
    az = np.linspace(0, 2 * np.pi, azimuth_steps, endpoint=False)
    e, a = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)],
                    axis=-1).reshape(-1, 3)


@dataclass
class Scene:
    """Axis-aligned boxes (``lo``, ``hi`` corners) and spheres (``centre``, ``radius``)."""
    boxes: List[Tuple[Sequence[float], Sequence[float]]] = field(default_factory=list)
    spheres: List[Tuple[Sequence[float], float]] = field(default_factory=list)


def raycast(scene: Scene, origin: Sequence[float], dirs: Array,
            max_range: float = np.inf) -> Tuple[Array, Array]:
    """First hits of the rays ``origin + t dirs`` on ``scene``: (points, normals facing the
    sensor) of the rays that hit something within ``max_range``."""
    o = np.asarray(origin, dtype=np.float64)
    best = np.full(len(dirs), np.inf)
    nrm = np.zeros((len(dirs), 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        for lo, hi in scene.boxes:
            t1 = (np.asarray(lo, dtype=np.float64) - o) * inv
            t2 = (np.asarray(hi, dtype=np.float64) - o) * inv
            tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
            t_near = np.nanmax(tmin, axis=1)
            t_far = np.nanmin(tmax, axis=1)
            hit = (t_near <= t_far) & (t_near > 1e-9) & (t_near < best)
            axis = np.nanargmax(tmin, axis=1)
            best[hit] = t_near[hit]
            n = np.zeros((int(hit.sum()), 3))
            n[np.arange(len(n)), axis[hit]] = -np.sign(dirs[hit, axis[hit]])
            nrm[hit] = n
    for c, r in scene.spheres:
        oc = o - np.asarray(c, dtype=np.float64)
        b = dirs @ oc
        disc = b * b - (oc @ oc - r * r)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        hit = (disc > 0) & (t > 1e-9) & (t < best)
        best[hit] = t[hit]
        nrm[hit] = _unit(o + t[hit, None] * dirs[hit] - np.asarray(c, dtype=np.float64))
    keep = best < max_range
    pts = o + best[keep, None] * dirs[keep]
    return pts, face_sensor(pts, nrm[keep], o)


def face_sensor(points: Array, normals: Array, sensor: Sequence[float]) -> Array:
    """``normals`` with each flipped to face ``sensor``."""
    s = np.asarray(sensor, dtype=np.float64)
    out = np.array(normals, dtype=np.float64, copy=True)
    out[np.einsum("ij,ij->i", out, s - points) < 0] *= -1.0
    return out


def zbuffer_scan(points: Array, normals: Array, sensor: Sequence[float], dirs: Array,
                 max_angle_deg: Optional[float] = None) -> Tuple[Array, Array]:
    """The samples of a dense surface sampling that the rays ``dirs`` from ``sensor`` see first.

    Each sample goes to the ray nearest in angle (within ``max_angle_deg``, default 1.5 times the
    rays' spacing); per ray the nearest sample is kept. Sample densely (several samples per ray
    footprint) or surfaces behind show through. Returns (points, normals facing the sensor).
    """
    from scipy.spatial import cKDTree

    s = np.asarray(sensor, dtype=np.float64)
    rel = points - s
    rng_ = np.linalg.norm(rel, axis=1)
    u = rel / rng_[:, None]
    tree = cKDTree(dirs)
    if max_angle_deg is None:
        spacing, _ = tree.query(dirs[:: max(1, len(dirs) // 2000)], k=2)
        max_angle_deg = 1.5 * np.degrees(np.median(spacing[:, 1]))
    dist, ray = tree.query(u, k=1, distance_upper_bound=np.radians(max_angle_deg))
    ok = np.isfinite(dist)
    idx = np.nonzero(ok)[0]
    order = np.lexsort((rng_[idx], ray[idx]))
    idx = idx[order]
    first = np.ones(len(idx), dtype=bool)
    first[1:] = ray[idx][1:] != ray[idx][:-1]
    keep = idx[first]
    return points[keep], face_sensor(points[keep], normals[keep], s)


def street_scene(seed: int = 0, length: float = 80.0, width: float = 16.0) -> Scene:
    """A straight street along x: ground, house fronts of varying depth and height on both
    sides, parked cars, posts and round bushes (metres)."""
    rng = np.random.default_rng(seed)
    half_l, half_w = length / 2, width / 2
    boxes: List[Tuple[Sequence[float], Sequence[float]]] = [
        ((-half_l, -half_w - 20, -0.5), (half_l, half_w + 20, 0.0))]  # ground slab
    for side in (-1, 1):
        x = -half_l
        while x < half_l:
            w = rng.uniform(6, 14)
            set_back = rng.uniform(0, 2.5)
            h = rng.uniform(5, 15)
            y0 = side * (half_w + set_back)
            boxes.append(((x, min(y0, y0 + side * 10), 0.0),
                          (x + w, max(y0, y0 + side * 10), h)))
            x += w + rng.uniform(0, 3)
        for _ in range(6):  # cars
            cx = rng.uniform(-half_l + 5, half_l - 5)
            cy = side * (half_w - 2.5)
            boxes.append(((cx - 2.2, cy - 0.9, 0.2), (cx + 2.2, cy + 0.9, 1.5)))
        for _ in range(5):  # posts
            px = rng.uniform(-half_l + 3, half_l - 3)
            py = side * (half_w - 0.6)
            boxes.append(((px - 0.08, py - 0.08, 0.0), (px + 0.08, py + 0.08, 3.5)))
    spheres = [((rng.uniform(-half_l + 5, half_l - 5), s * (half_w - 0.8), 0.7), 0.7)
               for s in (-1, 1) for _ in range(3)]
    return Scene(boxes=boxes, spheres=spheres)
