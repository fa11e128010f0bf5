"""The whole-cloud pipeline: the network at a few points, its accuracy at all of them.

Running MambaH-Fit at every point of a scan costs hours on a CPU, while most of a surface is
smooth enough that a classical fit at the right scale gives the network's answer. This module
spends the network where it changes the answer and carries its accuracy to every other point:

1. **Statistics** from a fixed random sample of the cloud (point spacing, the score's quantile), so
   that every later decision at a point depends only on the point's own surroundings.
2. **Seeds**: a sparse cover (one point per voxel of a grid sized for ``seed_ratio`` of the points)
   on which the network always runs. A fixed subset of them **calibrates** the classical scale:
   the PCA neighbourhood size ``k*`` whose normals agree best with the network there (small on
   clean data, large under noise, where the network behaves like a wide fit; where the
   noise-limited 160 hardly beats 96, 96: :data:`SHARP_TIE`).
3. **Score**: how much the network would change the classical answer, from the point's own
   multi-scale PCA (the angle between its small- and ``k*``-scale normals, and its surface
   variation at ``k*``, each relative to the cloud's typical value so that noise is not mistaken
   for geometry). The network runs at the ``budget`` share of points with the highest score.
   On a thin plate (two sheets at a noise-limited k*) the score also counts how far the point
   lies from its wide neighbourhood's centre along the surface, so the network runs on the rim.
   With ``wide_fit`` (both shipped settings) and a noise-limited k* (160 or more), the k*-scale
   fits come from moments at a sparse cover of centres (:class:`WideFit`) instead of a
   k*-neighbour query at every point: the same scale, about five times cheaper.
4. **Refinement**: where the network normals around a point disagree (a crease between network
   points), the network runs there too, up to ``refine`` more of the cloud.
5. **Transfer**: where the classical fit is sharp (small ``k*``), every other point weighs,
   among its own ``k*``-scale normal and its nearest neighbours' network and ``k*``-scale
   normals, the ones its own neighbourhood supports about as well as the best (an inlier
   score), so that points on either side of a crease take their own face's normal and
   candidates on one face average out their errors (on the crease itself, in a clean cloud,
   the plane through the point decides; in a noisy one, a point whose wide neighbourhood of
   :data:`FLAT_K` points lies on a plane within the noise takes that plane's normal, which
   averages more noise away than the ``k*``-scale fits, where it agrees with the answer).
   Where it is noise-limited (large ``k*``), a choice by fit would chase the noise: under
   noise, the point takes the mean of its neighbours' wide-scale and network normals (all
   estimates of one noisy plane); where the wide scale comes from two sheets a neighbourhood
   spans (a thin plate: the heights about the plane are two-valued, not Gaussian), the mean
   of its neighbours' wide-scale normals takes the network's correction of those normals at
   its network neighbours instead, each counted by how nearly the point lies on that
   neighbour's plane (the rim's correction is not the sides').
   **Face planes** (noisy clouds, ``Settings.face_planes``; experimental, off in the shipped
   qualities: on noisy CAD they lose about as much as they win; never on a thin plate): the
   planes of flat wide neighbourhoods nearby decide the normal of every point they explain,
   weighted by how well the point's position fits each (:mod:`pcnormal.estimators.faceplanes`):
   beside a noisy sharp edge the face the point lies on, a blend where its position cannot tell;
   on flat faces the mean of several wide fits. The network is not run where they decide (not by
   score, not for refinement, not for the time budget): it would change little there.

6. **Time budget** (``Settings.min_patches``: a time budget times the network's rate, converted
   once before the run by :func:`budget_patches`): where it buys more patches than the plan
   above is expected to spend (:func:`plan_patches`), the network also runs, after refinement,
   at the points with the highest score among those the plan left out, until plan and budget
   together hold ``min_patches`` (a threshold on the score from the same fixed sample; ties by
   a fixed hash of the index). It only adds points to the plan, so a larger budget runs the
   network at a superset of the points, and a budget for every point is the network at every
   point (``exact``) without the rest of the pipeline.

The shares are those of a 100k-point cloud and fall as 1/sqrt(points) on denser ones (a crease
zone is a few neighbourhoods wide, so its share of the points falls with density).

Every point's answer depends on bounded local information (its neighbourhoods, the network at
network points among them, and the cloud statistics from the fixed sample), so ``targets`` can
restrict the work to what a few points depend on, with exactly the answer the full run gives
there; the benchmark uses this.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Optional, Sequence

import numpy as np

from ..errors import PcnormalError
from ..neighbours import KNNIndex, batch_slices
from .classical import pca_frames, variation_of

__all__ = ["QUALITIES", "Settings", "WholeCloudReport", "settings_for", "whole_cloud_normals",
           "DEFAULT_TIME_BUDGET", "budget_patches", "plan_patches", "with_budget"]

#: PCA neighbourhood sizes the calibration chooses ``k*`` from
SCALES = (12, 24, 48, 96, 160, 320, 448)
#: from this k* on, the classical fit is noise-limited: carry the network's corrections
NOISE_LIMITED_K = 160
SAMPLE = 4000          # points in the fixed statistics sample
SCORE_TAIL = 50        # sample points above the score's threshold (at least SAMPLE points,
SCORE_SAMPLE_MAX = 100_000   # at most this many)
CALIBRATION = 192      # seeds whose network normals choose k*


#: the shares in :class:`Settings` are those of a cloud of this many points; a denser cloud's
#: crease zones (a few neighbourhoods wide) hold a share that falls as 1/sqrt(points)
REF_POINTS = 100_000


@dataclass(frozen=True)
class Settings:
    """Knobs of the whole-cloud pipeline (``QUALITIES`` names the shipped sets).

    The shares are those of a cloud of :data:`REF_POINTS` points (at most; smaller clouds keep
    them) and fall as ``sqrt(REF_POINTS / points)`` on denser clouds; ``max_patches`` caps the
    network's total (seeds, score and refinement together) whatever the cloud's size.
    """

    budget: float = 0.06        # share of points (by score) the network runs at
    seed_ratio: float = 0.01    # share of points in the sparse seed cover
    refine: float = 0.05        # at most this share more (the next-highest scores), where the
    #                             network normals around a point disagree
    max_patches: Optional[int] = None
    refine_angle: float = 20.0  # degrees between network normals around a point that trigger it
    neighbours: int = 16        # neighbourhood of a point's candidate network normals
    inlier_k: int = 16          # neighbours that score each candidate
    wide_fit: bool = True       # noise-limited k*: the k*-scale fit from centre moments
    #                             (:class:`WideFit`: several times cheaper at k* = 448)
    face_planes: bool = False   # noisy clouds: flat wide neighbourhoods' planes decide the
    #                             normals near them (:mod:`pcnormal.estimators.faceplanes`;
    #                             experimental: off by default, see docs/wholecloud.md)
    min_patches: Optional[int] = None   # at least this many network patches in all (a time
    #                             budget x the network's rate: :func:`with_budget`); the points
    #                             beyond the plan go by score, highest first; of the whole cloud
    #                             when ``points`` is a tile (``cloud_points``)


QUALITIES = {
    "fast": Settings(budget=0.015, seed_ratio=0.005, refine=0.01, max_patches=4000),
    "balanced": Settings(),
    # "exact": the network at every point (no Settings)
}


#: seconds of network time ``pcnormal estimate`` buys per cloud by default, per quality (None: the
#: plan only). 3 minutes: the network at every point of a 5,000-point cloud on two cores (about
#: 28-40 patches/s), while the balanced plan of a 100k-point cloud (about 12,000 patches, 5 min
#: at 40 patches/s) is left as it is unless the measured rate is above about 65 patches/s.
DEFAULT_TIME_BUDGET = {"balanced": 180.0, "fast": None}


def settings_for(quality: str) -> Optional[Settings]:
    """The :class:`Settings` of ``quality`` ("fast" | "balanced"); None for "exact"."""
    if quality == "exact":
        return None
    if quality not in QUALITIES:
        raise PcnormalError(f"unknown quality {quality!r}; choose one of "
                            f"{', '.join(list(QUALITIES) + ['exact'])}")
    return QUALITIES[quality]


@dataclass
class WholeCloudReport:
    """What a whole-cloud run did (for the CLI's summary and the benchmark)."""

    n_points: int = 0
    n_network: int = 0               # patches the network ran (seeds + score + refinement)
    n_seeds: int = 0
    n_refined: int = 0
    n_budget: int = 0                # patches the time budget added to the plan
    planned: int = 0                 # patches planned for the cloud: max(plan, time budget)
    k_star: int = 0
    wide_centres: int = 0            # centres of the k*-scale fit (0: each point's own fit)
    face_planes: bool = False        # whether the face planes decided the points they explain
    phases: dict = field(default_factory=dict)    # phase -> seconds
    refined: Optional[np.ndarray] = None           # cloud indices the refinement added

    @property
    def network_share(self) -> float:
        return self.n_network / max(1, self.n_points)


ProgressFn = Callable[[int], None]
# network(cloud indices, progress or None) -> (n, 3) unit normals
NetworkFn = Callable[[np.ndarray, Optional[ProgressFn]], np.ndarray]


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(norm > 1e-300, norm, 1.0)


def _hash01(idx: np.ndarray) -> np.ndarray:
    """A fixed pseudo-random number in [0, 1) per point index (splitmix64)."""
    z = idx.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def _neighbour_sums(index: KNNIndex, rows: np.ndarray, scales: Sequence[int], workers: int):
    """One kNN query at the largest of ``scales`` (ascending) for the local ``rows``: each
    row's own position (B, 3) and, per scale, the sums of its k nearest neighbours' offsets from
    it, s1 (B, 3) and s2 (B, 3, 3), each neighbour entering the sums once."""
    _, nb = index.query_local(rows, scales[-1], workers=workers)
    loc = np.take(index.local_points, nb, axis=0)
    origin = loc[:, :1, :].copy()
    loc -= origin
    s1 = np.zeros((len(loc), 3))
    s2 = np.zeros((len(loc), 3, 3))
    sums, done = [], 0
    for k in scales:
        seg = loc[:, done:k]
        s1 = s1 + seg.sum(axis=1)
        s2 = s2 + np.matmul(seg.transpose(0, 2, 1), seg)
        sums.append((s1, s2))
        done = k
    return origin[:, 0], sums


def multiscale_pca(index: KNNIndex, idx: np.ndarray, scales: Sequence[int] = SCALES,
                   workers: int = -1):
    """PCA normals and surface variation at each scale for ``idx`` (cloud indices).

    One kNN query at the largest scale; each smaller scale uses the nearest prefix of it.
    Returns normals (S, Q, 3) float64, variation (S, Q) = lambda_min / sum(lambda) and the mean
    squared distance of the neighbours to their plane (S, Q) = lambda_min / k.
    """
    scales = [min(int(k), index.n_points) for k in scales]
    kmax = max(scales)
    q = len(idx)
    normals = np.empty((len(scales), q, 3))
    variation = np.empty((len(scales), q))
    height2 = np.empty((len(scales), q))
    order = np.argsort(scales, kind="stable")
    step = max(256, (1 << 20) // kmax)
    for sl in batch_slices(q, step):
        _, sums = _neighbour_sums(index, index.rank[idx[sl]], [scales[i] for i in order],
                                  workers)
        for i, (s1, s2) in zip(order, sums):
            k = scales[i]
            mean = s1 / k
            cov = s2 - k * mean[:, :, None] * mean[:, None, :]
            val, vec = np.linalg.eigh(cov)
            normals[i, sl] = vec[:, :, 0]
            height2[i, sl] = np.clip(val[:, 0], 0, None) / k
            variation[i, sl] = variation_of(val)
    return normals, variation, height2


#: a calibration seed whose PCA normal is further than this from the network's counts as wrong,
#: however far (a truncated loss): see :func:`_choose_scale`
CALIBRATION_CAP_DEG = 20.0
#: k* is the scale below NOISE_LIMITED_K where that one wins the calibration by less than this
#: share of its error (a noisy cube's sampling at 0.3 % that calibrated to 160 by 5 %: +1.03 ->
#: +0.31 against the network at 400 points): see :func:`_choose_scale`
SHARP_TIE = 0.1


def _choose_scale(pca: np.ndarray, net: np.ndarray) -> int:
    """The index into :data:`SCALES` of k*: the scale whose PCA normals ``pca`` (S, C, 3) agree
    best with the network's ``net`` (C, 3) at the C calibration seeds, by the mean of sin^2
    truncated at :data:`CALIBRATION_CAP_DEG`.

    Untruncated, the mean is decided by the few seeds at creases, where every scale is far off
    and a wider one is a little less far off at more of them: on a clean CAD cloud of 1M points
    it took k = 24 over 12 by 4 %, and the whole-cloud result went from the network's accuracy
    to twice its error (docs/wholecloud.md). Truncated, such a seed counts once, however wrong;
    under noise the small scales are wrong at most seeds, and the wide ones still win.

    Where :data:`NOISE_LIMITED_K` wins by less than :data:`SHARP_TIE` over the scale below it,
    that one is taken: its transfer (the sharp branch) chooses among candidates by fit and keeps
    a noisy edge that the noise-limited one blurs over a neighbourhood, and on a noisy face its
    wide plane within the noise (:data:`FLAT_K`) averages as much noise away.
    """
    err = 1.0 - _abs_cos(pca, net[None]) ** 2                  # (S, C) sin^2
    err = np.minimum(err, np.sin(np.radians(CALIBRATION_CAP_DEG)) ** 2).mean(axis=1)
    ks = int(np.argmin(err))
    if len(err) == len(SCALES) and SCALES[ks] == NOISE_LIMITED_K and \
            err[ks - 1] <= (1.0 + SHARP_TIE) * err[ks]:
        ks -= 1                                  # about as good: the sharp transfer's scale
    return ks


def _abs_cos(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.einsum("...i,...i->...", a, b))


def _voxel_seeds(index: KNNIndex, h: float) -> np.ndarray:
    """One point per occupied voxel of edge ``h``: the one with the smallest fixed hash."""
    pts = index.local_points
    cell = np.floor((pts - pts.min(axis=0)) / h).astype(np.int64)
    key = (cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)
    pri = _hash01(index.order)
    order = np.lexsort((pri, key))
    first = np.ones(len(order), dtype=bool)
    first[1:] = key[order[1:]] != key[order[:-1]]
    return np.sort(index.order[order[first]])


def _score(normals: np.ndarray, variation: np.ndarray, ks: int) -> np.ndarray:
    """How much the network is expected to change the answer: the angle (as 1 - |cos|) between
    the k*-scale normal and the next smaller scale's (the next larger for the smallest), plus
    the surface variation at k*. Scales below k* are noise-dominated, so they are not used."""
    if ks == 0:
        return variation[0]
    return (1.0 - _abs_cos(normals[ks - 1], normals[ks])) + variation[ks]


def shares(settings: Settings, n_points: int) -> tuple[float, float, float]:
    """(budget, seed ratio, refinement cap) for a cloud of ``n_points``: the settings' shares,
    falling as 1/sqrt(points) above :data:`REF_POINTS`, scaled down to ``max_patches``."""
    f = min(1.0, np.sqrt(REF_POINTS / max(1, n_points)))
    total = (settings.budget + settings.seed_ratio + settings.refine) * f
    if settings.max_patches is not None and total * n_points > settings.max_patches:
        f *= settings.max_patches / (total * n_points)
    return settings.budget * f, settings.seed_ratio * f, settings.refine * f


def expected_share(settings: Settings, n_points: int) -> float:
    """The share of ``n_points`` the network is expected to run at, at most (for time
    estimates before a run): the budget, the seeds and the refinement cap, or the share
    ``min_patches`` asks for where that is more."""
    if n_points <= 0:
        return 0.0
    plan = min(1.0, sum(shares(settings, n_points)) + CALIBRATION / n_points)
    return max(plan, min(1.0, (settings.min_patches or 0) / n_points))


def plan_patches(settings: Settings, n_points: int) -> int:
    """The network patches the shares of ``settings`` are expected to spend on ``n_points`` at
    most (:func:`expected_share` without ``min_patches``): what a time budget is compared with."""
    plain = replace(settings, min_patches=None)
    return int(expected_share(plain, n_points) * n_points)


def budget_patches(seconds: Optional[float], patches_per_s: Optional[float],
                   views: int = 1) -> int:
    """Network patches that ``seconds`` of network time buy at ``patches_per_s`` patch-views
    per second with ``views`` views per patch (0 without a budget or a rate). Loading and
    compiling the network are not counted: the rate is the steady one
    (:mod:`pcnormal.estimators.rates`)."""
    if not seconds or not patches_per_s or seconds <= 0 or patches_per_s <= 0:
        return 0
    return int(np.floor(float(seconds) * float(patches_per_s) / max(1, int(views)) + 1e-9))


def with_budget(settings: Settings, seconds: Optional[float], patches_per_s: Optional[float],
                views: int = 1) -> Settings:
    """``settings`` with ``min_patches`` bought by a time budget (unchanged without one)."""
    patches = budget_patches(seconds, patches_per_s, views)
    return replace(settings, min_patches=patches) if patches > 0 else settings


def _top_up_share(settings: Settings, n_points: int) -> Optional[float]:
    """The share of ``n_points`` the time budget asks for, where it is more than the plan's
    (:func:`plan_patches`); at most 1 (every point). None: the plan stands."""
    want = int(settings.min_patches or 0)
    if n_points <= 0 or want <= plan_patches(settings, n_points):
        return None
    return min(1.0, want / n_points)


#: ties in the score are broken by a fixed hash of the point's index, this small (a plane's
#: scores are all about 0: its points then take the time budget's network in an even spread)
ORDER_JITTER = 1e-12


def _order_key(score: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The order in which the time budget gives points the network: by score, then by hash."""
    return score + ORDER_JITTER * _hash01(np.asarray(idx, np.int64) + 11)


def _top_up_threshold(key: np.ndarray, planned: np.ndarray, share: float) -> float:
    """The order key above which the sample's points that the plan leaves out (``planned``
    False) must lie so that the plan and they together hold ``share`` of the sample."""
    need = int(round(share * len(key))) - int(np.count_nonzero(planned))
    rest = np.sort(key[~planned])[::-1]
    if need <= 0:
        return np.inf
    if need >= len(rest):
        return -np.inf
    return 0.5 * (rest[need - 1] + rest[need])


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
    from ..neighbours import build_tree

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
    top = _top_up_share(settings, n_cloud)
    rep.planned = int(round(n * (expected_share(settings, n_cloud))))
    if top is not None and top >= 1.0:
        # a time budget for every point: the network at every point asked for (= exact)
        rep.n_network = rep.n_budget = n
        idx = np.arange(n, dtype=np.int64) if full else tg
        out = network(idx, tick("network", len(idx)))
        clock("network")
        return np.asarray(out, dtype=np.float64)          # as exact returns it

    # 1. statistics from a fixed sample, seeds, calibration -----------------------------------
    by_hash = np.argsort(_hash01(np.arange(n)), kind="stable")
    sample = np.sort(by_hash[:min(SAMPLE, n)])
    # the score's threshold: a sample with about SCORE_TAIL points above it (budgets are small)
    scored = np.sort(by_hash[:min(n, SCORE_SAMPLE_MAX,
                                  max(SAMPLE, int(np.ceil(SCORE_TAIL / max(budget, 1e-9)))))])
    s_h2 = multiscale_pca(index, sample, workers=workers)[2]
    dk, _ = index.query(sample, min(16, n), workers=workers)
    spacing = max(float(np.median(dk[:, -1])) / 2.0, 1e-12)
    area = n * np.pi * (2 * spacing) ** 2 / 16.0           # ~ surface area of the cloud
    h = np.sqrt(area / max(1.0, seed_ratio * n))
    seeds = _voxel_seeds(index, h) if seed_ratio > 0 else np.zeros(0, np.int64)
    rep.n_seeds = len(seeds)
    pool = seeds if len(seeds) >= 32 else sample
    cal = np.sort(pool[np.argsort(_hash01(pool + 7), kind="stable")[:CALIBRATION]])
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
    ks = _choose_scale(c_normals, netn[cal])
    rep.k_star = SCALES[ks]
    sigma = float(np.sqrt(np.median(s_h2[ks])))             # noise (+ curvature) height
    # noise-limited by noise, or by two sheets that a wide neighbourhood spans (a thin plate)
    noise_limited = SCALES[ks] >= NOISE_LIMITED_K
    sheets = (noise_limited or settings.face_planes) and \
        _height_kurtosis(index, cal, NOISE_LIMITED_K, workers) < TWO_SHEETS_KURTOSIS
    pool = noise_limited and not sheets
    wide = WideFit(index, ks, spacing, workers) \
        if settings.wide_fit and SCALES[ks] >= NOISE_LIMITED_K else None
    rep.wide_centres = 0 if wide is None else len(wide.centres)
    planes = None if sheets else \
        _face_planes(settings, index, ks, spacing, sigma, s_h2, wide, workers, cal, netn[cal],
                     c_normals[ks])
    rep.face_planes = planes is not None
    rims = sheets and noise_limited     # a thin plate: its rim must get the network
    s_score = _features(index, scored, ks, workers, wide=wide, rims=rims)[1]
    s_explained = None if planes is None else _explained(planes, index, scored)
    if s_explained is not None:               # the network would change little there
        s_score[s_explained] = 0.0
    thr = _upper_quantile(s_score, budget)
    thr_refine = _upper_quantile(s_score, budget + refine)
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
            r_key = _order_key(r_score, rest)
            if s_explained is not None:
                r_key[s_explained[~fixed[scored]]] = -np.inf
            thr_top = _top_up_threshold(r_key, r_score > thr,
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
    o_nks, o_score = _features(index, o_idx, ks, workers, tick("features", len(o_idx)),
                               wide=wide, rims=rims)
    o_explained = None if planes is None else _explained(planes, index, o_idx)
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
        cos = _disagreement(index, cand, kr, have, netn, workers)
        trig = np.unique(cand[cos < np.cos(np.radians(settings.refine_angle))])
        rep.refined = trig
        rep.n_refined = run_network(trig, "refine")

    # 4. the time budget: after the plan (so the plan is the same with or without it), the
    # points above the budget's threshold; with targets, those whose network the transfer reads
    rep.n_budget = 0
    planned = have[o_idx]
    if thr_top is not None:
        o_key = _order_key(o_score, o_idx)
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
    area_of = _areas(index, workers, every=full) if ki < NOISE_LIMITED_K else None
    flat = _flat_planes(index, ki, spacing, s_h2, workers) if ki < NOISE_LIMITED_K else None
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
            res[rest] = _transfer(index, rows[rest], o_nks[pos], have, netn, nks_of, kt, ki,
                                  sigma, workers, pool=pool, area_of=area_of, flat=flat)
        out[sl] = res
        if bar is not None:
            bar(len(rows))
    clock("transfer")

    # 6. face planes: under noise, the planes of flat wide neighbourhoods near a point --------
    if planes is not None:
        out = planes.normals(index.local_points[index.rank[tg]], _unit(out), nks_of(tg))
        clock("face planes")
    return _unit(out)


#: the noise height is this quantile over the sample (edges and corners only add to a point's
#: heights: on a clean CAD cloud most points' wide neighbourhoods lie on one face)
NOISE_QUANTILE = 0.25


def _noise_height(h2: np.ndarray, n_points: int) -> float:
    """The noise alone in the mean squared plane heights ``h2`` (S, Q) of
    :func:`multiscale_pca` at a sample of a cloud of ``n_points``: at two wide scales (160 and
    448; at small ones the nearest neighbours of a noisy point are biased towards its own
    height), with the curvature term, which grows as k² (the radius⁴), taken out; the lower
    quantile :data:`NOISE_QUANTILE` over the sample (so that a clean cloud's edges do not pass
    for noise), as a height. Unlike the heights at k*, a smooth curved surface without noise
    gives about 0."""
    i1, i2 = SCALES.index(NOISE_LIMITED_K), len(SCALES) - 1
    k1, k2 = (min(SCALES[i], n_points) for i in (i1, i2))
    a = h2[i1]
    if k2 > k1:
        a = a - (h2[i2] - a) * k1 ** 2 / (k2 ** 2 - k1 ** 2)
    return float(np.sqrt(max(float(np.quantile(a, NOISE_QUANTILE)), 0.0)))


#: face planes are used where, at the calibration seeds they would decide (at least
#: PLANES_SEEDS of them), they agree with the network better than this share of the k*-scale
#: fit's disagreement (the median sin² of the angle)
PLANES_MARGIN = 0.5
PLANES_SEEDS = 16


def _face_planes(settings: Settings, index: KNNIndex, ks: int, spacing: float, sigma: float,
                 h2: np.ndarray, wide: Optional["WideFit"], workers: int, cal: np.ndarray,
                 net: np.ndarray, fit: np.ndarray):
    """The :class:`~pcnormal.estimators.faceplanes.FacePlanes` of a noisy cloud whose network
    confirms them, else None (a clean cloud, a curved one, or ``settings.face_planes`` off).
    The caller does not ask for a thin plate (heights two-valued, :data:`TWO_SHEETS_KURTOSIS`):
    its two sides are not noise about one plane.

    Noisy: the network agrees best with a classical fit wider than the smallest (k* > 12), and
    the crease choice's width (:data:`CREASE_WIDTH` × the transfer's neighbourhood radius) is
    below twice the noise height (:func:`_noise_height` of the sample's heights ``h2``, at most
    the k*-scale height ``sigma``): a point's position cannot pick its face by the plane
    through it. Confirmed: at the calibration seeds ``cal`` the planes would decide, their
    normals are closer to the network's ``net`` than :data:`PLANES_MARGIN` times the k*-scale
    fit's ``fit`` (on a curved noisy surface the noise hides the curvature of a wide
    neighbourhood, and the planes' mean blurs what the network gets right)."""
    from .faceplanes import FacePlanes

    if not settings.face_planes or ks == 0:
        return None
    sigma = min(sigma, _noise_height(h2, index.n_points))
    ki = min(max(settings.inlier_k, SCALES[ks]), index.n_points)
    if not _positions_blurred(sigma, spacing, ki):
        return None
    top = len(SCALES) - 1
    wide = wide if wide is not None and wide.scales[-1] == SCALES[top] \
        else WideFit(index, top, spacing, workers)
    planes = FacePlanes(wide, sigma, wide.edge / WIDE_EDGE, workers)
    decided = _explained(planes, index, cal)
    if np.count_nonzero(decided) < PLANES_SEEDS:
        return None
    at = index.local_points[index.rank[cal[decided]]]
    own = fit[decided]

    def disagreement(normals):       # the median: seeds on an edge, where the network is
        return float(np.median(1.0 - _abs_cos(normals, net[decided]) ** 2))   # wrong, aside

    if disagreement(planes.normals(at, own, own)) >= PLANES_MARGIN * disagreement(own):
        return None
    return planes


def _positions_blurred(noise: float, spacing: float, ki: int) -> bool:
    """Whether a noise height ``noise`` hides which face a point lies on: twice it above the
    crease choice's width (:data:`CREASE_WIDTH`) at the typical radius of ``ki`` neighbours
    (16 neighbours: 2 ``spacing``)."""
    return bool(2.0 * noise > CREASE_WIDTH * 2.0 * spacing * np.sqrt(ki / 16))


def _explained(planes, index: KNNIndex, idx: np.ndarray) -> np.ndarray:
    """Where the face planes decide the normal (support at least
    :data:`~pcnormal.estimators.faceplanes.EXPLAINED`): no network there."""
    from .faceplanes import EXPLAINED

    return planes.support(index.local_points[index.rank[idx]]) >= EXPLAINED


REFINE_NEIGHBOURS = 8   # neighbours whose network normals decide whether a point is refined
#: the crease choice of :func:`_transfer`: candidates scoring at least this share of the best's
#: inlier score are the shortlist; one of them this many degrees from the best marks a crease;
#: there the plane through the point decides, with this width (× the inlier neighbourhood's
#: radius), where it is at least twice the cloud's noise height
CREASE_SHORTLIST = 0.3
CREASE_ANGLE = 20.0
CREASE_WIDTH = 0.03
#: the heights of a neighbourhood about its plane have a kurtosis of 3 under Gaussian noise and
#: of 1 where it spans two parallel sheets (a plate a few point spacings thick); below this
#: median over the calibration seeds at k = 160, a noise-limited k* is taken to come from such
#: sheets, not from noise (see :func:`_transfer`'s ``pool``), and the face planes stay off
#: (:func:`_face_planes`). Uniform noise (1.8) counts as sheets: such a cloud keeps the
#: network's correction instead of pooling
TWO_SHEETS_KURTOSIS = 2.0
#: on such sheets (the noise-limited transfer without pooling), a network neighbour's correction
#: counts for a point by a Gaussian of the point's height over that neighbour's network plane,
#: this many point spacings wide: the sheets are clean, so positions tell a plate's rim from its
#: sides (a 1 x 1 x 0.02 plate with an exact network: RMSE 17.7 -> 3.9 deg with the rim's score)
SHEET_WIDTH = 0.5
#: the transfer's sharp branch blends its candidates with weights exp(SOFT_CHOICE (s - 1)), s a
#: candidate's inlier score over the best's (a candidate at 0.9 of the best weighs e^-1 of it)
SOFT_CHOICE = 10.0
#: the sharp transfer counts each neighbour in a fit by the surface it stands for: the square of
#: the distance to its DENSITY_K-th neighbour over the neighbourhood's mean, clipped to
#: [1 / DENSITY_CLIP, DENSITY_CLIP], so that a densely sampled face does not outvote a sparse one
#: by count alone (density stripes and gradients, scans)
DENSITY_K = 16
DENSITY_CLIP = 3.0
#: the sharp transfer's wide plane: where positions are too noisy for the crease choice and a
#: point's FLAT_K-neighbourhood lies on a plane within the noise (its mean squared height at most
#: FLAT_NOISE times the cloud's noise height squared, :func:`_noise_height`), that plane's normal
#: is the point's: on a noisy face it averages FLAT_K points' noise where the k*-scale fits
#: average k* (a noisy cube: flat-face median error 1.9 -> 0.5 deg). It refines the answer, never
#: overturns it: a plane more than FLAT_AGREE degrees from the point's answer is left alone (a
#: strip of surface narrower than the neighbourhood, a noisy thin blade: heights within the
#: noise about a plane that is not the surface's)
FLAT_K = 320
FLAT_NOISE = 1.5
FLAT_AGREE = 10.0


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


SCORE_FLOOR = 1e-5     # below this score (a plane, or a sphere of 100k points) no network


def _upper_quantile(score: np.ndarray, share: float) -> float:
    """The score above which ``share`` of the sample lies (inf for share 0, -inf for 1)."""
    if share <= 0:
        return np.inf
    if share >= 1:
        return -np.inf
    return max(float(np.quantile(score, 1.0 - share)), SCORE_FLOOR)


def _estimated_network(have: np.ndarray, around: Optional[np.ndarray], n: int) -> int:
    """The network count a full run would have, estimated from the points around the
    targets (a partial run only knows its own neighbourhood): ``have`` at ``around``, or
    ``have`` itself (a mask over those points) without ``around``."""
    at = have if around is None else have[around]
    return int(round(at.mean() * n)) if len(at) else 0


def _features(index: KNNIndex, idx: np.ndarray, ks: int, workers: int, progress=None,
              wide: Optional["WideFit"] = None, rims: bool = False):
    """The k*-scale PCA normal and the score at ``idx``, in batches: (Q, 3), (Q,); from
    ``wide``'s centre moments where given (a noise-limited k*), else each point's own fit.
    With ``rims`` (two sheets at a noise-limited k*: a thin plate, whose k*-scale fit does not
    see its rim), the score adds how far the nearest centres' means lie from the point along
    the surface (:meth:`WideFit.fit`'s offsets: about 0.4 on the rim, 0.14 on the sides)."""
    normals = np.empty((len(idx), 3))
    score = np.empty(len(idx))
    lo = max(ks - 1, 0)
    scales = SCALES[lo:ks + 1] if ks > 0 else SCALES[:1]
    for sl in batch_slices(len(idx), 65536):
        rim = []                                 # with ``rims``: [the centres' offsets]
        if wide is not None:
            nrm, var, *rim = wide.fit(idx[sl], offsets=rims)
        else:
            nrm, var, _ = multiscale_pca(index, idx[sl], scales=scales, workers=workers)
        normals[sl] = nrm[-1]
        score[sl] = _score(nrm, var, len(scales) - 1) + sum(rim)
        if progress is not None:
            progress(sl.stop - sl.start)
    return normals, score


#: the wide fit's centres: a voxel cover with edge this share of the k*-neighbourhood's radius
WIDE_EDGE = 0.5
#: the centres whose moments a point's wide fit blends
WIDE_CENTRES = 8


def _centred_weights(g: np.ndarray, e: np.ndarray, normal: np.ndarray,
                     scale: float) -> np.ndarray:
    """Weights (Q, m) near ``g`` (which sum to one) that centre the blend on the point: the
    least-squares change of ``g`` (relative to it) after which the offsets ``e`` (Q, m, 3) of
    the centres' means, projected on the plane across ``normal`` (Q, 3), average to zero,
    clipped at zero and renormalised. The point's noise along the normal is left alone;
    negative weights would extrapolate the centres' noise instead of averaging it."""
    e = e - np.einsum("qmi,qi->qm", e, normal)[:, :, None] * normal[:, None, :]
    x = np.concatenate([np.ones(e.shape[:2] + (1,)), e / scale], axis=2)    # (Q, m, 4)
    a = np.einsum("qm,qmi,qmj->qij", g, x, x)
    a[:, 1:, 1:] += 1e-3 * np.eye(3) * g.sum(axis=1)[:, None, None]       # the normal axis
    rhs = np.zeros(a.shape[:2])
    rhs[:, 0] = 1.0
    coef = np.linalg.solve(a, rhs[:, :, None])[:, :, 0]                   # (Q, 4)
    w = np.clip(g * np.einsum("qmi,qi->qm", x, coef), 0, None)
    return w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)


def _blend(w: np.ndarray, cov: np.ndarray):
    """The weighted mean of covariances ``cov`` (Q, m, 3, 3) with weights ``w`` (Q, m):
    eigenvalues and eigenvectors (ascending). Not the mixture's covariance: under noise the
    centres' means scatter across the surface, and their spread would add to the normal's
    variance (at 0.6 % noise on a 1M-point CAD cloud it cost 2 degrees)."""
    return np.linalg.eigh(np.einsum("qm,qmij->qij", w, cov))


class WideFit:
    """PCA at a noise-limited k* (and the scale below it) from moments at a sparse set of
    centres, instead of a k*-neighbour query at every point.

    At k* = 448 the neighbourhood's radius is about ten point spacings, so the fits of points a
    few spacings apart share most of their neighbours and differ by their noise, not their
    geometry. The centres are a voxel cover (edge :data:`WIDE_EDGE` of that radius: about 1
    in 30 points at k* = 448, 1 in 12 at 160); each keeps the mean and covariance of its k
    nearest neighbours, and a point's covariance is the mean of its :data:`WIDE_CENTRES`
    nearest centres' covariances, weighted by a Gaussian of the distance and re-weighted so
    that the centres' means average to the point along the surface (:func:`_centred_weights`;
    without it a curved surface's normal is that of a spot beside the point). Centres'
    moments are computed when first needed, so a partial run (``targets``) computes those
    around its points only, with the same answer.
    """

    def __init__(self, index: KNNIndex, ks: int, spacing: float, workers: int = -1,
                 below: bool = True):
        from scipy.spatial import cKDTree

        self.index, self.workers = index, workers
        lo = max(ks - 1, 0) if below else ks     # without ``below``: k* alone
        self.scales = tuple(min(k, index.n_points) for k in SCALES[lo:ks + 1])
        radius = 2.0 * spacing * np.sqrt(self.scales[-1] / 16.0)   # 16 neighbours: 2 spacings
        self.edge = max(WIDE_EDGE * radius, 1e-12)
        self.centres = _voxel_seeds(index, self.edge)
        self.tree = cKDTree(index.local_points[index.rank[self.centres]])
        c, s = len(self.centres), len(self.scales)
        self.means = np.zeros((s, c, 3))           # of each scale's neighbourhoods
        self.mean = self.means[-1]                 # of the k*-neighbourhoods (a view)
        self.cov = np.zeros((s, c, 3, 3))
        self.done = np.zeros(c, dtype=bool)

    def _moments(self, j: np.ndarray) -> None:
        """Covariance and mean of each scale's neighbourhood at centres ``j``."""
        j = j[~self.done[j]]
        index = self.index
        j = j[np.argsort(index.rank[self.centres[j]])]                 # compact batches
        for sl in batch_slices(len(j), max(256, (1 << 20) // self.scales[-1])):
            jj = j[sl]
            origin, sums = _neighbour_sums(index, index.rank[self.centres[jj]], self.scales,
                                           self.workers)
            for i, (k, (s1, s2)) in enumerate(zip(self.scales, sums)):
                mu = s1 / k
                self.cov[i, jj] = s2 / k - mu[:, :, None] * mu[:, None, :]
                self.means[i, jj] = mu + origin
        self.done[j] = True

    def fit(self, idx: np.ndarray, heights: bool = False, offsets: bool = False):
        """Normals (S, Q, 3) and surface variation (S, Q) at cloud indices ``idx`` for the
        scales (k* and the one below it, or k* alone); with ``heights``, also the mean squared
        height about each plane (S, Q); with ``offsets``, also how far (Q,) the nearest
        centres' means lie from the point along the surface, over the k*-neighbourhood's radius
        (about 0.4 at a boundary of the surface, where every centre lies to one side)."""
        index = self.index
        m = min(WIDE_CENTRES, len(self.centres))
        at = index.local_points[index.rank[idx]]
        dist, j = self.tree.query(at, m, workers=self.workers)
        dist, j = dist.reshape(len(idx), m), j.reshape(len(idx), m)
        self._moments(np.unique(j))
        w = np.exp(-(dist / self.edge) ** 2)
        w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
        across = _blend(w, self.cov[-1][j])[1][:, :, 0]
        e = self.mean[j] - at[:, None, :]
        if offsets:
            off = np.einsum("qm,qmi->qi", w, e)
            off -= np.einsum("qi,qi->q", off, across)[:, None] * across
            offset = np.linalg.norm(off, axis=1) * (WIDE_EDGE / self.edge)
        w = _centred_weights(w, e, across, self.edge)
        normals = np.empty((len(self.scales), len(idx), 3))
        variation = np.empty((len(self.scales), len(idx)))
        height2 = np.empty((len(self.scales), len(idx)))
        for i in range(len(self.scales)):
            val, vec = _blend(w, self.cov[i][j])
            normals[i] = vec[:, :, 0]
            variation[i] = variation_of(val)
            height2[i] = np.clip(val[:, 0], 0, None)
        out = (normals, variation) + ((height2,) if heights else ())
        return out + ((offset,) if offsets else ())


def _height_kurtosis(index: KNNIndex, idx: np.ndarray, k: int, workers: int) -> float:
    """The median over ``idx`` of the kurtosis (m4 / m2²) of the heights of each point's ``k``
    nearest neighbours about their plane (0 where they all lie on it)."""
    k = min(k, index.n_points)
    _, nb = index.query_local(index.rank[idx], k, workers=workers)
    loc = np.take(index.local_points, nb, axis=0)
    loc -= loc.mean(axis=1, keepdims=True)
    hgt = np.einsum("bki,bi->bk", loc, pca_frames(loc)[0][:, :, 2])
    m2 = np.mean(hgt ** 2, axis=1)
    m4 = np.mean(hgt ** 4, axis=1)
    return float(np.median(np.where(m2 > 0, m4 / np.maximum(m2, 1e-300) ** 2, 0.0)))


def _disagreement(index: KNNIndex, rows: np.ndarray, k: int, have: np.ndarray,
                  netn: np.ndarray, workers: int) -> np.ndarray:
    """Per row, the smallest |cos| between a network normal among its ``k`` nearest neighbours
    and their (sign-aligned) mean; 1 where fewer than two of them are network points."""
    out = np.ones(len(rows))
    for sl in batch_slices(len(rows), 65536):
        _, nb = index.query(rows[sl], k, workers=workers)
        mask = have[nb]                                          # (B, k)
        v = netn[nb] * mask[:, :, None]
        first = np.argmax(mask, axis=1)
        ref = v[np.arange(len(nb)), first]                       # (B, 3)
        v = v * np.where(np.einsum("bki,bi->bk", v, ref) < 0, -1.0, 1.0)[:, :, None]
        mean = _unit(v.sum(axis=1))
        cos = np.abs(np.einsum("bki,bi->bk", v, mean))
        cos = np.where(mask, cos, 1.0).min(axis=1)
        out[sl] = np.where(mask.sum(axis=1) >= 2, cos, 1.0)
    return out


def _areas(index: KNNIndex, workers: int,
           every: bool = False) -> Callable[[np.ndarray], np.ndarray]:
    """``area_of(idx)``: the squared distance of each point to its :data:`DENSITY_K`-th
    neighbour (the surface it stands for, up to a constant), each point's queried once: all of
    them now with ``every`` (a full run), else as they are asked for."""
    k = min(DENSITY_K, index.n_points)
    if every:
        area = np.empty(index.n_points)
        for sl in batch_slices(index.n_points, 1 << 18):
            area[sl] = index.query(np.arange(sl.start, sl.stop), k, workers=workers)[0][:, -1] ** 2
        return area.__getitem__
    area = np.full(index.n_points, np.nan)

    def area_of(idx: np.ndarray) -> np.ndarray:
        miss = np.unique(idx[np.isnan(area[idx])])
        if len(miss):
            dk, _ = index.query(miss, k, workers=workers)
            area[miss] = dk[:, -1] ** 2
        return area[idx]

    return area_of


def _area_weights(area: np.ndarray) -> np.ndarray:
    """(R, k) weights of neighbourhoods whose points' areas are ``area`` (R, k): each over the
    row's mean, clipped to [1 / :data:`DENSITY_CLIP`, :data:`DENSITY_CLIP`]."""
    area = area / np.maximum(area.mean(axis=1, keepdims=True), 1e-300)
    return np.clip(area, 1.0 / DENSITY_CLIP, DENSITY_CLIP)


class _FlatPlanes:
    """The wide plane of :data:`FLAT_K` neighbours at any point (from a :class:`WideFit`'s
    centre moments) and the noise it is judged against."""

    def __init__(self, wide: "WideFit", noise: float):
        self.wide, self.noise = wide, noise

    def __call__(self, rows: np.ndarray):
        """(normals (R, 3), mask (R,)): the wide planes at ``rows``, and where one lies within
        the noise."""
        normals, _, height2 = self.wide.fit(rows, heights=True)
        return normals[-1], height2[-1] <= FLAT_NOISE * self.noise ** 2


def _flat_planes(index: KNNIndex, ki: int, spacing: float, h2: np.ndarray,
                 workers: int) -> Optional[_FlatPlanes]:
    """:class:`_FlatPlanes` for the sharp transfer of a noisy cloud (noise height, from the
    sample's heights ``h2``, above half the crease choice's width at a typical ``ki``-radius:
    positions cannot pick a face), else None (a clean cloud: the crease choice decides)."""
    noise = _noise_height(h2, index.n_points)
    if not _positions_blurred(noise, spacing, ki):
        return None
    return _FlatPlanes(WideFit(index, SCALES.index(FLAT_K), spacing, workers, below=False), noise)


def _transfer(index: KNNIndex, rows: np.ndarray, own: np.ndarray, have: np.ndarray,
              netn: np.ndarray, nks_of, kt: int, ki: int, sigma: float,
              workers: int, pool: bool = False,
              area_of: Optional[Callable[[np.ndarray], np.ndarray]] = None,
              flat: Optional[_FlatPlanes] = None) -> np.ndarray:
    """Normals (R, 3) at non-network ``rows`` from their own k*-scale normal ``own`` and the
    network normals among their ``kt`` nearest neighbours.

    Where the classical fit is sharp (k* below :data:`NOISE_LIMITED_K`) the row scores its own
    normal, those network normals and those neighbours' own k*-scale normals by how well its
    ``ki`` nearest neighbours fit each one's plane (at the neighbourhood's median height; a
    Gaussian inlier score, each neighbour counted by the surface it stands for:
    :func:`_area_weights`), and takes their mean weighted by how close each score comes to the
    best's (:data:`SOFT_CHOICE`): a point beside a crease takes its own face's normal, and where
    candidates on one face fit about as well their errors average out. Where shortlisted
    candidates far apart fit about as well (a point on the crease) and positions are precise,
    the plane through the point itself decides (see :data:`CREASE_SHORTLIST`); where they are
    not, a wide plane within the noise (``flat``, :data:`FLAT_K`) decides where there is one.
    Where the fit is noise-limited, choosing by fit would chase the noise; instead, with
    ``pool`` (the cloud's noise is noise: :data:`TWO_SHEETS_KURTOSIS`), the mean of the ``kt``
    neighbours' k*-scale normals (the row's own among them) and of the network normals among
    them; without (two sheets, a thin plate), the mean of the k*-scale normals takes the
    network's correction of the k*-scale normal at the network neighbours (mean of net -
    classical), each counted by how nearly the row lies on that neighbour's network plane
    (:data:`SHEET_WIDTH`).
    """
    r = len(rows)
    noisy = ki >= NOISE_LIMITED_K
    d, nb = index.query(rows, kt if noisy else max(kt, ki), workers=workers)
    nbt = nb[:, :kt]
    mask = have[nbt]
    if noisy:
        nk = nks_of(nbt)                                     # (R, kt, 3) the neighbours'
        nk *= np.where(np.einsum("rki,ri->rk", nk, own) < 0, -1.0, 1.0)[:, :, None]
        nt = netn[nbt]
        nt *= np.where(np.einsum("rki,rki->rk", nt, nk) < 0, -1.0, 1.0)[:, :, None]
        if pool:            # noise: the network normals are more estimates of the same plane
            return _unit(nk.sum(axis=1) + (nt * mask[:, :, None]).sum(axis=1))
        # each network neighbour's correction counts by how nearly the row lies on its
        # plane: beside a plate's rim, the sides' points do not take the rim's correction
        off = np.take(index.local_points, index.rank[nbt], axis=0)
        off -= np.take(index.local_points, index.rank[rows], axis=0)[:, None, :]
        hgt = np.einsum("rki,rki->rk", off, nt)
        tau = SHEET_WIDTH * d[:, kt - 1:kt] / (2.0 * np.sqrt(kt / 16.0))   # spacings
        on = np.exp(-(hgt / np.maximum(tau, 1e-300)) ** 2) * mask
        delta = ((nt - nk) * on[:, :, None]).sum(axis=1)
        base = _unit(nk.sum(axis=1))                         # k*-scale normals, their mean
        return _unit(base + delta / np.maximum(mask.sum(axis=1), 1)[:, None])
    # candidates: the row's own normal, its neighbours' network normals and their own
    # k*-scale normals (a neighbour further into the row's face has a clean one)
    cands = np.concatenate([own[:, None, :], netn[nbt], nks_of(nbt)], axis=1)   # (R, C, 3)
    valid = np.concatenate([np.ones((r, 1), bool), mask, np.ones((r, kt), bool)], axis=1)
    cen = index.local_points
    loc = np.take(cen, index.rank[nb[:, :ki]], axis=0)
    loc -= np.take(cen, index.rank[rows], axis=0)[:, None, :]             # (R, ki, 3)
    tau = np.maximum(np.maximum(d[:, ki - 1:ki] * 0.1, 2.0 * sigma), 1e-300)   # (R, 1)
    hgt = np.einsum("rki,rci->rck", loc, cands)                            # (R, C, ki)
    area_of = area_of or _areas(index, workers)
    area = _area_weights(area_of(nb[:, :ki]))[:, None, :]                # (R, 1, ki)
    fit = np.exp(-((hgt - np.median(hgt, axis=2, keepdims=True)) / tau[:, :, None]) ** 2)
    fit = np.where(valid, (fit * area).sum(axis=2), -np.inf)
    best = np.argmax(fit, axis=1)
    hard = cands[np.arange(r), best]
    # the candidates weighed by how close their score comes to the best's (sign-aligned to it):
    # neighbours on one face average out their noise, and where two faces fit about as well
    # the answer hedges between them rather than guessing
    w = np.exp(SOFT_CHOICE * (fit / np.maximum(fit[np.arange(r), best], 1e-300)[:, None] - 1.0))
    w *= np.where(np.einsum("rci,ri->rc", cands, hard) < 0, -1.0, 1.0)
    out = _unit(np.einsum("rc,rci->ri", w, cands))
    # a crease: candidates far apart fit the neighbourhood about as well (each face holds part
    # of it). Where positions are precise (clean clouds), the face the row lies on decides: the
    # shortlisted plane through the row itself that most neighbours lie on.
    width = d[:, ki - 1] * CREASE_WIDTH
    a = np.flatnonzero(width >= 2.0 * sigma)
    if len(a):
        short = valid[a] & (fit[a] >= CREASE_SHORTLIST * fit[a, best[a]][:, None])
        far = np.abs(np.einsum("aci,ai->ac", cands[a], hard[a])) < np.cos(np.radians(CREASE_ANGLE))
        crease = (short & far).any(axis=1)
        a, short = a[crease], short[crease]
        own_plane = np.exp(-(hgt[a] / np.maximum(width[a], 1e-300)[:, None, None]) ** 2)
        # among the shortlist, the plane with the most neighbours on it (ties: the better fit)
        own_plane = np.where(short, (own_plane * area[a]).sum(axis=2) + 1e-9 * fit[a], -np.inf)
        out[a] = cands[a, np.argmax(own_plane, axis=1)]
    if flat is not None:
        # a noisy face: where the crease choice cannot apply, a wide plane within the noise
        b = np.flatnonzero(width < 2.0 * flat.noise)
        if len(b):
            normals, within = flat(rows[b])
            within &= _abs_cos(normals, out[b]) >= np.cos(np.radians(FLAT_AGREE))
            out[b[within]] = normals[within]
    return out
