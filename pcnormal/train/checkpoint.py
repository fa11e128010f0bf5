"""What a run leaves on disk and reads back: the checkpoint (model, optimiser, position, RNG
states, config; written atomically), resume from it, the run folder, and the weights file with
its training metadata (also the ``--init`` weights a new run starts from). The log is
:mod:`pcnormal.runtime.runlog`'s."""
from __future__ import annotations

import contextlib
import os
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch

from ..errors import InputError
from .config import TrainConfig, mesh_seed_at, patch_size_at


CHECKPOINT = "checkpoint.pt"
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
CHECKPOINT_FORMAT = "pcnormal-train-checkpoint"
CHECKPOINT_VERSION = 1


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
    from ..models import save_weights

    n = metadata.get("training", {}).get("trained_patch_size")
    save_weights(model, path, metadata=metadata, dtype=torch.float16 if half else None,
                 patch_size=n)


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


def export_run_weights(run_dir, path=None, half: bool = False) -> Path:
    """Write the weights of a run's latest checkpoint (default ``RUN_DIR/model.safetensors``),
    with its training metadata; returns the path. This is how shipped weights are made."""
    from ..models import build_model

    run_dir = Path(run_dir)
    ckpt = load_checkpoint(run_dir)
    cfg = TrainConfig.from_dict(ckpt["config"])
    model = build_model(cfg.model, patch_size=cfg.patch_size, **cfg.model_overrides)
    model.load_state_dict(ckpt["model"])
    path = run_dir / WEIGHTS if path is None else Path(path)
    export_weights(model, path, _weights_metadata(cfg, _State(**ckpt["state"])), half=half)
    return path


def initial_weights(config: TrainConfig) -> Optional[Tuple[Dict[str, torch.Tensor],
                                                           Dict[str, Any]]]:
    """The state dict (fp32) and provenance record of ``config.init_weights``, or None.

    The file must hold the run's variant; its tensors must fit the model the run builds (so
    ``model_overrides`` must agree with the file's config). Problems are one-line InputErrors.
    """
    if config.init_weights is None:
        return None
    from ..errors import WeightsError
    from ..models import build_model, load_weights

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
