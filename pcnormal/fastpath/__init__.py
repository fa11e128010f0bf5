"""The fast CPU path of MambaH-Fit: inference and training step (issue 4).

The network and its parameters are those of :class:`pcnormal.models.MambaHFit` (state dicts and
weights files are unchanged); this package only computes the same maths faster. One module per
job:

- :mod:`~pcnormal.fastpath.forward`: :class:`FastMambaHFit` wraps a model and runs a restructured
  forward (same result as ``MambaHFit.forward`` up to rounding): the C++ in-patch kNN and
  selective scan (:mod:`pcnormal.models.kernels`, with pure-torch fallbacks); in the fitting stack
  all projections of the code C are one matmul (with mlp_pos's second layer folded in) and those
  of G one per-token matmul; BatchNorm applied as an affine map that ``torch.compile`` fuses with
  its neighbours; every max over K written as an elementwise tree of maxima.
- :mod:`~pcnormal.fastpath.folding`: :func:`optimize_for_inference` returns an eval-mode copy with
  every BatchNorm that directly follows a Linear folded into it (the model on disk keeps the
  original format); :func:`reference_model`, the plain reference.
- :mod:`~pcnormal.fastpath.precision`: what "mixed" and "fast" mean (:data:`MIXED_PARTS`,
  :data:`FAST_OPS`); "auto" is resolved by :func:`pcnormal.runtime.device.resolve_precision`.
- :mod:`~pcnormal.fastpath.runner`: :func:`make_inference_fn` returns ``fn(pos) -> normals``
  (where the CPU has AMX / AVX512-BF16: bf16 with fp32 islands if a one-time check on the model
  passes, else bf16 in the PSSM only; ``torch.compile`` where it works, graphs cached on disk,
  micro-batches of a fixed size so that activations stay in cache; graceful fallback to eager).
- :mod:`~pcnormal.fastpath.trainstep`: :func:`make_train_step` returns
  ``step(pos, normal_gt) -> (loss, parts)``: forward, loss, backward and optimizer step, compiled
  where it works.
- :mod:`~pcnormal.fastpath.compiling`: quiet ``torch.compile``, its cache in the user cache folder
  and the one-line notice before a compile that the cache will not spare.

The plain reference (``reference_model``) is the model itself run eagerly in fp32 with
``scan="ref"``; ``benchmarks/speed.py`` measures both side by side.

Every name below was importable from the single-module ``pcnormal.fastpath`` and still is. To
replace a helper for a test (``monkeypatch``), patch it in the module that uses it (e.g.
``pcnormal.fastpath.runner._compile``): these names are re-exports.
"""

from __future__ import annotations

import logging

# noqa: F401 throughout: re-exports (the old module's names, public and private)
from .compiling import _compile, _quiet  # noqa: F401
from .folding import _fold_bn_into, optimize_for_inference, reference_model  # noqa: F401
from .forward import (_USE_BN_KERNEL, FastMambaHFit, _bn_apply, _causal_conv,  # noqa: F401
                      _gather, _lin_bn, _max_k)
from .precision import (FAST_OPS, MIXED_PARTS, PRECISIONS, _apply_precision,  # noqa: F401
                        resolve_fast_precision)
from .runner import (CHECK_MAX_DEG, CHECK_MEAN_DEG,  # noqa: F401
                     CHECK_PATCHES, DEFAULT_MICRO_BATCH, InferenceFn, make_inference_fn)
from .trainstep import (LOSS_PARTS, TRAIN_COMPILED_PARTS, TrainStep, _LossModule,  # noqa: F401
                        make_train_step)

__all__ = ["FastMambaHFit", "optimize_for_inference", "make_inference_fn", "make_train_step",
           "reference_model", "resolve_fast_precision", "DEFAULT_MICRO_BATCH"]

log = logging.getLogger(__name__)
