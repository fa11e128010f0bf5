"""PCD (PCL's format): ``DATA ascii``, ``binary`` and ``binary_compressed`` in (LZF through
liblzf, the python-neo-lzf dependency; fields stored column by column); binary or ASCII out."""

from __future__ import annotations

import warnings
from typing import BinaryIO, Optional

import numpy as np

from ..errors import InputError
from .cloud import PointCloud, _native, _normals_from, _pack_ply_colour, _with_normals
from .text import _format_text_rows, _parse_table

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


# LZF's densest token is a 3-byte back reference that copies 264 bytes
_LZF_MAX_RATIO = 88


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
    if raw_size > _LZF_MAX_RATIO * compressed_size:
        # checked before the output buffer is allocated: a corrupt header cannot ask for GBs
        raise InputError(
            f"{name}: corrupt binary_compressed data ({compressed_size} compressed bytes cannot "
            f"hold {raw_size})"
        )
    body = payload[8:8 + compressed_size]
    if len(body) < compressed_size:
        raise InputError(
            f"{name}: truncated binary_compressed data ({len(body)} of {compressed_size} bytes)"
        )
    try:
        raw = lzf_decompress(body, raw_size)
    except ImportError:
        raise InputError(f"{name}: binary_compressed PCD needs the lzf module "
                         "(pip install python-neo-lzf)") from None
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


def lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Decompress a raw LZF stream (liblzf's format, as in PCD ``binary_compressed``) through
    liblzf itself (the ``lzf`` module of the python-neo-lzf dependency).

    Raises ValueError if the stream is corrupt or does not give exactly ``out_len`` bytes.
    """
    import lzf

    data = data if isinstance(data, bytes) else bytes(data)   # lzf takes bytes only
    if out_len <= 0 or not data:
        if out_len == 0 and not data:
            return b""
        raise ValueError(f"decompressed 0 bytes, expected {out_len}")
    try:
        out = lzf.decompress(data, out_len)
    except ValueError:
        raise ValueError("not a valid LZF stream") from None
    if out is None:
        raise ValueError("output longer than declared")
    if len(out) != out_len:
        raise ValueError(f"decompressed {len(out)} bytes, expected {out_len}")
    return out


def _pcd_output_columns(cloud: PointCloud, normals: Optional[np.ndarray]):
    """(name, values, dtype) columns for PCD output; values are (P,) or (P, count)."""
    columns: list[tuple[str, np.ndarray]] = []
    props = cloud.properties
    if props is None:
        columns = [(c, cloud.points[:, i]) for i, c in enumerate("xyz")]
    else:
        colour = _pack_ply_colour(props) if cloud.fmt in ("ply", "xyz") else None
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
