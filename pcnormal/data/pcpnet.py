"""The PCPNet layout: reading a dataset folder, and writing one.

A PCPNet-layout folder holds, for every cloud ``NAME``:

- ``NAME.xyz``      one point per line, ``x y z``
- ``NAME.normals``  one ground-truth normal per line, same order (unit length, unoriented is fine)
- ``NAME.pidx``     optional: the indices (0-based, one per line) of the points to evaluate on

plus list files (``trainingset_*.txt``, ``testset_*.txt``) naming one cloud per line, and the
PCPNet names of a shape's copies (:data:`NOISE_LEVELS`, :data:`DENSITY_VARIANTS`).

Reading: :func:`read_list`, :func:`load_shape`, :func:`load_dataset`.  Parsing is fast
(``np.fromstring`` with a count check) and never writes next to the data, which may be read-only;
parsed arrays are kept in a small in-process cache, and optionally in a cache folder the caller
names.  Writing: :func:`write_shape`, :func:`write_test_lists`, :func:`output_folder`, for the
builders in :mod:`pcnormal.data.meshes`, :mod:`pcnormal.data.benchmark` and
:mod:`pcnormal.data.scan_data`.
"""
from __future__ import annotations

import collections
import hashlib
import os
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from ..errors import InputError


PathLike = Union[str, os.PathLike]

#: PCPNet white-noise suffixes and their sigma as a fraction of the bounding-box diagonal.
NOISE_LEVELS = (("_noise_white_1.00e-02", 0.0012),
                ("_noise_white_5.00e-02", 0.006),
                ("_noise_white_1.00e-01", 0.012))
#: PCPNet varying-density suffixes.
DENSITY_VARIANTS = (("_ddist_minmax", "gradient"), ("_ddist_minmax_layers", "striped"))
#: Number of evaluation indices written to each ``.pidx``.
EVAL_POINTS = 5000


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
# Writing
# ---------------------------------------------------------------------------------------------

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
