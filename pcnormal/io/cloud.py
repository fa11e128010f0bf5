"""The point cloud and its property contract: normal names, subsetting, colours across formats.

A :class:`PointCloud` holds the coordinates and normals as float64 plus everything a writer needs
to put every other property back (``properties``, ``meta``). The helpers here are what more than
one format agrees on: where normals live in a record (``nx ny nz`` or ``normal_x normal_y
normal_z``), how PLY's ``red green blue [alpha]`` and PCD's packed ``rgb``/``rgba`` convert into
each other, and which PLY elements index vertices (dropped by a subset).

The contract imports no format. A format that keeps its own per-point record in ``meta`` (LAS:
the laspy record, so that a tile can be written back exactly) registers a :class:`SourceRecord`
for its ``fmt``: how to build ``properties`` from it on first access and how a subset carries it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

_NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))
_ALL_NORMAL_NAMES = frozenset(n for names in _NORMAL_NAMES for n in names)
# PLY elements whose data refers to vertex indices; they are dropped when a cloud is subset.
_VERTEX_INDEXING_ELEMENTS = frozenset({"face", "edge", "tristrips", "tristrip"})


@dataclass(frozen=True)
class SourceRecord:
    """What a format that keeps its own per-point record in ``PointCloud.meta`` tells the cloud.

    ``properties(cloud)`` builds the cloud's ``properties`` from that record (called on first
    access, when none were given); ``take(meta, idx)`` returns the metadata of the subset at
    ``idx`` (a copy of ``meta`` whose record holds just those points).
    """

    properties: Callable[["PointCloud"], Optional[np.ndarray]]
    take: Callable[[dict, np.ndarray], dict]


_SOURCE_RECORDS: dict[str, SourceRecord] = {}


def register_source_record(fmt: str, record: SourceRecord) -> None:
    """Let clouds of format ``fmt`` build their properties and subsets from their own record."""
    _SOURCE_RECORDS[fmt] = record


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
        record = _SOURCE_RECORDS.get(self.fmt) if self._properties is None else None
        if record is not None:
            self._properties = record.properties(self)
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

    @property
    def frame(self) -> Optional[tuple[int, int]]:
        """``(width, height)`` of an organised PCD cloud (a depth camera's pixel grid, row by
        row), else None."""
        return self.meta.get("pcd_organised") if self.fmt == "pcd" else None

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
            record = _SOURCE_RECORDS.get(self.fmt)
            if record is not None:
                meta = record.take(meta, idx)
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


def _native(arr: np.ndarray) -> np.ndarray:
    """A copy of a structured array in native byte order (and a plain, writable ndarray)."""
    return np.array(arr, dtype=arr.dtype.newbyteorder("="))


def _normals_from(props: np.ndarray) -> Optional[np.ndarray]:
    names = props.dtype.names or ()
    for triple in _NORMAL_NAMES:
        if all(n in names and props.dtype[n].shape == () for n in triple):
            return np.column_stack([props[n].astype(np.float64) for n in triple])
    return None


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
