"""The dev test set: :func:`make_benchmark`, file for file as the lab's builder makes it.

The development benchmark behind the README's accuracy tables was built by the lab's
``make_benchmark.py``; this module reproduces it file for file (same names, point counts,
coordinates, normals and .pidx for the same meshes, analytic shapes and seed), in the layout of
:mod:`pcnormal.data.pcpnet` (``testset_*.txt`` lists), optionally with analytic shapes
(:data:`ANALYTIC_SHAPES`).  Its rules differ from the training sampler of
:mod:`pcnormal.data.meshes` on purpose and must not be "unified" with it: one random stream per
shape, used in a fixed order; each cloud re-normalised by the bounding box of its own sample;
density copies that keep a subset of the clean cloud; no face dropped but zero-area ones.
"""
from __future__ import annotations

import zlib
from typing import Callable, Optional

import numpy as np

from ..errors import InputError
from .meshes import CREASE_ANGLE_DEG, _density_prob, find_meshes, read_mesh
from .pcpnet import (DENSITY_VARIANTS, EVAL_POINTS, NOISE_LEVELS, PathLike, output_folder,
                     write_shape, write_test_lists)


#: The PCPNet test-set list files :func:`make_benchmark` writes, and the suffixes each holds
#: (``testset_all.txt`` holds the other six, in this order).
BENCHMARK_LISTS = (("testset_no_noise.txt", ("",)),
                   ("testset_low_noise.txt", (NOISE_LEVELS[0][0],)),
                   ("testset_med_noise.txt", (NOISE_LEVELS[1][0],)),
                   ("testset_high_noise.txt", (NOISE_LEVELS[2][0],)),
                   ("testset_vardensity_gradient.txt", (DENSITY_VARIANTS[0][0],)),
                   ("testset_vardensity_striped.txt", (DENSITY_VARIANTS[1][0],)))


def benchmark_normalise(points: np.ndarray) -> np.ndarray:
    """``points`` centred on their bounding-box centre and scaled to a unit diagonal."""
    lo, hi = points.min(0), points.max(0)
    return (points - (lo + hi) / 2) / np.linalg.norm(hi - lo)


def benchmark_corner_normals(vertices: np.ndarray, faces: np.ndarray,
                             crease_deg: float = CREASE_ANGLE_DEG,
                             max_slots: int = 1 << 22) -> tuple[np.ndarray, np.ndarray]:
    """Twice the face areas (F,) and per-corner normals (F, 3, 3), as :func:`corner_normals`
    defines them, in the benchmark's arithmetic: the faces around a vertex are padded to the
    largest valence and summed by ``einsum`` (not binned), and the crease test has no tolerance.
    The two agree to rounding; the benchmark needs this one bit for bit.  Faces are taken
    ``max_slots // valence`` at a time, which bounds memory and does not change a bit."""
    cross = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                     vertices[faces[:, 2]] - vertices[faces[:, 0]])
    area2 = np.linalg.norm(cross, axis=1)
    fn = cross / np.maximum(area2, 1e-300)[:, None]
    order = np.argsort(faces.ravel(), kind="stable")
    vert_of = faces.ravel()[order]
    face_of = order // 3
    starts = np.searchsorted(vert_of, np.arange(len(vertices) + 1))
    cos_t = np.cos(np.radians(crease_deg))
    out = np.zeros((len(faces), 3, 3))
    for c in range(3):
        v = faces[:, c]
        counts = starts[v + 1] - starts[v]
        width = int(counts.max())
        step = max(1, int(max_slots) // width)
        for a in range(0, len(faces), step):
            rows = slice(a, a + step)
            slot = starts[v[rows]][:, None] + np.arange(width)[None, :]
            valid = np.arange(width)[None, :] < counts[rows, None]
            nb = face_of[np.minimum(slot, len(face_of) - 1)]
            nbn = fn[nb]
            keep = valid & (np.einsum("fkd,fd->fk", nbn, fn[rows]) >= cos_t)
            acc = np.einsum("fk,fkd->fd", keep * area2[nb], nbn)
            norm = np.linalg.norm(acc, axis=1, keepdims=True)
            out[rows, c] = np.where(norm > 0, acc / np.maximum(norm, 1e-300), fn[rows])
    return area2, out


class BenchmarkMeshSampler:
    """``sampler(n, rng) -> (points, normals)`` for one mesh, by the benchmark's rules: the
    vertices (all of them, used or not) normalised to a unit bounding-box diagonal, faces drawn
    by ``rng.choice`` with probability proportional to area (zero-area faces excluded), uniform
    barycentric points, crease-aware interpolated normals.  Checks the mesh on construction (raises
    :class:`InputError` naming ``path``); computes the corner normals at the first call."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, path: PathLike = "mesh"):
        lo, hi = vertices.min(0), vertices.max(0)
        if not np.linalg.norm(hi - lo) > 0:
            raise InputError(f"{path}: mesh has zero extent")
        self.vertices = benchmark_normalise(vertices)
        self.faces = faces
        tri = self.vertices[faces]
        if not np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                              axis=1).max() > 0:
            raise InputError(f"{path}: mesh has zero surface area")
        self._ready = None

    def _prepare(self):
        if self._ready is None:
            area2, cn = benchmark_corner_normals(self.vertices, self.faces)
            good = area2 > 0
            self._ready = (self.faces[good], area2[good] / area2[good].sum(), cn[good])
        return self._ready

    def __call__(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        faces, prob, cn = self._prepare()
        f = rng.choice(len(faces), size=n, p=prob)
        r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
        w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
        points = np.einsum("nc,ncd->nd", w, self.vertices[faces[f]])
        normals = np.einsum("nc,ncd->nd", w, cn[f])
        return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _sphere(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Uniform on the unit sphere (normalised Gaussian directions); the normal is the point."""
    p = _unit(rng.normal(size=(n, 3)))
    return p, p.copy()


def _cylinder(n: int, rng: np.random.Generator, radius: float = 0.3,
              height: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform on a closed cylinder about z (side and two caps; sharp rims)."""
    side, cap = 2 * np.pi * radius * height, np.pi * radius ** 2
    k = rng.binomial(n, side / (side + 2 * cap))
    t, z = rng.random(k) * 2 * np.pi, (rng.random(k) - 0.5) * height
    ps = np.stack([radius * np.cos(t), radius * np.sin(t), z], axis=1)
    ns = np.stack([np.cos(t), np.sin(t), np.zeros(k)], axis=1)
    m = n - k
    r, t = radius * np.sqrt(rng.random(m)), rng.random(m) * 2 * np.pi
    top = rng.random(m) < 0.5
    pc = np.stack([r * np.cos(t), r * np.sin(t), np.where(top, 0.5, -0.5) * height], axis=1)
    nc = np.stack([np.zeros(m), np.zeros(m), np.where(top, 1.0, -1.0)], axis=1)
    return np.vstack([ps, pc]), np.vstack([ns, nc])


def _torus(n: int, rng: np.random.Generator, big: float = 0.35,
           small: float = 0.12) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform on the torus about z, ring radius ``big``, tube radius ``small`` ((u, v)
    uniform, thinned with acceptance (big + small cos v) / (big + small))."""
    got_p, got_n, have = [], [], 0
    while have < n:
        u, v = rng.random(2 * n) * 2 * np.pi, rng.random(2 * n) * 2 * np.pi
        keep = rng.random(2 * n) < (big + small * np.cos(v)) / (big + small)
        u, v = u[keep], v[keep]
        c = np.stack([np.cos(u) * np.cos(v), np.sin(u) * np.cos(v), np.sin(v)], axis=1)
        ring = np.stack([big * np.cos(u), big * np.sin(u), np.zeros(len(u))], axis=1)
        got_p.append(ring + small * c)
        got_n.append(c)
        have += len(u)
    return np.vstack(got_p)[:n], np.vstack(got_n)[:n]


def _sheet(n: int, rng: np.random.Generator, amp: float = 0.08,
           freq: float = 2.5) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform on the open height field z = amp sin(freq x) cos(freq y) over
    [-0.5, 0.5]^2 (rejection by the area element)."""
    got_p, got_n, have = [], [], 0
    bound = np.sqrt(1 + 2 * (amp * freq) ** 2)
    while have < n:
        x, y = rng.random(2 * n) - 0.5, rng.random(2 * n) - 0.5
        zx = amp * freq * np.cos(freq * x) * np.cos(freq * y)
        zy = -amp * freq * np.sin(freq * x) * np.sin(freq * y)
        keep = rng.random(2 * n) < np.sqrt(1 + zx ** 2 + zy ** 2) / bound
        z = amp * np.sin(freq * x) * np.cos(freq * y)
        got_p.append(np.stack([x, y, z], axis=1)[keep])
        got_n.append(_unit(np.stack([-zx, -zy, np.ones_like(x)], axis=1))[keep])
        have += int(keep.sum())
    return np.vstack(got_p)[:n], np.vstack(got_n)[:n]


_ANALYTIC = {"cylinder_analytic": _cylinder, "sheet_analytic": _sheet,
             "sphere_analytic": _sphere, "torus_analytic": _torus}

#: The analytic shapes ``--analytic`` adds, with exact normals, in the order they are built: a
#: closed cylinder (sharp rims), a wavy open sheet, a sphere and a torus.
ANALYTIC_SHAPES = tuple(sorted(_ANALYTIC))


def _eval_indices(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.sort(rng.choice(n, size=min(EVAL_POINTS, n), replace=False)).astype(np.int64)


def _density_keep(points: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """Which points of a cloud a density copy keeps: along a random axis, with probability
    falling linearly from 1 to 0.1 (``gradient``) or alternating 1 / 0.15 in ten bands
    (``striped``) over the cloud's extent."""
    axis = _unit(rng.normal(size=(1, 3)))[0]
    t = points @ axis
    t = (t - t.min()) / max(t.max() - t.min(), 1e-12)
    return rng.random(len(points)) < _density_prob(t, kind)


def benchmark_clouds(name: str, sample: Callable, points: int = 100_000,
                     seed: int = 0) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """The six benchmark clouds of one shape, ``[(name, points, normals, pidx), ...]``: clean,
    the three white-noise copies, the gradient and the striped density copy.

    One stream, ``default_rng([seed, crc32(name)])``, drawn in this order: ``sample(points,
    rng)``; the clean cloud (re-normalised to its own bounding box) and its .pidx; per noise
    level the noise (sigma :data:`NOISE_LEVELS` of the unit diagonal, clean normals) and its
    .pidx; per density copy its axis, which clean points it keeps (so it has fewer than
    ``points``) and its .pidx.  Every .pidx holds up to :data:`EVAL_POINTS` sorted distinct
    indices."""
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    pts, nrm = sample(points, rng)
    pts = benchmark_normalise(pts)
    out = [(name, pts, nrm, _eval_indices(len(pts), rng))]
    for suffix, sigma in NOISE_LEVELS:
        noisy = pts + rng.normal(scale=sigma, size=pts.shape)
        out.append((name + suffix, noisy, nrm, _eval_indices(len(noisy), rng)))
    for suffix, kind in DENSITY_VARIANTS:
        keep = _density_keep(pts, kind, rng)
        out.append((name + suffix, pts[keep], nrm[keep], _eval_indices(int(keep.sum()), rng)))
    return out


def make_benchmark(out_dir: PathLike, meshes_dir: Optional[PathLike] = None,
                   analytic: bool = False, points: int = 100_000, seed: int = 0,
                   progress: Optional[Callable[[int], None]] = None) -> list[str]:
    """Write a PCPNet-layout test set: six clouds (:func:`benchmark_clouds`) per mesh in
    ``meshes_dir`` (sorted by name) and, with ``analytic``, per shape of :data:`ANALYTIC_SHAPES`
    (after the meshes), plus the six :data:`BENCHMARK_LISTS` and ``testset_all.txt`` (all of
    them, category by category).

    The files are those of the lab's ``make_benchmark.py --meshes DIR [--analytic] --seed N
    --points P`` byte for byte (the dev benchmark in the README is ``--seed 1``); .obj and .off
    meshes are read too.  Every mesh is read and checked before anything is written.
    ``progress(1)`` after each shape.  Returns the names of the clouds written.
    """
    if points < 1:
        raise InputError(f"--points must be positive, got {points}")
    if seed < 0:
        raise InputError(f"--seed must be >= 0 for a benchmark, got {seed}")
    meshes = find_meshes(meshes_dir) if meshes_dir is not None else []
    names = [p.stem for p in meshes] + (list(ANALYTIC_SHAPES) if analytic else [])
    if not names:
        raise InputError("nothing to build: give a mesh folder and/or the analytic shapes")
    clash = sorted(set(p.stem for p in meshes) & set(ANALYTIC_SHAPES if analytic else ()))
    if clash:
        raise InputError(f"{meshes_dir}: mesh {clash[0]!r} has the name of an analytic shape")
    samplers = [BenchmarkMeshSampler(*read_mesh(p, keep_degenerate=True), path=p)
                for p in meshes]
    samplers += [_ANALYTIC[n] for n in names[len(meshes):]]
    out_dir = output_folder(out_dir)
    written = []
    for i, name in enumerate(names):
        sample, samplers[i] = samplers[i], None          # a mesh's corner normals go with it
        for cloud_name, p, n, pidx in benchmark_clouds(name, sample, points, seed):
            write_shape(out_dir, cloud_name, p, n, pidx)
            written.append(cloud_name)
        if progress is not None:
            progress(1)
    write_test_lists(out_dir, names, BENCHMARK_LISTS)
    return written
