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
  decompressed here in pure Python, fields stored column by column). Normals are read from
  ``normal_x normal_y normal_z``; padding fields ``_`` are dropped. Writing gives binary PCD by
  default (ASCII with ``binary=False``), with PCL's ``normal_x normal_y normal_z`` fields.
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

import copy
import io as _io
import os
import re
import sys
import tempfile
import warnings
from pathlib import Path
from typing import BinaryIO, Iterator, Optional, Union

import numpy as np

from .errors import InputError

__all__ = [
    "PointCloud",
    "read",
    "write",
    "default_output_path",
    "format_from_extension",
    "check_not_same",
    "read_indices",
    "lzf_decompress",
    "FORMATS",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Format names accepted as ``fmt``, mapped to the reader/writer that handles them.
FORMATS = {"ply": "ply", "xyz": "xyz", "txt": "xyz", "xyzn": "xyz", "pcd": "pcd", "las": "las",
           "laz": "laz"}
_EXTENSIONS = {".ply": "ply", ".xyz": "xyz", ".txt": "xyz", ".xyzn": "xyz", ".pcd": "pcd",
               ".las": "las", ".laz": "laz"}
_CANONICAL_EXT = {"ply": ".ply", "xyz": ".xyz", "pcd": ".pcd", "las": ".las", "laz": ".laz"}

STDIN_NAME = "<stdin>"
STDOUT_NAME = "<stdout>"

_NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))
_ALL_NORMAL_NAMES = frozenset(n for names in _NORMAL_NAMES for n in names)
# PLY elements whose data refers to vertex indices; they are dropped when a cloud is subset.
_VERTEX_INDEXING_ELEMENTS = frozenset({"face", "edge", "tristrips", "tristrip"})
_TEXT_CHUNK_ROWS = 100_000


# --------------------------------------------------------------------------------------------
# The point cloud
# --------------------------------------------------------------------------------------------


class PointCloud:
    """A point cloud with everything needed to write its other properties back.

    Attributes
    ----------
    points : (P, 3) float64
        Coordinates exactly as stored in the file.
    normals : (P, 3) float64 or None
        Normals stored in the file (``nx ny nz`` / ``normal_x normal_y normal_z``), if any.
    properties : structured (P,) array or None
        Every per-point property of the source, in file order with the file's names and types
        (``x y z`` and any normals included; native byte order). None for XYZ input. Treat it as
        read-only: :func:`write` takes coordinates from ``points`` and normals from its argument.
        For a LAS/LAZ source it is built from the laspy record on first access (so that a large
        tile read only to be estimated and written back as LAS does not hold its points twice).
    fmt : str or None
        Source format (``"ply"``, ``"xyz"``, ``"pcd"``, ``"las"`` for LAS and LAZ), None for a
        cloud built from arrays.
    source : Path or None
        The file it was read from (None for stdin or arrays); :func:`write` refuses to replace it.
    meta : dict
        Format-specific data: PLY comments, obj_info and other elements; PCD version, viewpoint and
        organised width/height; a LAS/LAZ source's laspy record (``"las"``: header, VLRs, points).
    """

    def __init__(self, points: np.ndarray, normals: Optional[np.ndarray] = None,
                 properties: Optional[np.ndarray] = None, fmt: Optional[str] = None,
                 source: Optional[Path] = None, meta: Optional[dict] = None) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"points must have shape (P, 3), got {self.points.shape}")
        if normals is not None:
            normals = np.asarray(normals, dtype=np.float64)
            if normals.shape != self.points.shape:
                raise ValueError(f"normals must have shape {self.points.shape}, "
                                 f"got {normals.shape}")
        self.normals = normals
        self.properties = properties
        self.fmt = fmt
        self.source = source
        self.meta = {} if meta is None else meta

    @property
    def properties(self) -> Optional[np.ndarray]:
        if self._properties is None and self.fmt == "las" and "las" in self.meta:
            las = self.meta["las"]
            self._properties = _las_properties(las, self.points, _las_normal_dims(las))
        return self._properties

    @properties.setter
    def properties(self, value: Optional[np.ndarray]) -> None:
        if value is not None and value.shape != (len(self.points),):
            raise ValueError("properties must have one record per point")
        self._properties = value

    def __repr__(self) -> str:
        normals = None if self.normals is None else self.normals.shape
        return (f"PointCloud({len(self)} points, normals={normals}, fmt={self.fmt!r}, "
                f"source={self.source!r})")

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def take(self, idx: np.ndarray) -> "PointCloud":
        """The points at ``idx`` (integer indices or a boolean mask), in ``idx`` order.

        Per-point properties follow their points. Unless ``idx`` is the identity, PLY elements
        that index vertices (``face``, ``edge``, ...) are dropped and an organised PCD cloud
        becomes unorganised; other elements, comments and metadata are kept.
        """
        idx = np.asarray(idx)
        if idx.dtype == bool:
            if idx.shape != (len(self),):
                raise ValueError(f"boolean mask must have shape ({len(self)},), got {idx.shape}")
            idx = np.flatnonzero(idx)
        idx = idx.astype(np.int64, copy=False).reshape(-1)
        identity = len(idx) == len(self) and bool(np.array_equal(idx, np.arange(len(self))))
        meta = dict(self.meta)
        if not identity:
            if "ply_elements" in meta:
                meta["ply_elements"] = [
                    e for e in meta["ply_elements"] if e is None or not _indexes_vertices(e)
                ]
            meta.pop("pcd_organised", None)
            if "las" in meta:
                meta["las"] = _las_take(meta["las"], idx)
        return PointCloud(
            points=self.points[idx],
            normals=None if self.normals is None else self.normals[idx],
            properties=None if self._properties is None else self._properties[idx],
            fmt=self.fmt,
            source=self.source,
            meta=meta,
        )


def _indexes_vertices(element) -> bool:
    if element.name in _VERTEX_INDEXING_ELEMENTS:
        return True
    return any("vertex" in p.name for p in element.properties)


# --------------------------------------------------------------------------------------------
# Paths, formats, input
# --------------------------------------------------------------------------------------------


def _is_stdio(path) -> bool:
    return isinstance(path, str) and path == "-"


def _display(path) -> str:
    return str(path)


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


def _open_input(path) -> tuple[BinaryIO, str, Optional[Path]]:
    """Open ``path`` (or stdin for ``"-"``) for binary reading; fail with a clear InputError."""
    if _is_stdio(path):
        data = sys.stdin.buffer.read()
        if not data:
            raise InputError(f"{STDIN_NAME}: empty input")
        return _io.BytesIO(data), STDIN_NAME, None
    name = _display(path)
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{name}: is a directory, not a point-cloud file")
    try:
        f = open(p, "rb")
    except FileNotFoundError:
        raise InputError(f"{name}: no such file") from None
    except PermissionError:
        raise InputError(f"{name}: cannot read file (permission denied)") from None
    except OSError as e:
        raise InputError(f"{name}: cannot read file ({e.strerror or e})") from None
    try:
        size = os.fstat(f.fileno()).st_size
    except OSError:
        size = None
    if size == 0:
        f.close()
        raise InputError(f"{name}: empty file")
    return f, name, p


def _read_all(f: BinaryIO, name: str) -> bytes:
    try:
        data = f.read()
    except OSError as e:
        raise InputError(f"{name}: cannot read file ({e.strerror or e})") from None
    if not data:
        raise InputError(f"{name}: empty file")
    return data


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
    return _check_finite(cloud, name, drop_invalid)


def _check_finite(cloud: PointCloud, name: str, drop_invalid: bool) -> PointCloud:
    finite = np.isfinite(cloud.points).all(axis=1)
    n_bad = int(len(finite) - np.count_nonzero(finite))
    if n_bad == 0:
        return cloud
    first = int(np.flatnonzero(~finite)[0])
    if not drop_invalid:
        noun = "point has" if n_bad == 1 else "points have"
        raise InputError(
            f"{name}: {n_bad} {noun} non-finite coordinates (first at index {first}); "
            "--drop-invalid skips them"
        )
    if n_bad == len(cloud):
        raise InputError(f"{name}: all {n_bad} points have non-finite coordinates")
    return cloud.take(np.flatnonzero(finite))


def _native(arr: np.ndarray) -> np.ndarray:
    """A copy of a structured array in native byte order (and a plain, writable ndarray)."""
    return np.array(arr, dtype=arr.dtype.newbyteorder("="))


def _normals_from(props: np.ndarray) -> Optional[np.ndarray]:
    names = props.dtype.names or ()
    for triple in _NORMAL_NAMES:
        if all(n in names and props.dtype[n].shape == () for n in triple):
            return np.column_stack([props[n].astype(np.float64) for n in triple])
    return None


# --------------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------------


def _read_ply(f: BinaryIO, name: str) -> PointCloud:
    import plyfile

    if not _has_fileno(f):
        # stdin: spool to a real file so that plyfile can memory-map the binary data (its
        # non-mmap binary reader goes row by row).
        with tempfile.TemporaryFile() as spool:
            spool.write(f.read())
            spool.seek(0)
            return _read_ply(spool, name)
    try:
        ply = plyfile.PlyData.read(f, mmap="c")
        # Copy out of the memory map so that no view into the file outlives this call (the
        # vertex element is copied by _native below).
        for element in ply.elements:
            if element.name != "vertex":
                element.data = np.array(element.data)
    except plyfile.PlyParseError as e:
        if getattr(e, "message", "") == "early end-of-file":
            raise InputError(f"{name}: truncated PLY data ({_one_line(e)})") from None
        raise InputError(f"{name}: not a valid PLY file ({_one_line(e)})") from None
    except MemoryError:
        raise InputError(f"{name}: PLY header declares more data than fits in memory") from None
    except (ValueError, TypeError, KeyError, IndexError, UnicodeError, EOFError, OSError) as e:
        raise InputError(f"{name}: not a valid PLY file ({_one_line(e)})") from None
    if "vertex" not in ply:
        raise InputError(f"{name}: PLY file has no 'vertex' element")
    vertex = ply["vertex"]
    if vertex.count == 0:
        raise InputError(f"{name}: header declares no points (element vertex 0)")
    kinds = {p.name: p for p in vertex.properties}
    missing = [c for c in "xyz" if c not in kinds]
    if missing:
        raise InputError(f"{name}: PLY vertex element has no {'/'.join(missing)} property")
    list_props = {
        p.name: (p.len_dtype, p.val_dtype)
        for p in vertex.properties
        if isinstance(p, plyfile.PlyListProperty)
    }
    for c in "xyz":
        if c in list_props:
            raise InputError(f"{name}: PLY vertex property {c!r} is a list, not a number")
    props = _native(vertex.data)
    points = np.column_stack([props[c].astype(np.float64) for c in "xyz"])
    meta = {
        "ply_comments": list(ply.comments),
        "ply_obj_info": list(ply.obj_info),
        "ply_vertex_comments": list(vertex.comments),
        "ply_list_types": list_props,
        "ply_elements": [None if e.name == "vertex" else e for e in ply.elements],
        "ply_text": bool(ply.text),
    }
    return PointCloud(points, _normals_from(props), props, "ply", None, meta)


def _has_fileno(f) -> bool:
    try:
        f.fileno()
    except (AttributeError, OSError, ValueError):
        return False
    return True


def _write_ply(cloud: PointCloud, normals: Optional[np.ndarray], f: BinaryIO, binary: bool) -> None:
    import plyfile

    data, list_types = _ply_vertex_array(cloud, normals)
    vertex = plyfile.PlyElement.describe(
        data,
        "vertex",
        len_types={k: v[0] for k, v in list_types.items()},
        val_types={k: v[1] for k, v in list_types.items()},
        comments=cloud.meta.get("ply_vertex_comments", []) if cloud.fmt == "ply" else [],
    )
    if cloud.fmt == "ply":
        elements = [vertex if e is None else e for e in cloud.meta.get("ply_elements", [None])]
        comments = cloud.meta.get("ply_comments", [])
        obj_info = cloud.meta.get("ply_obj_info", [])
    else:
        elements, comments, obj_info = [vertex], [], []
    ply = plyfile.PlyData(
        elements, text=not binary, byte_order="<", comments=comments, obj_info=obj_info
    )
    if binary:
        ply.write(f)
    else:
        _write_ply_ascii(ply, f)


def _write_ply_ascii(ply, f: BinaryIO) -> None:
    """ASCII PLY, column-wise (plyfile's own ASCII writer goes row by row)."""
    import plyfile

    f.write(ply.header.encode("ascii") + b"\n")
    for element in ply.elements:
        columns = []
        for prop in element.properties:
            values = element.data[prop.name]
            if isinstance(prop, plyfile.PlyListProperty):
                columns.append((values, "list"))
            else:
                columns.append((values, _text_kind(values.dtype)))
        for chunk in _format_text_rows(columns):
            f.write(chunk)


def _text_kind(dt: np.dtype) -> str:
    if dt.kind == "f":
        return "f8" if dt.itemsize == 8 else "f4"
    return "int"


_PLY_TYPES = {np.dtype(t) for t in ("i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8")}


def _ply_vertex_array(cloud: PointCloud, normals: Optional[np.ndarray]):
    """The structured vertex array for PLY output, and the list-property types it needs."""
    columns: list[tuple[str, np.ndarray]] = []
    list_types: dict = {}
    props = cloud.properties
    if props is None:
        columns = [(c, cloud.points[:, i]) for i, c in enumerate("xyz")]
    else:
        source_lists = cloud.meta.get("ply_list_types", {}) if cloud.fmt == "ply" else {}
        colour = _unpack_pcd_colour(props) if cloud.fmt == "pcd" else None
        for fname in props.dtype.names:
            col = props[fname]
            if fname in ("x", "y", "z"):
                col = cloud.points[:, "xyz".index(fname)].astype(_ply_scalar_type(col.dtype))
                columns.append((fname, col))
            elif colour is not None and fname == colour[0]:
                columns.extend(colour[1])
            elif col.dtype == object:
                columns.append((fname, col))
                list_types[fname] = source_lists.get(fname, ("u1", "i4"))
            elif col.ndim == 2:  # a PCD field with COUNT > 1
                t = _ply_scalar_type(col.dtype)
                columns.extend((f"{fname}_{j}", col[:, j].astype(t)) for j in range(col.shape[1]))
            else:
                columns.append((fname, col.astype(_ply_scalar_type(col.dtype))))
    columns = _with_normals(columns, normals, ("nx", "ny", "nz"))
    data = np.empty(len(cloud), dtype=[(n, c.dtype) for n, c in columns])
    for n, c in columns:
        data[n] = c
    return data, list_types


def _ply_scalar_type(dt: np.dtype) -> np.dtype:
    dt = np.dtype(dt).newbyteorder("=")
    if dt in _PLY_TYPES:
        return dt
    if dt.kind in "iu" and dt.itemsize == 8:
        return np.dtype("f8")  # PLY has no 64-bit integers; exact up to 2**53
    if dt.kind == "b":
        return np.dtype("u1")
    return np.dtype("f8")


def _with_normals(columns, normals, names):
    """Replace any normal columns (both naming conventions) by ``names`` as float32, in place of
    the first one the source had, or appended at the end."""
    out, inserted = [], False
    new = []
    if normals is not None:
        new = [(n, normals[:, i].astype(np.float32)) for i, n in enumerate(names)]
    for n, c in columns:
        if n in _ALL_NORMAL_NAMES:
            if not inserted:
                out.extend(new)
                inserted = True
            continue
        out.append((n, c))
    if not inserted:
        out.extend(new)
    return out


# --------------------------------------------------------------------------------------------
# XYZ / TXT
# --------------------------------------------------------------------------------------------


def _read_xyz(data: bytes, name: str) -> PointCloud:
    text = data.decode("latin-1")
    lines = text.splitlines()
    first = _first_data_line(lines)
    if first is None:
        raise InputError(f"{name}: no points (only comments or blank lines)")
    delimiter = "," if "," in lines[first].split("#", 1)[0] else None
    table = _parse_table(text, lines, name, delimiter=delimiter, ncols=None)
    ncols = table.shape[1]
    if ncols not in (3, 6):
        raise InputError(
            f"{name}: line {first + 1} has {ncols} column{'s' if ncols != 1 else ''}; "
            "expected 3 (x y z) or 6 (x y z nx ny nz)"
        )
    points = np.ascontiguousarray(table[:, :3])
    normals = np.ascontiguousarray(table[:, 3:6]) if ncols == 6 else None
    return PointCloud(points, normals, None, "xyz")


def _first_data_line(lines) -> Optional[int]:
    for i, line in enumerate(lines):
        if line.split("#", 1)[0].strip():
            return i
    return None


def _parse_table(text: str, lines, name: str, *, delimiter, ncols, line_offset: int = 0):
    """Parse whitespace/comma separated numbers into a (rows, cols) float64 array.

    ``line_offset`` is the number of file lines before ``text`` (for messages). Fast path with
    numpy; on failure, a line-by-line scan names the first offending line.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            table = np.loadtxt(
                _io.StringIO(text), dtype=np.float64, comments="#", delimiter=delimiter, ndmin=2
            )
    except ValueError as e:
        raise _locate_table_error(lines, name, delimiter, ncols, line_offset, e) from None
    if ncols is not None and table.size and table.shape[1] != ncols:
        first = _first_data_line(lines)
        raise InputError(
            f"{name}: line {first + 1 + line_offset} has {table.shape[1]} columns, "
            f"expected {ncols}"
        )
    return table


def _locate_table_error(lines, name, delimiter, ncols, line_offset, err) -> InputError:
    expected = ncols
    for i, raw in enumerate(lines):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = [t.strip() for t in line.split(delimiter)] if delimiter else line.split()
        lineno = i + 1 + line_offset
        for t in tokens:
            try:
                float(t)
            except ValueError:
                shown = t if len(t) <= 20 else t[:20] + "..."
                return InputError(f"{name}: line {lineno}: {shown!r} is not a number")
        if expected is None:
            expected = len(tokens)
        elif len(tokens) != expected:
            return InputError(
                f"{name}: line {lineno} has {len(tokens)} columns, expected {expected}"
            )
    return InputError(f"{name}: cannot parse numbers ({_one_line(err)})")


def _format_text_rows(columns) -> Iterator[bytes]:
    """Yield encoded text rows, in chunks, for columns of (values (P,), kind) with kind
    ``"f8"`` (shortest round-trip repr), ``"f4"`` (%.9g), ``"int"`` or ``"list"`` (an object
    array of 1-d arrays, written PLY-style as ``len v0 v1 ...``)."""
    if not columns:
        return
    n = len(columns[0][0])
    fmt = " ".join({"f8": "%r", "f4": "%.9g", "int": "%d", "list": "%s"}[k] for _, k in columns)
    for start in range(0, n, _TEXT_CHUNK_ROWS):
        stop = min(n, start + _TEXT_CHUNK_ROWS)
        block = [_text_column(v[start:stop], k) for v, k in columns]
        rows = [fmt % row for row in zip(*block)]
        yield ("\n".join(rows) + "\n").encode("ascii")


def _text_column(values: np.ndarray, kind: str) -> list:
    if kind == "int":
        return values.astype(np.int64).tolist()
    if kind != "list":
        return values.astype(np.float64).tolist()
    out = []
    for a in values:
        a = np.asarray(a)
        cast = np.int64 if a.dtype.kind in "iub" else np.float64
        items = a.astype(cast).tolist()
        out.append(" ".join(map(repr, [len(items)] + items)))
    return out


def _write_xyz(cloud: PointCloud, normals: Optional[np.ndarray], f: BinaryIO) -> None:
    columns = [(cloud.points[:, i], "f8") for i in range(3)]
    if normals is not None:
        columns += [(normals[:, i], "f4") for i in range(3)]
    for chunk in _format_text_rows(columns):
        f.write(chunk)


# --------------------------------------------------------------------------------------------
# PCD
# --------------------------------------------------------------------------------------------

_PCD_KEYWORDS = (
    "VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA",
)
_PCD_DTYPES = {
    ("F", 4): "<f4", ("F", 8): "<f8",
    ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
    ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
}


def _read_pcd(data: bytes, name: str) -> PointCloud:
    header, pos, nlines = _parse_pcd_header(data, name)
    fields = header["FIELDS"]
    n_fields = len(fields)
    sizes = _pcd_ints(header.get("SIZE"), "SIZE", name, n_fields)
    counts = _pcd_ints(header.get("COUNT", ["1"] * n_fields), "COUNT", name, n_fields)
    types = header.get("TYPE")
    if types is None or len(types) != n_fields:
        raise InputError(f"{name}: PCD header TYPE must list one type per field")
    width = _pcd_ints(header.get("WIDTH"), "WIDTH", name, 1)[0] if "WIDTH" in header else None
    height = _pcd_ints(header.get("HEIGHT", ["1"]), "HEIGHT", name, 1)[0]
    if "POINTS" in header:
        n_points = _pcd_ints(header["POINTS"], "POINTS", name, 1)[0]
    elif width is not None:
        n_points = width * height
    else:
        raise InputError(f"{name}: PCD header has neither POINTS nor WIDTH")
    if n_points == 0:
        raise InputError(f"{name}: header declares no points (POINTS 0)")

    # Structured dtype of one point, padding fields ('_') under unique private names.
    dtype_fields, names = [], []
    for i, (fname, t, size, count) in enumerate(zip(fields, types, sizes, counts)):
        key = (t.upper(), size)
        if key not in _PCD_DTYPES:
            raise InputError(f"{name}: PCD field {fname!r} has unsupported TYPE {t} SIZE {size}")
        if count < 1:
            raise InputError(f"{name}: PCD field {fname!r} has COUNT {count}")
        uname = f"\0pad{i}" if fname == "_" else fname
        if uname in names:
            raise InputError(f"{name}: PCD header lists field {fname!r} twice")
        names.append(uname)
        dtype_fields.append((uname, _PCD_DTYPES[key]) if count == 1
                            else (uname, _PCD_DTYPES[key], (count,)))
    dtype = np.dtype(dtype_fields)
    for c in "xyz":
        if c not in names:
            raise InputError(f"{name}: PCD file has no {c!r} field")
        if dtype[c].shape != ():
            raise InputError(f"{name}: PCD field {c!r} must have COUNT 1")

    encoding = header["DATA"][0].lower() if header["DATA"] else ""
    payload = memoryview(data)[pos:]
    if encoding == "ascii":
        props = _pcd_ascii(bytes(payload), dtype, fields, counts, n_points, name, nlines)
    elif encoding == "binary":
        need = n_points * dtype.itemsize
        if len(payload) < need:
            raise InputError(
                f"{name}: truncated binary data ({len(payload)} of {need} bytes for "
                f"{n_points} points)"
            )
        props = np.frombuffer(payload, dtype=dtype, count=n_points).copy()
    elif encoding == "binary_compressed":
        props = _pcd_compressed(payload, dtype, n_points, name)
    else:
        raise InputError(f"{name}: unknown PCD DATA type {' '.join(header['DATA'])!r}")

    keep = [n for n in names if not n.startswith("\0pad")]
    if len(keep) != len(names):
        props = np.array(props[keep])  # drops the padding (a packed copy)
    props = _native(props)
    points = np.column_stack([props[c].astype(np.float64) for c in "xyz"])
    meta = {
        "pcd_version": " ".join(header.get("VERSION", ["0.7"])),
        "pcd_viewpoint": " ".join(header.get("VIEWPOINT", ["0 0 0 1 0 0 0"])),
    }
    if width is not None and height > 1 and width * height == n_points:
        meta["pcd_organised"] = (width, height)
    return PointCloud(points, _normals_from(props), props, "pcd", None, meta)


def _parse_pcd_header(data: bytes, name: str):
    header: dict = {}
    pos = 0
    nlines = 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            end = len(data)
        raw = data[pos:end]
        nlines += 1
        next_pos = end + 1
        line = raw.decode("latin-1").strip()
        if line and not line.startswith("#"):
            parts = line.split()
            key = parts[0].upper()
            if key not in _PCD_KEYWORDS:
                if not header:
                    raise InputError(f"{name}: not a PCD file (header line {nlines} is not a "
                                     "PCD keyword)")
                raise InputError(f"{name}: unknown PCD header line {nlines}: {line[:40]!r}")
            header[key] = parts[1:]
            if key == "DATA":
                break
        if next_pos > len(data):
            raise InputError(f"{name}: PCD header has no DATA line (truncated or not a PCD file)")
        pos = next_pos
    if "FIELDS" not in header or not header["FIELDS"]:
        raise InputError(f"{name}: PCD header has no FIELDS")
    if "SIZE" not in header:
        raise InputError(f"{name}: PCD header has no SIZE")
    return header, min(next_pos, len(data)), nlines


def _pcd_ints(values, key: str, name: str, n: int) -> list[int]:
    if values is None:
        raise InputError(f"{name}: PCD header has no {key}")
    if len(values) != n:
        raise InputError(f"{name}: PCD header {key} has {len(values)} values, expected {n}")
    try:
        out = [int(v) for v in values]
    except ValueError:
        raise InputError(f"{name}: PCD header {key} is not a list of integers") from None
    if any(v < 0 for v in out):
        raise InputError(f"{name}: PCD header {key} has a negative value")
    return out


def _pcd_ascii(payload, dtype, fields, counts, n_points, name, nlines) -> np.ndarray:
    text = payload.decode("latin-1")
    lines = text.splitlines()
    ncols = sum(counts)
    table = _parse_table(text, lines, name, delimiter=None, ncols=ncols, line_offset=nlines)
    if table.size == 0:
        table = table.reshape(0, ncols)
    if len(table) < n_points:
        raise InputError(
            f"{name}: truncated data (header declares {n_points} points, found {len(table)})"
        )
    if len(table) > n_points:
        raise InputError(
            f"{name}: {len(table)} data lines but the header declares POINTS {n_points}"
        )
    props = np.empty(n_points, dtype=dtype)
    col = 0
    for fname, uname in zip(fields, dtype.names):
        count = 1 if dtype[uname].shape == () else dtype[uname].shape[0]
        values = table[:, col:col + count]
        col += count
        base = dtype[uname].base
        if fname in ("rgb", "rgba") and base == np.float32 and _all_integral(values):
            # PCL writes a packed colour in ASCII as its uint32 bit pattern.
            values = values.astype(np.uint32).view(np.float32)
        else:
            values = values.astype(base)
        props[uname] = values[:, 0] if count == 1 else values
    return props


def _all_integral(values: np.ndarray) -> bool:
    finite = np.isfinite(values)
    return bool(finite.all() and (values == np.round(values)).all()
                and (values >= 0).all() and (values < 2**32).all())


def _pcd_compressed(payload, dtype, n_points, name) -> np.ndarray:
    if len(payload) < 8:
        raise InputError(f"{name}: truncated binary_compressed data (no size header)")
    compressed_size, raw_size = np.frombuffer(payload[:8], dtype="<u4").tolist()
    need = n_points * dtype.itemsize
    if raw_size != need:
        raise InputError(
            f"{name}: binary_compressed data holds {raw_size} bytes, expected {need} for "
            f"{n_points} points"
        )
    body = payload[8:8 + compressed_size]
    if len(body) < compressed_size:
        raise InputError(
            f"{name}: truncated binary_compressed data ({len(body)} of {compressed_size} bytes)"
        )
    try:
        raw = lzf_decompress(body, raw_size)
    except ValueError as e:
        raise InputError(f"{name}: corrupt binary_compressed data ({e})") from None
    # Column-wise: all values of field 0, then all of field 1, ...
    props = np.empty(n_points, dtype=dtype)
    offset = 0
    for uname in dtype.names:
        fdt = dtype[uname]
        count = 1 if fdt.shape == () else fdt.shape[0]
        values = np.frombuffer(raw, dtype=fdt.base, count=n_points * count, offset=offset)
        offset += values.nbytes
        props[uname] = values if count == 1 else values.reshape(n_points, count)
    return props


def lzf_decompress(data: bytes, out_len: int) -> bytearray:
    """Decompress a raw LZF stream (liblzf's format, as in PCD ``binary_compressed``).

    Each control byte ``c`` starts either a literal run (``c < 32``: the next ``c + 1`` bytes)
    or a back reference (length ``(c >> 5) + 2``, plus a following byte when ``c >> 5 == 7``;
    distance ``((c & 31) << 8) + next byte + 1`` back from the output end; copies may overlap).

    Raises ValueError if the stream is corrupt or does not give exactly ``out_len`` bytes.
    """
    out = bytearray(out_len)
    src = memoryview(data) if not isinstance(data, (bytes, bytearray)) else data
    ip, op, n = 0, 0, len(src)
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:
            run = ctrl + 1
            if ip + run > n:
                raise ValueError("literal run past the end of the input")
            if op + run > out_len:
                raise ValueError("output longer than declared")
            out[op:op + run] = src[ip:ip + run]
            ip += run
            op += run
            continue
        length = ctrl >> 5
        if length == 7:
            if ip >= n:
                raise ValueError("back reference past the end of the input")
            length += src[ip]
            ip += 1
        if ip >= n:
            raise ValueError("back reference past the end of the input")
        dist = ((ctrl & 0x1F) << 8) + src[ip] + 1
        ip += 1
        length += 2
        ref = op - dist
        if ref < 0:
            raise ValueError("back reference before the start of the output")
        if op + length > out_len:
            raise ValueError("output longer than declared")
        if dist >= length:
            out[op:op + length] = out[ref:ref + length]
        else:  # overlapping copy: the last `dist` bytes repeat
            pattern = out[ref:op]
            out[op:op + length] = (pattern * (length // dist + 1))[:length]
        op += length
    if op != out_len:
        raise ValueError(f"decompressed {op} bytes, expected {out_len}")
    return out


def _pcd_output_columns(cloud: PointCloud, normals: Optional[np.ndarray]):
    """(name, values, dtype) columns for PCD output; values are (P,) or (P, count)."""
    columns: list[tuple[str, np.ndarray]] = []
    props = cloud.properties
    if props is None:
        columns = [(c, cloud.points[:, i]) for i, c in enumerate("xyz")]
    else:
        colour = _pack_ply_colour(props) if cloud.fmt == "ply" else None
        dropped = []
        for fname in props.dtype.names:
            col = props[fname]
            if fname in ("x", "y", "z"):
                t = col.dtype if col.dtype.kind == "f" else np.dtype("f8")
                columns.append((fname, cloud.points[:, "xyz".index(fname)].astype(t)))
            elif colour is not None and fname in colour[1]:
                if fname == colour[1][0]:
                    columns.append(colour[0])
            elif col.dtype == object:
                dropped.append(fname)
            elif col.dtype.kind == "b":
                columns.append((fname, col.astype(np.uint8)))
            elif col.dtype.kind not in "iuf":
                dropped.append(fname)
            else:
                columns.append((fname, col))
        if dropped:
            warnings.warn(
                f"PCD cannot hold list properties; dropped {', '.join(dropped)}", stacklevel=3
            )
    return _with_normals(columns, normals, ("normal_x", "normal_y", "normal_z"))


def _pcd_type(dt: np.dtype) -> tuple[str, int]:
    return {"f": "F", "i": "I", "u": "U"}[dt.kind], dt.itemsize


def _write_pcd(cloud: PointCloud, normals: Optional[np.ndarray], f: BinaryIO, binary: bool):
    columns = _pcd_output_columns(cloud, normals)
    n = len(cloud)
    fields, sizes, types, counts, dtype = [], [], [], [], []
    for fname, col in columns:
        base = col.dtype.newbyteorder("<")
        t, size = _pcd_type(base)
        count = 1 if col.ndim == 1 else col.shape[1]
        fields.append(fname)
        sizes.append(str(size))
        types.append(t)
        counts.append(str(count))
        dtype.append((fname, base) if count == 1 else (fname, base, (count,)))
    width, height = cloud.meta.get("pcd_organised", (n, 1)) if cloud.fmt == "pcd" else (n, 1)
    viewpoint = cloud.meta.get("pcd_viewpoint", "0 0 0 1 0 0 0") if cloud.fmt == "pcd" else (
        "0 0 0 1 0 0 0")
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\n"
        f"SIZE {' '.join(sizes)}\n"
        f"TYPE {' '.join(types)}\n"
        f"COUNT {' '.join(counts)}\n"
        f"WIDTH {width}\n"
        f"HEIGHT {height}\n"
        f"VIEWPOINT {viewpoint}\n"
        f"POINTS {n}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    )
    f.write(header.encode("ascii"))
    if binary:
        data = np.empty(n, dtype=np.dtype(dtype))
        for fname, col in columns:
            data[fname] = col
        f.write(data.tobytes())
        return
    text_cols = []
    for fname, col in columns:
        cols = [col] if col.ndim == 1 else [col[:, j] for j in range(col.shape[1])]
        for c in cols:
            if fname in ("rgb", "rgba") and c.dtype == np.float32:
                text_cols.append((c.view(np.uint32), "int"))  # PCL's ASCII convention
            elif c.dtype.kind == "f":
                text_cols.append((c, "f8" if c.dtype.itemsize == 8 else "f4"))
            else:
                text_cols.append((c, "int"))
    for chunk in _format_text_rows(text_cols):
        f.write(chunk)


def _unpack_pcd_colour(props: np.ndarray):
    """PCD packed ``rgb``/``rgba`` -> (field name, [(red, u1), (green, u1), (blue, u1)...])."""
    names = props.dtype.names
    for fname in ("rgb", "rgba"):
        if fname in names and props.dtype[fname].shape == () and props.dtype[fname].itemsize == 4:
            bits = props[fname].view(np.uint32) if props.dtype[fname].kind == "f" else \
                props[fname].astype(np.uint32)
            cols = [
                ("red", ((bits >> 16) & 0xFF).astype(np.uint8)),
                ("green", ((bits >> 8) & 0xFF).astype(np.uint8)),
                ("blue", (bits & 0xFF).astype(np.uint8)),
            ]
            if fname == "rgba":
                cols.append(("alpha", ((bits >> 24) & 0xFF).astype(np.uint8)))
            if any(c[0] in names for c in cols):
                return None  # the file already has separate colour properties
            return fname, cols
    return None


def _pack_ply_colour(props: np.ndarray):
    """PLY ``red green blue [alpha]`` uchar -> (PCL packed column, names it replaces)."""
    names = props.dtype.names
    rgb = ("red", "green", "blue")
    if not all(c in names and props.dtype[c] == np.uint8 for c in rgb):
        return None
    if "rgb" in names or "rgba" in names:
        return None
    r, g, b = (props[c].astype(np.uint32) for c in rgb)
    bits = (r << 16) | (g << 8) | b
    if "alpha" in names and props.dtype["alpha"] == np.uint8:
        bits |= props["alpha"].astype(np.uint32) << 24
        return ("rgba", bits), rgb + ("alpha",)
    return ("rgb", bits.view(np.float32)), rgb


# --------------------------------------------------------------------------------------------
# LAS / LAZ (laspy, optional)
# --------------------------------------------------------------------------------------------

#: Extra-bytes names read as normals (compared case-insensitively), and the names written.
_LAS_NORMAL_NAMES = (("normalx", "normaly", "normalz"), ("nx", "ny", "nz"),
                     ("normal_x", "normal_y", "normal_z"))
_LAS_NORMAL_OUT = ("NormalX", "NormalY", "NormalZ")
_LAS_EXTRA_TYPES = {np.dtype(t) for t in ("u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f4",
                                          "f8")}


def _laspy(name: str):
    try:
        import laspy
    except ImportError:
        raise InputError(
            f"{name}: LAS/LAZ needs laspy (pip install 'pcnormal[las]', or laspy lazrs)"
        ) from None
    return laspy


def _las_normal_dims(las) -> Optional[tuple[str, str, str]]:
    """The extra-bytes dimensions that hold normals, in x, y, z order, or None."""
    extra = {n.lower(): n for n in las.point_format.extra_dimension_names}
    for triple in _LAS_NORMAL_NAMES:
        if all(t in extra for t in triple):
            return tuple(extra[t] for t in triple)
    return None


def _no_laz_backend(text: str) -> bool:
    """Whether a laspy error message says that no LAZ (de)compressor is installed."""
    return "LazBackend" in text or "lazrs" in text or "laszip" in text


def _read_las(f: BinaryIO, name: str) -> PointCloud:
    laspy = _laspy(name)
    try:
        las = laspy.read(f, closefd=False)      # from the open file; read() closes it
    except Exception as err:  # noqa: BLE001 - laspy raises many kinds for a bad file
        text = _one_line(err)
        if _no_laz_backend(text):
            raise InputError(f"{name}: LAZ needs a decompressor (pip install lazrs)") from None
        short = _las_truncation(laspy, f)
        if short:
            raise InputError(f"{name}: truncated LAS/LAZ file ({short})") from None
        raise InputError(f"{name}: not a readable LAS/LAZ file ({text})") from None
    n = int(len(las.points))
    if n == 0:
        raise InputError(f"{name}: the file has no points")
    points = np.column_stack([np.asarray(las.x, dtype=np.float64),
                              np.asarray(las.y, dtype=np.float64),
                              np.asarray(las.z, dtype=np.float64)])
    ndims = _las_normal_dims(las)
    normals = None
    if ndims is not None:
        normals = np.column_stack([np.asarray(las[d], dtype=np.float64) for d in ndims])
    # properties: built from the record when first asked for (PointCloud.properties)
    return PointCloud(points=points, normals=normals, fmt="las", meta={"las": las})


def _las_truncation(laspy, f: BinaryIO) -> Optional[str]:
    """Why a file whose header reads is too short for the points it declares, or None."""
    try:
        size = f.seek(0, os.SEEK_END)
        f.seek(0)
        header = laspy.LasHeader.read_from(f)
    except Exception:  # noqa: BLE001 - not even a header: not a truncation
        return None
    n = int(header.point_count)
    if header.are_points_compressed:
        return f"its header declares {n} compressed points; the data ends early"
    need = int(header.offset_to_point_data) + n * int(header.point_format.size)
    if size < need:
        return f"{size} bytes, but its header declares {n} points, which need {need}"
    return None


def _las_properties(las, points: np.ndarray, ndims) -> np.ndarray:
    """Every dimension as a plain column, for output to other formats: ``x y z`` (float64),
    the standard dimensions by laspy's names (bit fields unpacked), colour as uchar ``red green
    blue`` (the high byte where the file uses 16 bits), the extra bytes, normals as ``nx ny nz``."""
    cols: list[tuple[str, np.ndarray]] = [(c, points[:, i]) for i, c in enumerate("xyz")]
    colour = ("red", "green", "blue")
    names = list(las.point_format.dimension_names)
    for dim in names:
        if dim in ("X", "Y", "Z"):
            continue
        if ndims is not None and dim in ndims:
            cols.append((("nx", "ny", "nz")[ndims.index(dim)], np.asarray(las[dim])))
            continue
        if dim in colour:
            continue
        col = np.asarray(las[dim])
        if col.ndim == 1 and col.dtype.kind in "biuf":
            cols.append((dim, col))
    if all(c in names for c in colour):
        rgb = [np.asarray(las[c]).astype(np.uint16) for c in colour]
        shift = 8 if max(int(c.max(initial=0)) for c in rgb) > 255 else 0
        cols.extend((c, (v >> shift).astype(np.uint8)) for c, v in zip(colour, rgb))
    props = np.empty(len(points), dtype=[(n, c.dtype) for n, c in cols])
    for n, c in cols:
        props[n] = c
    return props


def _las_take(las, idx: np.ndarray):
    import laspy

    return laspy.LasData(copy.deepcopy(las.header), points=las.points[idx])


def _las_scale(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per axis, the finest power of ten at which the cloud's extent takes at most 2e9 steps
    (int32 holds them from an offset at the minimum), but no finer than float64 resolves at the
    cloud's largest coordinate (2^-44 of it: 1e-6 at UTM northings of 4e6 m); 1e-9 for a flat
    axis near the origin."""
    extent = np.maximum(hi - lo, 0.0)
    big = np.maximum(np.abs(lo), np.abs(hi))
    floor = np.where(big > 0, big * 2.0 ** -44, 1e-9)
    need = np.maximum(extent / 2e9, floor)
    return 10.0 ** np.ceil(np.log10(need))


def _las_output(cloud: PointCloud, normals: Optional[np.ndarray], name: str):
    """The laspy LasData to write: the source's record for a LAS/LAZ cloud, else a new one."""
    laspy = _laspy(name)
    lo, hi = cloud.points.min(axis=0), cloud.points.max(axis=0)
    src = cloud.meta.get("las") if cloud.fmt == "las" else None
    if src is not None:
        # A copy of the header too: adding the normal dimensions changes it, and the source's
        # record must stay as it was read.
        out = laspy.LasData(copy.deepcopy(src.header), points=src.points.copy())
        ndims = _las_normal_dims(out)
    else:
        out, ndims = _las_from_columns(laspy, cloud, lo, hi, name), None
    scales, offsets = np.asarray(out.header.scales), np.asarray(out.header.offsets)
    for bound in (lo, hi):
        q = np.round((bound - offsets) / scales)
        if np.any(np.abs(q) > 2**31 - 1):
            raise InputError(f"{name}: coordinates do not fit the LAS file's scale and offset")
    out.x, out.y, out.z = cloud.points[:, 0], cloud.points[:, 1], cloud.points[:, 2]
    if normals is not None:
        if ndims is None:
            out.add_extra_dims([laspy.ExtraBytesParams(name=n, type=np.float32)
                                for n in _LAS_NORMAL_OUT])
            ndims = _LAS_NORMAL_OUT
        for i, d in enumerate(ndims):
            out[d] = normals[:, i].astype(np.float32)
    return out


def _las_from_columns(laspy, cloud: PointCloud, lo: np.ndarray, hi: np.ndarray, name: str):
    """A LAS 1.4 record (point format 6, 7 with colour) for a cloud from another format whose
    coordinates span ``lo``..``hi``."""
    props = cloud.properties
    columns: list[tuple[str, np.ndarray]] = []
    colour = None
    if props is not None:
        unpacked = _unpack_pcd_colour(props) if cloud.fmt == "pcd" else None
        skip = {unpacked[0]} if unpacked else set()
        for fname in props.dtype.names:
            col = props[fname]
            if fname in ("x", "y", "z") or fname in _ALL_NORMAL_NAMES or fname in skip:
                continue
            if col.ndim == 2:
                columns.extend((f"{fname}_{j}", col[:, j]) for j in range(col.shape[1]))
            else:
                columns.append((fname, col))
        if unpacked:
            columns.extend(unpacked[1])
        by_name = dict(columns)
        if all(c in by_name and by_name[c].dtype.kind in "u" for c in ("red", "green", "blue")):
            colour = [by_name.pop(c) for c in ("red", "green", "blue")]
            columns = [(n, c) for n, c in columns if n not in ("red", "green", "blue")]
    header = laspy.LasHeader(point_format=7 if colour else 6, version="1.4")
    header.scales = _las_scale(lo, hi)
    header.offsets = np.floor(lo / header.scales) * header.scales
    standard = set(header.point_format.standard_dimension_names)
    dropped, extra = [], []
    for fname, col in columns:
        if col.dtype == object or col.dtype.kind not in "biuf":
            dropped.append(fname)
        elif fname in standard:
            extra.append((fname, col, True))
        elif len(fname.encode()) > 32:
            dropped.append(fname)
        else:
            extra.append((fname, col, False))
    params = [laspy.ExtraBytesParams(name=n, type=_las_extra_type(c.dtype))
              for n, c, std in extra if not std]
    if params:
        header.add_extra_dims(params)
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=header)
    for fname, col, std in extra:
        if std:
            target = np.asarray(las[fname]).dtype
            cast = col.astype(target)
            if not np.array_equal(cast, col):
                dropped.append(fname)
                continue
            las[fname] = cast
        else:
            las[fname] = col.astype(_las_extra_type(col.dtype))
    if colour:
        rgb16 = [c.astype(np.uint16) * (257 if c.dtype.itemsize == 1 else 1) for c in colour]
        las.red, las.green, las.blue = rgb16
    if dropped:
        warnings.warn(f"{name}: LAS cannot hold {', '.join(dropped)} as they are; dropped",
                      stacklevel=4)
    return las


def _seekable(f) -> bool:
    try:
        return bool(f.seekable())
    except (AttributeError, ValueError, OSError):
        return False


def _las_extra_type(dt: np.dtype) -> np.dtype:
    dt = np.dtype(dt).newbyteorder("=")
    if dt.kind == "b":
        return np.dtype("u1")
    return dt if dt in _LAS_EXTRA_TYPES else np.dtype("f8")


def _write_las(las, f: BinaryIO, compress: bool, name: str) -> None:
    try:
        if _seekable(f):
            las.write(f, do_compress=compress)
        else:  # laspy goes back to the header at the end: stage a pipe's output in memory
            buf = _io.BytesIO()
            las.write(buf, do_compress=compress)
            f.write(buf.getvalue())
    except Exception as err:  # noqa: BLE001 - laspy's errors, e.g. no LAZ backend
        text = _one_line(err)
        if compress and _no_laz_backend(text):
            raise InputError(f"{name}: writing LAZ needs a compressor "
                             f"(pip install lazrs)") from None
        raise InputError(f"{name}: cannot write LAS ({text})") from None


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def check_not_same(input_path: PathLike, output_path: PathLike) -> None:
    """Raise InputError if ``output_path`` would replace ``input_path`` (``"-"`` never does)."""
    if _is_stdio(input_path) or _is_stdio(output_path):
        return
    a, b = Path(input_path), Path(output_path)
    try:
        same = a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        same = False
    if same or a.resolve() == b.resolve():
        raise InputError(f"{output_path}: output would overwrite the input file")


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

    target = Path(path)
    if cloud.source is not None:
        check_not_same(cloud.source, target)
    if target.is_dir():
        raise InputError(f"{name}: is a directory")
    if (target.exists() or target.is_symlink()) and not overwrite:
        raise InputError(f"{name}: already exists (use --overwrite to replace it)")
    folder = target.parent
    if not folder.is_dir():
        raise InputError(f"{name}: folder {str(folder)!r} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
    except OSError as e:
        raise InputError(f"{name}: cannot write file ({e.strerror or e})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            emit(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise InputError(f"{name}: cannot write file ({e.strerror or e})") from None
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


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


# --------------------------------------------------------------------------------------------
# Query indices
# --------------------------------------------------------------------------------------------

_INT_RE = re.compile(r"^[+-]?\d+$")


def read_indices(path: PathLike, n_points: int) -> np.ndarray:
    """Read 0-based point indices, one per line (PCPNet ``.pidx``), blank lines tolerated.

    Returns an int64 array in file order (duplicates kept). Raises InputError naming the first
    offending line for a non-integer, a negative index or one ``>= n_points``.
    """
    f, name, _ = _open_input(path)
    try:
        text = _read_all(f, name).decode("latin-1")
    finally:
        f.close()
    lines = text.splitlines()
    numbered = [(i, s) for i, s in enumerate(line.strip() for line in lines) if s]
    if not numbered:
        raise InputError(f"{name}: holds no indices")
    try:
        idx = np.array([s for _, s in numbered]).astype(np.int64)
        ok = all(_INT_RE.match(s) for _, s in numbered)
    except (ValueError, OverflowError):
        ok = False
    if not ok:
        for i, s in numbered:
            if not _INT_RE.match(s):
                shown = s if len(s) <= 20 else s[:20] + "..."
                raise InputError(f"{name}: line {i + 1}: {shown!r} is not an integer index")
        raise InputError(f"{name}: cannot parse indices")  # pragma: no cover
    bad = np.flatnonzero((idx < 0) | (idx >= n_points))
    if len(bad):
        k = int(bad[0])
        line, value = numbered[k][0] + 1, int(idx[k])
        what = "negative index" if value < 0 else f"index {value} >= number of points {n_points}"
        raise InputError(
            f"{name}: line {line}: {what} ({len(bad)} invalid of {len(idx)} indices)"
        )
    return idx


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= 160 else text[:157] + "..."
