"""A training run's settings: :class:`TrainConfig` (the paper's recipe by default) and the
schedules that are pure functions of the config and the epoch (:func:`patch_size_at`,
:func:`mesh_seed_at`, :func:`draw_end`, :func:`lr_at`)."""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ..errors import InputError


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
