"""The format table and the whole-file entry points: ``read``, ``write``, ``default_output_path``.

:mod:`pcnormal.io` re-exports the public names (its docstring holds the formats' rules);
:mod:`pcnormal.io.stream` uses the private ones, so that neither imports the package's
``__init__``.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import InputError
from .cloud import PointCloud
from .files import (STDIN_NAME, STDOUT_NAME, PathLike, _atomic_file, _display, _is_stdio,
                    _non_finite, _open_input, _read_all)
from .las import _las_output, _read_las, _write_las
from .pcd import _read_pcd, _write_pcd
from .ply import _read_ply, _write_ply
from .xyz import _read_xyz, _write_xyz

#: Format names accepted as ``fmt``, mapped to the reader/writer that handles them.
FORMATS = {"ply": "ply", "xyz": "xyz", "txt": "xyz", "xyzn": "xyz", "pcd": "pcd", "las": "las",
           "laz": "laz"}
_EXTENSIONS = {".ply": "ply", ".xyz": "xyz", ".txt": "xyz", ".xyzn": "xyz", ".csv": "xyz",
               ".asc": "xyz", ".pts": "xyz", ".pcd": "pcd", ".las": "las", ".laz": "laz"}
_CANONICAL_EXT = {"ply": ".ply", "xyz": ".xyz", "pcd": ".pcd", "las": ".las", "laz": ".laz"}


def format_from_extension(path: PathLike) -> Optional[str]:
    """The format a path's extension names ("ply", "xyz", "pcd"), or None."""
    return _EXTENSIONS.get(Path(str(path)).suffix.lower())


def _resolve_format(path, fmt: Optional[str], name: str, *, reading: bool) -> str:
    if fmt is not None:
        key = str(fmt).lower().lstrip(".")
        if key not in FORMATS:
            raise InputError(
                f"{name}: unknown format {fmt!r} (choose one of {', '.join(sorted(FORMATS))})"
            )
        return FORMATS[key]
    if _is_stdio(path):
        what = "reading standard input" if reading else "writing standard output"
        option = "--input-format" if reading else "--format"
        raise InputError(f"{name}: {what} needs a format ({option} ply|xyz|pcd|las|laz)")
    suffix = Path(path).suffix.lower()
    if suffix not in _EXTENSIONS:
        shown = f"extension {suffix!r}" if suffix else "no extension"
        known = ", ".join(sorted(_EXTENSIONS))
        raise InputError(f"{name}: unknown file format ({shown}; known: {known})")
    return _EXTENSIONS[suffix]


def read(path: PathLike, fmt: Optional[str] = None, *, drop_invalid: bool = False,
         keep_frame: bool = False) -> PointCloud:
    """Read a point cloud.

    Parameters
    ----------
    path : path or ``"-"``
        The file; ``"-"`` reads ``sys.stdin.buffer`` and then needs ``fmt``.
    fmt : ``"ply" | "xyz" | "txt" | "pcd" | "las" | "laz"``, optional
        Overrides the format the extension implies.
    drop_invalid : bool
        Remove points with non-finite coordinates (with all their properties) instead of failing.
    keep_frame : bool
        Without ``drop_invalid``: an organised PCD cloud (:attr:`PointCloud.frame`) is returned
        whole, its non-finite points (the pixels where a depth camera had no return, NaN by
        PCL's convention) kept, instead of failing; :func:`finite_rows` tells them apart.

    Raises
    ------
    InputError
        For any problem with the file; the one-line message names the file and the problem.
    """
    cloud, name = _read_unchecked(path, fmt)
    if keep_frame and not drop_invalid and cloud.frame is not None:
        return cloud
    return _check_finite(cloud, name, drop_invalid)


def finite_rows(cloud: PointCloud) -> Optional[np.ndarray]:
    """The boolean mask of the points with finite coordinates, or None when every one is."""
    finite = np.isfinite(cloud.points).all(axis=1)
    return None if finite.all() else finite


def _read_unchecked(path: PathLike, fmt: Optional[str] = None) -> tuple[PointCloud, str]:
    """:func:`read` before the finite-coordinates check: the cloud as stored, and the file's
    display name (the streaming reader needs the rows before any drop)."""
    name = STDIN_NAME if _is_stdio(path) else _display(path)
    if fmt is not None or _is_stdio(path):
        kind = _resolve_format(path, fmt, name, reading=True)
        f, name, source = _open_input(path)
    else:
        f, name, source = _open_input(path)  # missing file / directory before the extension
        try:
            kind = _resolve_format(path, fmt, name, reading=True)
        except InputError:
            f.close()
            raise
    try:
        if kind == "ply":
            cloud = _read_ply(f, name)
        elif kind == "xyz":
            cloud = _read_xyz(_read_all(f, name), name)
        elif kind in ("las", "laz"):
            cloud = _read_las(f, name)
        else:
            cloud = _read_pcd(_read_all(f, name), name)
    finally:
        f.close()
    cloud.source = source
    return cloud, name


def _check_finite(cloud: PointCloud, name: str, drop_invalid: bool) -> PointCloud:
    finite = finite_rows(cloud)
    if finite is None:
        return cloud
    n_bad = int(len(finite) - np.count_nonzero(finite))
    first = int(np.flatnonzero(~finite)[0])
    if not drop_invalid:
        raise _non_finite(name, n_bad, first, cloud.frame)
    if n_bad == len(cloud):
        raise InputError(f"{name}: all {n_bad} points have non-finite coordinates")
    return cloud.take(np.flatnonzero(finite))


def write(
    cloud: PointCloud,
    normals: Optional[np.ndarray],
    path: PathLike,
    fmt: Optional[str] = None,
    *,
    overwrite: bool = False,
    binary: bool = True,
) -> None:
    """Write ``cloud`` with ``normals`` to ``path`` (``"-"``: ``sys.stdout.buffer``).

    Parameters
    ----------
    normals : (P, 3) array or None
        The normals to store (as float32); None writes the cloud's own normals, if any.
    fmt : optional
        Output format; default from the extension (for ``"-"``: the cloud's source format).
    overwrite : bool
        Replace an existing file. The file ``cloud`` was read from is never replaced.
    binary : bool
        Binary PLY (little-endian) / binary PCD; False writes ASCII. XYZ is always text; LAS is
        always binary (LAZ compressed).

    The write is atomic: a temporary file in the target folder is renamed over ``path`` when
    complete and removed on any error.
    """
    to_stdout = _is_stdio(path)
    name = STDOUT_NAME if to_stdout else _display(path)
    if fmt is None and to_stdout and cloud.fmt is not None:
        fmt = cloud.fmt
    kind = _resolve_format(path, fmt, name, reading=False)
    if normals is None:
        normals = cloud.normals
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != (len(cloud), 3):
            raise ValueError(f"normals must have shape ({len(cloud)}, 3), got {normals.shape}")
    writer = {"ply": _write_ply, "xyz": _write_xyz, "pcd": _write_pcd, "las": _write_las,
              "laz": _write_las}[kind]

    def emit(f):
        if kind == "xyz":               # commas for a .csv, else the text source's separator
            writer(cloud, normals, f, "," if name.lower().endswith(".csv") else None)
        elif kind in ("las", "laz"):     # its checks raise before a byte is written
            writer(_las_output(cloud, normals, name), f, kind == "laz", name)
        else:
            writer(cloud, normals, f, binary)

    if to_stdout:
        out = sys.stdout.buffer
        emit(out)
        out.flush()
        return

    with _atomic_file(path, name, overwrite=overwrite, source=cloud.source) as f:
        emit(f)


def default_output_path(input_path: PathLike, fmt: Optional[str] = None) -> Path:
    """Where output goes when none is given: beside the input, ``scan.ply`` -> ``scan_normals.ply``.

    With ``fmt``, the extension is that format's (the input's own when it already is one of it).
    The path may exist; the caller's overwrite rule applies. It is never the input itself.
    """
    if _is_stdio(input_path):
        raise InputError(f"{STDIN_NAME}: give an output path (-o) when reading standard input")
    p = Path(input_path)
    suffix = p.suffix
    if fmt is not None:
        kind = _resolve_format(p, fmt, _display(input_path), reading=False)
        if format_from_extension(p) != kind:
            suffix = _CANONICAL_EXT[kind]
    return p.with_name(f"{p.stem}_normals{suffix}")
