"""The MambaH-Fit patch pipeline (spec section 1, HSurf-Net / PCPNet style).

For each query point:

1. its N nearest neighbours (N = 700 by default), nearest first, the query itself in row 0;
2. minus the query point, so the query is at the origin;
3. divided by the distance to the farthest (N-th) neighbour, so the patch lies in the unit ball;
4. rotated into its PCA frame: R's columns are the principal directions of the mean-centred patch,
   by decreasing variance (the left singular vectors of P̄ᵀ), and the rows are rotated as
   ``p ← p·R``: x = largest variance, y = middle, z = smallest (close to the normal).

A predicted normal n̂ (in the frame) goes back to the world as ``n_world = n̂·Rᵀ``
(:func:`to_world`).

Conventions and rules:

- Sign of each principal direction: eigenvectors are only defined up to sign, and the network is not
  invariant to flipping an axis, so each column r_k of R is oriented such that Σ_i p_i·r_k ≥ 0
  (p_i relative to the query), i.e. towards the side where the patch's centroid lies. This makes the
  frame, and so the prediction, a function of the geometry alone: a rotated cloud gives exactly the
  rotated normal. R may be a reflection (det −1); for unoriented normals that does not matter.
- Fewer than N points in the cloud (P < N): the P-point neighbour list (all points, nearest first)
  is repeated cyclically until it has N rows, so row j is neighbour j mod P; the scale is the
  distance to the farthest of the P points. The first rows, which become the tokens, stay
  nearest-first.
- Degenerate patches: a patch whose points all coincide (radius 0) is left unscaled (all zeros);
  coplanar/collinear patches get a valid orthonormal frame from ``eigh``. The outputs stay finite.
- Arithmetic is float64 (on the index's centred coordinates) until the patch is centred, scaled and
  rotated; only the result is cast to float32.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = ["Patches", "extract_patches", "pca_frames", "to_world", "build_index", "flip_frames",
           "FRAME_FLIPS"]


@dataclass
class Patches:
    """A batch of Q patches of N points in their PCA frames."""

    pos: np.ndarray                       # (Q, N, 3) float32: the patch, query at the origin, row 0
    rot: np.ndarray                       # (Q, 3, 3) float32: R, world → frame is p·R
    normal: Optional[np.ndarray] = None   # (Q, 3) float32: the query's normal in the frame (n·R)
    scale: Optional[np.ndarray] = None    # (Q,) float64: the farthest neighbour's distance
    idx: Optional[np.ndarray] = None      # (Q, N) int64: cloud indices of the rows

    def __len__(self) -> int:
        return int(self.pos.shape[0])


def build_index(points: np.ndarray):
    """The project's kd-tree (:func:`pcnormal.neighbours.build_tree`) on ``points``."""
    from ..neighbours import build_tree

    return build_tree(points)


def pca_frames(pos: np.ndarray) -> np.ndarray:
    """Rotations R (Q, 3, 3) of patches ``pos`` (Q, N, 3): columns = principal directions.

    Columns are sorted by decreasing variance of the mean-centred patch and oriented so that
    Σ_i pos_i·r_k ≥ 0 (see the module docstring).
    """
    pos = np.asarray(pos, dtype=np.float64)
    centred = pos - pos.mean(axis=1, keepdims=True)                       # (Q, N, 3)
    cov = np.matmul(centred.transpose(0, 2, 1), centred)                 # (Q, 3, 3)
    _, vec = np.linalg.eigh(cov)                                          # ascending eigenvalues
    rot = vec[:, :, ::-1].copy()                                          # decreasing variance
    s = np.matmul(pos.sum(axis=1)[:, None, :], rot)[:, 0]               # Σ_i p_i·r_k  (Q, 3)
    sign = np.where(s < 0.0, -1.0, 1.0)
    return rot * sign[:, None, :]


def extract_patches(points: np.ndarray, index, query_idx: np.ndarray, patch_size: int = 700,
                    normals: Optional[np.ndarray] = None, workers: int = -1) -> Patches:
    """Patches around ``points[query_idx]``, in their PCA frames.

    Parameters
    ----------
    points : (P, 3) array of the cloud (world coordinates); only used if ``index`` is None.
    index : a :class:`pcnormal.neighbours.KNNIndex` on ``points`` (or None: one is built).
    query_idx : (Q,) int indices of the query points.
    patch_size : N, the points per patch.
    normals : optional (P, 3) normals of the cloud; the queries' are rotated into the frames.

    Returns :class:`Patches` with ``pos`` (Q, N, 3) float32, ``rot`` (Q, 3, 3) float32 and
    ``normal`` (Q, 3) float32 in the frame (or None).
    """
    if index is None:
        index = build_index(points)
    query_idx = np.asarray(query_idx, dtype=np.int64).reshape(-1)
    n = int(patch_size)
    # Gathered in the index's spatial order (local positions): the same float64 coordinates as
    # index.centred_points, from memory that neighbours share.
    cloud = index.local_points                                            # (P, 3) float64
    p_total = cloud.shape[0]
    k = min(n, p_total)
    q = query_idx.shape[0]
    if q == 0:
        return Patches(np.zeros((0, n, 3), np.float32), np.zeros((0, 3, 3), np.float32),
                       None if normals is None else np.zeros((0, 3), np.float32),
                       np.zeros(0), np.zeros((0, n), np.int64))
    local_q = index.rank[query_idx]
    dist, local = index.query_local(local_q, k, workers=workers)          # (Q, k) nearest-first
    if k < n:                                                             # repeat cyclically
        local = local[:, np.arange(n) % k]
    radius = dist[:, -1].astype(np.float64)                               # (Q,)
    pos = np.take(cloud, local, axis=0) - cloud[local_q][:, None, :]      # (Q, N, 3) float64
    idx = index.order[local]                                              # cloud indices
    scale = np.where(radius > 0.0, radius, 1.0)
    pos /= scale[:, None, None]
    rot = pca_frames(pos)                                                 # (Q, 3, 3)
    pos = np.matmul(pos, rot)                                             # p ← p·R
    normal = None
    if normals is not None:
        nq = np.asarray(normals, dtype=np.float64)[query_idx]             # (Q, 3)
        normal = np.einsum("qi,qij->qj", nq, rot).astype(np.float32)
    return Patches(pos.astype(np.float32), rot.astype(np.float32), normal, radius, idx)


def to_world(pred: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Normals predicted in the PCA frames (Q, 3) → world frame: n_world = n̂·Rᵀ (float64)."""
    pred = np.asarray(pred, dtype=np.float64)
    rot = np.asarray(rot, dtype=np.float64)
    return np.einsum("qj,qij->qi", pred, rot)


# The four sign patterns of the frame's x and y axes (z, the normal's axis, keeps its sign):
# the canonical frame first. Each is a reflection or a half-turn about z, so a patch seen through
# one is the same surface in an equally valid PCA frame: only the sign convention of the module
# docstring picks the first.
FRAME_FLIPS = np.array([[1, 1, 1], [-1, 1, 1], [1, -1, 1], [-1, -1, 1]], dtype=np.float32)


def flip_frames(pos: np.ndarray, signs: np.ndarray, normal: Optional[np.ndarray] = None):
    """Patches (Q, N, 3) and optional normals (Q, 3) with each frame's axes scaled by ``signs``.

    ``signs`` is (Q, 3) or (3,) of ±1. Returns new arrays ``(pos, normal)``; applying the same
    signs again restores the input. Used for flip augmentation in training and for averaging
    predictions over :data:`FRAME_FLIPS` at inference.
    """
    signs = np.asarray(signs, dtype=pos.dtype)
    out = pos * (signs[:, None, :] if signs.ndim == 2 else signs)
    if normal is None:
        return out, None
    return out, normal * signs.astype(normal.dtype)
