"""Training MambaH-Fit: sampler, background patch loader, checkpoints, exact resume, logs.

The defaults of :class:`TrainConfig` are the paper's recipe (spec section 1): batch 100, Adam at
lr 5e-4 without weight decay, 900 epochs, lr × 0.2 at epochs 200/400/600/800 with a floor of 1e-6,
N = 700, seed 2022, no gradient clipping, and every epoch 1000 patch centres per shape on average,
drawn uniformly without replacement from the union of all points of all shapes. No augmentation
(HSurf-Net's choice); ``augment="flips"`` is this project's option for view averaging at inference.

How a run is laid out (``RUN_DIR``)::

    config.json        the TrainConfig of the latest start or resume
    log.jsonl          one JSON record per line: "start", "train" (every ``log_every`` steps),
                       "epoch" (mean loss, validation RMSE), "checkpoint", "resume", "stop"
    checkpoint.pt      model, optimiser, schedule, position (epoch, step in epoch), RNG states,
                       config; written atomically; loads with ``torch.load(weights_only=True)``
    model.safetensors  the weights alone, via :func:`pcnormal.models.save_weights`
    curve.png          loss / lr / validation curves (only when matplotlib is installed)

Exact resume: the centres of epoch ``e`` are a pure function of ``(seed, e)``, the clouds sampled
from meshes of ``(mesh_seed, e // mesh_redraw)`` (:func:`mesh_seed_at`), patch building is
deterministic, and the checkpoint holds everything else, so ``--resume`` continues with the very
step the uninterrupted run would have taken next. A run that draws new clouds (``mesh_redraw``)
loads them at the draw's first epoch and, with ``processes > 1``, forks its ranks anew for them.

Library code prints nothing: pass ``progress``, a callable that receives every log record (a dict
with a ``"kind"`` key) plus a ``{"kind": "step", ...}`` record after every step, to drive a display.
"""
from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import gc
import json
import math
import multiprocessing
import os
import random
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .datasets import Shape, load_dataset, sample_mesh_shapes
from .errors import InputError
from .heap import keep_freed_memory, release_free_memory
from .parallel import DataParallel, apply_step, fork_group
from .runlog import LOG, ProgressFn, RunLog, atomic_write_text, plot_curve, read_log
from .threads import cpu_flags, network_threads

__all__ = ["TrainConfig", "TrainResult", "train", "train_from_args", "resume_config",
           "parse_patch_schedule", "lr_at", "mesh_seed_at", "draw_end", "patch_size_at",
           "TrainingSet", "load_checkpoint",
           "CHECKPOINT", "WEIGHTS", "LOG", "CONFIG", "export_run_weights", "export_weights",
           "read_log", "plot_curve"]

CHECKPOINT = "checkpoint.pt"
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
CHECKPOINT_FORMAT = "pcnormal-train-checkpoint"
CHECKPOINT_VERSION = 1


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

#: How a training step runs: "reference" is the plain eager model (the spec's maths, as written);
#: "fast" is pcnormal.fastpath's restructured step (same maths, C++ kernels, fewer copies);
#: "compiled" is that step under torch.compile (about 2x the reference on this CPU, after a
#: one-off compile of ~1 min per patch size). "auto": "compiled" on the CPU, "reference" on CUDA
#: (where mamba_ssm's fused kernels serve the reference model).
TRAIN_STEPS = ("auto", "reference", "fast", "compiled")
AUGMENTS = ("none", "flips")


@dataclass
class TrainConfig:
    """Every knob of a training run; the defaults reproduce the paper's recipe."""

    # --- data ------------------------------------------------------------------------------------
    data: List[str] = field(default_factory=list)      # PCPNet-layout folders ...
    lists: List[str] = field(default_factory=list)     # ... and one list file for each
    # mesh folders sampled in memory like make-dataset
    meshes: List[str] = field(default_factory=list)
    mesh_points: int = 100_000                         # points per cloud sampled from a mesh
    mesh_seed: int = 0                                 # make-dataset's --seed for those
    mesh_density_variants: bool = False                # also the two varying-density copies
    mesh_stretched_copies: int = 0                     # K randomly stretched copies of each mesh
    mesh_max_stretch: float = 1.5                      # ... up to this factor along each axis
    # draw the mesh clouds anew every this many epochs (0: one draw for the whole run); see
    # mesh_seed_at
    mesh_redraw: int = 0
    # optional parse cache (never the data folders)
    cache_dir: Optional[str] = None
    # --- model -----------------------------------------------------------------------------------
    model: str = "ours-l"                              # "ours" | "ours-l"
    model_overrides: Dict[str, Any] = field(default_factory=dict)
    init_weights: Optional[str] = None                 # start a new run from this weights file
    # --- recipe ----------------------------------------------------------------------------------
    epochs: int = 900
    patches_per_shape: int = 1000                      # centres per epoch: sum_s min(this, |s|)
    batch_size: int = 100
    lr: float = 5e-4
    weight_decay: float = 0.0
    milestones: List[int] = field(default_factory=lambda: [200, 400, 600, 800])
    gamma: float = 0.2
    lr_floor: float = 1e-6                             # 5e-4·0.2⁴ = 8e-7 is raised to 1e-6
    patch_size: int = 700                              # N (and the model's inference N)
    patch_schedule: Optional[str] = None               # "epoch:N,...", e.g. "0:256,30:448,60:700"
    seed: int = 2022
    # "none" (the paper: no augmentation) | "flips": each patch's frame x/y axes flipped at random
    # (patches.FRAME_FLIPS)
    augment: str = "none"
    # --- run control -----------------------------------------------------------------------------
    out: str = "runs/train"
    resume: Optional[str] = None                       # RUN_DIR to continue (set by resume_config)
    # stop cleanly (with a checkpoint) before this
    max_minutes: Optional[float] = None
    # stop after this many steps in this invocation
    max_steps: Optional[int] = None
    device: str = "auto"                               # "auto" | "cpu" | "cuda" | "cuda:1" ...
    precision: str = "auto"                            # "auto" | "fp32" | "bf16"
    train_step: str = "auto"                           # "auto" | "reference" | "fast" | "compiled"
    # torch intra-op threads (None: the free cores; exactly 1 when processes > 1)
    num_threads: Optional[int] = None
    # data-parallel processes (CPU; see parallel.py)
    processes: int = 1
    loader_workers: int = 0                            # 0: one background thread; n: n processes
    prefetch: int = 4                                  # batches built ahead of the step
    checkpoint_minutes: float = 10.0                   # wall-clock checkpoint interval
    log_every: int = 10                                # steps per "train" log record
    # --- validation ------------------------------------------------------------------------------
    val_data: Optional[str] = None
    val_list: Optional[str] = None
    val_queries: int = 500                             # first K .pidx points of each shape
    val_every: int = 1                                 # epochs
    val_patch_size: Optional[int] = None               # None: the epoch's training N
    val_batch_size: Optional[int] = None               # None: batch_size

    def __post_init__(self) -> None:
        self.data = [str(d) for d in _as_list(self.data)]
        self.lists = [str(x) for x in _as_list(self.lists)]
        self.meshes = [str(m) for m in _as_list(self.meshes)]
        self.milestones = sorted(int(m) for m in _as_list(self.milestones))
        self.model_overrides = dict(self.model_overrides or {})

    def validate(self) -> None:
        """Raise :class:`InputError` for an unusable combination of settings."""
        if len(self.data) != len(self.lists):
            raise InputError(f"give one --list per --data folder ({len(self.data)} folders, "
                             f"{len(self.lists)} lists)")
        if not self.data and not self.meshes:
            raise InputError("no training data: give --data DIR --list FILE (or a mesh folder)")
        for name, value, lo in (("epochs", self.epochs, 1), ("batch-size", self.batch_size, 1),
                                ("patches-per-shape", self.patches_per_shape, 1),
                                ("log-every", self.log_every, 1), ("val-every", self.val_every, 1),
                                ("prefetch", self.prefetch, 1),
                                ("val-queries", self.val_queries, 1),
                                ("loader-workers", self.loader_workers, 0),
                                ("processes", self.processes, 1),
                                ("stretched-copies", self.mesh_stretched_copies, 0),
                                ("mesh-redraw", self.mesh_redraw, 0)):
            if int(value) != value or value < lo:
                raise InputError(f"--{name} must be an integer >= {lo}, got {value}")
        if not (self.mesh_max_stretch >= 1 and math.isfinite(self.mesh_max_stretch)):
            raise InputError(f"--max-stretch must be >= 1, got {self.mesh_max_stretch}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise InputError(f"--lr must be positive, got {self.lr}")
        if self.weight_decay < 0:
            raise InputError(f"--weight-decay must be >= 0, got {self.weight_decay}")
        if not 0 < self.gamma <= 1:
            raise InputError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.augment not in AUGMENTS:
            raise InputError(f"--augment must be one of {', '.join(AUGMENTS)}, "
                             f"got {self.augment!r}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise InputError(f"--precision must be auto, fp32 or bf16, got {self.precision!r}")
        if self.train_step not in TRAIN_STEPS:
            raise InputError(f"--train-step must be one of {', '.join(TRAIN_STEPS)}, "
                             f"got {self.train_step!r}")
        if not (self.device in ("auto", "cpu") or self.device.startswith("cuda")):
            raise InputError(f"--device must be auto, cpu or cuda[:i], got {self.device!r}")
        if self.processes > 1 and self.batch_size < self.processes:
            raise InputError(f"--batch-size ({self.batch_size}) must be at least --processes "
                             f"({self.processes}): every process trains on a share of each batch")
        if self.processes > 1 and self.num_threads not in (None, 1):
            raise InputError(f"--processes {self.processes} runs one thread per process (OpenMP "
                             f"thread pools do not survive the fork); drop --threads "
                             f"{self.num_threads} or use --processes 1")
        if self.processes > 1 and not hasattr(os, "fork"):
            raise InputError("--processes > 1 needs os.fork (Linux or macOS)")
        if self.processes > 1 and self.device not in ("auto", "cpu"):
            raise InputError(f"--processes > 1 trains on the CPU; it cannot be combined with "
                             f"--device {self.device}")
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise InputError(f"--max-minutes must be positive, got {self.max_minutes}")
        if self.checkpoint_minutes <= 0:
            raise InputError(f"checkpoint interval must be positive, got {self.checkpoint_minutes}")
        if self.init_weights is not None and self.resume is None \
                and not Path(self.init_weights).is_file():
            raise InputError(f"{self.init_weights}: --init weights file not found")
        if (self.val_data is None) != (self.val_list is None):
            raise InputError("give --val and --val-list together")
        for n in [self.patch_size, self.val_patch_size] + [n for _, n in self.schedule()]:
            if n is not None:
                _check_patch_size(n, "patch size")

    def schedule(self) -> List[Tuple[int, int]]:
        """The patch-size schedule as sorted (first epoch, N) pairs; always starts at epoch 0."""
        if not self.patch_schedule:
            return [(0, int(self.patch_size))]
        return parse_patch_schedule(self.patch_schedule)

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown training option(s): {', '.join(unknown)}")
        return cls(**d)


def _as_list(x) -> list:
    if x is None:
        return []
    if isinstance(x, (str, os.PathLike, int)):
        return [x]
    return list(x)


def _check_patch_size(n, what: str) -> None:
    if int(n) != n or n < 20 or n % 4:
        raise InputError(f"{what} N must be a multiple of 4 and at least 20, got {n}")


def parse_patch_schedule(text: str) -> List[Tuple[int, int]]:
    """``"0:256,30:448,60:700"`` → ``[(0, 256), (30, 448), (60, 700)]`` (epoch → N from then on).

    Epochs are 0-based; the first entry must start at epoch 0.
    """
    pairs = []
    for item in str(text).replace(" ", "").split(","):
        if not item:
            continue
        try:
            e, n = item.split(":")
            pairs.append((int(e), int(n)))
        except ValueError:
            raise InputError(f"--patch-schedule: {item!r} is not EPOCH:N "
                             f"(e.g. 0:256,30:700)") from None
    if not pairs:
        raise InputError("--patch-schedule is empty")
    pairs.sort()
    if pairs[0][0] != 0:
        raise InputError("--patch-schedule must start at epoch 0 (e.g. 0:256,30:700)")
    if len({e for e, _ in pairs}) != len(pairs):
        raise InputError("--patch-schedule names an epoch twice")
    for _, n in pairs:
        _check_patch_size(n, "--patch-schedule")
    return pairs


def patch_size_at(config: TrainConfig, epoch: int) -> int:
    """N used for the patches of ``epoch`` (0-based)."""
    n = None
    for start, size in config.schedule():
        if epoch >= start:
            n = size
    return int(n)


def mesh_seed_at(config: TrainConfig, epoch: int) -> int:
    """make-dataset's ``--seed`` for the mesh clouds trained on in ``epoch``.

    Draw ``d = epoch // mesh_redraw`` (always 0 when ``mesh_redraw`` is 0): draw 0 uses
    ``mesh_seed`` itself, so a run that redraws starts on the very clouds of one that does not;
    a later draw uses a 31-bit seed derived from ``(mesh_seed, d)``. A pure function of the config
    and the epoch, so a resumed run trains on the clouds the uninterrupted one would have.
    """
    draw = epoch // config.mesh_redraw if config.mesh_redraw else 0
    if draw == 0:
        return config.mesh_seed
    entropy = np.random.SeedSequence([config.mesh_seed, _REDRAW_TAG, draw])
    return int(entropy.generate_state(1)[0] & 0x7FFFFFFF)


_REDRAW_TAG = 0x72647277   # "rdrw": keeps the derived seeds apart from other uses of mesh_seed


def draw_end(config: TrainConfig, epoch: int) -> int:
    """The first epoch after ``epoch`` that trains on a new draw of the mesh clouds, or the
    run's end (``config.epochs``) if none comes before it."""
    if not (config.mesh_redraw and config.meshes):
        return config.epochs
    return min(config.epochs, (epoch // config.mesh_redraw + 1) * config.mesh_redraw)


def lr_at(config: TrainConfig, epoch: int) -> float:
    """Learning rate of ``epoch`` (0-based): lr·γ^(milestones passed), floored at ``lr_floor``.

    As in PyTorch's MultiStepLR, the decay at milestone m applies from epoch m on.  The floor
    only limits decay: an initial lr below the floor is kept.
    """
    k = sum(1 for m in config.milestones if epoch >= m)
    lr = config.lr * config.gamma ** k
    return max(lr, min(config.lr_floor, config.lr)) if k else config.lr


# ---------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------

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
    from .datasets import clouds_per_mesh, find_meshes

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
        from .neighbours import build_tree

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
        from .patches import extract_patches, flip_frames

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
        from .neighbours import build_tree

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
        from .patches import extract_patches

        if n not in self._cache:
            self._cache.clear()  # one N at a time bounds memory
            self._cache[n] = [extract_patches(s.points, t, q, patch_size=n)
                              for s, t, q in zip(self.shapes, self.trees, self.query)]
        return self._cache[n]


# ---------------------------------------------------------------------------------------------
# Devices, precision, RNG
# ---------------------------------------------------------------------------------------------

def cpu_has_amx() -> bool:
    """Whether this CPU has AMX bf16 tiles (Linux /proc/cpuinfo); False when unknown."""
    return "amx_bf16" in cpu_flags()


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available (use --device cpu)")
    return dev


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto``: bf16 on CUDA devices with bf16 support and on CPUs with AMX, else fp32."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_amx() else "fp32"


def _autocast(device: torch.device, precision: str):
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _rng_state() -> Dict[str, Any]:
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"python": list(_to_lists(random.getstate())),
             "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)),
                       "pos": int(pos), "has_gauss": int(has_gauss),
                       "cached_gaussian": float(cached)},
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _to_lists(x):
    return [_to_lists(v) for v in x] if isinstance(x, (tuple, list)) else x


def _to_tuples(x):
    return tuple(_to_tuples(v) for v in x) if isinstance(x, list) else x


def _set_rng_state(state: Dict[str, Any]) -> None:
    random.setstate(_to_tuples(state["python"]))
    npst = state["numpy"]
    np.random.set_state((npst["kind"], npst["keys"].numpy().astype(np.uint32), npst["pos"],
                         npst["has_gauss"], npst["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        with contextlib.suppress(Exception):
            torch.cuda.set_rng_state_all(state["cuda"])


# ---------------------------------------------------------------------------------------------
# Checkpoints and weights (the log: pcnormal.runlog)
# ---------------------------------------------------------------------------------------------

def atomic_torch_save(obj, path: Path) -> None:
    """``torch.save`` through a temporary file, fsync and a rename: never a half-written file."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def load_checkpoint(path, map_location="cpu") -> Dict[str, Any]:
    """Read a training checkpoint (``RUN_DIR`` or the ``.pt`` file) with ``weights_only=True``."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    if not path.is_file():
        raise InputError(f"{path}: no training checkpoint here")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling/IO failure is a bad checkpoint
        raise InputError(f"{path}: not a readable training checkpoint ({err})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not a pcnormal training checkpoint")
    if ckpt.get("version", 0) > CHECKPOINT_VERSION:
        raise InputError(f"{path}: checkpoint version {ckpt['version']} "
                         f"is newer than this pcnormal")
    return ckpt


def _weights_metadata(config: TrainConfig, state: "_State") -> Dict[str, Any]:
    """What a weights file records about its training (the model card's numbers)."""
    # The epoch of the last step taken: at an epoch boundary that is the previous epoch.
    last_epoch = state.epoch - 1 if state.step_in_epoch == 0 and state.epoch > 0 else state.epoch
    return {"training": {
        "variant": config.model, "epochs_completed": state.epoch,
        "step_in_epoch": state.step_in_epoch,
        "steps": state.global_step, "patches_seen": state.patches_seen, "seed": config.seed,
        "patch_size": config.patch_size, "patch_schedule": config.schedule(),
        "trained_patch_size": patch_size_at(config, last_epoch),
        "lr": config.lr, "milestones": config.milestones, "gamma": config.gamma,
        "lr_floor": config.lr_floor, "batch_size": config.batch_size,
        "patches_per_shape": config.patches_per_shape,
        "train_seconds": round(state.train_seconds, 1),
        "compute_seconds": {k: round(v, 1) for k, v in state.compute_seconds.items()},
        "data": [list(p) for p in zip(config.data, config.lists)], "meshes": config.meshes,
        "mesh_sampling": {"points": config.mesh_points, "seed": config.mesh_seed,
                          "redraw_every": config.mesh_redraw,
                          "last_seed": mesh_seed_at(config, last_epoch),
                          "density_variants": config.mesh_density_variants,
                          "stretched_copies": config.mesh_stretched_copies,
                          "max_stretch": config.mesh_max_stretch},
        "augment": config.augment, "best_val_rmse": state.best_val, "init_from": state.init_from}}


def export_weights(model, path: Path, metadata: Dict[str, Any], half: bool = False) -> None:
    """Weights via :func:`pcnormal.models.save_weights` (atomic), in fp16 when ``half``.

    The file's inference patch size is the N the run last trained at (``metadata``'s
    ``training.trained_patch_size``), so a run stopped early on a progressive schedule is used
    at the scale it learned.
    """
    from .models import save_weights

    n = metadata.get("training", {}).get("trained_patch_size")
    save_weights(model, path, metadata=metadata, dtype=torch.float16 if half else None,
                 patch_size=n)


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------

@dataclass
class _State:
    epoch: int = 0                   # current (0-based) epoch
    step_in_epoch: int = 0           # next step to run within the epoch
    global_step: int = 0             # steps taken in total
    patches_seen: int = 0
    train_seconds: float = 0.0       # wall time inside this run's training loops, all invocations
    compute_seconds: Dict[str, float] = field(default_factory=dict)   # per device type: step wall
    #                                  time x processes (CPU: process-seconds, one thread each)
    epoch_loss_sum: float = 0.0      # for the epoch's mean loss across resumes
    epoch_loss_count: int = 0
    best_val: Optional[float] = None
    skipped_nonfinite: int = 0
    init_from: Optional[Dict[str, Any]] = None   # the --init file: name and its training record


@dataclass
class TrainResult:
    run_dir: str
    stop_reason: str                 # "done" | "max_minutes" | "max_steps" | "signal"
    epoch: int
    step_in_epoch: int
    global_step: int
    patches_seen: int
    last_loss: Optional[float]
    last_val_rmse: Optional[float]


class _StopFlag:
    """SIGINT/SIGTERM → stop at the next step boundary; a second SIGINT interrupts at once."""

    def __init__(self):
        self.reason: Optional[str] = None
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.reason == "signal" and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.reason = "signal"

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def _check_run_dir(config: TrainConfig) -> Path:
    run_dir = Path(config.resume or config.out)
    if config.resume is None and (run_dir / CHECKPOINT).exists():
        raise InputError(f"{run_dir}: already holds a training run; continue it with --resume "
                         f"{run_dir} or choose another --out")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{run_dir}: cannot create run folder ({err})") from None
    return run_dir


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
    from .patches import FRAME_FLIPS

    rng = np.random.default_rng([int(config.seed), int(epoch), int(step), 0xF11B5])
    return FRAME_FLIPS[rng.integers(0, len(FRAME_FLIPS), size=n)]


def train(config: TrainConfig, progress: Optional[ProgressFn] = None) -> TrainResult:
    """Train (or, with ``config.resume``, continue) a MambaH-Fit run; see the module docstring.

    Stops when the epochs are done, ``max_minutes`` would be exceeded by the next step,
    ``max_steps`` steps have run, or on SIGINT/SIGTERM, always leaving a checkpoint behind.
    Seeds Python's, numpy's and torch's global RNGs (``config.seed``, or the checkpoint's state).
    """
    t_start = time.monotonic()
    config.validate()
    init = None if config.resume else initial_weights(config)   # before the run folder exists
    run_dir = _check_run_dir(config)
    log = RunLog(run_dir, progress)

    ckpt = load_checkpoint(run_dir) if config.resume else None
    threads_before = torch.get_num_threads()
    torch.set_num_threads(int(config.num_threads) if config.num_threads else
                          1 if config.processes > 1 else network_threads())
    try:
        return _run(config, run_dir, log, ckpt, t_start, progress, init)
    finally:
        torch.set_num_threads(threads_before)


def initial_weights(config: TrainConfig) -> Optional[Tuple[Dict[str, torch.Tensor],
                                                           Dict[str, Any]]]:
    """The state dict (fp32) and provenance record of ``config.init_weights``, or None.

    The file must hold the run's variant; its tensors must fit the model the run builds (so
    ``model_overrides`` must agree with the file's config). Problems are one-line InputErrors.
    """
    if config.init_weights is None:
        return None
    from .errors import WeightsError
    from .models import build_model, load_weights

    path = Path(config.init_weights)
    try:
        source = load_weights(path, variant=config.model)
    except WeightsError as err:
        raise InputError(f"--init: {err}") from None
    state = {k: v.float() if v.is_floating_point() else v
             for k, v in source.state_dict().items()}
    target = build_model(config.model, patch_size=config.patch_size, **config.model_overrides)
    for name, ref in target.state_dict().items():
        if name not in state or tuple(state[name].shape) != tuple(ref.shape):
            raise InputError(f"{path}: --init weights do not fit the {config.model!r} model this "
                             f"run builds (tensor {name}); check the model overrides")
    return state, {"file": path.name, "training": source.weights_metadata.get("training")}


def _run(config: TrainConfig, run_dir: Path, log: "RunLog", ckpt, t_start: float,
         progress, init=None) -> TrainResult:
    device = resolve_device(config.device)
    precision = resolve_precision(config.precision, device)
    val = None
    if config.val_data is not None:
        val = ValidationSet(load_dataset(config.val_data, config.val_list,
                                         cache_dir=config.cache_dir), config.val_queries,
                            config.seed)
    first_step = 0 if ckpt is None else int(ckpt["state"]["global_step"])
    steps_done = None   # by the earlier draws of this invocation (max_steps counts them all)
    while True:
        result = _run_draw(config, run_dir, log, ckpt, t_start, device, precision, val, init,
                           steps_done)
        if result.stop_reason != "redraw":
            return result
        steps_done = result.global_step - first_step
        # The epoch that just ended was the last on these clouds (config.mesh_redraw): its
        # checkpoint is on disk, and the next draw continues from it exactly as --resume would.
        ckpt, init = load_checkpoint(run_dir), None
        # The last draw's clouds and kd-trees go back to the OS before the next draw is sampled
        # (its memory check reads what the OS has available).
        gc.collect()
        release_free_memory()


def _run_draw(config, run_dir, log, ckpt, t_start, device, precision, val, init,
              steps_done=None) -> TrainResult:
    """Train on one draw of the training clouds: until the run stops, or to the end of the last
    epoch before the next draw (stop reason "redraw"). ``steps_done``: the steps of this
    invocation's earlier draws (None: this is its first)."""
    epoch = 0 if ckpt is None else int(ckpt["state"]["epoch"])
    t_load = time.monotonic()
    max_n = max(n for _, n in config.schedule())
    ts = TrainingSet(load_training_shapes(config, epoch), min_points=max_n)
    release_free_memory()
    # Every step allocates and frees the same large buffers: keep them from now on
    # (pcnormal.heap). Set once the data is loaded and before the ranks fork, so they inherit it.
    keep_freed_memory()
    load_s = time.monotonic() - t_load
    n_centres = ts.centres_per_epoch(config.patches_per_shape)
    steps_per_epoch = max(1, n_centres // config.batch_size)
    if config.processes > 1 and min(n_centres, config.batch_size) < config.processes:
        raise InputError(f"the training set has {n_centres} patch centres per epoch, fewer than "
                         f"--processes {config.processes}")
    if config.processes > 1 and device.type != "cpu":
        raise InputError(f"--processes > 1 trains on the CPU; this run resolved to {device}")

    def rank_main(group: Optional[DataParallel]):
        rank0 = group is None or group.rank == 0
        return _run_rank(config, run_dir, log if rank0 else _NullLog(), ckpt, t_start, ts,
                         val if rank0 else None, device, precision, n_centres,
                         steps_per_epoch, group, init, (load_s, steps_done))

    if config.processes == 1:
        return rank_main(None)
    # The other ranks are forked here: after the data is loaded (shared copy-on-write), before
    # the model, the loader's thread and anything that touches CUDA or OpenMP.
    group = fork_group(config.processes, rank_main)
    try:
        result = rank_main(group)
    except BaseException:
        group.abort()
        raise
    group.close()
    return result


def _run_rank(config, run_dir, log, ckpt, t_start, ts, val, device, precision, n_centres,
              steps_per_epoch, group, init=None, draw=(0.0, None)) -> TrainResult:
    """Build the model and the loader and train: the whole run, or one rank's part of it."""
    from .models import build_model

    # Seeded before the model is built, so the initial weights are a function of the seed.
    random.seed(config.seed)
    np.random.seed(config.seed % 2 ** 32)
    torch.manual_seed(config.seed)
    model = build_model(config.model, patch_size=config.patch_size, **config.model_overrides)
    state = _State()
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        for key, value in ckpt["state"].items():
            setattr(state, key, value)
    elif init is not None:
        model.load_state_dict(init[0])
        state.init_from = init[1]
    # The loader's worker processes are forked here, before anything touches CUDA.
    loader = None
    if state.epoch < config.epochs:
        loader = BatchLoader(ts, _tasks(ts, config, steps_per_epoch, state.epoch,
                                        state.step_in_epoch),
                             workers=config.loader_workers, depth=config.prefetch,
                             shard=(0, 1) if group is None else (group.rank, group.world))
    try:
        return _loop(config, run_dir, log, ckpt, t_start, model, state, loader, ts, val, device,
                     precision, n_centres, steps_per_epoch, model.loss, group, draw)
    finally:
        if loader is not None:
            loader.close()


def _loop(config, run_dir, log, ckpt, t_start, model, state, loader, ts, val, device, precision,
          n_centres, steps_per_epoch, loss_fn, group=None, draw=(0.0, None)) -> TrainResult:
    """The steps of one draw of the clouds; ``draw``: (seconds its data took to load, the steps
    of this invocation's earlier draws, None if there were none)."""
    rank0 = group is None or group.rank == 0
    load_s, steps_done = draw
    continued = steps_done is not None
    next_draw = draw_end(config, state.epoch)
    seeds = {"mesh_seed": mesh_seed_at(config, state.epoch)} if config.meshes else {}
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    step_kind, step_fn = make_step(model, opt, config.train_step, device, precision,
                                   loss_fn, group)
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        _set_rng_state(ckpt["rng"])
        # Through TrainConfig, so a field added since the checkpoint was written (at its default,
        # e.g. augment) does not show as a change.
        saved = TrainConfig.from_dict(ckpt["config"]).to_dict()
        changed = {k: [saved[k], v] for k, v in config.to_dict().items()
                   if saved[k] != v and k not in ("resume", "out")}
        log.truncate_after(state.global_step)
        log.write({"kind": "redraw" if continued else "resume", "step": state.global_step,
                   "epoch": state.epoch, "step_in_epoch": state.step_in_epoch,
                   "changed": changed, **seeds,
                   "train_step": step_kind, "threads": torch.get_num_threads(),
                   "processes": config.processes})
    else:
        log.write({"kind": "start", "step": 0, "epoch": 0, "n_shapes": len(ts.names),
                   "n_points": ts.total, "centres_per_epoch": n_centres,
                   "steps_per_epoch": steps_per_epoch, "device": str(device),
                   "precision": precision, "train_step": step_kind,
                   "threads": torch.get_num_threads(), "processes": config.processes,
                   "model": config.model, "init_from": state.init_from, **seeds,
                   "n_params": sum(p.numel() for p in model.parameters()),
                   "shapes": ts.names})
    if rank0:
        atomic_write_text(run_dir / CONFIG, json.dumps(config.to_dict(), indent=1) + "\n")

    stop = _StopFlag()
    budget_s = None if config.max_minutes is None else 60.0 * config.max_minutes
    last_ckpt = time.monotonic()
    step_time_ema = None
    steps_this_run = steps_done or 0
    last_loss = last_val = None
    interval = _Interval()
    stop_reason = "done"
    dev_key = device.type

    saved_at = None

    def save(reason: str) -> None:
        nonlocal last_ckpt, saved_at
        if not rank0:
            return
        if reason == "stop" and saved_at == (state.global_step, state.epoch):
            return  # nothing happened since the last checkpoint
        saved_at = (state.global_step, state.epoch)
        atomic_torch_save({
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "model": model.state_dict(), "optimizer": opt.state_dict(),
            "scheduler": {"kind": "multistep", "epoch": state.epoch,
                          "lr": lr_at(config, state.epoch), "milestones": list(config.milestones),
                          "gamma": config.gamma, "floor": config.lr_floor},
            "state": dataclasses.asdict(state), "rng": _rng_state(), "config": config.to_dict(),
        }, run_dir / CHECKPOINT)
        export_weights(model, run_dir / WEIGHTS, _weights_metadata(config, state))
        plot_curve(run_dir)
        last_ckpt = time.monotonic()
        log.write({"kind": "checkpoint", "reason": reason, "step": state.global_step,
                   "epoch": state.epoch, "step_in_epoch": state.step_in_epoch,
                   "patches_seen": state.patches_seen})

    last_task = None
    with stop:
        try:
            _set_lr(opt, lr_at(config, state.epoch))
            model.train()
            while loader is not None:
                code = 0
                if stop.reason:
                    code = 1
                elif config.max_steps is not None and steps_this_run >= config.max_steps:
                    code = 2
                # (at the end of a draw, the next step comes after loading the next draw)
                elif budget_s is not None and step_time_ema is not None and \
                        time.monotonic() - t_start + 1.2 * step_time_ema \
                        + (load_s if state.epoch >= next_draw else 0.0) > budget_s:
                    code = 3
                if group is not None:   # every rank stops at the same step
                    code = group.agree_stop(code)
                if code:
                    stop_reason = _STOP_REASONS[code]
                    break
                item = next(loader, None)
                if item is None:   # the run's end, or this draw's
                    stop_reason = "done" if state.epoch >= config.epochs else "redraw"
                    break
                task, pos_np, nrm_np, build_s, wait_s = item
                last_task = task
                if task.epoch != state.epoch:  # only when a resume changed the epoch length
                    state.epoch, state.step_in_epoch = task.epoch, 0
                    state.epoch_loss_sum, state.epoch_loss_count = 0.0, 0
                    _set_lr(opt, lr_at(config, state.epoch))
                t0 = time.monotonic()
                loss, parts = step_fn(pos_np, nrm_np,
                                      len(pos_np) / len(task.gids))  # share: 1 alone
                dt = time.monotonic() - t0 + wait_s
                step_time_ema = dt if step_time_ema is None else 0.8 * step_time_ema + 0.2 * dt
                steps_this_run += 1
                state.global_step += 1
                state.step_in_epoch = task.step + 1
                state.train_seconds += dt
                state.compute_seconds[dev_key] = (state.compute_seconds.get(dev_key, 0.0)
                                                  + dt * config.processes)
                bsz = len(task.gids)
                state.patches_seen += bsz
                if loss is None:
                    state.skipped_nonfinite += 1
                    log.write({"kind": "nonfinite", "step": state.global_step, "epoch": task.epoch})
                else:
                    last_loss = loss
                    state.epoch_loss_sum += loss * bsz
                    state.epoch_loss_count += bsz
                    interval.add(loss, parts, bsz, dt, build_s, wait_s)
                log.emit({"kind": "step", "step": state.global_step, "epoch": task.epoch,
                          "step_in_epoch": state.step_in_epoch, "steps_per_epoch": steps_per_epoch,
                          "loss": float("nan") if loss is None else loss, "seconds": dt,
                          "patch_size": task.patch_size})
                epoch_done = state.step_in_epoch >= steps_per_epoch
                if interval.count and (interval.steps >= config.log_every or epoch_done):
                    log.write(interval.record(state, task, opt, config))
                    interval = _Interval()
                if epoch_done:
                    last_val = _end_epoch(config, state, model, val, device, precision, log, stop,
                                          t_start, budget_s, task.patch_size) or last_val
                    if state.epoch < config.epochs:
                        _set_lr(opt, lr_at(config, state.epoch))
                    save("epoch")
                elif time.monotonic() - last_ckpt >= 60.0 * config.checkpoint_minutes:
                    save("interval")
        finally:
            if loader is not None:
                loader.close()  # stop building batches before the final checkpoint
    if interval.count:
        log.write(interval.record(state, last_task, opt, config))
    if state.epoch >= config.epochs:
        stop_reason = "done"
    save("stop")
    result = TrainResult(run_dir=str(run_dir), stop_reason=stop_reason, epoch=state.epoch,
                         step_in_epoch=state.step_in_epoch, global_step=state.global_step,
                         patches_seen=state.patches_seen, last_loss=last_loss,
                         last_val_rmse=last_val)
    log.write({"kind": "stop", "reason": stop_reason, "step": state.global_step,
               "epoch": state.epoch, "step_in_epoch": state.step_in_epoch,
               "patches_seen": state.patches_seen,
               "seconds": round(time.monotonic() - t_start, 1)})
    return result


_STOP_REASONS = {1: "signal", 2: "max_steps", 3: "max_minutes"}


class _NullLog:
    """The log of a data-parallel rank other than 0: rank 0 writes the run's records."""

    def truncate_after(self, step: int) -> None:
        pass

    def write(self, record: Dict[str, Any]) -> None:
        pass

    def emit(self, record: Dict[str, Any]) -> None:
        pass


class _Interval:
    """Accumulates the steps between two "train" log records."""

    def __init__(self):
        self.steps = self.count = 0
        self.loss = 0.0
        self.parts: Dict[str, float] = {}
        self.seconds = self.build = self.wait = 0.0

    def add(self, loss, parts, n, seconds, build_s, wait_s):
        self.steps += 1
        self.count += n
        self.loss += loss * n
        for k, v in parts.items():
            self.parts[k] = self.parts.get(k, 0.0) + v * n
        self.seconds += seconds
        self.build += build_s
        self.wait += wait_s

    def record(self, state: _State, task: _Task, opt, config: TrainConfig) -> Dict[str, Any]:
        return {"kind": "train", "step": state.global_step, "epoch": task.epoch,
                "step_in_epoch": state.step_in_epoch, "patches_seen": state.patches_seen,
                "loss": self.loss / self.count,
                **{f"loss_{k}": v / self.count for k, v in self.parts.items()},
                "lr": opt.param_groups[0]["lr"], "patch_size": task.patch_size,
                "patches_per_s": self.count / max(self.seconds, 1e-9),
                "loader_patches_per_s": self.count / max(self.build, 1e-9),
                "data_wait_s": self.wait, "steps": self.steps}


def _set_lr(opt, lr: float) -> None:
    for group in opt.param_groups:
        group["lr"] = lr


def make_step(model, opt, kind: str, device: torch.device, precision: str, loss_fn,
              group: Optional[DataParallel] = None):
    """``(resolved kind, step(pos_np, nrm_np[, share]) -> (loss, parts))`` for a
    TrainConfig.train_step (``loss_fn`` serves the reference step; the fast step has the same loss
    built in). With a data-parallel ``group`` the step takes this rank's shard and its ``share``
    of the batch, and sums the gradients over the ranks."""
    if kind == "auto":
        kind = "compiled" if device.type == "cpu" else "reference"
    if kind == "reference":
        return kind, lambda pos_np, nrm_np, share=1.0: _train_step(
            model, opt, loss_fn, pos_np, nrm_np, device, precision, group, share)
    from .fastpath import make_train_step

    step = make_train_step(model, opt, precision=precision, compile=kind == "compiled")
    step.group = group
    return kind, step


def _train_step(model, opt, loss_fn, pos_np, nrm_np, device, precision, group=None, share=1.0):
    """One optimiser step; returns (loss, parts) as floats, or (None, {}) if the loss is not finite
    (the step is then skipped)."""
    pos = torch.from_numpy(pos_np).to(device, non_blocking=True)
    gt = torch.from_numpy(nrm_np).to(device, non_blocking=True)
    with _autocast(device, precision):
        normal, weights = model(pos)
    loss, parts = loss_fn(normal.float(), weights.float(), pos, gt)
    opt.zero_grad(set_to_none=True)
    names = [k for k, v in parts.items() if k != "loss" and _is_scalar(v)]
    value, values = apply_step(loss, [parts[k] for k in names], opt, group, share)
    if value is None:
        return None, {}
    return value, dict(zip(names, values))


def _is_scalar(v) -> bool:
    return isinstance(v, (int, float)) or (torch.is_tensor(v) and v.numel() == 1)


def _end_epoch(config, state, model, val, device, precision, log, stop, t_start, budget_s,
               patch_size) -> Optional[float]:
    """Validation (if due), the "epoch" record, and the move to the next epoch."""
    epoch = state.epoch
    rec = {"kind": "epoch", "step": state.global_step, "epoch": epoch,
           "patches_seen": state.patches_seen,
           "loss_mean": state.epoch_loss_sum / max(state.epoch_loss_count, 1),
           "train_seconds": round(state.train_seconds, 1)}
    val_rmse = None
    if val is not None and (epoch + 1) % config.val_every == 0:
        deadline = None if budget_s is None else t_start + budget_s
        per_shape = validate(model, val, config.val_patch_size or patch_size, device, precision,
                             config.val_batch_size or config.batch_size,
                             should_stop=lambda: bool(stop.reason) or (
                                 deadline is not None and time.monotonic() > deadline))
        if per_shape is not None:
            val_rmse = float(np.mean(list(per_shape.values())))
            rec.update(val_rmse=val_rmse, val_per_shape=per_shape,
                       val_patch_size=config.val_patch_size or patch_size)
            if state.best_val is None or val_rmse < state.best_val:
                state.best_val = val_rmse
        else:
            rec["val_aborted"] = True
    state.epoch += 1
    state.step_in_epoch = 0
    state.epoch_loss_sum, state.epoch_loss_count = 0.0, 0
    log.write(rec)
    return val_rmse


@torch.no_grad()
def validate(model, val: ValidationSet, patch_size: int, device, precision: str, batch_size: int,
             should_stop: Callable[[], bool] = lambda: False) -> Optional[Dict[str, float]]:
    """Unoriented RMSE (degrees) per validation shape, predicting in the PCA frame and mapping
    back to world like inference.  None if ``should_stop`` fired part-way."""
    from .evaluate import angle_errors, rmse
    from .patches import to_world

    was_training = model.training
    model.eval()
    out = {}
    try:
        for shape, q, patches in zip(val.shapes, val.query, val.patches(patch_size)):
            preds = []
            for start in range(0, len(q), batch_size):
                if should_stop():
                    return None
                pos = torch.from_numpy(np.ascontiguousarray(patches.pos[start:start + batch_size]))
                with _autocast(device, precision):
                    normal, _ = model(pos.to(device))
                preds.append(normal.float().cpu().numpy())
            world = to_world(np.concatenate(preds).astype(np.float64), patches.rot)
            out[shape.name] = rmse(angle_errors(world, shape.normals[q]))
    finally:
        model.train(was_training)
    return out


# ---------------------------------------------------------------------------------------------
# Entry points for the CLI and scripts
# ---------------------------------------------------------------------------------------------

def resume_config(run_dir, **overrides) -> TrainConfig:
    """The config saved in ``run_dir``'s checkpoint, with ``overrides`` applied and ``resume`` set.

    Any field may be overridden (e.g. ``epochs``, ``max_minutes``, ``device``); the ``resume``
    record in the log lists what changed.  ``max_minutes`` and ``max_steps`` limit one invocation
    and are not inherited.  Changing the recipe (lr, batch size, schedule) means
    the continued run is no longer the uninterrupted one.
    """
    ckpt = load_checkpoint(run_dir)
    d = dict(ckpt["config"])
    d.update(max_minutes=None, max_steps=None)  # limits of one invocation, not of the run
    if "model_overrides" in overrides:  # merged: e.g. a new loss_sin2 keeps the other fields
        overrides = dict(overrides)
        overrides["model_overrides"] = {**d.get("model_overrides", {}),
                                        **overrides["model_overrides"]}
    d.update(overrides)
    d["resume"] = str(run_dir)
    d["out"] = str(run_dir)
    return TrainConfig.from_dict(d)


_ARG_ALIASES = {"list": "lists", "val": "val_data", "model_variant": "model"}
# Options that are model-config fields (MambaHFitConfig), set through TrainConfig.model_overrides.
_MODEL_ARGS = ("loss_sin2",)


def train_from_args(args: Dict[str, Any], progress: Optional[ProgressFn] = None) -> TrainResult:
    """Train from CLI-style options: keys are TrainConfig fields (dashes or underscores; ``list``
    and ``val`` are accepted for ``lists`` and ``val_data``), ``None`` values mean "not given".

    With ``resume``, the run's saved config is the base and only the given options override it.
    """
    given, model_args = {}, {}
    for key, value in args.items():
        key = _ARG_ALIASES.get(key.replace("-", "_"), key.replace("-", "_"))
        if value is None or (isinstance(value, (list, tuple)) and not value
                             and key != "milestones"):
            continue
        (model_args if key in _MODEL_ARGS else given)[key] = value
    if model_args:
        given["model_overrides"] = {**given.get("model_overrides", {}), **model_args}
    if isinstance(given.get("milestones"), str):
        given["milestones"] = [int(m) for m in given["milestones"].replace(" ", "").split(",") if m]
    run = given.pop("resume", None)
    if run is not None and "init_weights" in given:
        raise InputError("--init starts a new run from a weights file; --resume continues a run "
                         "from its checkpoint: give one of them")
    if run is not None:
        given.pop("out", None)
        config = resume_config(run, **given)
    else:
        config = TrainConfig.from_dict(given)
    return train(config, progress=progress)


def export_run_weights(run_dir, path=None, half: bool = False) -> Path:
    """Write the weights of a run's latest checkpoint (default ``RUN_DIR/model.safetensors``),
    with its training metadata; returns the path. This is how shipped weights are made."""
    from .models import build_model

    run_dir = Path(run_dir)
    ckpt = load_checkpoint(run_dir)
    cfg = TrainConfig.from_dict(ckpt["config"])
    model = build_model(cfg.model, patch_size=cfg.patch_size, **cfg.model_overrides)
    model.load_state_dict(ckpt["model"])
    path = run_dir / WEIGHTS if path is None else Path(path)
    export_weights(model, path, _weights_metadata(cfg, _State(**ckpt["state"])), half=half)
    return path
