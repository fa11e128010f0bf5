"""The fast training step: :func:`make_train_step` → :class:`TrainStep`,
``step(pos, normal_gt) -> (loss, parts)``: forward (:class:`FastMambaHFit`), loss, backward and
optimizer step, its parts compiled where it works."""

from __future__ import annotations

import time
from typing import Optional

import torch
from torch import nn

from ..models.mambahfit import MambaHFit, mambahfit_loss
from ..runtime.parallel import apply_step
from .forward import FastMambaHFit
from .precision import _apply_precision, resolve_fast_precision

__all__ = ["TrainStep", "make_train_step", "LOSS_PARTS", "TRAIN_COMPILED_PARTS"]

LOSS_PARTS = ("sin", "sin2", "weight")   # the loss parts _LossModule returns after the loss


class _LossModule(nn.Module):
    """forward(pos, normal_gt) -> (loss, sin, sin2, weight): the fast forward plus the loss."""

    def __init__(self, fast: FastMambaHFit, bf16: bool):
        super().__init__()
        self.fast = fast
        self.bf16 = bf16

    def forward(self, pos, normal_gt):
        with torch.autocast(device_type=pos.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            normal, w = self.fast(pos)
        cfg = self.fast.net.cfg
        loss, parts = mambahfit_loss(normal.float(), w.float(), pos, normal_gt,
                                     cfg.loss_sin, cfg.loss_weight, cfg.loss_sin2)
        return (loss, *(parts[k] for k in LOSS_PARTS))


# Parts compiled in training. Inductor made EncodeNet 2.4x and the PSSM 1.5x faster from the
# start; the BN-heavy fusion layers and fitting stack were slower compiled until training-mode
# BatchNorm became the C++ op pcnormal::bn_train (opaque to inductor, which now only fuses the
# elementwise work around it). Measured since (Ours-L, bf16, 1 thread, beside a training job):
# compiling all five parts took the median step from 5.84 to 4.71 s and from 6.50 to 5.79 s in two
# interleaved A/B runs at N = 700, batch 64 (1.24x, 1.12x; benchmarks/train_parts_ab.py) and from
# 1.72 to 1.37 s at N = 448, batch 32.
TRAIN_COMPILED_PARTS = ("encode_net", "fusion", "fitting", "pssm", "heads")


class TrainStep:
    """``step(pos, normal_gt) -> (loss, parts)``: one optimiser step (see
    :func:`make_train_step`)."""

    def __init__(self, model: MambaHFit, optimizer: torch.optim.Optimizer,
                 precision: str = "auto", compile: bool = True,
                 use_kernels: Optional[bool] = None,
                 compiled_parts=TRAIN_COMPILED_PARTS):
        self.model = model
        self.optimizer = optimizer
        dev = next(model.parameters()).device
        self.device = dev
        self.precision = resolve_fast_precision(precision, dev, "training")
        self.fast = FastMambaHFit(model, use_kernels=use_kernels)
        self.loss_module = _LossModule(self.fast, _apply_precision(self.fast, self.precision))
        self.want_compile = bool(compile) and dev.type == "cpu"
        if self.want_compile:
            self.fast.compile_parts(compiled_parts)
        self._seen: set = set()
        self.compile_seconds = 0.0
        self.group = None          # a parallel.DataParallel: gradients are summed over its ranks

    @property
    def compiled(self) -> bool:
        """True while at least one part runs compiled."""
        return bool(self.fast._part_fns)

    @property
    def fallback_reason(self) -> Optional[str]:
        errs = self.fast.part_errors
        return "; ".join(f"{k}: {v}" for k, v in errs.items()) if errs else None

    def __call__(self, pos, normal_gt, share: float = 1.0):
        if not torch.is_tensor(pos):
            pos = torch.from_numpy(pos)
        if not torch.is_tensor(normal_gt):
            normal_gt = torch.from_numpy(normal_gt)
        pos = pos.to(self.device, torch.float32)
        gt = normal_gt.to(self.device, torch.float32)
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        key = tuple(pos.shape)
        t0 = time.perf_counter()
        loss, *terms = self.loss_module(pos, gt)
        value, parts = apply_step(loss, terms, self.optimizer, self.group, share)
        if value is None:
            return None, {}
        if self.want_compile and key not in self._seen:
            self._seen.add(key)
            self.compile_seconds += time.perf_counter() - t0
        return value, dict(zip(LOSS_PARTS, parts))


def make_train_step(model: MambaHFit, optimizer: torch.optim.Optimizer, precision: str = "auto",
                    compile: bool = True, **kw) -> TrainStep:
    """A training-step function for ``model`` and ``optimizer``.

    ``step(pos, normal_gt) -> (loss, parts)``: ``pos`` (B, N, 3) patches and ``normal_gt`` (B, 3)
    (tensors or float32 arrays); sets ``model.train()``, zeroes the gradients (set_to_none),
    computes forward (bf16 autocast where ``precision`` resolves to bf16) and the loss, and unless
    the loss is non-finite (then ``(None, {})`` and no update) runs backward and
    ``optimizer.step()``. Returns the loss and ``{"sin": …, "sin2": …, "weight": …}`` (the
    parts of :func:`mambahfit_loss`) as floats. With ``step.group`` set to a
    :class:`pcnormal.runtime.parallel.DataParallel`, ``step(pos, normal_gt, share)`` takes this
    rank's shard (``share`` of the batch); the update and the returned losses are then those of the
    whole batch. With ``compile=True`` the forward+loss is compiled with ``torch.compile`` per (B,
    N) (AOTAutograd compiles the backward); a failure falls back to eager silently. Parameter names,
    the state dict and BatchNorm running statistics are those of ``model`` (updated in place).
    """
    return TrainStep(model, optimizer, precision=precision, compile=compile, **kw)
