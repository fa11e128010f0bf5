"""The user cache folder: where pcnormal keeps what it learns about this machine between runs.

One rule, :func:`cache_dir`, for everything kept there (measured network rates in
:mod:`pcnormal.estimators.rates`; compiled artefacts). Nothing in it is needed for a correct result:
every reader treats a missing, unreadable or corrupt entry as absent, and every writer ignores a
failure to write.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir"]


def cache_dir() -> Path:
    """``$PCNORMAL_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/pcnormal``, else
    ``~/.cache/pcnormal``. Read at each call (not created here: writers create it)."""
    own = os.environ.get("PCNORMAL_CACHE_DIR")
    if own:
        return Path(own).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and Path(xdg).is_absolute():          # the XDG spec: a relative value is ignored
        return Path(xdg) / "pcnormal"
    return Path.home() / ".cache" / "pcnormal"
