"""PCPNet-layout datasets: reading them, and building them from triangle meshes.

A PCPNet-layout folder holds, for every cloud ``NAME``:

- ``NAME.xyz``      one point per line, ``x y z``
- ``NAME.normals``  one ground-truth normal per line, same order (unit length, unoriented is fine)
- ``NAME.pidx``     optional: the indices (0-based, one per line) of the points to evaluate on

plus list files (``trainingset_*.txt``, ``testset_*.txt``) naming one cloud per line.

Reading: :func:`read_list`, :func:`load_shape`, :func:`load_dataset`.  Parsing is fast
(``np.fromstring`` with a count check) and never writes next to the data, which may be read-only;
parsed arrays are kept in a small in-process cache, and optionally in a cache folder the caller
names.

Building: :func:`make_dataset` samples clouds from triangle meshes (PLY, OBJ, OFF): area-uniform
points, ground-truth normals that keep sharp edges sharp (per-corner normals averaged only over the
faces within :data:`CREASE_ANGLE_DEG` of the face's own normal, interpolated across the face), each
shape centred and scaled to a unit bounding-box diagonal, white-noise copies at the PCPNet training
levels and, optionally, two varying-density copies.  :func:`sample_mesh_shapes` gives the same
clouds in memory (training can read a mesh folder directly), :func:`mesh_clouds` those of one mesh.
:func:`make_benchmark` writes a PCPNet-layout test set (``testset_*.txt`` lists), optionally with
analytic shapes (:data:`ANALYTIC_SHAPES`), by the rules of the lab's ``make_benchmark.py`` (the
dev benchmark behind the README's tables), file for file; see that section.
"""
from __future__ import annotations

import collections
import hashlib
import json
import os
import threading
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import numpy as np

from ..errors import InputError

PathLike = Union[str, os.PathLike]

#: PCPNet white-noise suffixes and their sigma as a fraction of the bounding-box diagonal.
NOISE_LEVELS = (("_noise_white_1.00e-02", 0.0012),
                ("_noise_white_5.00e-02", 0.006),
                ("_noise_white_1.00e-01", 0.012))
#: PCPNet varying-density suffixes.
DENSITY_VARIANTS = (("_ddist_minmax", "gradient"), ("_ddist_minmax_layers", "striped"))
#: Faces around a vertex whose normals differ by more than this from a face's own normal do not
#: contribute to that face's corner normal, so edges sharper than this stay sharp.
CREASE_ANGLE_DEG = 30.0
#: Number of evaluation indices written to each ``.pidx``.
EVAL_POINTS = 5000
MESH_SUFFIXES = (".ply", ".obj", ".off")


@dataclass
class Shape:
    """One PCPNet-layout cloud.  The arrays are read-only (they may be shared through the cache)."""

    name: str
    points: np.ndarray            # (P, 3) float64, as in the file
    normals: np.ndarray           # (P, 3) float32, unit length
    pidx: Optional[np.ndarray]    # (Q,) int64 indices into points, or None without a .pidx

    def __len__(self) -> int:
        return len(self.points)


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------

def read_list(path: PathLike) -> list[str]:
    """Names in a PCPNet list file: one per line; blank lines and ``#`` comments are skipped."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: list file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read list file ({err})") from None
    names = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.append(line)
    if not names:
        raise InputError(f"{path}: list file names no shapes")
    return names


def resolve_list(data_dir: PathLike, list_file: PathLike) -> Path:
    """A list file given as a name inside ``data_dir`` (looked up first, the PCPNet layout) or as
    a path of its own."""
    inside = Path(data_dir) / list_file
    if inside.is_file():
        return inside
    candidate = Path(list_file)
    if candidate.is_file():
        return candidate
    raise InputError(f"{list_file}: list file not found "
                     f"(looked in the current folder and in {data_dir})")


class _MemoryCache:
    """A thread-safe LRU of parsed arrays, bounded in bytes, keyed by file identity."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self._items: "collections.OrderedDict[tuple, np.ndarray]" = collections.OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            arr = self._items.get(key)
            if arr is not None:
                self._items.move_to_end(key)
            return arr

    def put(self, key, arr: np.ndarray) -> None:
        if arr.nbytes > self.max_bytes:
            return
        with self._lock:
            if key in self._items:
                return
            self._items[key] = arr
            self._bytes += arr.nbytes
            while self._bytes > self.max_bytes and self._items:
                _, old = self._items.popitem(last=False)
                self._bytes -= old.nbytes

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0


_CACHE = _MemoryCache(1 << 30)


def set_memory_cache_bytes(max_bytes: int) -> None:
    """Bound the in-process cache of parsed files (0 turns it off).  Default: 1 GiB."""
    _CACHE.clear()
    _CACHE.max_bytes = int(max_bytes)


def _file_key(path: Path, kind: str) -> tuple:
    st = path.stat()
    return (str(path.resolve()), st.st_mtime_ns, st.st_size, kind)


def _parse_numbers(path: Path, columns: int, dtype) -> np.ndarray:
    """Parse a whitespace-separated text table with ``columns`` numbers per non-blank line."""
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err})") from None
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file of numbers") from None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # fromstring only warns when it stops at a bad token
        try:
            values = (np.fromstring(text, dtype=dtype, sep=" ") if text.strip()
                      else np.zeros(0, dtype))
        except (ValueError, DeprecationWarning):
            values = None
    n_lines = _count_nonblank_lines(text)
    if values is None or values.size != columns * n_lines:
        _explain_bad_table(path, text, columns)
    return values.reshape(-1, columns) if columns > 1 else values


def _count_nonblank_lines(text: str) -> int:
    n = text.count("\n") + (0 if text.endswith("\n") or not text else 1)
    if "\n\n" in text or text.startswith("\n") or " \n" in text or "\t" in text or "\r" in text:
        n = sum(1 for line in text.splitlines() if line.strip())
    return n


def _explain_bad_table(path: Path, text: str, columns: int) -> None:
    for lineno, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != columns:
            raise InputError(f"{path}: line {lineno} has {len(fields)} values, expected {columns}")
        for field in fields:
            try:
                float(field)
            except ValueError:
                raise InputError(f"{path}: line {lineno}: {field!r} is not a number") from None
        if columns == 1 and not fields[0].lstrip("+-").isdigit():
            raise InputError(f"{path}: line {lineno}: {fields[0]!r} is not an integer index")
    raise InputError(f"{path}: cannot parse as a table of {columns} numbers per line")


def _load_array(path: Path, columns: int, dtype, kind: str,
                cache_dir: Optional[Path]) -> np.ndarray:
    key = _file_key(path, kind)
    arr = _CACHE.get(key)
    if arr is not None:
        return arr
    sidecar = None
    if cache_dir is not None:
        digest = hashlib.sha1(repr(key).encode()).hexdigest()[:20]
        sidecar = cache_dir / f"{path.name}.{digest}.npy"
        if sidecar.is_file():
            try:
                arr = np.load(sidecar, allow_pickle=False)
            except (OSError, ValueError):
                arr = None
    if arr is None:
        arr = _parse_numbers(path, columns, dtype)
        if sidecar is not None:
            try:
                cache_dir.mkdir(parents=True, exist_ok=True)
                tmp = sidecar.with_name(sidecar.name + f".tmp{os.getpid()}")
                with open(tmp, "wb") as fh:
                    np.save(fh, arr, allow_pickle=False)
                os.replace(tmp, sidecar)
            except OSError:
                pass  # the cache is an optimisation only
    arr.flags.writeable = False
    _CACHE.put(key, arr)
    return arr


def load_shape(data_dir: PathLike, name: str, *, cache_dir: Optional[PathLike] = None,
               require_pidx: bool = False) -> Shape:
    """Read ``NAME.xyz``, ``NAME.normals`` and (if present) ``NAME.pidx`` from ``data_dir``.

    Normals are checked for finiteness and non-zero length and returned unit length as float32.
    Raises :class:`InputError` naming the file for anything missing or malformed.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise InputError(f"{data_dir}: dataset folder not found")
    cache = Path(cache_dir) if cache_dir is not None else None
    xyz, nrm, pid = (data_dir / f"{name}{ext}" for ext in (".xyz", ".normals", ".pidx"))
    for path in (xyz, nrm):
        if not path.is_file():
            raise InputError(f"{path}: missing (listed shape {name!r} needs .xyz and .normals)")
    points = _load_array(xyz, 3, np.float64, "xyz", cache)
    if len(points) == 0:
        raise InputError(f"{xyz}: no points")
    if not np.isfinite(points).all():
        raise InputError(f"{xyz}: contains non-finite coordinates")
    normals = _load_normals(nrm, cache)
    if len(normals) != len(points):
        raise InputError(f"{nrm}: {len(normals)} normals for {len(points)} points in {xyz.name}")
    pidx = None
    if pid.is_file():
        pidx = _load_array(pid, 1, np.int64, "pidx", cache)
        if len(pidx) and (pidx.min() < 0 or pidx.max() >= len(points)):
            raise InputError(f"{pid}: index out of range for {len(points)} points")
    elif require_pidx:
        raise InputError(f"{pid}: missing (evaluation needs the .pidx of {name!r})")
    return Shape(name=name, points=points, normals=normals, pidx=pidx)


def _load_normals(path: Path, cache: Optional[Path]) -> np.ndarray:
    key = _file_key(path, "normals-unit")
    arr = _CACHE.get(key)
    if arr is not None:
        return arr
    raw = _load_array(path, 3, np.float64, "normals", cache)
    if not np.isfinite(raw).all():
        raise InputError(f"{path}: contains non-finite values")
    length = np.linalg.norm(raw, axis=1)
    bad = np.flatnonzero(length < 1e-12)
    if len(bad):
        raise InputError(f"{path}: line {bad[0] + 1} has a zero-length normal")
    arr = (raw / length[:, None]).astype(np.float32)
    arr.flags.writeable = False
    _CACHE.put(key, arr)
    return arr


def load_dataset(data_dir: PathLike, list_file: PathLike, *, cache_dir: Optional[PathLike] = None,
                 require_pidx: bool = False) -> list[Shape]:
    """Every shape named by ``list_file`` (a path, or a name inside ``data_dir``)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise InputError(f"{data_dir}: dataset folder not found")
    names = read_list(resolve_list(data_dir, list_file))
    seen = set()
    for name in names:
        if name in seen:
            raise InputError(f"{list_file}: shape {name!r} is listed twice")
        seen.add(name)
    return [load_shape(data_dir, n, cache_dir=cache_dir, require_pidx=require_pidx) for n in names]


# ---------------------------------------------------------------------------------------------
# Meshes
# ---------------------------------------------------------------------------------------------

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


def _write_table(path: Path, arr: np.ndarray, fmt: str) -> None:
    cols = arr.shape[1] if arr.ndim == 2 else 1
    line = " ".join([fmt] * cols) + "\n"
    text = (line * len(arr)) % tuple(arr.ravel().tolist())
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_shape(out_dir: PathLike, name: str, points: np.ndarray, normals: np.ndarray,
                pidx: Optional[np.ndarray] = None) -> None:
    """Write ``NAME.xyz``, ``NAME.normals`` (6 decimals) and, if given, ``NAME.pidx``."""
    out_dir = Path(out_dir)
    _write_table(out_dir / f"{name}.xyz", np.asarray(points, np.float64), "%.6f")
    _write_table(out_dir / f"{name}.normals", np.asarray(normals, np.float64), "%.6f")
    if pidx is not None:
        _write_table(out_dir / f"{name}.pidx", np.asarray(pidx, np.int64), "%d")


def output_folder(out_dir: PathLike) -> Path:
    """``out_dir``, created with its parents if missing (an :class:`InputError` if it cannot be)."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{out_dir}: cannot create output folder ({err})") from None
    return out_dir


def write_test_lists(out_dir: Path, names: Sequence[str], lists) -> None:
    """One list file per ``(file name, suffixes)`` of ``lists`` (every name with each suffix, suffix
    by suffix) and ``testset_all.txt`` holding them all, in that order."""
    every = []
    for list_name, suffixes in lists:
        listed = [n + s for s in suffixes for n in names]
        (out_dir / list_name).write_text("".join(f"{n}\n" for n in listed))
        every += listed
    (out_dir / "testset_all.txt").write_text("".join(f"{n}\n" for n in every))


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


# ---------------------------------------------------------------------------------------------
# Benchmark
# ---------------------------------------------------------------------------------------------
#
# The development benchmark behind the README's accuracy tables was built by the lab's
# ``make_benchmark.py``; this section reproduces it file for file (same names, point counts,
# coordinates, normals and .pidx for the same meshes, analytic shapes and seed).  Its rules differ
# from the training sampler above on purpose and must not be "unified" with it: one random stream
# per shape, used in a fixed order; each cloud re-normalised by the bounding box of its own
# sample; density copies that keep a subset of the clean cloud; no face dropped but zero-area ones.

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
