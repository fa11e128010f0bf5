"""Triangle meshes, and the PCPNet-layout training set sampled from them.

:func:`read_mesh` reads PLY, OBJ and OFF meshes.  :func:`make_dataset` samples clouds from every
mesh of a folder: area-uniform points, ground-truth normals that keep sharp edges sharp (per-corner
normals averaged only over the faces within :data:`CREASE_ANGLE_DEG` of the face's own normal,
interpolated across the face), each shape centred and scaled to a unit bounding-box diagonal,
white-noise copies at the PCPNet training levels and, optionally, two varying-density copies and
randomly stretched copies.  :func:`sample_mesh_shapes` gives the same clouds in memory (training
can read a mesh folder directly), :func:`mesh_clouds` those of one mesh.  The files are written
in the layout of :mod:`pcnormal.data.pcpnet`; the dev test set has its own sampling rules, in
:mod:`pcnormal.data.benchmark`.
"""
from __future__ import annotations

import collections
import json
import zlib
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from ..errors import InputError
from .pcpnet import (DENSITY_VARIANTS, EVAL_POINTS, NOISE_LEVELS, PathLike, Shape, output_folder,
                     write_shape)


#: Faces around a vertex whose normals differ by more than this from a face's own normal do not
#: contribute to that face's corner normal, so edges sharper than this stay sharp.
CREASE_ANGLE_DEG = 30.0
MESH_SUFFIXES = (".ply", ".obj", ".off")


def read_mesh(path: PathLike, keep_degenerate: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (F, 3) int64 of a PLY, OBJ or OFF mesh.

    Polygons are triangulated by fanning from their first corner.  Faces that repeat a vertex are
    dropped here unless ``keep_degenerate`` (the benchmark keeps the file's faces as they are);
    zero-area faces are dropped by the sampler.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: mesh not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".ply":
            vertices, polygons = _read_ply(path)
        elif suffix == ".obj":
            vertices, polygons = _read_obj(path)
        elif suffix == ".off":
            vertices, polygons = _read_off(path)
        else:
            raise InputError(f"{path}: unsupported mesh format (use .ply, .obj or .off)")
    except InputError:
        raise
    except (OSError, ValueError, KeyError, IndexError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read mesh ({err})") from None
    if len(vertices) == 0:
        raise InputError(f"{path}: mesh has no vertices")
    if not np.isfinite(vertices).all():
        raise InputError(f"{path}: mesh has non-finite vertex coordinates")
    faces = _fan_triangulate(polygons)
    if len(faces) == 0:
        raise InputError(f"{path}: mesh has no faces (a point cloud, not a surface?)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(f"{path}: face refers to a vertex that does not exist")
    if keep_degenerate:
        return vertices, faces
    distinct = ((faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
                & (faces[:, 0] != faces[:, 2]))
    return vertices, faces[distinct]


def _read_ply(path: Path):
    from plyfile import PlyData, PlyParseError

    try:
        ply = PlyData.read(str(path))
    except PlyParseError as err:
        raise InputError(f"{path}: not a valid PLY file ({err})") from None
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise InputError(f"{path}: PLY has no vertex element")
    v = ply["vertex"].data
    vertices = np.stack([np.asarray(v[c], dtype=np.float64) for c in ("x", "y", "z")], axis=1)
    if "face" not in names:
        raise InputError(f"{path}: mesh has no faces (a point cloud, not a surface?)")
    fdata = ply["face"].data
    prop = next((p for p in ("vertex_indices", "vertex_index") if p in fdata.dtype.names), None)
    if prop is None:
        raise InputError(f"{path}: PLY face element has no vertex_indices property")
    return vertices, list(fdata[prop])


def _read_obj(path: Path):
    vertices, polygons = [], []
    with open(path, "r", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                vertices.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                corners = []
                for token in line.split()[1:]:
                    i = int(token.split("/")[0])
                    corners.append(i - 1 if i > 0 else len(vertices) + i)
                polygons.append(corners)
    return np.asarray(vertices, dtype=np.float64).reshape(-1, 3), polygons


def _read_off(path: Path):
    tokens = []
    with open(path, "r", errors="replace") as fh:
        for line in fh:
            line = line.split("#", 1)[0]
            tokens.extend(line.split())
    if not tokens or not tokens[0].endswith("OFF"):
        raise InputError(f"{path}: not an OFF file")
    pos = 1
    if tokens[0] != "OFF":  # e.g. "COFF": colours follow the coordinates
        raise InputError(f"{path}: only plain OFF is supported, not {tokens[0]}")
    nv, nf = int(tokens[pos]), int(tokens[pos + 1])
    pos += 3
    vertices = np.asarray(tokens[pos:pos + 3 * nv], dtype=np.float64).reshape(nv, 3)
    pos += 3 * nv
    polygons = []
    for _ in range(nf):
        k = int(tokens[pos])
        polygons.append([int(t) for t in tokens[pos + 1:pos + 1 + k]])
        pos += 1 + k
    return vertices, polygons


def _fan_triangulate(polygons: Sequence) -> np.ndarray:
    if isinstance(polygons, np.ndarray) and polygons.ndim == 2:
        by_len = {polygons.shape[1]: polygons.astype(np.int64)}
    else:
        groups = collections.defaultdict(list)
        for poly in polygons:
            groups[len(poly)].append(poly)
        by_len = {k: np.asarray(v, dtype=np.int64).reshape(len(v), k) for k, v in groups.items()}
    tris = []
    for k, polys in by_len.items():
        for i in range(1, k - 1):
            tris.append(polys[:, [0, i, i + 1]])
    return np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)


def face_agreement(vertices: np.ndarray, polygons: Sequence,
                   normals: np.ndarray) -> np.ndarray:
    """How far each vertex's ``normals`` row lies from the mesh's own surface: the sign-free
    angle in degrees to the nearest normal among the vertex's faces (so a vertex on a sharp
    edge agrees with either face), for the vertices that some non-degenerate face uses.

    ``polygons`` are vertex index arrays (a PLY ``face`` element's), fan-triangulated; faces
    naming a vertex that does not exist are left out."""
    n = len(vertices)
    if len(polygons) == 0:
        return np.zeros(0)
    sizes = np.fromiter(map(len, polygons), np.int64, len(polygons))
    if (sizes == 3).all():
        faces = np.vstack(polygons).astype(np.int64)
    else:
        faces = _fan_triangulate([p for p, k in zip(polygons, sizes) if k >= 3])
    faces = faces[((faces >= 0) & (faces < n)).all(axis=1)]
    cross = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                     vertices[faces[:, 2]] - vertices[faces[:, 0]])
    area2 = np.linalg.norm(cross, axis=1)
    faces, face_n = faces[area2 > 0], cross[area2 > 0] / area2[area2 > 0, None]
    best = np.full(n, -1.0)
    for corner in range(3):
        cos = np.abs(np.einsum("ij,ij->i", normals[faces[:, corner]], face_n))
        np.maximum.at(best, faces[:, corner], cos)
    return np.degrees(np.arccos(np.clip(best[best >= 0], 0.0, 1.0)))


def normalisation(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (bounding-box centre) and bounding-box diagonal of the vertices the faces use."""
    used = vertices[np.unique(faces)]
    lo, hi = used.min(axis=0), used.max(axis=0)
    return (lo + hi) / 2, float(np.linalg.norm(hi - lo))


def corner_normals(vertices: np.ndarray, faces: np.ndarray,
                   crease_deg: float = CREASE_ANGLE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Twice the face areas (F,) and per-corner normals (F, 3, 3).

    The normal at corner c of face f is the area-weighted mean normal of the faces around that
    corner's vertex whose normal lies within ``crease_deg`` of face f's normal (f itself always
    counts).  Flat regions therefore get their exact face normal, smooth regions a smooth field,
    and edges sharper than the crease angle stay sharp.
    """
    cross = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                     vertices[faces[:, 2]] - vertices[faces[:, 0]])        # (F, 3)
    area2 = np.linalg.norm(cross, axis=1)                                  # (F,)
    face_n = cross / np.maximum(area2, 1e-300)[:, None]                    # (F, 3)
    n_faces = len(faces)
    corner_vertex = faces.ravel()                                          # (3F,)
    order = np.argsort(corner_vertex, kind="stable")
    faces_by_vertex = order // 3                                           # incident faces, grouped
    counts = np.bincount(corner_vertex, minlength=len(vertices))           # valence per vertex
    starts = np.concatenate([[0], np.cumsum(counts)])
    # Every (corner, incident face of its vertex) pair, as flat arrays of length sum(valence).
    per_corner = counts[corner_vertex]                                     # (3F,)
    pair_corner = np.repeat(np.arange(3 * n_faces), per_corner)
    offset_in_group = np.arange(len(pair_corner)) - np.repeat(np.cumsum(per_corner) - per_corner,
                                                              per_corner)
    pair_face = faces_by_vertex[starts[corner_vertex[pair_corner]] + offset_in_group]
    own = face_n[pair_corner // 3]
    other = face_n[pair_face]
    keep = np.einsum("pd,pd->p", own, other) >= np.cos(np.radians(crease_deg)) - 1e-12
    weight = np.where(keep, area2[pair_face], 0.0)
    acc = np.stack([np.bincount(pair_corner, weights=weight * other[:, d], minlength=3 * n_faces)
                    for d in range(3)], axis=1)                            # (3F, 3)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    own_corner = np.repeat(face_n, 3, axis=0)
    acc = np.where(length > 1e-300, acc / np.maximum(length, 1e-300), own_corner)
    return area2, acc.reshape(n_faces, 3, 3)


class MeshSampler:
    """Area-uniform sampling of a normalised mesh with crease-aware interpolated normals."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray,
                 crease_deg: float = CREASE_ANGLE_DEG):
        self.centre, self.diagonal = normalisation(vertices, faces)
        if not self.diagonal > 0:
            raise InputError("mesh has zero extent")
        self.vertices = (vertices - self.centre) / self.diagonal
        area2, cn = corner_normals(self.vertices, faces, crease_deg)
        good = area2 > 1e-14 * max(area2.max(), 1e-300)
        if not good.any():
            raise InputError("mesh has zero surface area")
        self.faces, self.corner_n = faces[good], cn[good]
        self.dropped_faces = int((~good).sum())
        self.cdf = np.cumsum(area2[good])
        self.cdf /= self.cdf[-1]

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points (n, 3) float64 and unit normals (n, 3) float64."""
        f = np.minimum(np.searchsorted(self.cdf, rng.random(n), side="right"), len(self.cdf) - 1)
        r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
        bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)  # (n, 3) uniform in a triangle
        points = np.einsum("nc,ncd->nd", bary, self.vertices[self.faces[f]])
        normals = np.einsum("nc,ncd->nd", bary, self.corner_n[f])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        # Opposite corner normals can cancel on a knife edge; fall back to the face normal there.
        tri = self.vertices[self.faces[f]]
        face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        face_n /= np.linalg.norm(face_n, axis=1, keepdims=True)
        normals = np.where(length > 1e-6, normals / np.maximum(length, 1e-300), face_n)
        return points, normals

    def sample_density(self, n: int, kind: str,
                       rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points whose density varies along a random axis: a linear ``gradient`` (10:1)
        or ``striped`` (ten bands alternating between full and 15% density)."""
        return density_sample(self.sample, self.vertices[np.unique(self.faces)], n, kind, rng)


def _density_prob(t: np.ndarray, kind: str) -> np.ndarray:
    """Keep probability at position ``t`` in [0, 1] along the density axis: falling linearly
    from 1 to 0.1 (``gradient``) or alternating 1 / 0.15 in ten bands (``striped``)."""
    if kind == "gradient":
        return 1.0 - 0.9 * t
    if kind == "striped":
        return np.where(np.floor(t * 10).astype(int) % 2 == 0, 1.0, 0.15)
    raise ValueError(f"unknown density kind {kind!r}")


def density_sample(sample: Callable, support: np.ndarray, n: int, kind: str,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points of ``sample(m, rng) -> (points, normals)`` thinned to a density that varies
    along a random axis, over the extent of ``support`` (points) along it: a linear
    ``gradient`` (from 1 down to 0.1) or ``striped`` (ten bands alternating between 1 and
    0.15)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    t_all = support @ axis
    lo, span = t_all.min(), max(t_all.max() - t_all.min(), 1e-12)
    got_p, got_n, have = [], [], 0
    while have < n:
        p, nn = sample(2 * n, rng)
        keep = rng.random(len(p)) < _density_prob((p @ axis - lo) / span, kind)
        got_p.append(p[keep])
        got_n.append(nn[keep])
        have += int(keep.sum())
    return np.concatenate(got_p)[:n], np.concatenate(got_n)[:n]


def find_meshes(meshes_dir: PathLike) -> list[Path]:
    """Mesh files (.ply, .obj, .off) directly inside ``meshes_dir``, sorted by name."""
    meshes_dir = Path(meshes_dir)
    if not meshes_dir.is_dir():
        raise InputError(f"{meshes_dir}: mesh folder not found")
    paths = sorted(p for p in meshes_dir.iterdir()
                   if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not paths:
        raise InputError(f"{meshes_dir}: no .ply, .obj or .off meshes in this folder")
    stems = collections.Counter(p.stem for p in paths)
    clash = [s for s, c in stems.items() if c > 1]
    if clash:
        raise InputError(f"{meshes_dir}: several meshes are named {clash[0]!r} "
                         f"(different extensions)")
    return paths


def random_stretch(rng: np.random.Generator, max_stretch: float) -> np.ndarray:
    """A random symmetric 3x3 matrix ``R diag(s) R^T``: scaling by ``s_i`` along three random
    orthogonal axes, each ``log s_i`` uniform in ``[-log max_stretch, log max_stretch]``."""
    if not max_stretch >= 1.0:
        raise InputError(f"the largest stretch must be >= 1, got {max_stretch}")
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))                       # uniform over rotations and reflections
    s = np.exp(rng.uniform(-np.log(max_stretch), np.log(max_stretch), size=3))
    return (q * s) @ q.T


def stretched_name(name: str, copy: int) -> str:
    """The cloud name of a mesh's ``copy``-th stretched copy (``copy`` >= 1)."""
    return f"{name}_stretch{copy}"


def mesh_clouds(path: PathLike, points: int = 100_000, seed: int = 0,
                density_variants: bool = False, stretch_copy: int = 0,
                max_stretch: float = 1.5) -> tuple[list[tuple[str, np.ndarray, np.ndarray,
                                                              np.ndarray]], dict]:
    """The clouds :func:`make_dataset` writes for one mesh, in memory.

    Returns ``[(name, points (P,3) float64, normals (P,3) float64, pidx (Q,) int64), ...]`` (clean,
    the three white-noise copies, then the density copies if asked) and a manifest entry with the
    normalisation (centre, diagonal) of the mesh.  A pure function of (mesh, points, seed, name).

    ``stretch_copy = c >= 1`` gives the clouds of a new shape instead: the mesh stretched by
    :func:`random_stretch` (a random anisotropic scaling, up to ``max_stretch`` along each of
    three random axes, drawn from (seed, mesh name, c)) before sampling, so its curvatures and
    edge angles are new while its normals stay exact (they come from the stretched mesh).  Its
    clouds are named ``NAME_stretch{c}...``; the unstretched clouds do not depend on it.
    """
    path = Path(path)
    name = path.stem
    vertices, faces = read_mesh(path)
    stretch = None
    if stretch_copy:
        stretch = random_stretch(np.random.default_rng(
            np.random.SeedSequence([seed, zlib.crc32(name.encode()), stretch_copy])), max_stretch)
        vertices = vertices @ stretch.T
        name = stretched_name(name, stretch_copy)
    try:
        sampler = MeshSampler(vertices, faces)
    except InputError as err:
        raise InputError(f"{path}: {err}") from None
    out = sampler_clouds(name, sampler, points, seed, density_variants)
    info = {"source": path.name, "centre": sampler.centre.tolist(), "diagonal": sampler.diagonal,
            "faces": int(len(faces)), "dropped_zero_area_faces": sampler.dropped_faces}
    if stretch is not None:
        info["stretch"] = stretch.tolist()          # applied to the vertices before normalising
    return out, info


def sampler_clouds(name: str, sampler, points: int, seed: int,
                   density_variants: bool) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """The clouds of one shape from its sampler (``sample(n, rng)``, ``sample_density(n, kind,
    rng)``, in normalised coordinates): clean, the three white-noise copies (the clean points
    plus Gaussian noise of sigma :data:`NOISE_LEVELS` of the unit diagonal, same normals) and,
    with ``density_variants``, the two density copies, each with a ``.pidx`` of up to
    :data:`EVAL_POINTS` sorted random indices. A pure function of (sampler, points, seed, name)."""
    # Independent streams per output, so adding variants never changes the others.
    streams = np.random.SeedSequence([seed, zlib.crc32(name.encode())]).spawn(12)
    rngs = [np.random.default_rng(s) for s in streams]
    pts, nrm = sampler.sample(points, rngs[0])
    clouds = [(name, pts, nrm, rngs[1])]
    for i, (suffix, sigma) in enumerate(NOISE_LEVELS):
        noisy = pts + rngs[2 + i].normal(scale=sigma, size=pts.shape)
        clouds.append((name + suffix, noisy, nrm, rngs[5 + i]))
    if density_variants:
        for i, (suffix, kind) in enumerate(DENSITY_VARIANTS):
            dp, dn = sampler.sample_density(points, kind, rngs[8 + i])
            clouds.append((name + suffix, dp, dn, rngs[10 + i]))
    out = []
    for cloud_name, p, n, rng in clouds:
        pidx = np.sort(rng.choice(len(p), size=min(EVAL_POINTS, len(p)), replace=False))
        out.append((cloud_name, p, n, pidx.astype(np.int64)))
    return out


def clouds_per_mesh(density_variants: bool = False, stretched_copies: int = 0) -> int:
    """How many clouds :func:`sample_mesh_shapes` / :func:`make_dataset` make from one mesh."""
    per_shape = 1 + len(NOISE_LEVELS) + (len(DENSITY_VARIANTS) if density_variants else 0)
    return per_shape * (1 + int(stretched_copies))


def _mesh_jobs(paths: Sequence[Path], stretched_copies: int,
               max_stretch: float) -> list[tuple[Path, int]]:
    """(mesh, copy) pairs: copy 0 is the mesh itself, 1..K its stretched copies."""
    if int(stretched_copies) != stretched_copies or stretched_copies < 0:
        raise InputError(f"stretched copies must be an integer >= 0, got {stretched_copies}")
    if stretched_copies and not max_stretch >= 1.0:
        raise InputError(f"the largest stretch must be >= 1, got {max_stretch}")
    return [(p, c) for p in paths for c in range(int(stretched_copies) + 1)]


def sample_mesh_shapes(meshes_dir: PathLike, points: int = 100_000, seed: int = 0,
                       density_variants: bool = False,
                       progress: Optional[Callable[[int], None]] = None,
                       workers: int = 0, stretched_copies: int = 0,
                       max_stretch: float = 1.5) -> list[Shape]:
    """The clouds ``make_dataset`` would write for every mesh in ``meshes_dir``, as :class:`Shape`
    objects in memory (coordinates not rounded to the files' 6 decimals).  ``workers > 1``
    samples the meshes in that many processes; the result is the same.  ``progress(1)`` is
    called after each mesh and after each stretched copy."""
    if points < 1:
        raise InputError(f"points per cloud must be positive, got {points}")
    import functools

    jobs = _mesh_jobs(find_meshes(meshes_dir), stretched_copies, max_stretch)
    job = functools.partial(_mesh_job, points=points, seed=seed,
                            density_variants=density_variants, max_stretch=max_stretch)
    if workers > 1 and len(jobs) > 1:
        import concurrent.futures as cf
        import multiprocessing

        with cf.ProcessPoolExecutor(max_workers=workers,
                                    mp_context=multiprocessing.get_context("fork")) as pool:
            results = list(pool.map(job, jobs))
    else:
        results = (job(j) for j in jobs)
    shapes = []
    for clouds, _ in results:
        for name, p, n, pidx in clouds:
            p = np.ascontiguousarray(p, dtype=np.float64)
            n = np.ascontiguousarray(n, dtype=np.float32)
            for a in (p, n, pidx):
                a.flags.writeable = False
            shapes.append(Shape(name=name, points=p, normals=n, pidx=pidx))
        if progress is not None:
            progress(1)
    return shapes


def _mesh_job(path_copy: tuple[Path, int], points: int, seed: int, density_variants: bool,
              max_stretch: float):
    return mesh_clouds(path_copy[0], points, seed, density_variants, path_copy[1], max_stretch)


def make_dataset(meshes_dir: PathLike, out_dir: PathLike, points: int = 100_000, seed: int = 0,
                 density_variants: bool = False,
                 progress: Optional[Callable[[int], None]] = None,
                 stretched_copies: int = 0, max_stretch: float = 1.5) -> list[str]:
    """Sample a PCPNet-layout training set from every mesh in ``meshes_dir``.

    For each mesh ``NAME`` it writes ``NAME`` (clean) and ``NAME_noise_white_{1.00e-02,5.00e-02,
    1.00e-01}`` (Gaussian noise with sigma 0.12%, 0.6% and 1.2% of the bounding-box diagonal),
    plus with ``density_variants`` ``NAME_ddist_minmax`` and ``NAME_ddist_minmax_layers``; every
    cloud has ``points`` points, ``.xyz``, ``.normals`` and a ``.pidx`` of up to 5000 random
    indices.  Shapes are centred on their bounding-box centre and scaled to a unit diagonal; the
    centre and diagonal of each are recorded in ``make_dataset.json``.  List files:
    ``trainingset_all.txt`` (every cloud written), ``trainingset_no_noise.txt`` and
    ``trainingset_whitenoise.txt`` (clean plus white noise).  Output is identical for the same seed,
    whatever else is in the folder, and the clean/noisy clouds do not depend on
    ``density_variants``.

    ``stretched_copies = K`` adds K new shapes per mesh, each the mesh under a random anisotropic
    stretch of up to ``max_stretch`` (see :func:`mesh_clouds`), with the same set of clouds each,
    named ``NAME_stretch{1..K}...``; the manifest records each stretch matrix.

    ``progress(1)`` is called after each mesh and each stretched copy.  Returns the names of the
    clouds written.
    """
    if points < 1:
        raise InputError(f"--points must be positive, got {points}")
    jobs = _mesh_jobs(find_meshes(meshes_dir), stretched_copies, max_stretch)
    out_dir = output_folder(out_dir)
    written, clean, whitenoise = [], [], []
    manifest = {"points": points, "seed": seed, "crease_angle_deg": CREASE_ANGLE_DEG,
                "noise_sigma_fraction_of_diagonal": {s: sig for s, sig in NOISE_LEVELS},
                "density_variants": bool(density_variants),
                "stretched_copies": int(stretched_copies), "max_stretch": float(max_stretch),
                "shapes": {}}
    for path, copy in jobs:
        clouds, info = mesh_clouds(path, points, seed, density_variants, copy, max_stretch)
        for cloud_name, p, n, pidx in clouds:
            write_shape(out_dir, cloud_name, p, n, pidx)
            written.append(cloud_name)
        name = stretched_name(path.stem, copy) if copy else path.stem
        clean.append(name)
        whitenoise += [name] + [name + s for s, _ in NOISE_LEVELS]
        manifest["shapes"][name] = info
        if progress is not None:
            progress(1)
    for list_name, names in (("trainingset_all.txt", written), ("trainingset_no_noise.txt", clean),
                             ("trainingset_whitenoise.txt", whitenoise)):
        (out_dir / list_name).write_text("".join(f"{n}\n" for n in names))
    (out_dir / "make_dataset.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return written
