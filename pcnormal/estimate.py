"""The library entry point: ``estimate(points, method=..., ...) -> normals``.

It wires the pipeline stages together — neighbourhoods, an estimator, orientation — and nothing
else: file handling lives in :mod:`pcnormal.io`, the CLI in :mod:`pcnormal.cli`.
"""
from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .errors import PcnormalError
from .runtime.progress import ProgressFn
from .runtime.threads import network_threads
from .estimators.wholecloud import QUALITIES as _WHOLE_CLOUD_QUALITIES
from .shipped import DEFAULT_VARIANT, default_method, fallback_notice, resolve_weights

METHODS = ("pca", "jet", "mambahfit")
QUALITIES = (*_WHOLE_CLOUD_QUALITIES, "exact")
ORIENTATIONS = ("none", "viewpoint", "up", "mst", "outward")
VARIANTS = ("ours-l", "ours")

_log = logging.getLogger(__name__)
_fallback_said = False


def _say_fallback() -> None:
    """Log :func:`fallback_notice` once per process (logger ``pcnormal.estimate``)."""
    global _fallback_said
    notice = fallback_notice()
    if notice is not None and not _fallback_said:
        _fallback_said = True
        _log.warning(notice)


def checked_points(points) -> np.ndarray:
    """``points`` as a float64 (P, 3) array; a one-line error if it is empty, of another shape, or
    holds non-finite coordinates."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise PcnormalError(f"points must be a non-empty (P, 3) array, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise PcnormalError("points contain non-finite coordinates")
    return points


def estimate(points: np.ndarray, method: Optional[str] = None, *, k: Optional[int] = None,
             order: Optional[int] = None, query_indices: Optional[Sequence[int]] = None,
             orient: str = "none", viewpoint: Optional[Sequence[float]] = None,
             model: Optional[str] = None, weights: Optional[str | Path] = None,
             device: str = "auto", batch_size: Optional[int] = None, precision: str = "auto",
             threads: Optional[int] = None, index=None,
             progress: Optional[ProgressFn] = None, views: int = 1,
             quality: str = "balanced", whole_cloud: bool = False, phase=None,
             report=None, meta: Optional[dict] = None, orient_report=None,
             cloud_points: Optional[int] = None,
             network_cache: Optional[str | Path] = None,
             time_budget: Optional[float | str] = None,
             network_rate: Optional[float] = None,
             face_planes: bool = False) -> np.ndarray:
    """Estimate unit normals for a point cloud.

    Args:
        points: (P, 3) coordinates (any float dtype; work is done in float64 around the centre,
            so coordinates far from the origin lose no precision).
        method: "pca" (plane fit), "jet" (n-jet, Cazals & Pouget) or "mambahfit" (learned);
            default :func:`pcnormal.shipped.default_method`: the shipped Ours-L model, or "pca"
            where its weights are not found (said once on stderr, through the ``pcnormal``
            logger).
        k: neighbourhood size for pca/jet (default: each method's own default).
        order: jet order 1..4 (default 2).
        query_indices: estimate only at these point indices, in this order (default: all).
        orient: "none" (signs as estimated), "viewpoint" (towards ``viewpoint``, default the
            origin), "up" (towards +z), "mst" (consistent propagation; closed parts outward,
            open ones towards the sensor: :mod:`pcnormal.orientation.parts`) or "outward"
            (consistent propagation, every part outward). With ``query_indices``, "mst" and
            "outward" propagate over the whole cloud and return the query points' signs: pca and jet
            run at every point for it (the signs are then exactly the whole-cloud run's), MambaH-Fit
            at the query points only, with PCA normals elsewhere.
        model, weights, device, batch_size, precision: MambaH-Fit options; without ``weights``
            the shipped weights for ``model`` (default "ours-l") are used; with ``weights`` and
            no ``model`` the variant is read from the file.
        threads: CPU threads for kNN and the network (default: all cores).
        index: a prebuilt :func:`pcnormal.neighbours.build_tree` index of ``points`` to reuse.
        progress: optional ``progress(n_done)`` callable, advanced per batch of queries.
        views: mambahfit only: average over this many flips of each patch's frame (1-4; see
            :func:`pcnormal.estimators.inference.mambahfit_normals`), at that many times the cost.
        quality: mambahfit on a whole cloud (no ``query_indices``) only: "balanced" (default)
            and "fast" run the network at a share of the points and carry its accuracy to the
            rest (:mod:`pcnormal.estimators.wholecloud`); "exact" runs it at every point. With
            ``query_indices`` the network runs at exactly those points, unless ``whole_cloud``.
        whole_cloud: with ``query_indices`` and quality "fast"/"balanced": return what the
            whole-cloud run gives at those points, computing only what they depend on (the
            answer equals the full run's there); for benchmarks of the default.
        cloud_points: with the whole-cloud pipeline, when ``points`` is a tile (plus halo) of a
            larger cloud (:mod:`pcnormal.tiles`): that cloud's size, which the network's shares
            follow, so that the tiles together spend about what the untiled run would.
        network_cache: mambahfit only: a file
            (:class:`pcnormal.estimators.netcache.NetworkCache`) that keeps this cloud's network
            normals across calls; a call with the same model, weights, precision and views runs
            the network only at points no earlier call did (any quality, any ``query_indices``).
            Made if absent; a stale one is replaced.
        time_budget: with the whole-cloud pipeline: seconds of network time (or a duration
            such as "90s", "2m", "1h": :func:`pcnormal.estimators.rates.parse_seconds`) the caller
            accepts; where they buy more patches than the quality's plan spends, the network
            also runs at the next points by score (:mod:`pcnormal.estimators.wholecloud`), at every
            point where they buy that many (the ``exact`` answer). Default None: the plan only (the
            answer does not depend on this machine's speed); ``pcnormal estimate`` buys
            :data:`pcnormal.estimators.wholecloud.DEFAULT_TIME_BUDGET` by default.
        network_rate: patch-views per second that convert ``time_budget`` into patches
            (:func:`pcnormal.estimators.wholecloud.budget_patches`, once, before the run; the result
            is then reproducible); default :func:`budget_rate`: the rate measured on this machine
            (:mod:`pcnormal.estimators.rates`), else its conservative default; for a tile of a
            larger cloud (``cloud_points``) the budget is the whole cloud's.
        face_planes: with the whole-cloud pipeline, experimental: on a noisy cloud the planes
            of flat wide neighbourhoods decide the normals beside sharp edges and on flat faces
            (:mod:`pcnormal.estimators.wholecloud.faceplanes`; for noisy man-made objects; off
            on a thin plate, whose two sides are not noise about one plane).
        phase: optional ``phase(name, total) -> progress`` callable: the whole-cloud pipeline
            announces each phase (calibrate, network, refine, transfer) with its size; when
            given, it is used instead of ``progress`` for that pipeline.
        report: optional :class:`pcnormal.estimators.wholecloud.WholeCloudReport`, filled in by the
            whole-cloud pipeline (network share, phases).
        meta: the file's format data (:attr:`pcnormal.io.PointCloud.meta`): a recorded
            acquisition viewpoint is the sensor for "mst" when ``viewpoint`` is not given.
        orient_report: optional :class:`pcnormal.orientation.parts.PartReport`, filled in by
            "mst" with each part's rule (closed/open, outward/sensor/up).

    Returns:
        (Q, 3) float64 unit normals in world coordinates, one per query point.
    """
    from . import neighbours
    from .estimators import classical
    from .orientation.orient import orient as orient_normals

    if method is None:
        method = default_method(model, weights)
        if method == "pca":
            _say_fallback()
    if method not in METHODS:
        raise PcnormalError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if views != 1 and method != "mambahfit":
        raise PcnormalError(f"views applies to the mambahfit method only, not {method!r}")
    if quality not in QUALITIES:
        raise PcnormalError(f"unknown quality {quality!r}; choose one of {', '.join(QUALITIES)}")
    if orient not in ORIENTATIONS:
        raise PcnormalError(f"unknown orientation {orient!r}; "
                            f"choose one of {', '.join(ORIENTATIONS)}")
    points = checked_points(points)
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
    else:
        network = _network(points, index, model, weights, device, batch_size, precision,
                           threads, views, network_cache)
        if (query is None or whole_cloud) and quality != "exact":
            from .estimators.wholecloud import settings_for, with_budget

            settings = settings_for(quality)
            if face_planes:
                from dataclasses import replace

                settings = replace(settings, face_planes=True)
            seconds = _budget_seconds(time_budget)
            if seconds and network_rate is None:
                rate = budget_rate(seconds, views, model, weights, device, precision, threads)
                network_rate = None if rate is None else rate.patches_per_s
            settings = with_budget(settings, seconds, network_rate, views)
            normals = _whole_cloud(points, index, query, settings, network, threads, progress,
                                   phase, report, cloud_points)
        else:
            normals = network(query, progress)

    if orient == "none":
        return normals
    vp = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
    kw = dict(mode=orient, viewpoint=vp, meta=meta, report=orient_report, workers=workers)
    if query is None:
        return orient_normals(points, normals, index=index, **kw)
    if orient not in ("mst", "outward"):
        return orient_normals(points[query], normals, **kw)
    # propagate over the whole cloud: pca and jet (cheap) run everywhere, so the query points
    # get exactly the whole-cloud run's signs; MambaH-Fit's normals at the queries sit in a PCA
    # field elsewhere
    if method in ("pca", "jet"):
        field = estimate(points, method=method, k=k, order=order, index=index, threads=threads)
    else:
        field = classical.pca_normals(points, index=index, workers=workers)
    field[query] = normals
    signs = np.sign(np.einsum("ij,ij->i", orient_normals(points, field, index=index, **kw)[query],
                              normals))
    return normals * np.where(signs < 0, -1.0, 1.0)[:, None]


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


def _weights_path(variant: Optional[str], weights) -> Path:
    if variant is not None and variant not in VARIANTS:
        raise PcnormalError(f"unknown model {variant!r}; choose one of {', '.join(VARIANTS)}")
    return resolve_weights(variant or DEFAULT_VARIANT, weights)


def _mambahfit(points, query, index, variant, weights, device, batch_size, precision, threads,
               progress, views=1):
    import torch

    from .estimators.inference import mambahfit_normals

    path = _weights_path(variant, weights)
    net = _load_cached(path, variant)
    kw = {} if batch_size is None else {"batch_size": batch_size}
    before = torch.get_num_threads()
    torch.set_num_threads(int(threads) if threads is not None else network_threads())
    try:
        return mambahfit_normals(points, net, query_idx=query, index=index, device=device,
                                 precision=precision, progress=progress, views=views, **kw)
    finally:
        torch.set_num_threads(before)                     # no lasting side effect on the caller


def _network(points, index, variant, weights, device, batch_size, precision, threads, views,
             cache_path=None):
    """``network(idx, bar=None) -> normals``: MambaH-Fit at cloud indices (None: every point),
    answered from ``cache_path`` where an earlier call with the same network computed them."""

    def network(idx, bar=None):
        return _mambahfit(points, idx, index, variant, weights, device, batch_size, precision,
                          threads, bar, views)

    if cache_path is None:
        return network
    from .estimators.netcache import NetworkCache

    key = network_cache_key(variant, weights, device, precision, views)
    return NetworkCache(cache_path, points, key).wrap(network)


def network_cache_key(model: Optional[str] = None, weights: Optional[str | Path] = None,
                      device: str = "auto", precision: str = "auto", views: int = 1) -> dict:
    """What identifies MambaH-Fit's answers for :class:`pcnormal.estimators.netcache.NetworkCache`:
    the weights file's contents, the options that change the arithmetic, and (for "auto" precision,
    which means bf16 on bf16 hardware) whether this CPU has bf16."""
    from .runtime.device import cpu_has_bf16, resolve_device
    from .estimators.netcache import file_digest

    dev = resolve_device(device).type
    return {"weights": file_digest(_weights_path(model, weights)), "variant": model,
            "precision": str(precision).lower(), "views": int(views), "device": dev,
            "bf16_cpu": dev == "cpu" and cpu_has_bf16()}


def _budget_seconds(time_budget) -> Optional[float]:
    """``time_budget`` in seconds (a number or a duration string); None for none."""
    if time_budget is None:
        return None
    from .estimators.rates import parse_seconds

    return parse_seconds(time_budget)


def budget_rate(seconds: Optional[float], views: int = 1, model: Optional[str] = None,
                weights=None, device: str = "auto", precision: str = "auto",
                threads: Optional[int] = None):
    """The :class:`pcnormal.estimators.rates.Rate` that converts a time budget of ``seconds`` into
    network patches for a MambaH-Fit job with these options: the rate stored for this machine
    (:func:`pcnormal.estimators.rates.lookup`; compiled where the budget buys enough patches for the
    CPU path to compile), else the conservative default; None where there is none (a GPU not
    measured yet, options that do not describe a runnable job)."""
    from .estimators.rates import default_rate, lookup, network_key, with_compile

    key = network_key(device, precision, threads, model, weights, job="whole-cloud")
    if key is None:
        return None
    rate = lookup(key) or default_rate(key)
    if rate is not None:
        compiled = with_compile(key, (seconds or 0) * rate.patches_per_s / max(1, views))
        if compiled.compiled:
            rate = lookup(compiled) or rate
    return rate


def _whole_cloud(points, index, targets, settings, network, threads, progress, phase, report,
                 cloud_points=None):
    """MambaH-Fit by the whole-cloud pipeline: the network at the points that need it."""
    from .estimators.wholecloud import whole_cloud_normals

    if phase is None:                       # one plain progress callable: advance on transfer
        def phase(name, total):
            return progress if name == "transfer" else None
    workers = -1 if threads is None else int(threads)
    return whole_cloud_normals(points, network, settings, index=index, targets=targets,
                               workers=workers, phase=phase, report=report,
                               cloud_points=cloud_points)
