"""The run: :func:`train` (and :func:`train_from_args`, its CLI-style entry), one draw of the
clouds after another, each rank's model and loader (``processes > 1`` forks the ranks through
:mod:`pcnormal.runtime.parallel`), the step loop with its stops and checkpoints, the training step,
validation and the end of an epoch."""
from __future__ import annotations

import dataclasses
import gc
import json
import random
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Optional

import numpy as np
import torch

from ..data.pcpnet import load_dataset
from ..errors import InputError
from ..runtime.heap import keep_freed_memory, release_free_memory
from ..runtime.parallel import DataParallel, apply_step, fork_group
from ..runtime.runlog import ProgressFn, RunLog, atomic_write_text, plot_curve
from ..runtime.threads import network_threads
from .checkpoint import CHECKPOINT, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, CONFIG, WEIGHTS, \
    _check_run_dir, _rng_state, _set_rng_state, _State, _weights_metadata, atomic_torch_save, \
    export_weights, initial_weights, load_checkpoint, resume_config
from .config import TrainConfig, draw_end, lr_at, mesh_seed_at
from .data import BatchLoader, TrainingSet, ValidationSet, _Task, _tasks, load_training_shapes
from .precision import _autocast, resolve_device, resolve_precision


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


def train(config: TrainConfig, progress: Optional[ProgressFn] = None) -> TrainResult:
    """Train (or, with ``config.resume``, continue) a MambaH-Fit run; see :mod:`pcnormal.train`.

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
    # (pcnormal.runtime.heap). Set once the data is loaded and before the ranks fork, so they
    # inherit it.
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
    from ..models import build_model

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
    from ..fastpath import make_train_step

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
    from ..data.evaluate import angle_errors, rmse
    from ..estimators.patches import to_world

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
