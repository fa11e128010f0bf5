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

The package, by concept: :mod:`~pcnormal.train.config` (TrainConfig and its schedules),
:mod:`~pcnormal.train.data` (training clouds, sampler, batch loader, validation set),
:mod:`~pcnormal.train.checkpoint` (RNG state, checkpoints, resume, run folder, weights export),
:mod:`~pcnormal.train.precision` (device and autocast precision) and
:mod:`~pcnormal.train.loop` (the run, its steps, validation, ``train_from_args``). Every name is
importable from ``pcnormal.train`` itself; to replace a module attribute in a test, patch the
module that reads it (e.g. ``pcnormal.train.loop.time``, ``pcnormal.train.data.available_memory``).
"""
from __future__ import annotations

from ..data.meshes import sample_mesh_shapes  # noqa: F401
from ..data.pcpnet import Shape, load_dataset  # noqa: F401
from ..errors import InputError  # noqa: F401
from ..runtime.runlog import (  # noqa: F401
    LOG, ProgressFn, RunLog, atomic_write_text, plot_curve, read_log)
from .checkpoint import (  # noqa: F401
    CHECKPOINT, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, CONFIG, WEIGHTS, _check_run_dir,
    _rng_state, _set_rng_state, _State, _to_lists, _to_tuples, _weights_metadata,
    atomic_torch_save, export_run_weights, export_weights, initial_weights, load_checkpoint,
    resume_config)
from .config import (  # noqa: F401
    _REDRAW_TAG, AUGMENTS, TRAIN_STEPS, TrainConfig, _as_list, _check_patch_size, draw_end, lr_at,
    mesh_seed_at, parse_patch_schedule, patch_size_at)
from .data import (  # noqa: F401
    BYTES_PER_TRAINING_POINT, BatchLoader, TrainingSet, ValidationSet, _flip_signs, _Task, _tasks,
    _worker_build, _worker_init, available_memory, check_memory, load_training_shapes)
from .loop import (  # noqa: F401
    _ARG_ALIASES, _MODEL_ARGS, _STOP_REASONS, TrainResult, _end_epoch, _Interval, _is_scalar,
    _loop, _NullLog, _run, _run_draw, _run_rank, _set_lr, _StopFlag, _train_step, make_step,
    train, train_from_args, validate)
from .precision import _autocast, cpu_has_amx, resolve_device, resolve_precision  # noqa: F401

__all__ = ["TrainConfig", "TrainResult", "train", "train_from_args", "resume_config",
           "parse_patch_schedule", "lr_at", "mesh_seed_at", "draw_end", "patch_size_at",
           "TrainingSet", "load_checkpoint",
           "CHECKPOINT", "WEIGHTS", "LOG", "CONFIG", "export_run_weights", "export_weights",
           "read_log", "plot_curve"]
