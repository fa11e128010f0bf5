"""Query indices: 0-based point indices, one per line (PCPNet ``.pidx``)."""

from __future__ import annotations

import re

import numpy as np

from ..errors import InputError
from .files import PathLike, _open_input, _read_all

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
