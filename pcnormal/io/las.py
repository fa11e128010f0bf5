"""LAS/LAZ through laspy (the optional ``las`` extra; lazrs for LAZ)."""

from __future__ import annotations

import contextlib
import copy
import io as _io
import os
import warnings
from typing import BinaryIO, Optional

import numpy as np

from ..errors import InputError
from .cloud import (_ALL_NORMAL_NAMES, PointCloud, SourceRecord, _unpack_pcd_colour,
                    register_source_record)
from .files import _one_line, _seekable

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


def _record_properties(cloud: PointCloud) -> Optional[np.ndarray]:
    las = cloud.meta.get("las")
    return None if las is None else _las_properties(las, cloud.points, _las_normal_dims(las))


def _record_take(meta: dict, idx: np.ndarray) -> dict:
    if "las" in meta:
        meta = dict(meta, las=_las_take(meta["las"], idx))
    return meta


# A LAS/LAZ cloud keeps its laspy record in meta["las"]: properties and subsets come from it.
register_source_record("las", SourceRecord(properties=_record_properties, take=_record_take))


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


def _las_extra_type(dt: np.dtype) -> np.dtype:
    dt = np.dtype(dt).newbyteorder("=")
    if dt.kind == "b":
        return np.dtype("u1")
    return dt if dt in _LAS_EXTRA_TYPES else np.dtype("f8")


@contextlib.contextmanager
def _las_errors(name: str, compress: bool):
    """laspy's write errors as one-line InputErrors naming the output."""
    try:
        yield
    except InputError:
        raise
    except Exception as err:  # noqa: BLE001 - laspy's errors, e.g. no LAZ backend
        text = _one_line(err)
        if compress and _no_laz_backend(text):
            raise InputError(f"{name}: writing LAZ needs a compressor "
                             f"(pip install lazrs)") from None
        raise InputError(f"{name}: cannot write LAS ({text})") from None


def _write_las(las, f: BinaryIO, compress: bool, name: str) -> None:
    with _las_errors(name, compress):
        if _seekable(f):
            las.write(f, do_compress=compress)
        else:  # laspy goes back to the header at the end: stage a pipe's output in memory
            buf = _io.BytesIO()
            las.write(buf, do_compress=compress)
            f.write(buf.getvalue())
