"""The library entry point: ``estimate(points, method=..., ...) -> normals``.

It wires the pipeline stages together — neighbourhoods, an estimator, orientation — and nothing
else: file handling lives in :mod:`pcnormal.io`, the CLI in :mod:`pcnormal.cli`.
"""
from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .errors import PcnormalError, WeightsError
from .progress import ProgressFn
from .threads import network_threads
from .wholecloud import QUALITIES as _WHOLE_CLOUD_QUALITIES

METHODS = ("pca", "jet", "mambahfit")
QUALITIES = (*_WHOLE_CLOUD_QUALITIES, "exact")
ORIENTATIONS = ("none", "viewpoint", "up", "mst")
VARIANTS = ("ours-l", "ours")

# Shipped weights live in the repository's weights/ folder (next to the package in a source or
# editable install). PCNORMAL_WEIGHTS_DIR points elsewhere, e.g. for a wheel install.
WEIGHTS_DIR = Path(os.environ.get("PCNORMAL_WEIGHTS_DIR",
                                  Path(__file__).resolve().parents[1] / "weights"))


def shipped_weights(variant: str) -> Path:
    """Path of the shipped weights file for ``variant`` ("ours-l" or "ours")."""
    return WEIGHTS_DIR / f"mambahfit-{variant}.safetensors"


def resolve_weights(variant: str, weights: Optional[str | Path]) -> Path:
    """The weights file to use: the given one, else the shipped one; never random weights."""
    if weights is not None:
        path = Path(weights)
        if not path.is_file():
            raise WeightsError(f"{path}: weights file not found")
        return path
    path = shipped_weights(variant)
    if not path.is_file():
        raise WeightsError(f"no trained weights are shipped for MambaH-Fit {variant} yet "
                           f"({path} is missing); pass --weights FILE (e.g. from `pcnormal train`)")
    return path


def default_method() -> str:
    """"mambahfit" when shipped Ours-L weights exist, else "pca"."""
    return "mambahfit" if shipped_weights("ours-l").is_file() else "pca"


def estimate(points: np.ndarray, method: Optional[str] = None, *, k: Optional[int] = None,
             order: Optional[int] = None, query_indices: Optional[Sequence[int]] = None,
             orient: str = "none", viewpoint: Optional[Sequence[float]] = None,
             model: Optional[str] = None, weights: Optional[str | Path] = None,
             device: str = "auto", batch_size: Optional[int] = None, precision: str = "auto",
             threads: Optional[int] = None, index=None,
             progress: Optional[ProgressFn] = None, views: int = 1,
             quality: str = "balanced", whole_cloud: bool = False, phase=None,
             report=None) -> np.ndarray:
    """Estimate unit normals for a point cloud.

    Args:
        points: (P, 3) coordinates (any float dtype; work is done in float64 around the centre,
            so coordinates far from the origin lose no precision).
        method: "pca" (plane fit), "jet" (n-jet, Cazals & Pouget) or "mambahfit" (learned);
            default :func:`default_method` (the shipped Ours-L model).
        k: neighbourhood size for pca/jet (default: each method's own default).
        order: jet order 1..4 (default 2).
        query_indices: estimate only at these point indices, in this order (default: all).
        orient: "none" (signs as estimated), "viewpoint" (towards ``viewpoint``, default the
            origin), "up" (towards +z) or "mst" (consistent propagation, outward global sign).
        model, weights, device, batch_size, precision: MambaH-Fit options; without ``weights``
            the shipped weights for ``model`` (default "ours-l") are used; with ``weights`` and
            no ``model`` the variant is read from the file.
        threads: CPU threads for kNN and the network (default: all cores).
        index: a prebuilt :func:`pcnormal.neighbours.build_tree` index of ``points`` to reuse.
        progress: optional ``progress(n_done)`` callable, advanced per batch of queries.
        views: mambahfit only: average over this many flips of each patch's frame (1-4; see
            :func:`pcnormal.inference.mambahfit_normals`), at that many times the cost.
        quality: mambahfit on a whole cloud (no ``query_indices``) only: "balanced" (default)
            and "fast" run the network at a share of the points and carry its accuracy to the
            rest (:mod:`pcnormal.wholecloud`); "exact" runs it at every point. With
            ``query_indices`` the network runs at exactly those points, unless ``whole_cloud``.
        whole_cloud: with ``query_indices`` and quality "fast"/"balanced": return what the
            whole-cloud run gives at those points, computing only what they depend on (the
            answer equals the full run's there); for benchmarks of the default.
        phase: optional ``phase(name, total) -> progress`` callable: the whole-cloud pipeline
            announces each phase (calibrate, network, refine, transfer) with its size; when
            given, it is used instead of ``progress`` for that pipeline.
        report: optional :class:`pcnormal.wholecloud.WholeCloudReport`, filled in by the
            whole-cloud pipeline (network share, phases).

    Returns:
        (Q, 3) float64 unit normals in world coordinates, one per query point.
    """
    from . import classical, neighbours
    from .orient import orient as orient_normals

    method = default_method() if method is None else method
    if method not in METHODS:
        raise PcnormalError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if views != 1 and method != "mambahfit":
        raise PcnormalError(f"views applies to the mambahfit method only, not {method!r}")
    if quality not in QUALITIES:
        raise PcnormalError(f"unknown quality {quality!r}; choose one of {', '.join(QUALITIES)}")
    if orient not in ORIENTATIONS:
        raise PcnormalError(f"unknown orientation {orient!r}; "
                            f"choose one of {', '.join(ORIENTATIONS)}")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise PcnormalError(f"points must be a non-empty (P, 3) array, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise PcnormalError("points contain non-finite coordinates")
    query = None if query_indices is None else np.asarray(query_indices, dtype=np.int64)
    if query is not None and len(query) and (query.min() < 0 or query.max() >= len(points)):
        raise PcnormalError(f"query indices must lie in [0, {len(points)})")
    workers = -1 if threads is None else int(threads)
    if index is None:
        index = neighbours.build_tree(points)

    if method == "pca":
        kw = {} if k is None else {"k": k}
        normals = classical.pca_normals(points, query_idx=query, index=index, workers=workers,
                                        progress=progress, **kw)
    elif method == "jet":
        kw = {} if k is None else {"k": k}
        if order is not None:
            kw["order"] = order
        normals = classical.jet_normals(points, query_idx=query, index=index, workers=workers,
                                        progress=progress, **kw)
    elif (query is None or whole_cloud) and quality != "exact":
        normals = _whole_cloud(points, index, query, quality, model, weights, device,
                               batch_size, precision, threads, progress, views, phase, report)
    else:
        normals = _mambahfit(points, query, index, model, weights, device, batch_size,
                             precision, threads, progress, views)

    if orient != "none":
        qpoints = points if query is None else points[query]
        vp = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
        normals = orient_normals(qpoints, normals, mode=orient, viewpoint=vp,
                                 index=index if query is None else None)
    return normals


def _load_cached(path: Path, variant: Optional[str]):
    """The model in ``path``, loaded once per (file, version, variant) and then reused.

    Reuse matters beyond the load itself: the fast path prepares (and for large jobs compiles) one
    function per model object and checks ``fast`` against fp32 on it once, so repeated calls, as
    in ``pcnormal benchmark`` (one call per shape), pay that only once. A file that changes on
    disk (size or modification time) is loaded anew. The last two models are kept.
    """
    st = Path(path).stat()
    return _load_model(str(Path(path).resolve()), st.st_mtime_ns, st.st_size, variant)


@functools.lru_cache(maxsize=2)
def _load_model(path: str, mtime_ns: int, size: int, variant: Optional[str]):
    from .models import load_weights

    return load_weights(path, variant=variant)


def _mambahfit(points, query, index, variant, weights, device, batch_size, precision, threads,
               progress, views=1):
    import torch

    from .inference import mambahfit_normals

    if variant is not None and variant not in VARIANTS:
        raise PcnormalError(f"unknown model {variant!r}; choose one of {', '.join(VARIANTS)}")
    path = resolve_weights(variant or "ours-l", weights)
    net = _load_cached(path, variant)
    kw = {} if batch_size is None else {"batch_size": batch_size}
    before = torch.get_num_threads()
    torch.set_num_threads(int(threads) if threads is not None else network_threads())
    try:
        return mambahfit_normals(points, net, query_idx=query, index=index, device=device,
                                 precision=precision, progress=progress, views=views, **kw)
    finally:
        torch.set_num_threads(before)                     # no lasting side effect on the caller


def _whole_cloud(points, index, targets, quality, model, weights, device, batch_size, precision,
                 threads, progress, views, phase, report):
    """MambaH-Fit by the whole-cloud pipeline: the network at the points that need it."""
    from .wholecloud import settings_for, whole_cloud_normals

    settings = settings_for(quality)

    def network(idx, bar=None):
        return _mambahfit(points, idx, index, model, weights, device, batch_size, precision,
                          threads, bar, views)

    if phase is None:                       # one plain progress callable: advance on transfer
        def phase(name, total):
            return progress if name == "transfer" else None
    workers = -1 if threads is None else int(threads)
    return whole_cloud_normals(points, network, settings, index=index, targets=targets,
                               workers=workers, phase=phase, report=report)
