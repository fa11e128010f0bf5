"""Running a MambaH-Fit model over a whole point cloud, in bounded-memory batches of queries.

:func:`mambahfit_normals` streams over the query points: for each batch it builds the patches
(:mod:`pcnormal.estimators.patches`), runs the network in eval mode under ``torch.inference_mode``
(optionally under bf16 autocast), rotates the predictions back to the world frame and writes them
into the (Q, 3) result. Memory is that of one batch of patches plus the result, whatever the cloud
size.

On the CPU the network runs through the fast path (:mod:`pcnormal.fastpath`: BN folded, C++ kNN
and scan, bf16 on AMX/AVX512-BF16 CPUs with ``precision="auto"``, ``torch.compile`` for large
jobs with a silent eager fallback), and the next batch's patches are built in a background thread
while the network works on the current one.
"""

from __future__ import annotations

import concurrent.futures as cf
import weakref
from typing import Callable, Optional, Union

import numpy as np
import torch

from ..runtime.device import cpu_has_bf16, resolve_device, resolve_precision
from ..errors import PcnormalError
from ..fastpath import compiling, make_inference_fn
from .patches import FRAME_FLIPS, build_index, extract_patches, flip_frames, to_world

__all__ = ["mambahfit_normals", "resolve_device", "resolve_precision", "cpu_has_bf16",
           "DEFAULT_BATCH_SIZE", "COMPILE_MIN_QUERIES", "COMPILE_MIN_QUERIES_CACHED",
           "compile_min_queries", "compile_state", "will_compile", "MAX_VIEWS", "average_views"]

DEFAULT_BATCH_SIZE = 64
# compile="auto" compiles only for calls at least this large (will_compile). Compiling costs about a
# minute the first time on a machine and 10-13 s after that (the graph comes from inductor's cache
# in the user cache folder, see pcnormal.fastpath.compiling), and then saves ~6 ms per query:
# shipped Ours-L "fast" on examples/torus patches, 2 threads, 2-core AMD EPYC with AVX-512 BF16
# (session 69), alternated in one process: eager 41-52 patches/s, compiled 57-72; the first call
# 2.4 s eager, 11.0 s compiled from the cache. So compiling pays from about 1,500 queries once this
# configuration is in the cache and from several thousand the first time; a call after one that
# compiled in this process pays from a micro-batch (the graph is loaded: nothing more to pay).
COMPILE_MIN_QUERIES = 4_000
COMPILE_MIN_QUERIES_CACHED = 1_500
# views > 1 averages the predictions over the first ``views`` sign patterns of the frame's x and
# y axes (patches.FRAME_FLIPS): test-time augmentation, ``views`` times the network's work.
MAX_VIEWS = len(FRAME_FLIPS)


def mambahfit_normals(points: np.ndarray, model: torch.nn.Module,
                      query_idx: Optional[np.ndarray] = None, index=None,
                      batch_size: int = DEFAULT_BATCH_SIZE,
                      device: Union[str, torch.device] = "auto", precision: str = "auto",
                      progress: Optional[Callable[[int], None]] = None,
                      patch_size: Optional[int] = None, workers: int = -1,
                      fast: Optional[bool] = None,
                      compile: Union[bool, str] = "auto", views: int = 1) -> np.ndarray:
    """Unit, unoriented normals (Q, 3) float64 in the world frame at ``points[query_idx]``.

    Parameters
    ----------
    points : (P, 3) cloud.
    model : a :class:`~pcnormal.models.MambaHFit` (moved to ``device`` and set to eval mode).
    query_idx : indices to estimate at (default: every point).
    index : a :class:`pcnormal.neighbours.KNNIndex` on ``points`` (built if None).
    batch_size : patches built and run per step.
    device : "auto" | "cpu" | "cuda".
    precision : "auto" | "fp32" | "bf16" (autocast; see
    :func:`pcnormal.runtime.device.resolve_precision`,
        re-exported here as :func:`resolve_precision`). On the fast
        path also "mixed" | "fast", and "auto" means, on bf16 CPUs, "fast" if a one-time check
        on this model's first 32 patches keeps it well within the accuracy guard, else "mixed"
        (see :func:`pcnormal.fastpath.make_inference_fn`; the prepared function, with its
        decision, is cached per model).
    progress : called with the number of queries finished after each batch.
    patch_size : N (default: the model config's ``patch_size``).
    fast : use :mod:`pcnormal.fastpath` (default: on the CPU).
    compile : fast path only: True | False | "auto" (compile when there are enough queries to pay
        for it: :func:`will_compile`). A failed compile falls back to eager silently.
    views : 1 (the canonical frame) to :data:`MAX_VIEWS`: also run each patch with its frame's x
        and/or y axis flipped and average the predictions (:func:`average_views`), at ``views``
        times the cost. It pays only with weights trained with ``augment="flips"``; the model
        file's metadata says how it was trained.
    """
    points = np.asarray(points)
    if index is None:
        index = build_index(points)
    n_points = index.n_points if hasattr(index, "n_points") else len(points)
    if query_idx is None:
        query_idx = np.arange(n_points, dtype=np.int64)
    query_idx = np.asarray(query_idx, dtype=np.int64).reshape(-1)
    n = int(patch_size if patch_size is not None else model.cfg.patch_size)
    views = int(views)
    if not 1 <= views <= MAX_VIEWS:
        raise PcnormalError(f"views must be between 1 and {MAX_VIEWS}, got {views}")
    dev = resolve_device(device)
    prec = resolve_precision(precision, dev)
    batch_size = max(1, int(batch_size))
    model = model.to(dev).eval()
    q = query_idx.shape[0]
    out = np.empty((q, 3), dtype=np.float64)
    if q == 0:
        return out

    use_fast = (dev.type == "cpu") if fast is None else bool(fast)
    if use_fast:
        # "auto": the fast path checks "fast" on this model (once per cached function), else "mixed"
        fprec = "auto" if precision is None else str(precision).lower()
        fingerprint = _fingerprint(model, n)
        do_compile = will_compile(fingerprint, fprec, q) if compile == "auto" else bool(compile)
        run = _fast_fn(model, fprec, do_compile)
    else:
        def run(pos):
            with torch.inference_mode(), torch.autocast(device_type=dev.type,
                                                        dtype=torch.bfloat16,
                                                        enabled=(prec == "bf16")):
                return model(pos)[0]

    def build(start):
        stop = min(start + batch_size, q)
        return start, stop, extract_patches(points, index, query_idx[start:stop], patch_size=n,
                                            workers=workers)

    starts = list(range(0, q, batch_size))
    with cf.ThreadPoolExecutor(max_workers=1) as pool:   # next batch's patches, in background
        nxt = pool.submit(build, starts[0])
        for i in range(len(starts)):
            start, stop, patches = nxt.result()
            if i + 1 < len(starts):
                nxt = pool.submit(build, starts[i + 1])
            preds = []
            for signs in FRAME_FLIPS[:views]:
                view = patches.pos if views == 1 else flip_frames(patches.pos, signs)[0]
                pos = torch.from_numpy(view).to(dev, non_blocking=True)
                pred = run(pos).float().cpu().numpy().astype(np.float64)  # (b, 3) in the view
                preds.append(pred * signs)                                # back in the frame
            pred = preds[0] if views == 1 else average_views(np.stack(preds))
            out[start:stop] = to_world(_fix_degenerate(pred), patches.rot)
            if progress is not None:
                progress(stop - start)
    if use_fast and getattr(run, "compiled", False) and (fingerprint, fprec) not in _compiled_here:
        _compiled_here.add((fingerprint, fprec))                 # once: the mark is a file
        compiling.mark_configuration_cached(fingerprint, fprec)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(norm > 0.0, norm, 1.0)


# (model fingerprint, precision) pairs whose graph compiled in this process
_compiled_here: set = set()


def compile_min_queries(model: Optional[str], precision: str = "auto") -> int:
    """The fewest queries for which one call of the CPU fast path compiles the network (compile
    "auto"), for a model of fingerprint ``model`` (:func:`pcnormal.models.config.
    model_fingerprint`, as :class:`~pcnormal.estimators.rates.RateKey` holds it) at the requested
    ``precision``: one micro-batch where it compiled in this process already,
    :data:`COMPILE_MIN_QUERIES_CACHED` where the inductor cache in use holds its graph
    (:func:`pcnormal.fastpath.compiling.configuration_cached`), else :data:`COMPILE_MIN_QUERIES`.
    The rate keys (``pcnormal estimate``'s plan, the time budget's rate, the rate meter) ask this
    too, so that a rate is filed as compiled exactly when the calls it timed compiled."""
    from ..fastpath.runner import DEFAULT_MICRO_BATCH

    return {"process": DEFAULT_MICRO_BATCH, "cached": COMPILE_MIN_QUERIES_CACHED,
            "cold": COMPILE_MIN_QUERIES}[compile_state(model, precision)]


def compile_state(model: Optional[str], precision: str = "auto") -> str:
    """Where the graph of fingerprint ``model`` at ``precision`` stands: "process" (compiled in
    this process), "cached" (its configuration's mark in the inductor folder in use) or "cold"
    (also for no model known). :func:`compile_min_queries` and
    :func:`pcnormal.estimators.rates.compile_seconds` read it."""
    prec = str(precision or "auto").lower()
    if model is None:
        return "cold"
    if (model, prec) in _compiled_here:
        return "process"
    return "cached" if compiling.configuration_cached(model, prec) else "cold"


def will_compile(model: Optional[str], precision: str, queries: int) -> bool:
    """Whether a call of ``queries`` queries compiles (see :func:`compile_min_queries`)."""
    return int(queries) >= compile_min_queries(model, precision)


def _fingerprint(model, patch_size: int) -> str:
    """The rate keys' fingerprint of ``model`` run at ``patch_size``."""
    from ..models.config import model_fingerprint

    return model_fingerprint({**model.cfg.to_dict(), "patch_size": int(patch_size)})


# One prepared fast-path function per (model, precision, compile); rebuilt when the model's
# parameters or buffers change in place (their version counters move) or it is moved.
_FAST_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _model_signature(model: torch.nn.Module):
    ts = list(model.parameters()) + list(model.buffers())
    return tuple((t.data_ptr(), t._version) for t in ts)


def _fast_fn(model, prec: str, do_compile: bool):
    sig = _model_signature(model)
    per_model = _FAST_CACHE.setdefault(model, {})
    key = (prec, do_compile)
    hit = per_model.get(key)
    if hit is not None and hit[0] == sig:
        return hit[1]
    fn = make_inference_fn(model, precision=prec, compile=do_compile)
    per_model[key] = (sig, fn)
    return fn


def average_views(preds: np.ndarray) -> np.ndarray:
    """Unoriented mean of V predictions per query, (V, Q, 3) → (Q, 3): each unit prediction is
    signed to agree with the first view's, then they are summed (normalised by the caller)."""
    norm = np.linalg.norm(preds, axis=2, keepdims=True)
    unit = preds / np.where(norm > 0.0, norm, 1.0)
    agree = np.einsum("vqi,qi->vq", unit, unit[0])
    return np.einsum("vq,vqi->qi", np.where(agree < 0.0, -1.0, 1.0), unit)


def _fix_degenerate(pred: np.ndarray) -> np.ndarray:
    """Predictions that are non-finite or zero → the frame's z axis (the PCA normal)."""
    norm = np.linalg.norm(pred, axis=1)
    bad = ~np.isfinite(norm) | (norm < 1e-12)
    if bad.any():
        pred = pred.copy()
        pred[bad] = (0.0, 0.0, 1.0)
    return pred
