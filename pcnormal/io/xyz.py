"""XYZ/TXT/CSV/ASC/PTS: one point per line, ``x y z`` first, then any other columns.

The columns are named by a header line where the file has one (its first data line, when a token
of it is not a number; CloudCompare's leading ``//`` is dropped): ``x y z`` (any case) are the
coordinates, wherever they stand (else the first three columns), ``nx ny nz`` or ``normal_x
normal_y normal_z`` the normals, ``r g b`` / ``red green blue`` colour (as uchar where every value
is an integer in 0-255). Without a header, the first three columns are ``x y z`` and the first
three consecutive columns after them whose every row is a unit vector are the normals (so
``x y z r g b`` keeps its colours, and ``x y z nx ny nz`` reads as before); every other column is
a property ``column_J`` (J its 1-based place). A first line holding one integer, the number of
points that follow (Leica PTS), is skipped. The properties are kept: a text output of a text
source with a header or more columns writes every column back in its place (the normals replaced
where the source had them, else appended), with the source's header, separator and count line;
PLY, PCD and LAS outputs take them as per-point properties. Commas separate the columns of a
``.csv`` output; another text output has the source's separator where it writes the source's
columns back, else spaces.
"""

from __future__ import annotations

import re
from typing import BinaryIO, Optional

import numpy as np

from ..errors import InputError
from .cloud import PointCloud
from .text import _first_data_line, _format_text_rows, _parse_table

#: Header names of normals (lower case), each triple in x, y, z order.
_NORMAL_HEADERS = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"),
                   ("normalx", "normaly", "normalz"))
_COLOUR_HEADERS = (("r", "g", "b"), ("red", "green", "blue"))
#: How far from 1 a text normal's length may be (normals printed to 3 decimals err by under
#: 1e-3; colours and intensities are nowhere near unit length on every row).
UNIT_TOLERANCE = 1e-2


def _tokens(line: str, delimiter: Optional[str]) -> list:
    line = line.split("#", 1)[0].strip()
    return [t.strip() for t in line.split(delimiter)] if delimiter else line.split()


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_xyz(data: bytes, name: str) -> PointCloud:
    text = data.decode("latin-1")
    lines = text.splitlines()
    first = _first_data_line(lines)
    if first is None:
        raise InputError(f"{name}: no points (only comments or blank lines)")
    head = lines[first].split("#", 1)[0]
    delimiter = "," if "," in head else None
    tokens = _tokens(head, delimiter)
    header, slashes = None, False
    skip = 0                                    # lines before the table
    if not all(_is_number(t) for t in tokens):
        header = [t.strip().strip('"').strip("'") for t in tokens]
        slashes = header[0].startswith("//")
        header[0] = header[0].lstrip("/").strip()
        skip = first + 1
    elif len(tokens) == 1 and re.fullmatch(r"\d+", tokens[0]):
        skip = first + 1                        # PTS: the count of the points that follow
    rest = lines[skip:]
    if _first_data_line(rest) is None:
        raise InputError(f"{name}: no points (only a header, comments or blank lines)")
    table = _parse_table(text if skip == 0 else "\n".join(rest), rest, name,
                         delimiter=delimiter,
                         ncols=None if header is None else len(header), line_offset=skip)
    ncols = table.shape[1]
    if ncols < 3:
        raise InputError(f"{name}: line {skip + _first_data_line(rest) + 1} has {ncols} "
                         f"column{'s' if ncols != 1 else ''}; expected at least 3 (x y z)")
    coords, normal_cols, names = _columns(table, header)
    points = np.ascontiguousarray(table[:, coords])
    normals = None if normal_cols is None else np.ascontiguousarray(table[:, normal_cols])
    meta = {"xyz_header": header, "xyz_delimiter": delimiter,
            "xyz_header_slashes": slashes,
            "xyz_count_line": skip > 0 and header is None}
    plain = ncols == 3 or (ncols == 6 and normal_cols == [3, 4, 5])
    props = None if plain and header is None else _properties(table, names)
    return PointCloud(points, normals, props, "xyz", None, meta)


def _columns(table: np.ndarray, header: Optional[list]):
    """The coordinates' and normals' column indices, and every column's property name."""
    ncols = table.shape[1]
    lower = None if header is None else [h.lower() for h in header]
    coords = [0, 1, 2]
    if lower is not None and all(c in lower for c in "xyz"):
        coords = [lower.index(c) for c in "xyz"]
    normal_cols = None
    if lower is not None:
        for triple in _NORMAL_HEADERS:
            if all(c in lower for c in triple):
                normal_cols = [lower.index(c) for c in triple]
                break
    else:
        for j in range(3, ncols - 2):
            length = np.linalg.norm(table[:, j:j + 3], axis=1)
            if np.all(np.abs(length - 1.0) <= UNIT_TOLERANCE):
                normal_cols = [j, j + 1, j + 2]
                break
    names = [f"column_{j + 1}" for j in range(ncols)] if header is None else \
        [re.sub(r"\W", "_", h) or f"column_{j + 1}" for j, h in enumerate(header)]
    for c, j in zip("xyz", coords):
        names[j] = c
    for c, j in zip(("nx", "ny", "nz"), normal_cols or []):
        names[j] = c
    if lower is not None:
        for triple in _COLOUR_HEADERS:
            if all(c in lower for c in triple):
                cols = [lower.index(c) for c in triple]
                if _bytes(table[:, cols]):
                    for c, j in zip(("red", "green", "blue"), cols):
                        names[j] = c
                break
    seen: dict = {}
    for j, n in enumerate(names):           # unique names: a second "a" becomes "a_2"
        seen[n] = seen.get(n, 0) + 1
        if seen[n] > 1:
            names[j] = f"{n}_{seen[n]}"
    return coords, normal_cols, names


def _bytes(values: np.ndarray) -> bool:
    return bool(np.all((values >= 0) & (values <= 255) & (values == np.round(values))))


def _properties(table: np.ndarray, names: list) -> np.ndarray:
    """The columns as a structured array: colour as uchar, other integer-valued columns as
    int32 where they fit, the rest float64 (the coordinates and normals always)."""
    dtypes = []
    for j, n in enumerate(names):
        col = table[:, j]
        if n in ("red", "green", "blue"):
            dtypes.append((n, "u1"))
        elif n not in ("x", "y", "z", "nx", "ny", "nz") and np.all(np.isfinite(col)) and \
                np.all(col == np.round(col)) and np.all(np.abs(col) < 2**31):
            dtypes.append((n, "i4"))
        else:
            dtypes.append((n, "f8"))
    props = np.empty(len(table), dtype=dtypes)
    for j, n in enumerate(names):
        props[n] = table[:, j]
    return props


def _write_xyz(cloud: PointCloud, normals: Optional[np.ndarray], f: BinaryIO,
               delimiter: Optional[str] = None) -> None:
    """``x y z [nx ny nz]``, or for a text source with a header or more columns every column in
    its place; ``delimiter`` (None: such a source's, else a space) separates them."""
    meta = cloud.meta if cloud.fmt == "xyz" else {}
    props = cloud.properties if cloud.fmt == "xyz" else None
    sep = delimiter or (props is not None and meta.get("xyz_delimiter")) or " "
    header = meta.get("xyz_header") if props is not None else None
    if props is None:
        columns = [(cloud.points[:, i], "f8") for i in range(3)]
        if normals is not None:
            columns += [(normals[:, i], "f4") for i in range(3)]
    else:
        columns, titles, placed = [], [], False
        for j, n in enumerate(props.dtype.names):
            title = header[j] if header else n
            if n in ("x", "y", "z"):
                columns.append((cloud.points[:, "xyz".index(n)], "f8"))
            elif n in ("nx", "ny", "nz"):
                if normals is None:
                    continue
                columns.append((normals[:, ("nx", "ny", "nz").index(n)], "f4"))
                placed = True
            else:
                columns.append((props[n], "f8" if props.dtype[n].kind == "f" else "int"))
            titles.append(title)
        if normals is not None and not placed:
            columns += [(normals[:, i], "f4") for i in range(3)]
            titles += ["nx", "ny", "nz"]
    if header:
        f.write((("//" if meta.get("xyz_header_slashes") else "") + sep.join(titles)
                 + "\n").encode("latin-1"))
    elif meta.get("xyz_count_line"):
        f.write(f"{len(cloud)}\n".encode("ascii"))
    for chunk in _format_text_rows(columns, sep):
        f.write(chunk)
