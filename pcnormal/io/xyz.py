"""XYZ/TXT: one point per line, ``x y z`` or ``x y z nx ny nz``."""

from __future__ import annotations

from typing import BinaryIO, Optional

import numpy as np

from ..errors import InputError
from .cloud import PointCloud
from .text import _first_data_line, _format_text_rows, _parse_table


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


def _write_xyz(cloud: PointCloud, normals: Optional[np.ndarray], f: BinaryIO) -> None:
    columns = [(cloud.points[:, i], "f8") for i in range(3)]
    if normals is not None:
        columns += [(normals[:, i], "f4") for i in range(3)]
    for chunk in _format_text_rows(columns):
        f.write(chunk)
