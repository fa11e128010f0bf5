"""Reading and writing point clouds: PLY, XYZ/TXT, PCD, LAS/LAZ, and ``-`` for stdin/stdout.

Formats (chosen from the file extension, case-insensitive; an explicit ``fmt`` overrides it):

- **PLY** (``.ply``): ASCII, binary little-endian and binary big-endian, through plyfile. The
  ``vertex`` element needs scalar ``x y z`` properties of any numeric type; normals are read from
  ``nx ny nz`` (or ``normal_x normal_y normal_z``). Every vertex property (colours, intensity,
  labels, list properties), every other element (``face``, ``edge``, ...), comments and obj_info
  are kept and written back.
- **XYZ/TXT** (``.xyz``, ``.txt``, ``.xyzn``): one point per line, columns ``x y z`` or
  ``x y z nx ny nz``, separated by whitespace (or by commas, when the first data line has one).
  ``#`` starts a comment; blank lines are skipped. Every data line must have the same number of
  columns. Writing gives ``x y z nx ny nz`` (``x y z`` without normals); other properties are lost,
  as the format has no place for them.
- **PCD** (``.pcd``): PCL's format, ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF,
  decompressed by liblzf through python-neo-lzf; fields stored column by column). Normals are
  read from ``normal_x normal_y normal_z``; padding fields ``_`` are dropped. Writing gives binary
  PCD by default (ASCII with ``binary=False``), with PCL's ``normal_x normal_y normal_z`` fields.
- **LAS/LAZ** (``.las``, ``.laz``; needs the ``las`` extra: laspy, and lazrs for LAZ): any version
  and point format laspy reads. Coordinates are the scaled ones (``X·scale + offset``, float64).
  Normals are read from extra-bytes dimensions ``NormalX NormalY NormalZ`` (PDAL's names; also
  ``nx ny nz`` or ``normal_x normal_y normal_z``, any case) and written as float32 extra bytes
  ``NormalX NormalY NormalZ``, three separate dimensions as the LAS working group advises. A
  LAS/LAZ source is written back with its header, VLRs and every point dimension unchanged;
  ``.laz`` output is compressed. A LAS 1.0–1.3 source keeps its version: its points grow by the
  12 bytes of the normals, described by an extra-bytes VLR, which the LAS 1.4 specification
  defines and laspy writes and reads in the older versions too. From other formats, LAS output
  is version 1.4, point format 6 (7 with colour), per axis the finest power-of-ten scale at
  which the cloud's extent fits in int32 and that float64 still resolves at the cloud's
  coordinates (1e-9 for a unit cloud at the origin, 1e-6 at UTM northings), and the other numeric
  properties as extra bytes (those named like a standard dimension go there when their values
  fit its type).

Conventions:

- ``PointCloud.points`` is ``(P, 3)`` float64 holding exactly the values in the file (float32
  files widen exactly; text is parsed straight to float64), so LiDAR coordinates of 1e6–1e7 m lose
  nothing. Text output writes coordinates with Python's shortest round-trip ``repr``, so
  float64 survives a write/read cycle bit for bit. When a cloud has no typed source (XYZ, or built
  from arrays), PLY and PCD output store ``x y z`` as float64; otherwise the source type is kept.
- Normals are written as float32 (``%.9g`` in text), which is far finer than any estimator.
- Written PLY/PCD files keep every per-point property the source had. Across formats, PLY colours
  ``red green blue [alpha]`` (uchar) and PCD's packed ``rgb``/``rgba`` convert into each other,
  PCD fields with ``COUNT > 1`` become ``name_0, name_1, ...`` PLY properties, and PLY list
  properties (which PCD cannot hold) are dropped with a warning.
- Every problem with a file raises :class:`~pcnormal.errors.InputError` with a one-line message
  that starts with the file name. Non-finite coordinates are an error unless ``drop_invalid=True``,
  which removes those points with all their properties. Duplicate points and degenerate geometry
  are not I/O errors.
- Writes are atomic: the data goes to a temporary file in the target folder, which is renamed
  over the target only once it is complete and is removed on any error. An existing file is only
  replaced with ``overwrite=True``, and never the file the cloud was read from
  (``PointCloud.source``; :func:`check_not_same` lets a caller check this before any work).
- Subsetting a cloud (:meth:`PointCloud.take`, ``drop_invalid``) drops PLY elements that index
  vertices (``face``, ``edge``, ...), as their indices would no longer be valid, and makes an
  organised PCD cloud unorganised (``HEIGHT 1``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import InputError
from .cloud import PointCloud
from .files import (STDIN_NAME, STDOUT_NAME, PathLike, _atomic_file, _display, _is_stdio,
                    _non_finite, _open_input, _read_all, check_not_same)
from .files import _umask  # noqa: F401 - models.weights imports it from here
from .indices import read_indices
from .las import _las_output, _read_las, _write_las
from .pcd import _read_pcd, _write_pcd, lzf_decompress
from .ply import _read_ply, _write_ply
from .stream import Source, open_source, write_like
from .xyz import _read_xyz, _write_xyz

__all__ = [
    "PointCloud",
    "read",
    "write",
    "default_output_path",
    "format_from_extension",
    "check_not_same",
    "read_indices",
    "lzf_decompress",
    "open_source",
    "Source",
    "write_like",
    "FORMATS",
]

#: Format names accepted as ``fmt``, mapped to the reader/writer that handles them.
FORMATS = {"ply": "ply", "xyz": "xyz", "txt": "xyz", "xyzn": "xyz", "pcd": "pcd", "las": "las",
           "laz": "laz"}
_EXTENSIONS = {".ply": "ply", ".xyz": "xyz", ".txt": "xyz", ".xyzn": "xyz", ".pcd": "pcd",
               ".las": "las", ".laz": "laz"}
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


def read(path: PathLike, fmt: Optional[str] = None, *, drop_invalid: bool = False) -> PointCloud:
    """Read a point cloud.

    Parameters
    ----------
    path : path or ``"-"``
        The file; ``"-"`` reads ``sys.stdin.buffer`` and then needs ``fmt``.
    fmt : ``"ply" | "xyz" | "txt" | "pcd" | "las" | "laz"``, optional
        Overrides the format the extension implies.
    drop_invalid : bool
        Remove points with non-finite coordinates (with all their properties) instead of failing.

    Raises
    ------
    InputError
        For any problem with the file; the one-line message names the file and the problem.
    """
    cloud, name = _read_unchecked(path, fmt)
    return _check_finite(cloud, name, drop_invalid)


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
    finite = np.isfinite(cloud.points).all(axis=1)
    n_bad = int(len(finite) - np.count_nonzero(finite))
    if n_bad == 0:
        return cloud
    first = int(np.flatnonzero(~finite)[0])
    if not drop_invalid:
        raise _non_finite(name, n_bad, first)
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
        if kind == "xyz":
            writer(cloud, normals, f)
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
