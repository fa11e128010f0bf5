"""The training data: the clouds a config names (with a memory check first), the
:class:`TrainingSet` with its per-epoch centre sampler and batch builder, the :class:`BatchLoader`
that builds batches ahead of the step (a thread, or forked worker processes), and the
:class:`ValidationSet`."""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import time
from collections import deque
from dataclasses import dataclass
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..data.meshes import sample_mesh_shapes
from ..data.pcpnet import Shape, load_dataset
from ..errors import InputError
from .config import TrainConfig, draw_end, mesh_seed_at, patch_size_at


#: Peak memory per training point while the set is built (points, normals, kd-tree and the heap
#: the sampling leaves behind): measured 12.7 MB per 100k-point cloud before the trim, 9.5 after.
BYTES_PER_TRAINING_POINT = 130


def available_memory() -> Optional[int]:
    """Bytes the kernel says can be allocated without swapping (Linux MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_memory(n_points: int, what: str, available: Optional[int] = None) -> None:
    """Refuse, with the numbers, a training set that cannot fit: better than being killed by the
    OOM killer after minutes of sampling."""
    available = available_memory() if available is None else available
    need = int(n_points) * BYTES_PER_TRAINING_POINT
    if available is not None and need > available:
        gib = 1 << 30
        raise InputError(f"{what}: {n_points:,} points need about {need / gib:.1f} GiB of memory "
                         f"to train on, {available / gib:.1f} GiB is available (use fewer "
                         f"--stretched-copies, no --density-variants, or fewer meshes)")


def load_training_shapes(config: TrainConfig, epoch: int = 0) -> List[Shape]:
    """Every training cloud named by the config for ``epoch``: PCPNet folders, then mesh folders
    (sampled with :func:`mesh_seed_at`)."""
    from ..data.meshes import clouds_per_mesh, find_meshes

    shapes: List[Shape] = []
    for data_dir, list_file in zip(config.data, config.lists):
        shapes += load_dataset(data_dir, list_file, cache_dir=config.cache_dir)
    clouds = clouds_per_mesh(config.mesh_density_variants, config.mesh_stretched_copies)
    n_meshes = sum(len(find_meshes(m)) for m in config.meshes)
    if n_meshes:
        # The loaded PCPNet clouds already hold their points; their kd-trees are still to come.
        check_memory(n_meshes * clouds * config.mesh_points + sum(len(s) for s in shapes) // 2,
                     f"{n_meshes} meshes x {clouds} clouds")
    for mesh_dir in config.meshes:
        shapes += sample_mesh_shapes(mesh_dir, points=config.mesh_points,
                                     seed=mesh_seed_at(config, epoch),
                                     density_variants=config.mesh_density_variants,
                                     workers=config.loader_workers,
                                     stretched_copies=config.mesh_stretched_copies,
                                     max_stretch=config.mesh_max_stretch)
    names = [s.name for s in shapes]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"training shape {dup!r} comes from two sources; each name must be unique")
    return shapes


class TrainingSet:
    """Clouds with their kd-trees, the per-epoch centre sampler and the batch builder."""

    def __init__(self, shapes: Sequence[Shape], min_points: int = 1):
        from ..neighbours import build_tree

        if not shapes:
            raise InputError("the training set is empty")
        for s in shapes:
            if len(s) < min_points:
                raise InputError(f"training shape {s.name!r} has {len(s)} points, fewer than the "
                                 f"patch size {min_points}")
        # Only the names, normals and kd-trees are kept: an index holds the points (in its own
        # order), so the shapes' own coordinate arrays can be freed once the set is built.
        self.names = [s.name for s in shapes]
        self.normals = [s.normals for s in shapes]
        self.trees = [build_tree(s.points) for s in shapes]
        self.sizes = np.array([len(s) for s in shapes], dtype=np.int64)
        self.ends = np.cumsum(self.sizes)
        self.starts = self.ends - self.sizes
        self.total = int(self.ends[-1])

    def centres_per_epoch(self, per_shape: int) -> int:
        return int(np.minimum(self.sizes, per_shape).sum())

    def epoch_centres(self, epoch: int, seed: int, per_shape: int) -> np.ndarray:
        """Global point ids of epoch ``epoch``'s centres, in training order (a pure function)."""
        rng = np.random.default_rng([int(seed), int(epoch), 0x5A3D])
        return rng.choice(self.total, size=self.centres_per_epoch(per_shape), replace=False)

    def build_batch(self, gids: np.ndarray, patch_size: int,
                    signs: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
        """Patches (B, N, 3) float32 and ground-truth normals (B, 3) float32, PCA frame; with
        ``signs`` (B, 3) each patch's frame axes are flipped by its row (flip augmentation)."""
        from ..estimators.patches import extract_patches, flip_frames

        gids = np.asarray(gids, dtype=np.int64)
        shape_of = np.searchsorted(self.ends, gids, side="right")
        local = gids - self.starts[shape_of]
        pos = np.empty((len(gids), patch_size, 3), np.float32)
        nrm = np.empty((len(gids), 3), np.float32)
        for s in np.unique(shape_of):
            rows = np.flatnonzero(shape_of == s)
            p = extract_patches(None, self.trees[s], local[rows], patch_size=patch_size,
                                normals=self.normals[s], workers=1)
            pos[rows] = p.pos
            nrm[rows] = p.normal
        if signs is not None:
            pos, nrm = flip_frames(pos, signs, nrm)
        return pos, nrm


# The process-pool loader hands each worker the training set once, through fork.
_WORKER_SET: Optional[TrainingSet] = None


def _worker_init(ts: Optional[TrainingSet]) -> None:
    global _WORKER_SET
    if ts is not None:
        _WORKER_SET = ts
    torch.set_num_threads(1)


def _worker_build(gids: np.ndarray, patch_size: int, signs: Optional[np.ndarray]):
    t0 = time.perf_counter()
    pos, nrm = _WORKER_SET.build_batch(gids, patch_size, signs)
    return pos, nrm, time.perf_counter() - t0


@dataclass
class _Task:
    epoch: int
    step: int          # index within the epoch
    gids: np.ndarray
    patch_size: int
    signs: Optional[np.ndarray] = None   # (B, 3) frame flips (augment="flips"), else None

    def shard(self, sel: slice):
        return self.gids[sel], self.patch_size, None if self.signs is None else self.signs[sel]


class BatchLoader:
    """Builds batches ahead of the training step, in order, with at most ``depth`` in flight.

    ``workers == 0`` uses one background thread (scipy's kd-tree queries and numpy release the
    GIL); ``workers > 0`` uses that many forked processes (each inherits the training set).
    """

    def __init__(self, ts: TrainingSet, tasks: Iterator[_Task], workers: int = 0, depth: int = 4,
                 shard: Tuple[int, int] = (0, 1)):
        global _WORKER_SET
        self.ts = ts
        rank, world = shard      # this process builds gids[rank::world] of every batch
        self._sel = slice(rank, None, world)
        self.tasks = tasks
        self.depth = max(1, depth + max(0, workers - 1))
        self.pending: deque = deque()
        if workers > 0:
            _WORKER_SET = ts  # inherited by the forked workers
            ctx = multiprocessing.get_context("fork")
            self.pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                               initializer=_worker_init, initargs=(None,))
            self._submit = lambda t: self.pool.submit(_worker_build, *t.shard(self._sel))
        else:
            self.pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="pcnormal-loader")
            self._submit = lambda t: self.pool.submit(self._thread_build, *t.shard(self._sel))
        self._fill()

    def _thread_build(self, gids, patch_size, signs):
        t0 = time.perf_counter()
        pos, nrm = self.ts.build_batch(gids, patch_size, signs)
        return pos, nrm, time.perf_counter() - t0

    def _fill(self) -> None:
        while len(self.pending) < self.depth:
            task = next(self.tasks, None)
            if task is None:
                return
            self.pending.append((task, self._submit(task)))

    def __iter__(self):
        return self

    def __next__(self):
        if not self.pending:
            raise StopIteration
        task, fut = self.pending.popleft()
        t0 = time.perf_counter()
        pos, nrm, build_s = fut.result()
        wait_s = time.perf_counter() - t0
        self._fill()
        return task, pos, nrm, build_s, wait_s

    def close(self) -> None:
        for _, fut in self.pending:
            fut.cancel()
        self.pending.clear()
        self.pool.shutdown(wait=True, cancel_futures=True)


class ValidationSet:
    """The first K ``.pidx`` points of each validation shape; patches cached per N."""

    def __init__(self, shapes: Sequence[Shape], queries: int, seed: int):
        from ..neighbours import build_tree

        self.shapes = list(shapes)
        self.trees = [build_tree(s.points) for s in self.shapes]
        self.query = []
        for s in self.shapes:
            if s.pidx is not None:
                q = np.asarray(s.pidx[:queries], np.int64)
            else:
                rng = np.random.default_rng([seed, 0x7A1])
                q = np.sort(rng.choice(len(s), size=min(queries, len(s)), replace=False))
            self.query.append(q)
        self._cache: Dict[int, list] = {}

    def patches(self, n: int) -> list:
        from ..estimators.patches import extract_patches

        if n not in self._cache:
            self._cache.clear()  # one N at a time bounds memory
            self._cache[n] = [extract_patches(s.points, t, q, patch_size=n)
                              for s, t, q in zip(self.shapes, self.trees, self.query)]
        return self._cache[n]


def _tasks(ts: TrainingSet, config: TrainConfig, steps_per_epoch: int, epoch: int,
           step: int) -> Iterator[_Task]:
    """Every remaining (epoch, step) batch of this draw of the clouds (the run's, when they are
    drawn once), starting at the resume position."""
    b = config.batch_size
    end = draw_end(config, epoch)
    while epoch < end:
        centres = ts.epoch_centres(epoch, config.seed, config.patches_per_shape)
        n = patch_size_at(config, epoch)
        for k in range(step, steps_per_epoch):
            gids = centres[k * b:(k + 1) * b] if len(centres) >= b else centres
            yield _Task(epoch, k, gids, n, _flip_signs(config, epoch, k, len(gids)))
        epoch, step = epoch + 1, 0


def _flip_signs(config: TrainConfig, epoch: int, step: int, n: int) -> Optional[np.ndarray]:
    """The (n, 3) frame flips of batch (epoch, step) under augment="flips" (a pure function of
    the seed and the position, so a resumed run and every data-parallel rank draw the same)."""
    if config.augment != "flips":
        return None
    from ..estimators.patches import FRAME_FLIPS

    rng = np.random.default_rng([int(config.seed), int(epoch), int(step), 0xF11B5])
    return FRAME_FLIPS[rng.integers(0, len(FRAME_FLIPS), size=n)]
