"""How many patches the network gets: the plan's shares of a cloud, a time budget converted to
patches, and the order in which the budget gives points the network beyond the plan."""
from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from .calibration import CALIBRATION
from .cover import hash01
from .settings import REF_POINTS, Settings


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


def largest_call(settings: Settings, n_points: int, bought: int = 0) -> int:
    """The most patches one network call of the run is expected to take: the plan's main call
    (the score's budget and the seeds; calibration and refinement are calls of their own), or
    the time budget's top-up beyond it where that is more. Whether the run compiles the network
    is decided per call (:func:`pcnormal.estimators.inference.will_compile`), so this, not the
    run's total, says which rate the run goes at."""
    b, s, _ = shares(settings, n_points)
    main = min(n_points, int((b + s) * n_points))
    return max(main, min(n_points, int(bought)) - main)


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


def top_up_share(settings: Settings, n_points: int) -> Optional[float]:
    """The share of ``n_points`` the time budget asks for, where it is more than the plan's
    (:func:`plan_patches`); at most 1 (every point). None: the plan stands."""
    want = int(settings.min_patches or 0)
    if n_points <= 0 or want <= plan_patches(settings, n_points):
        return None
    return min(1.0, want / n_points)


#: ties in the score are broken by a fixed hash of the point's index, this small (a plane's
#: scores are all about 0: its points then take the time budget's network in an even spread)
ORDER_JITTER = 1e-12


def order_key(score: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The order in which the time budget gives points the network: by score, then by hash."""
    return score + ORDER_JITTER * hash01(np.asarray(idx, np.int64) + 11)


def top_up_threshold(key: np.ndarray, planned: np.ndarray, share: float) -> float:
    """The order key above which the sample's points that the plan leaves out (``planned``
    False) must lie so that the plan and they together hold ``share`` of the sample."""
    need = int(round(share * len(key))) - int(np.count_nonzero(planned))
    rest = np.sort(key[~planned])[::-1]
    if need <= 0:
        return np.inf
    if need >= len(rest):
        return -np.inf
    return 0.5 * (rest[need - 1] + rest[need])
