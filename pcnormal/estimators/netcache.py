"""Network normals kept on disk per cloud, so that repeated runs compute each patch once.

A benchmark that scores several settings of the whole-cloud pipeline (``--quality``, query
counts, design variants) on the same clouds asks the network for largely the same points each
time. :class:`NetworkCache` wraps the network call: it answers the points an earlier run
computed from its file and runs the network only at the rest, then adds them to the file.

An entry is valid only for the cloud and the network it was made with: the file records a hash
of the points and a key (weights file contents, variant, precision, views); a file whose hash or
key differs, or that cannot be read, counts as empty and is replaced on the next write. A patch's
normal is the one its first run gave (up to the last bits of the batch it ran in, the same
normal). Writes are atomic (a temporary file, then a rename) and a failed write loses only the
reuse, never the answer.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Callable, Optional

import numpy as np

__all__ = ["NetworkCache", "file_digest", "points_digest"]

FORMAT = "pcnormal-network-cache"
VERSION = 1

Network = Callable[..., np.ndarray]


def points_digest(points: np.ndarray) -> str:
    """SHA-256 of the coordinates (as float64, C order): the cloud a cache file belongs to."""
    a = np.ascontiguousarray(points, dtype=np.float64)
    return hashlib.sha256(memoryview(a).cast("B")).hexdigest()


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes (a weights file: the network a cache file belongs to), read
    once per version of the file (path, size and modification time) in this process."""
    st = Path(path).stat()
    return _digest(str(Path(path).resolve()), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _digest(path: str, mtime_ns: int, size: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class NetworkCache:
    """Unit normals of one cloud's points from one network, read from and added to ``path``.

    ``key`` names the network (any JSON-able mapping: weights digest, variant, precision,
    views); ``points`` the cloud. Call :meth:`wrap` on the network function
    ``network(idx, bar=None) -> (len(idx), 3)`` to get one with the same signature that
    computes only what the file lacks. ``computed`` counts the patches run through it.
    """

    def __init__(self, path: str | Path, points: np.ndarray, key: dict):
        self.path = Path(path)
        self.n = len(points)
        self.tag = json.dumps({"format": FORMAT, "version": VERSION, "points": self.n,
                               "digest": points_digest(points), "key": key}, sort_keys=True)
        self.normals = np.full((self.n, 3), np.nan)
        self.computed = 0
        self._load()

    def _load(self) -> None:
        try:
            with np.load(self.path, allow_pickle=False) as z:
                if str(z["tag"]) != self.tag:
                    return
                idx, nrm = z["idx"], z["nrm"]
                if (idx.ndim != 1 or nrm.shape != (len(idx), 3)
                        or (len(idx) and (idx.min() < 0 or idx.max() >= self.n))):
                    return
                self.normals[idx] = nrm
        except (OSError, ValueError, KeyError, EOFError):
            return                                     # absent, unreadable or corrupt: empty

    def _save(self) -> None:
        have = np.flatnonzero(~np.isnan(self.normals[:, 0]))
        tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                np.savez(f, tag=np.array(self.tag), idx=have, nrm=self.normals[have])
            os.replace(tmp, self.path)
        except OSError:
            try:
                tmp.unlink()
            except OSError:
                pass

    @property
    def known(self) -> int:
        """How many of the cloud's points have a normal in the cache."""
        return int(np.count_nonzero(~np.isnan(self.normals[:, 0])))

    def wrap(self, network: Network) -> Network:
        """``network`` answered from the cache where it can; ``idx=None`` means every point."""

        def cached(idx: Optional[np.ndarray], bar=None) -> np.ndarray:
            want = (np.arange(self.n, dtype=np.int64) if idx is None
                    else np.asarray(idx, dtype=np.int64))
            lacking = np.isnan(self.normals[want, 0])
            missing = np.unique(want[lacking])
            if bar is not None and not lacking.all():
                bar(int(np.count_nonzero(~lacking)))       # answered from the file
            if len(missing):
                self.normals[missing] = network(missing, bar)
                self.computed += len(missing)
                self._save()
            return self.normals[want].copy()

        return cached
