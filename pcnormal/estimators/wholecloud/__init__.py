"""The whole-cloud pipeline: the network at a few points, its accuracy at all of them.

Running MambaH-Fit at every point of a scan costs hours on a CPU, while most of a surface is
smooth enough that a classical fit at the right scale gives the network's answer. This package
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
   weighted by how well the point's position fits each (:mod:`.faceplanes`):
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

The package, one step per module, in the order the data flows (:mod:`.pipeline` runs them):
:mod:`.settings` (knobs, report), :mod:`.cover` (fixed hash, voxel cover), :mod:`.multiscale`
(PCA at several scales), :mod:`.calibration` (k*), :mod:`.noise` (noise height, two sheets),
:mod:`.widefit` (noise-limited fits from centre moments), :mod:`.score` (score, threshold,
refinement test), :mod:`.budget` (shares, time budget), :mod:`.transfer`, :mod:`.faceplanes`.
"""

from .budget import (budget_patches, expected_share, largest_call, plan_patches, shares,
                     with_budget)
from .calibration import CALIBRATION
from .multiscale import NOISE_LIMITED_K, SCALES, multiscale_pca
from .pipeline import whole_cloud_normals
from .settings import (DEFAULT_TIME_BUDGET, QUALITIES, REF_POINTS, Settings, WholeCloudReport,
                       settings_for)
from .widefit import WideFit

__all__ = ["QUALITIES", "Settings", "WholeCloudReport", "settings_for", "whole_cloud_normals",
           "DEFAULT_TIME_BUDGET", "budget_patches", "plan_patches", "largest_call", "with_budget",
           "shares", "expected_share", "SCALES", "NOISE_LIMITED_K", "CALIBRATION", "REF_POINTS",
           "multiscale_pca", "WideFit"]
