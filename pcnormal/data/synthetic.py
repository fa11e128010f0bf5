"""Analytic point clouds with exact normals (for tests, benchmarks and examples).

Each function returns ``(points, normals)``: two ``(n, 3)`` float64 arrays, the normals unit and
outward. ``seed`` is an int or a :class:`numpy.random.Generator` (passed to
:func:`numpy.random.default_rng`, so a Generator is used, and advanced, as it is).
"""

from __future__ import annotations

from typing import Sequence, Union

import numpy as np

Seed = Union[int, np.random.Generator]


def sphere(n: int, radius: float = 1.0, seed: Seed = 0,
           centre: Sequence[float] = (0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Uniform on the sphere |p - centre| = radius: normalised standard Gaussian directions."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return radius * v + np.asarray(centre, dtype=np.float64), v.copy()


def torus(n: int, R: float = 1.0, r: float = 0.4, seed: Seed = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform on the torus about the z axis, ring radius ``R``, tube radius ``r`` (R > r).

    p(u, v) = ((R + r cos v) cos u, (R + r cos v) sin u, r sin v), normal
    (cos v cos u, cos v sin u, sin v). (u, v) is uniform on [0, 2π)², thinned by rejection with
    acceptance (R + r cos v) / (R + r), the area element up to a constant.
    """
    rng = np.random.default_rng(seed)
    us, vs, have = [np.empty(0)], [np.empty(0)], 0
    while have < n:
        u = rng.uniform(0, 2 * np.pi, 2 * n)
        v = rng.uniform(0, 2 * np.pi, 2 * n)
        keep = rng.uniform(0, R + r, 2 * n) < R + r * np.cos(v)
        us.append(u[keep])
        vs.append(v[keep])
        have += int(keep.sum())
    u, v = np.concatenate(us)[:n], np.concatenate(vs)[:n]
    nrm = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
    centre = np.stack([R * np.cos(u), R * np.sin(u), np.zeros(n)], axis=1)
    return centre + r * nrm, nrm


def box(n: int, size: Sequence[float] = (1.0, 0.8, 0.6),
        seed: Seed = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform on the surface of the axis-aligned box [-size/2, size/2] (six faces).

    A face is drawn with probability proportional to its area (faces 0-2 are +x, +y, +z,
    3-5 are -x, -y, -z), then a uniform point on it; the normal is the face's axis direction.
    """
    rng = np.random.default_rng(seed)
    s = np.asarray(size, dtype=np.float64)
    area = np.array([s[1] * s[2], s[0] * s[2], s[0] * s[1]])
    face = rng.choice(6, n, p=np.r_[area, area] / (2 * area.sum()))
    p = rng.uniform(-0.5, 0.5, (n, 3)) * s
    axis, side = face % 3, np.where(face < 3, 1.0, -1.0)
    p[np.arange(n), axis] = side * s[axis] / 2
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), axis] = side
    return p, nrm
