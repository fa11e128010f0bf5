"""Synthetic scans with exact normals and an exact sensor: a scanner model for benchmarks,
training data and tests.

A real scan sees each surface from one side: every point it returns faces the sensor. Its
sampling is the sensor's, not the surface's: a grid of rays, spacing stretched where a surface is
seen at a grazing angle, noise along the line of sight, depth discontinuities at silhouettes,
holes in shadow. These scans reproduce that, with an exact truth for normals and orientation:

- :func:`camera_rays` / :func:`lidar_rays`: the rays of a pinhole depth camera (a pixel grid) or a
  spinning LiDAR (rings of constant elevation, 360 degrees of azimuth).
- :func:`raycast`: the first hit of each ray on a scene of axis-aligned boxes and spheres
  (exact, analytic), with the surface normal there.
- :func:`zbuffer_scan`: the points of a densely sampled surface (e.g. a mesh) that a set of rays
  sees first: the nearest sample in each ray's angular bin, a z-buffer.
- :func:`street_scene`: a street with ground, house fronts, cars, posts and bushes.

The scanner model for triangle meshes:

- :class:`Camera` (a pinhole depth camera or structured-light projector: one ray per pixel
  centre) and :class:`Lidar` (a spinning LiDAR: rings of constant elevation) know their rays and
  where a point falls on their ray grid.
- :func:`mesh_raycast`: the exact first hit of every ray on a triangle mesh (Moller-Trumbore on
  the rays that each triangle's footprint on the ray grid can hold) and the exact normal there:
  the face's, or the mesh's per-corner normals interpolated at the hit.
- :class:`ScanNoise` and :func:`scan_mesh`: noise along the ray (constant sigma plus a part that
  grows as range squared, as depth cameras have), range quantisation, dropouts at grazing angles,
  beyond a maximum range and at random; :func:`merge_scans` joins registered views (with an
  optional registration error per view), as users merge scans. Seeded: the same arguments and
  generator state give the same scan.

Every scan returns ``(points, normals)`` with the normals of the surface flipped to face the
sensor, which is what a correctly oriented normal of a single-view scan does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np

__all__ = ["Scene", "camera_rays", "lidar_rays", "raycast", "zbuffer_scan", "street_scene",
           "face_sensor", "Camera", "Lidar", "RayHits", "mesh_raycast", "ScanNoise", "Scan",
           "scan_mesh", "merge_scans"]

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


# --------------------------------------------------------------------------------------------------
# The scanner model for triangle meshes


@dataclass(frozen=True)
class Camera:
    """A pinhole depth camera (or structured-light projector) at ``position`` looking along
    ``forward``: one ray through each pixel centre of a ``pixels`` = (width, height) grid that
    spans ``fov_deg`` = (horizontal, vertical) degrees; the rays of :func:`camera_rays`."""
    position: Tuple[float, float, float]
    forward: Tuple[float, float, float]
    up: Tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: Tuple[float, float] = (57.0, 43.0)
    pixels: Tuple[int, int] = (640, 480)

    @classmethod
    def looking_at(cls, position: Sequence[float], target: Sequence[float],
                   **kwargs) -> "Camera":
        pos = tuple(float(v) for v in position)
        fwd = tuple(float(v) for v in np.subtract(target, position))
        return cls(pos, fwd, **kwargs)

    @property
    def shape(self) -> Tuple[int, int]:
        """(rows, columns) of the ray grid; ray ``r * columns + c`` is row r, column c."""
        return int(self.pixels[1]), int(self.pixels[0])

    def directions(self) -> Array:
        return camera_rays(self.forward, self.up, self.fov_deg, self.pixels)

    def _frame(self) -> Tuple[Array, Array, Array]:
        f = _unit(np.asarray(self.forward, dtype=np.float64))
        right = np.cross(f, np.asarray(self.up, dtype=np.float64))
        if np.linalg.norm(right) < 1e-9:
            right = np.cross(f, [1.0, 0.0, 0.0])
        right = _unit(right)
        return f, right, np.cross(f, right)

    def grid_coords(self, points: Array) -> Tuple[Array, Array]:
        """((n, 2) fractional (row, column) where the ray through each point meets the grid,
        (n,) bool: the point is in front of the camera). Straight lines stay straight on the
        grid, so a triangle in front of the camera covers only rays inside its corners' box."""
        f, right, down = self._frame()
        rel = np.asarray(points, dtype=np.float64) - np.asarray(self.position, dtype=np.float64)
        depth = rel @ f
        ok = depth > 0
        z = np.where(ok, depth, 1.0)
        tx = np.tan(np.radians(self.fov_deg[0]) / 2)
        ty = np.tan(np.radians(self.fov_deg[1]) / 2)
        rows, cols = self.shape
        col = ((rel @ right) / z / tx + 1) * (cols - 1) / 2
        row = ((rel @ down) / z / ty + 1) * (rows - 1) / 2
        return np.stack([row, col], axis=1), ok

    def footprints(self, tri: Array) -> Tuple[Array, Array, Array, Array]:
        """Per triangle (``tri`` (F, 3, 3) corners), the inclusive box of grid rows and columns
        of the rays that can meet it: the box of its corners (a pixel of margin for rounding);
        a triangle with a corner behind the camera gets the whole grid."""
        rows, cols = self.shape
        rc, ok = self.grid_coords(tri.reshape(-1, 3))
        rc, ok = rc.reshape(-1, 3, 2), ok.reshape(-1, 3).all(axis=1)
        lo = np.floor(rc.min(axis=1)).astype(np.int64) - 1
        hi = np.ceil(rc.max(axis=1)).astype(np.int64) + 1
        lo = np.where(ok[:, None], lo, 0)
        hi = np.where(ok[:, None], hi, [rows - 1, cols - 1])
        return (np.clip(lo[:, 0], 0, rows - 1), np.clip(hi[:, 0], -1, rows - 1),
                np.clip(lo[:, 1], 0, cols - 1), np.clip(hi[:, 1], -1, cols - 1))

    #: the grid's columns do not wrap around
    periodic = False


@dataclass(frozen=True)
class Lidar:
    """A spinning LiDAR at ``position``: ``rings`` rings of constant elevation, evenly spaced over
    ``elevation_deg``, each sampled at ``azimuth_steps`` azimuths over 360 degrees about +z; the
    rays of :func:`lidar_rays`."""
    position: Tuple[float, float, float]
    rings: int = 64
    elevation_deg: Tuple[float, float] = (-25.0, 3.0)
    azimuth_steps: int = 1800

    @property
    def shape(self) -> Tuple[int, int]:
        """(rows = rings, columns = azimuth steps); ray ``r * columns + c``."""
        return int(self.rings), int(self.azimuth_steps)

    def directions(self) -> Array:
        return lidar_rays(self.rings, self.elevation_deg, self.azimuth_steps)

    def footprints(self, tri: Array) -> Tuple[Array, Array, Array, Array]:
        """Per triangle (``tri`` (F, 3, 3) corners), the inclusive box of rings and azimuth steps
        of the rays that can meet it (columns may run past the seam; taken modulo the steps).

        Exact up to a step of margin: a triangle's edges are great-circle arcs as seen from the
        sensor, so its azimuths are the circle less the widest gap between its corners', and its
        elevations run between its corners' and the arcs' own extremes (where an arc bulges
        towards a pole); a triangle around the vertical axis through the sensor covers every
        azimuth up to the pole."""
        rows, cols = self.shape
        o = np.asarray(self.position, dtype=np.float64)
        d = tri - o
        d = d / np.maximum(np.linalg.norm(d, axis=2, keepdims=True), 1e-300)
        el = np.degrees(np.arcsin(np.clip(d[:, :, 2], -1.0, 1.0)))
        el_lo, el_hi = el.min(axis=1), el.max(axis=1)
        z = np.array([0.0, 0.0, 1.0])
        for a, b in ((0, 1), (1, 2), (2, 0)):
            p, q = d[:, a], d[:, b]
            m = np.cross(p, q)
            m_len = np.linalg.norm(m, axis=1)
            m = m / np.maximum(m_len, 1e-300)[:, None]
            top = z - m[:, 2:3] * m
            t_len = np.linalg.norm(top, axis=1)
            top = top / np.maximum(t_len, 1e-300)[:, None]
            usable = (m_len > 1e-12) & (t_len > 1e-12)
            for sign in (1.0, -1.0):
                t = sign * top
                on_arc = usable & (np.einsum("ij,ij->i", np.cross(p, t), m) >= 0) \
                    & (np.einsum("ij,ij->i", np.cross(t, q), m) >= 0)
                e = np.degrees(np.arcsin(np.clip(t[:, 2], -1.0, 1.0)))
                el_hi = np.where(on_arc & (sign > 0), np.maximum(el_hi, e), el_hi)
                el_lo = np.where(on_arc & (sign < 0), np.minimum(el_lo, e), el_lo)
        az = np.mod(np.degrees(np.arctan2(d[:, :, 1], d[:, :, 0])), 360.0)
        az = np.sort(az, axis=1)
        gaps = np.diff(np.concatenate([az, az[:, :1] + 360.0], axis=1), axis=1)  # (F, 3)
        widest = gaps.argmax(axis=1)
        start = az[np.arange(len(az)), (widest + 1) % 3]   # the corner after the widest gap
        span = 360.0 - gaps.max(axis=1)
        # around the vertical axis: a ray straight up or down meets the triangle
        pole = np.zeros(len(tri), dtype=bool)
        for sign in (1.0, -1.0):
            _, _, _, hit = _moller_trumbore(o, np.tile(sign * z, (len(tri), 1)), tri)
            pole |= hit
            if sign > 0:
                el_hi = np.where(hit, 90.0, el_hi)
            else:
                el_lo = np.where(hit, -90.0, el_lo)
        lo_deg, hi_deg = self.elevation_deg
        scale = (self.rings - 1) / (hi_deg - lo_deg) if self.rings > 1 else 1.0
        r0 = np.clip(np.floor((el_lo - lo_deg) * scale).astype(np.int64) - 1, 0, rows - 1)
        r1 = np.clip(np.ceil((el_hi - lo_deg) * scale).astype(np.int64) + 1, -1, rows - 1)
        step = 360.0 / cols
        c0 = np.floor(start / step).astype(np.int64) - 1
        c1 = np.ceil((start + span) / step).astype(np.int64) + 1
        full = pole | (c1 - c0 + 1 >= cols)
        return r0, r1, np.where(full, 0, c0), np.where(full, cols - 1, c1)

    #: the grid's columns wrap around (azimuth)
    periodic = True


Sensor = Union[Camera, Lidar]


@dataclass
class RayHits:
    """First hits of a sensor's rays: ``points`` (n, 3), ``normals`` (n, 3) unit, facing the
    sensor, ``ray`` (n,) index into the sensor's :meth:`directions`, ``range`` (n,) distance from
    the sensor, ``cos`` (n,) |cosine| between the ray and the normal (1: seen head-on), ``face``
    (n,) the triangle hit."""
    points: Array
    normals: Array
    ray: Array
    range: Array
    cos: Array
    face: Array


_PAIRS = 1 << 20  # (triangle, ray) candidates tested at a time


def mesh_raycast(vertices: Array, faces: Array, sensor: Sensor,
                 corner_normals: Optional[Array] = None,
                 max_range: float = np.inf) -> RayHits:
    """The exact first hit of each of ``sensor``'s rays on the triangle mesh (``vertices`` (V, 3),
    ``faces`` (F, 3)), within ``max_range``.

    Every triangle is tested (Moller-Trumbore, float64) against the rays in its footprint on the
    sensor's ray grid (``sensor.footprints``: the rows and columns of rays that can meet it), so
    the cost follows the number of (triangle, ray) pairs that can meet, not rays x triangles. A
    ray that passes exactly through an edge shared by two triangles hits one of them (the test
    is inclusive), so a closed mesh shows no cracks. The normal at a hit is the face's unless
    ``corner_normals`` (F, 3, 3) are given (e.g. crease-aware ones), which are interpolated
    barycentrically; either way it is turned to face the sensor.
    """
    v = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    o = np.asarray(sensor.position, dtype=np.float64)
    dirs = sensor.directions()
    rows, cols = sensor.shape
    if not sensor.periodic:  # a triangle wholly behind the camera cannot be seen
        f, _, _ = sensor._frame()
        seen = ((v - o) @ f > 0)[faces].any(axis=1)
    else:
        seen = np.ones(len(faces), dtype=bool)
    ids = np.nonzero(seen)[0]
    r0, r1, c0, c1 = sensor.footprints(v[faces[ids]])
    n_r, n_c = r1 - r0 + 1, c1 - c0 + 1
    count = np.maximum(n_r, 0) * np.maximum(n_c, 0)
    best_t = np.full(len(dirs), np.inf)
    best_f = np.full(len(dirs), -1, dtype=np.int64)
    best_uv = np.zeros((len(dirs), 2))
    ends = np.cumsum(count)
    start = 0
    while start < len(ids):
        # the triangles whose pairs fit in one batch (at least one triangle)
        stop = max(start + 1, int(np.searchsorted(ends, (ends[start - 1] if start else 0)
                                                  + _PAIRS, side="right")))
        sl = slice(start, stop)
        start = stop
        cnt = count[sl]
        total = int(cnt.sum())
        if total == 0:
            continue
        tri = np.repeat(ids[sl], cnt)
        local = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        nc = np.repeat(n_c[sl], cnt)
        r = np.repeat(r0[sl], cnt) + local // nc
        c = np.repeat(c0[sl], cnt) + local % nc
        if sensor.periodic:
            c = np.mod(c, cols)
        ray = r * cols + c
        t, u, w, hit = _moller_trumbore(o, dirs[ray], v[faces[tri]])
        hit &= t < best_t[ray]
        ray, t, tri, u, w = ray[hit], t[hit], tri[hit], u[hit], w[hit]
        order = np.lexsort((t, ray))
        first = np.ones(len(order), dtype=bool)
        first[1:] = ray[order][1:] != ray[order][:-1]
        sel = order[first]
        best_t[ray[sel]] = t[sel]
        best_f[ray[sel]] = tri[sel]
        best_uv[ray[sel]] = np.stack([u[sel], w[sel]], axis=1)
    keep = np.nonzero(np.isfinite(best_t) & (best_t <= max_range))[0]
    t, face, uv = best_t[keep], best_f[keep], best_uv[keep]
    d = dirs[keep]
    pts = o + t[:, None] * d
    tri = v[faces[face]]
    nrm = _unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    cos = np.einsum("ij,ij->i", nrm, d)
    nrm[cos > 0] *= -1.0  # the side of the face the ray sees: against the ray
    if corner_normals is not None:
        cn = np.asarray(corner_normals, dtype=np.float64)[face]
        bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        smooth = _unit(np.einsum("nc,ncd->nd", bary, cn))
        # on the seen side of the face (near a silhouette the smooth normal may lean past
        # perpendicular to the ray; its side is still the face's)
        smooth[np.einsum("ij,ij->i", smooth, nrm) < 0] *= -1.0
        nrm = smooth
        cos = np.einsum("ij,ij->i", nrm, d)
    return RayHits(points=pts, normals=nrm, ray=keep, range=t, cos=np.abs(cos), face=face)


def _moller_trumbore(o: Array, d: Array, tri: Array):
    """(t, u, v, hit) of rays ``o + t d`` (d: (n, 3)) against triangles ``tri`` (n, 3, 3)."""
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    good = np.abs(det) > 1e-12 * scale
    inv = 1.0 / np.where(good, det, 1.0)
    s = o - tri[:, 0]
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    w = np.einsum("ij,ij->i", d, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    eps = 1e-12
    hit = good & (u >= -eps) & (w >= -eps) & (u + w <= 1 + eps) & (t > 1e-12)
    return t, u, w, hit


@dataclass(frozen=True)
class ScanNoise:
    """What a sensor does to its true hits.

    ``sigma`` + ``sigma_r2`` x range²: the standard deviation of Gaussian noise along the ray
    (scene units; depth cameras' noise grows as range squared). ``quantum`` + ``quantum_r2`` x
    range²: the measured range is rounded to multiples of this (after the noise; 0: none).
    ``grazing_deg`` = (start, end): a hit seen at an angle (between the ray and the surface normal)
    above ``start`` is lost with a probability rising linearly to 1 at ``end``. ``max_range``:
    nothing returns from farther. ``dropout``: the share of the remaining hits lost at random.
    """
    sigma: float = 0.0
    sigma_r2: float = 0.0
    quantum: float = 0.0
    quantum_r2: float = 0.0
    grazing_deg: Optional[Tuple[float, float]] = None
    max_range: float = np.inf
    dropout: float = 0.0


@dataclass
class Scan:
    """A simulated scan: ``points`` (n, 3) as measured, ``normals`` (n, 3) the exact normals of
    the true hits, facing the sensor that saw them, ``view`` (n,) which of ``sensors`` (one
    (3,) position per view) saw each point, ``ray`` (n,) the index of its ray among its view's
    sensor's directions, ``incidence_deg`` (n,) the angle between the ray and the surface
    normal, ``range`` (n,) the true range."""
    points: Array
    normals: Array
    view: Array
    sensors: Array
    ray: Array
    incidence_deg: Array
    range: Array


def scan_mesh(vertices: Array, faces: Array, sensor: Sensor,
              noise: ScanNoise = ScanNoise(), rng: Optional[np.random.Generator] = None,
              corner_normals: Optional[Array] = None) -> Scan:
    """One view of a triangle mesh through ``sensor`` with ``noise`` (draws from ``rng``, in a
    fixed order: dropouts, then the noise along the ray)."""
    rng = np.random.default_rng(0) if rng is None else rng
    hits = mesh_raycast(vertices, faces, sensor, corner_normals, max_range=noise.max_range)
    incidence = np.degrees(np.arccos(np.clip(hits.cos, 0.0, 1.0)))
    keep = np.ones(len(hits.range), dtype=bool)
    if noise.grazing_deg is not None:
        a, b = noise.grazing_deg
        p_lost = np.clip((incidence - a) / max(b - a, 1e-9), 0.0, 1.0)
        keep &= rng.random(len(keep)) >= p_lost
    if noise.dropout > 0:
        keep &= rng.random(len(keep)) >= noise.dropout
    idx = np.nonzero(keep)[0]
    r = hits.range[idx]
    measured = r + rng.normal(size=len(r)) * (noise.sigma + noise.sigma_r2 * r * r)
    q = noise.quantum + noise.quantum_r2 * r * r
    measured = np.where(q > 0, np.round(measured / np.where(q > 0, q, 1.0)) * q, measured)
    o = np.asarray(sensor.position, dtype=np.float64)
    d = (hits.points[idx] - o) / r[:, None]
    return Scan(points=o + measured[:, None] * d, normals=hits.normals[idx],
                view=np.zeros(len(idx), dtype=np.int64), sensors=o[None, :].copy(),
                ray=hits.ray[idx], incidence_deg=incidence[idx], range=r)


def merge_scans(scans: Sequence[Scan], registration_sigma: float = 0.0,
                rng: Optional[np.random.Generator] = None) -> Scan:
    """Registered views joined into one cloud, as users merge scans. With
    ``registration_sigma`` > 0, each view after the first is moved by a small rigid error (a
    rotation about its centroid by a random axis and an angle of that many radians per unit of
    its extent, and a shift of that size per axis), as real registration leaves; the normals are
    rotated with it."""
    rng = np.random.default_rng(0) if rng is None else rng
    pts, nrm, view = [], [], []
    for i, s in enumerate(scans):
        p, n = s.points, s.normals
        if registration_sigma > 0 and i > 0 and len(p):
            c = p.mean(axis=0)
            extent = float(np.linalg.norm(p.max(axis=0) - p.min(axis=0))) or 1.0
            axis = _unit(rng.normal(size=3))
            angle = rng.normal() * registration_sigma / extent
            rot = _rotation(axis, angle)
            p = (p - c) @ rot.T + c + rng.normal(size=3) * registration_sigma
            n = n @ rot.T
        pts.append(p)
        nrm.append(n)
        view.append(s.view + sum(len(x.sensors) for x in scans[:i]))
    return Scan(points=np.concatenate(pts), normals=np.concatenate(nrm),
                view=np.concatenate(view), sensors=np.concatenate([s.sensors for s in scans]),
                ray=np.concatenate([s.ray for s in scans]),
                incidence_deg=np.concatenate([s.incidence_deg for s in scans]),
                range=np.concatenate([s.range for s in scans]))


def _rotation(axis: Array, angle: float) -> Array:
    """Rodrigues: the rotation by ``angle`` radians about the unit ``axis``."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)
