"""The compiled inference runner: :func:`make_inference_fn` → :class:`InferenceFn`,
``fn(pos) -> normals`` (where the CPU has AMX / AVX512-BF16: bf16 with fp32 islands if a one-time
check on the model passes, else bf16 in the PSSM only; ``torch.compile`` where it works (weights
as graph inputs, not frozen: see :func:`make_inference_fn`), micro-batches of a fixed size so
that activations stay in cache; graceful fallback to eager). Compiled graphs are cached on disk
(:mod:`pcnormal.fastpath.compiling`)."""

from __future__ import annotations

import logging
import threading
import time
from typing import Dict, Optional

import torch

from ..data.evaluate import angle_errors
from ..models.mambahfit import MambaHFit
from . import compiling
from .compiling import _compile, _quiet
from .folding import optimize_for_inference
from .precision import _apply_precision, resolve_fast_precision

__all__ = ["InferenceFn", "make_inference_fn", "DEFAULT_MICRO_BATCH", "CHECK_PATCHES",
           "CHECK_MEAN_DEG", "CHECK_MAX_DEG"]

log = logging.getLogger(__name__)

# Patches per compiled forward in inference: small enough that the (µB·M·K, 128) activations of
# the fitting stack stay in L2, large enough for efficient matmuls.
DEFAULT_MICRO_BATCH = 8
# "auto"'s check of "fast": the first CHECK_PATCHES patches of the first call, against the fp32
# fast path, must be within CHECK_MEAN_DEG mean and CHECK_MAX_DEG max. Under the guard's mean 0.1°
# with a margin for the sample size: on noisy dev patches with the trained weights, means of 8
# patches ranged 0.042–0.109° (overall 0.062°), so 32 patches (std ≈ 0.01°) pass 0.08° nearly
# always, while a model that is ~1° off under "fast" fails it by a wide margin.
CHECK_PATCHES = 32
CHECK_MEAN_DEG = 0.08
CHECK_MAX_DEG = 1.0


class InferenceFn:
    """``fn(pos) -> normals``: the fast inference path built by :func:`make_inference_fn`.

    ``pos`` (B, N, 3) float32 tensor or array of patches in their PCA frames; returns (B, 3)
    float32 unit normals in the same frames. Runs in micro-batches of ``micro_batch`` patches (the
    last one padded, so compiled shapes stay static). Attributes: ``precision`` (the one in use),
    ``precision_check`` ("auto"'s check of "fast", see :func:`make_inference_fn`; None until it
    ran or when there is none), ``compiled`` (True once a compiled graph ran),
    ``compile_seconds``, ``fallback_reason``.
    """

    def __init__(self, model: MambaHFit, precision: str = "auto", compile: bool = True,
                 micro_batch: int = DEFAULT_MICRO_BATCH, fit_chunk: int = 2,
                 use_kernels: Optional[bool] = None):
        dev = next(model.parameters()).device
        self.device = dev
        self.precision = resolve_fast_precision(precision, dev, "inference")
        auto = precision is None or str(precision).lower() == "auto"
        self._check_pending = auto and self.precision == "fast"          # see _check_fast
        self.precision_check: Optional[Dict[str, object]] = None
        self.micro_batch = max(1, int(micro_batch))
        if use_kernels is not False and compiling.kernels_will_build():
            compiling.notice(compiling.KERNELS_NOTICE)
        self.net = optimize_for_inference(model, use_kernels=use_kernels)
        self.net.fit_chunk = fit_chunk
        self._bf16 = _apply_precision(self.net, self.precision)
        self.want_compile = bool(compile) and dev.type == "cpu"
        self.compiled = False
        self.compile_seconds = 0.0
        self.fallback_reason: Optional[str] = None
        self._compiled_fn = None
        self._shape_failed: set = set()
        self._compiled_shapes: set = set()        # input shapes this graph has compiled for
        # One call at a time: the function is shared (pcnormal.estimate caches models, and
        # pcnormal.estimators.inference one function per model), and auto's check may switch its
        # precision.
        self._lock = threading.Lock()

    def _autocast(self):
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16,
                              enabled=self._bf16)

    def _run(self, x: torch.Tensor) -> torch.Tensor:
        key = tuple(x.shape)
        if self.want_compile and key not in self._shape_failed:
            try:
                if self._compiled_fn is None:
                    self._compiled_fn = _compile(self.net)
                t0 = time.perf_counter()
                first = key not in self._compiled_shapes
                graph = self._graph_key(key) if first else None
                if graph is not None and not compiling.graph_cached(graph):
                    compiling.notice(compiling.NETWORK_NOTICE)      # inductor's cache is cold
                with _quiet():
                    out = self._compiled_fn(x)[0]
                if first:
                    self.compile_seconds += time.perf_counter() - t0
                    self._compiled_shapes.add(key)
                    if graph is not None:
                        compiling.mark_graph_cached(graph)
                self.compiled = True
                return out
            except Exception as exc:  # noqa: BLE001 - any compile failure: eager from now on
                self._shape_failed.add(key)
                self.fallback_reason = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
                log.debug("torch.compile failed, running eagerly: %s", self.fallback_reason)
        return self.net(x)[0]

    def _graph_key(self, shape) -> Optional[str]:
        """:func:`compiling.graph_key` of the graph compiled for ``shape`` now; None if it
        cannot be computed (then nothing is said or marked)."""
        try:
            return compiling.graph_key(self.net, shape, self._bf16)
        except Exception as exc:  # noqa: BLE001 - the notice is best effort
            log.debug("no graph key: %s", exc)
            return None

    def __call__(self, pos) -> torch.Tensor:
        if not torch.is_tensor(pos):
            pos = torch.from_numpy(pos)
        pos = pos.to(self.device, torch.float32)
        b = pos.shape[0]
        outs = []
        with self._lock, torch.inference_mode():
            start = 0
            if self._check_pending and b:
                start = min(b, CHECK_PATCHES)
                outs.append(self._check_fast(pos[:start]))
            if start < b:
                outs.append(self._batches(pos[start:]))
        return torch.cat(outs, 0) if outs else pos.new_zeros(0, 3)

    def _batches(self, x: torch.Tensor, step=None) -> torch.Tensor:
        """``step`` (default :meth:`_batch`) on each micro-batch of ``x``, concatenated."""
        step = step or self._batch
        mb = self.micro_batch
        return torch.cat([step(x[s0:s0 + mb]) for s0 in range(0, x.shape[0], mb)], 0)

    def _eager_batches(self, x: torch.Tensor) -> torch.Tensor:
        """``x``'s normals at the current precision without compiling (no padding needed)."""
        with self._autocast():
            return self._batches(x, lambda c: self.net(c.contiguous())[0].float())

    def _batch(self, x: torch.Tensor) -> torch.Tensor:
        """One micro-batch (≤ micro_batch patches) at the current precision."""
        nb, mb = x.shape[0], self.micro_batch
        if nb < mb and self.want_compile:
            x = torch.cat([x, x[:1].expand(mb - nb, -1, -1)], 0)           # pad: static shape
        with self._autocast():
            return self._run(x.contiguous())[:nb].float()

    def _check_fast(self, x: torch.Tensor) -> torch.Tensor:
        """"auto"'s one-time check: x (the first ≤ CHECK_PATCHES patches) at "fast" against the
        eager fp32 fast path; "fast" stays if within CHECK_MEAN_DEG / CHECK_MAX_DEG (patches whose
        fp32 normal is not finite are left out), else this function switches to "mixed" for good.
        Returns x's normals. Both sides run eagerly: a graph is compiled only for the precision
        chosen (compiling "fast" first cost a second compile wherever the check fails)."""
        out = self._eager_batches(x)
        net = self.net
        saved = net.op_precision, net.part_precision                     # the objects compiled on
        _apply_precision(net, "fp32")
        try:
            ref = net(x.contiguous())[0].float()                          # eager: no 2nd compile
        finally:
            net.op_precision, net.part_precision = saved
        finite = torch.isfinite(ref).all(-1).cpu().numpy()
        ang = angle_errors(out.cpu().numpy()[finite], ref.cpu().numpy()[finite])
        mean, mx = (float(ang.mean()), float(ang.max())) if ang.size else (float("nan"),) * 2
        ok = mean <= CHECK_MEAN_DEG and mx <= CHECK_MAX_DEG                 # NaN: not ok
        self._check_pending = False
        self.precision_check = {"mean_deg": mean, "max_deg": mx, "patches": int(ang.size),
                                "chosen": "fast" if ok else "mixed"}
        if ok:
            return out
        log.debug("precision auto: fast is %.3f° mean, %.3f° max off fp32: mixed", mean, mx)
        self.precision = "mixed"
        self._bf16 = _apply_precision(self.net, "mixed")
        return self._batches(x)


def make_inference_fn(model: MambaHFit, precision: str = "auto", compile: bool = True,
                      micro_batch: int = DEFAULT_MICRO_BATCH, **kw) -> InferenceFn:
    """The fast inference function for ``model`` (a copy is prepared; ``model`` is untouched).

    precision (figures: trained Ours-L, N = 700, 1 thread, compiled; see FAST_OPS, MIXED_PARTS):

    - "fp32": the reference maths (within 0.01° of ``reference_model``).
    - "mixed": bf16 only in the PSSM; within the accuracy guard (mean 0.1°, p99 1° from fp32)
      on every model measured, trained and random-init (~0.03° mean), ~41 patches/s.
    - "fast": bf16 autocast except fp32 islands (:data:`FAST_OPS`); ~0.06° mean with the trained
      weights, ~61 patches/s, but ~1° on a random-init model: not checked.
    - "bf16": everything under bf16 autocast: fastest (~88 patches/s), ~0.2° mean (trained), up
      to several degrees on other weights.
    - "auto": on bf16 hardware (AMX / AVX512-BF16 CPU, bf16 GPU) "fast" if it passes a check on
      this model, else "mixed"; elsewhere "fp32". The check runs once, on the first
      CHECK_PATCHES (32) patches the function computes: those at "fast" and at fp32, both
      eager; a mean angle > CHECK_MEAN_DEG (0.08°) or a max > CHECK_MAX_DEG (1°) switches the
      function to "mixed" for good (those patches recomputed), and only the precision chosen is
      compiled. ``fn.precision``
      is then the precision in use and ``fn.precision_check`` = {"mean_deg", "max_deg",
      "patches", "chosen"}.

    compile: try ``torch.compile`` (inductor); any failure falls back to the eager fast path
    silently (``fn.fallback_reason`` says why). Weights are not frozen into the graph: inductor
    caches no frozen graph (torch 2.13 bypasses its FX graph cache for them), so every process
    paid the whole compile (shipped Ours-L, "fast", 2-core AMD EPYC: 25-34 s each run), while an
    unfrozen graph compiles once per machine and loads in 10-13 s after that, for any weights of
    the same configuration, at the same speed (paired runs: 49.5 vs 49.0 patches/s "fast",
    39.0 vs 38.1 fp32, 42.1 vs 44.8 "mixed"; normals within 0.04°).
    """
    return InferenceFn(model, precision=precision, compile=compile, micro_batch=micro_batch, **kw)
