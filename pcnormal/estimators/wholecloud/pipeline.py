"""The pipeline: statistics, seeds and calibration, score, network, refinement, time budget,
transfer (the steps the package's docstring describes)."""
from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from ...neighbours import KNNIndex, batch_slices
from .budget import expected_share, order_key, shares, top_up_share, top_up_threshold
from .calibration import CALIBRATION, choose_scale
from .cover import hash01, voxel_seeds
from .faceplanes import confirmed_planes, explained
from .multiscale import NOISE_LIMITED_K, SCALES, multiscale_pca, unit
from .noise import TWO_SHEETS_KURTOSIS, height_kurtosis
from .score import disagreement, features, upper_quantile
from .settings import NetworkFn, ProgressFn, Settings, WholeCloudReport
from .transfer import areas, flat_planes, transfer
from .widefit import WideFit

SAMPLE = 4000          # points in the fixed statistics sample
SCORE_TAIL = 50        # sample points above the score's threshold (at least SAMPLE points,
SCORE_SAMPLE_MAX = 100_000   # at most this many)
REFINE_NEIGHBOURS = 8   # neighbours whose network normals decide whether a point is refined


class _Clock:
    """Seconds per phase into ``report.phases``."""

    def __init__(self, report: WholeCloudReport):
        import time

        self._time = time.perf_counter
        self._last = self._time()
        self._report = report

    def __call__(self, name: str) -> None:
        now = self._time()
        self._report.phases[name] = self._report.phases.get(name, 0.0) + now - self._last
        self._last = now


def _estimated_network(have: np.ndarray, around: Optional[np.ndarray], n: int) -> int:
    """The network count a full run would have, estimated from the points around the
    targets (a partial run only knows its own neighbourhood): ``have`` at ``around``, or
    ``have`` itself (a mask over those points) without ``around``."""
    at = have if around is None else have[around]
    return int(round(at.mean() * n)) if len(at) else 0


def whole_cloud_normals(points: np.ndarray, network: NetworkFn, settings: Settings,
                        index: Optional[KNNIndex] = None,
                        targets: Optional[np.ndarray] = None, workers: int = -1,
                        phase: Optional[Callable[[str, int], Optional[ProgressFn]]] = None,
                        report: Optional[WholeCloudReport] = None,
                        cloud_points: Optional[int] = None) -> np.ndarray:
    """Unit, unoriented normals at ``targets`` (default: every point) by the seeded pipeline.

    ``network(idx, progress)`` returns the network's normals at cloud indices ``idx``. With
    ``targets``, only what those points depend on is computed, and the answer there equals the
    full run's. ``phase(name, total)`` is called as each phase starts (features, calibrate,
    network, refine, budget, transfer) and may return a progress callable for it.
    ``cloud_points``: when ``points`` is a tile of a larger cloud, that cloud's size: the
    shares (and the ``max_patches`` cap and ``min_patches``, in proportion) follow it instead
    of the tile's. With ``settings.min_patches`` at least the cloud's size, the network runs
    at every point asked for, and nothing else is computed.
    """
    from ...neighbours import build_tree

    if index is None:
        index = build_tree(points)
    rep = report if report is not None else WholeCloudReport()
    n = index.n_points
    rep.n_points = n
    full = targets is None
    tg = np.arange(n, dtype=np.int64) if full else np.asarray(targets, np.int64).reshape(-1)
    tick = phase or (lambda name, total: None)
    clock = _Clock(rep)
    n_cloud = max(n, int(cloud_points or 0))
    budget, seed_ratio, refine = shares(settings, n_cloud)
    top = top_up_share(settings, n_cloud)
    rep.planned = int(round(n * (expected_share(settings, n_cloud))))
    if top is not None and top >= 1.0:
        # a time budget for every point: the network at every point asked for (= exact)
        rep.n_network = rep.n_budget = n
        idx = np.arange(n, dtype=np.int64) if full else tg
        out = network(idx, tick("network", len(idx)))
        clock("network")
        return np.asarray(out, dtype=np.float64)          # as exact returns it

    # 1. statistics from a fixed sample, seeds, calibration -----------------------------------
    by_hash = np.argsort(hash01(np.arange(n)), kind="stable")
    sample = np.sort(by_hash[:min(SAMPLE, n)])
    # the score's threshold: a sample with about SCORE_TAIL points above it (budgets are small)
    scored = np.sort(by_hash[:min(n, SCORE_SAMPLE_MAX,
                                  max(SAMPLE, int(np.ceil(SCORE_TAIL / max(budget, 1e-9)))))])
    s_h2 = multiscale_pca(index, sample, workers=workers)[2]
    dk, _ = index.query(sample, min(16, n), workers=workers)
    spacing = max(float(np.median(dk[:, -1])) / 2.0, 1e-12)
    area = n * np.pi * (2 * spacing) ** 2 / 16.0           # ~ surface area of the cloud
    h = np.sqrt(area / max(1.0, seed_ratio * n))
    seeds = voxel_seeds(index, h) if seed_ratio > 0 else np.zeros(0, np.int64)
    rep.n_seeds = len(seeds)
    pool = seeds if len(seeds) >= 32 else sample
    cal = np.sort(pool[np.argsort(hash01(pool + 7), kind="stable")[:CALIBRATION]])
    netn = np.zeros((n, 3))                                 # network normals where have
    have = np.zeros(n, dtype=bool)

    def run_network(idx, name):
        idx = np.unique(idx)
        idx = idx[~have[idx]]
        if len(idx):
            netn[idx] = network(idx, tick(name, len(idx)))
            have[idx] = True
        clock(name)
        return len(idx)

    clock("statistics")
    run_network(cal, "calibrate")
    c_normals, _, _ = multiscale_pca(index, cal, workers=workers)
    ks = choose_scale(c_normals, netn[cal])
    rep.k_star = SCALES[ks]
    sigma = float(np.sqrt(np.median(s_h2[ks])))             # noise (+ curvature) height
    # noise-limited by noise, or by two sheets that a wide neighbourhood spans (a thin plate)
    noise_limited = SCALES[ks] >= NOISE_LIMITED_K
    sheets = (noise_limited or settings.face_planes) and \
        height_kurtosis(index, cal, NOISE_LIMITED_K, workers) < TWO_SHEETS_KURTOSIS
    pool = noise_limited and not sheets
    wide = WideFit(index, ks, spacing, workers) \
        if settings.wide_fit and SCALES[ks] >= NOISE_LIMITED_K else None
    rep.wide_centres = 0 if wide is None else len(wide.centres)
    planes = None if sheets else \
        confirmed_planes(settings, index, ks, spacing, sigma, s_h2, wide, workers, cal,
                         netn[cal], c_normals[ks])
    rep.face_planes = planes is not None
    rims = sheets and noise_limited     # a thin plate: its rim must get the network
    s_score = features(index, scored, ks, workers, wide=wide, rims=rims)[1]
    s_explained = None if planes is None else explained(planes, index, scored)
    if s_explained is not None:               # the network would change little there
        s_score[s_explained] = 0.0
    thr = upper_quantile(s_score, budget)
    thr_refine = upper_quantile(s_score, budget + refine)
    is_seed = np.zeros(n, dtype=bool)
    is_seed[seeds] = True
    thr_top = None
    if top is not None:
        # the time budget: the order key above which the points beyond the plan (seeds,
        # calibration, score) bring plan + budget to ``top`` of the cloud. Seeds and calibration
        # are counted in the cloud (seeds prefer small hashes, as the sample does), the rest
        # from the sample's other points
        fixed = is_seed | have
        n_fixed = int(np.count_nonzero(fixed))
        rest = scored[~fixed[scored]]
        if n_fixed >= n or not len(rest):
            thr_top = -np.inf
        else:
            r_score = s_score[~fixed[scored]]
            r_key = order_key(r_score, rest)
            if s_explained is not None:
                r_key[s_explained[~fixed[scored]]] = -np.inf
            thr_top = top_up_threshold(r_key, r_score > thr,
                                       (top * n - n_fixed) / (n - n_fixed))

    # 2. the points the targets depend on, their features, the network at the chosen ----------
    kt = min(settings.neighbours, n)
    kr = min(REFINE_NEIGHBOURS, n)
    if full:
        outer = region = None
    else:
        region = np.unique(index.query(tg, kt, workers=workers)[1])
        outer = np.unique(index.query(region, kr, workers=workers)[1]) \
            if refine > 0 else region
    o_idx = np.arange(n, dtype=np.int64) if outer is None else outer
    o_nks, o_score = features(index, o_idx, ks, workers, tick("features", len(o_idx)),
                              wide=wide, rims=rims)
    o_explained = None if planes is None else explained(planes, index, o_idx)
    if o_explained is not None:
        o_score[o_explained] = 0.0
    clock("features")
    run_network(o_idx[(o_score > thr) | is_seed[o_idx]], "network")

    # 3. refinement: high-scoring points whose neighbours' network normals disagree -----------
    rep.n_refined = 0
    if refine > 0:
        r_idx = np.arange(n, dtype=np.int64) if region is None else region
        r_score = o_score if outer is None else o_score[np.searchsorted(outer, r_idx)]
        cand = r_idx[(r_score > thr_refine) & ~have[r_idx]]
        cos = disagreement(index, cand, kr, have, netn, workers)
        trig = np.unique(cand[cos < np.cos(np.radians(settings.refine_angle))])
        rep.refined = trig
        rep.n_refined = run_network(trig, "refine")

    # 4. the time budget: after the plan (so the plan is the same with or without it), the
    # points above the budget's threshold; with targets, those whose network the transfer reads
    rep.n_budget = 0
    planned = have[o_idx]
    if thr_top is not None:
        o_key = order_key(o_score, o_idx)
        if o_explained is not None:
            o_key[o_explained] = -np.inf
        o_top = o_key > thr_top
        planned = planned | o_top
        if full:
            rep.n_budget = run_network(o_idx[o_top], "budget")
        else:
            pos = np.searchsorted(outer, region)
            rep.n_budget = run_network(region[o_top[pos]], "budget")
    rep.n_network = int(have.sum()) if full else _estimated_network(planned, None, n)

    # 5. transfer ------------------------------------------------------------------------------
    out = np.empty((len(tg), 3))
    ki = min(max(settings.inlier_k, SCALES[ks]), n)

    def nks_of(idx):
        return o_nks[idx if outer is None else np.searchsorted(outer, idx)]

    # the sharp branch's fits weigh each neighbour by its area (noise-limited: no fits)
    area_of = areas(index, workers, every=full) if ki < NOISE_LIMITED_K else None
    flat = flat_planes(index, ki, spacing, s_h2, workers) if ki < NOISE_LIMITED_K else None
    bar = tick("transfer", len(tg))
    for sl in batch_slices(len(tg), max(256, (1 << 20) // ki)):
        rows = tg[sl]
        own = have[rows]
        res = netn[rows]
        rest = np.flatnonzero(~own)
        if o_explained is not None and len(rest):
            # the face planes decide these: their own k*-scale normal is the prior
            pos = rows[rest] if outer is None else np.searchsorted(outer, rows[rest])
            decided = o_explained[pos]
            res[rest[decided]] = o_nks[pos[decided]]
            rest = rest[~decided]
        if len(rest):
            pos = rows[rest] if outer is None else np.searchsorted(outer, rows[rest])
            res[rest] = transfer(index, rows[rest], o_nks[pos], have, netn, nks_of, kt, ki,
                                 sigma, workers, pool=pool, area_of=area_of, flat=flat)
        out[sl] = res
        if bar is not None:
            bar(len(rows))
    clock("transfer")

    # 6. face planes: under noise, the planes of flat wide neighbourhoods near a point --------
    if planes is not None:
        out = planes.normals(index.local_points[index.rank[tg]], unit(out), nks_of(tg))
        clock("face planes")
    return unit(out)
