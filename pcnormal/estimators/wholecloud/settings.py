"""The whole-cloud pipeline's knobs (:class:`Settings`, the shipped ``QUALITIES``, the default
time budget) and what a run reports (:class:`WholeCloudReport`)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from ...errors import PcnormalError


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
    #                             (:class:`.widefit.WideFit`: several times cheaper at k* = 448)
    face_planes: bool = False   # noisy clouds: flat wide neighbourhoods' planes decide the
    #                             normals near them (:mod:`.faceplanes`;
    #                             experimental: off by default, see docs/wholecloud.md)
    min_patches: Optional[int] = None   # at least this many network patches in all (a time
    #                             budget x the network's rate: :func:`.budget.with_budget`);
    #                             the points beyond the plan go by score, highest first; of the
    #                             whole cloud when ``points`` is a tile (``cloud_points``)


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
