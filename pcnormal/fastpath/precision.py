"""What the fast path's precisions mean for :class:`FastMambaHFit`: "mixed" (:data:`MIXED_PARTS`)
and "fast" (:data:`FAST_OPS`), set on a model by :func:`_apply_precision`. Which precision "auto"
resolves to is :func:`pcnormal.runtime.device.resolve_precision`'s (:func:`resolve_fast_precision`
is it with the fast path's keywords)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional

import torch

from ..runtime.device import PRECISIONS, resolve_precision

if TYPE_CHECKING:
    from .forward import FastMambaHFit

__all__ = ["MIXED_PARTS", "FAST_OPS", "PRECISIONS", "resolve_fast_precision"]

# "mixed": bf16 autocast only where it keeps the fast path within the accuracy guard (mean angle
# to the fp32 reference ≤ 0.1°, p99 ≤ 1°). Measured on patches of a real cloud with a trained
# Ours-L, bf16 in one part at a time (mean / p99 degrees): EncodeNet 0.43 / 1.69, fusion 0.13 /
# 0.44, fitting stack 0.17 / 0.57, PSSM 0.026 / 0.077, heads 0.10 / 0.25; everything 0.47 / 1.80.
MIXED_PARTS = {"encode_net": "fp32", "fusion": "fp32", "fitting": "fp32", "pssm": "bf16",
               "heads": "fp32"}
# "fast": bf16 autocast everywhere except these fp32 islands (op names as in FastMambaHFit: the
# heads; the fitting stack's input/output layers: the position code's first 3→64 layer on the
# relative offsets, the folded code weights and code projections, the output layer; EncodeNet's
# per-point and per-edge layers). Measured with the trained weights
# (weights/mambahfit-ours-l.safetensors), N = 700, 256 patches of the devbench "fertility" cloud,
# vs the fp32 reference (mean / p99 / max degrees): white noise 5e-2 0.062 / 0.23 / 0.33, clean
# 0.010 mean; 61 patches/s against 41 for "mixed" (1 thread, compiled, micro-batch 8). But bf16
# robustness depends on the weights: a random-init model is ~1.0-1.3° mean off under "fast", so
# "auto" only keeps "fast" after checking it on the model (InferenceFn._check_fast).
FAST_OPS = {op: "fp32" for op in ("head.feat", "head.w", "head.conv", "head.fc",
                                  "fit.pos", "fit.fold", "fit.code", "fit.out",
                                  "enc.trans0", "enc.trans", "enc.edge")}


def resolve_fast_precision(precision: Optional[str], device: torch.device,
                           purpose: str = "inference") -> str:
    """"auto" → where the hardware has fast bf16 (AMX / AVX512-BF16 CPU, bf16 GPU): "fast" for
    inference (the candidate: :class:`InferenceFn` checks it on the model and falls back to
    "mixed"), "bf16" for training; else "fp32". Other values are checked and returned.
    (:func:`pcnormal.runtime.device.resolve_precision` with ``fast=purpose``.)"""
    return resolve_precision(precision, device,
                             fast="inference" if purpose == "inference" else "training")


def _apply_precision(fast: "FastMambaHFit", precision: str) -> bool:
    """Set ``fast``'s per-part and per-op precision; returns whether the outer autocast is bf16."""
    fast.part_precision = dict(MIXED_PARTS) if precision == "mixed" else None
    fast.op_precision = dict(FAST_OPS) if precision == "fast" else None
    return precision in ("fast", "bf16")
