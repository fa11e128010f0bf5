"""Text tables shared by the text formats (XYZ, ASCII PLY, ASCII PCD): parsing whitespace- or
comma-separated numbers to float64 with messages that name the offending line, and formatting
columns (float64 as shortest round-trip ``repr``, float32 as ``%.9g``, integers, PLY lists)."""

from __future__ import annotations

import io as _io
import warnings
from typing import Iterator, Optional

import numpy as np

from ..errors import InputError
from .files import _one_line

_TEXT_CHUNK_ROWS = 100_000


def _text_kind(dt: np.dtype) -> str:
    if dt.kind == "f":
        return "f8" if dt.itemsize == 8 else "f4"
    return "int"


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


def _format_text_rows(columns, sep: str = " ") -> Iterator[bytes]:
    """Yield encoded text rows, in chunks, for columns of (values (P,), kind) with kind
    ``"f8"`` (shortest round-trip repr), ``"f4"`` (%.9g), ``"int"`` or ``"list"`` (an object
    array of 1-d arrays, written PLY-style as ``len v0 v1 ...``), separated by ``sep``."""
    if not columns:
        return
    n = len(columns[0][0])
    fmt = sep.join({"f8": "%r", "f4": "%.9g", "int": "%d", "list": "%s"}[k] for _, k in columns)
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
