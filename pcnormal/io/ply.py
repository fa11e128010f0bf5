"""PLY through plyfile: ASCII, binary little- and big-endian; every element, property, comment
and obj_info kept."""

from __future__ import annotations

import tempfile
from typing import BinaryIO, Optional

import numpy as np

from ..errors import InputError
from .cloud import PointCloud, _native, _normals_from, _unpack_pcd_colour, _with_normals
from .files import _has_fileno, _one_line
from .text import _format_text_rows, _text_kind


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


def ply_faces(cloud: PointCloud) -> Optional[list]:
    """The polygons (vertex index arrays) of a PLY cloud's ``face`` element, or None where it
    has none (a point cloud)."""
    if cloud.fmt != "ply":
        return None
    for element in cloud.meta.get("ply_elements", []):
        if element is not None and element.name == "face" and element.count > 0:
            names = element.data.dtype.names or ()
            prop = next((p for p in ("vertex_indices", "vertex_index") if p in names), None)
            if prop is not None:
                return list(element.data[prop])
    return None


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
