"""Classical normal estimators: PCA plane fit (Hoppe et al. 1992) and n-jet fitting
(Cazals & Pouget 2005).

Both return **unit, unoriented** normals, float64, in the world frame, one per query point, and work
on the k nearest neighbours of each query (the query itself included) in batches with no Python loop
per point. All arithmetic is float64 in the index's centred frame, with each neighbourhood
additionally expressed relative to its query point, so clouds far from the origin lose nothing.

PCA
    normal = eigenvector of the smallest eigenvalue of the 3x3 covariance of the neighbourhood
    (centred on its mean), by batched ``np.linalg.eigh``.
n-jet (spec section 7)
    local frame from the same PCA (x, y = the two largest principal directions, z = the smallest),
    origin at the query point, coordinates divided by the neighbourhood radius (the distance to the
    k-th neighbour) for conditioning; least-squares fit of J(x, y) = sum_{i+j<=n} a_ij x^i y^j to
    the heights z (Eq. 1) by batched normal equations (columns equilibrated, a tiny ridge so that
    rank deficient neighbourhoods stay finite); normal (Eq. 2)
    n = (-a10, -a01, 1) / sqrt(1 + a10^2 + a01^2) in the local frame, rotated back to world. Order n
    needs (n+1)(n+2)/2 neighbours (3/6/10/15 for n = 1..4); with fewer (a cloud smaller than that),
    the highest order the neighbourhood supports is used, and below 3 neighbours the PCA normal.

Degenerate neighbourhoods give defined unit normals, never NaN: all points identical -> (0, 0, 1);
all on a line -> a unit vector perpendicular to the line (eigh's choice); all on a plane -> the
plane's normal. A cloud smaller than k uses all its points (the caller warns).

Default k, chosen on the dev benchmark (``/work/data/devbench``: 14 shapes x 6 categories of 100k
points; first 1000 .pidx points per shape; unoriented RMSE in degrees; Avg = mean of the six
category means; ``python benchmarks/classical_k_sweep.py /work/data/devbench``)::

    k       12     20     30     50     70    100    125    150    175    200    300
    PCA   24.26  21.42  19.36  16.52  14.96  13.74  13.44  13.35  13.44  13.58  14.35
    jet2  24.80  21.40  19.21  16.36  14.84  13.68  13.37  13.28  13.33  13.43  14.14

Avg is flat between k = 140 and 160 for both, so DEFAULT_PCA_K = DEFAULT_JET_K = 150 (on all 5000
.pidx points: PCA 13.55, jet2 13.49; at k = 20: 21.57 and 21.58). The noisy
categories drive this choice; on clean, sharp-featured scans a small k is better (no-noise RMSE
5.4 deg at k = 12 vs 8.4 deg at k = 150), so pass ``k=20`` or so for clean data.
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from ..neighbours import KNNIndex, batch_size_for, build_tree

__all__ = [
    "DEFAULT_JET_K",
    "DEFAULT_JET_ORDER",
    "DEFAULT_PCA_K",
    "JET_MIN_POINTS",
    "jet_normals",
    "pca_frames",
    "pca_normals",
    "surface_variation",
    "variation_of",
]

DEFAULT_PCA_K = 150
DEFAULT_JET_K = 150
DEFAULT_JET_ORDER = 2
#: neighbours needed to fit a jet of order n: (n + 1)(n + 2) / 2 coefficients
JET_MIN_POINTS = {1: 3, 2: 6, 3: 10, 4: 15}

Progress = Optional[Callable[[int], None]]


# --------------------------------------------------------------------------------------------------
# shared helpers


def _prepare(points, query_idx, index: Optional[KNNIndex]):
    """(index, query indices) with the index built if not given."""
    if index is None:
        index = build_tree(points)
    n = index.n_points
    if query_idx is None:
        q = np.arange(n, dtype=np.int64)
    else:
        q = np.asarray(query_idx).reshape(-1)
        if q.size and not np.issubdtype(q.dtype, np.integer):
            raise TypeError("query_idx must be an integer array")
        q = q.astype(np.int64, copy=False)
        if q.size and (q.min() < 0 or q.max() >= n):
            raise IndexError(f"query_idx out of range for a cloud of {n} points")
    return index, q


def _local_neighbourhoods(index: KNNIndex, idx: np.ndarray) -> np.ndarray:
    """(B, k, 3) neighbour coordinates relative to their query point (column 0), float64.

    ``idx`` holds local positions (``query_batches(..., local=True)``).
    """
    nb = np.take(index.local_points, idx, axis=0)  # (B, k, 3); np.take: ~3x faster than nb[idx]
    nb -= nb[:, 0:1, :].copy()
    return nb


def _scatter(local: np.ndarray) -> np.ndarray:
    """(B, 3, 3) scatter of each neighbourhood ``local`` (B, k, 3) about its mean, without a
    (B, k, 3) temporary; exact enough because ``local`` is relative to a point of the
    neighbourhood (coordinates of the order of the radius)."""
    mean = local.mean(axis=1)  # (B, 3)
    return (np.matmul(local.transpose(0, 2, 1), local)
            - local.shape[1] * mean[:, :, None] * mean[:, None, :])


def pca_frames(local: np.ndarray):
    """Batched PCA of neighbourhoods.

    Parameters
    ----------
    local : (B, k, 3) float64 neighbourhood coordinates (any origin).

    Returns
    -------
    frame : (B, 3, 3) rotation whose columns are the principal directions sorted by *decreasing*
        variance (column 2 is the PCA normal).
    degenerate : (B,) bool, True where all points coincide (no direction is defined).
    """
    cov = _scatter(local)
    _, vec = np.linalg.eigh(cov)  # ascending eigenvalues; columns are eigenvectors
    frame = vec[:, :, ::-1]  # (B, 3, 3) decreasing variance
    scale = np.einsum("bii->b", cov)
    degenerate = ~(scale > 0.0)
    return frame, degenerate


def _finish(normals: np.ndarray, degenerate: np.ndarray) -> np.ndarray:
    """Unit-normalise, replace undefined normals by (0, 0, 1)."""
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    bad = degenerate | ~np.isfinite(norm[:, 0]) | (norm[:, 0] < 1e-12)
    normals = normals / np.where(bad[:, None], 1.0, norm)
    normals[bad] = (0.0, 0.0, 1.0)
    return normals


# --------------------------------------------------------------------------------------------------
# PCA


def pca_normals(
    points: np.ndarray,
    k: int = DEFAULT_PCA_K,
    query_idx: Optional[np.ndarray] = None,
    index: Optional[KNNIndex] = None,
    workers: int = -1,
    progress: Progress = None,
) -> np.ndarray:
    """PCA normals at ``query_idx`` (default: every point).

    Parameters
    ----------
    points : (P, 3) cloud (ignored if ``index`` is given; the index's points are used).
    k : neighbours per query, the query included; clamped to P.
    query_idx : (Q,) int indices of the points to estimate at, in output order.
    index : a prebuilt :class:`~pcnormal.neighbours.KNNIndex` of the same cloud.
    workers : kd-tree query threads (-1: all cores).
    progress : optional callable, called with the number of queries finished after each batch.

    Returns
    -------
    (Q, 3) float64 unit normals, unoriented, world frame.
    """
    index, q = _prepare(points, query_idx, index)
    out = np.empty((q.size, 3), dtype=np.float64)
    for rows, _, idx in index.query_batches(q, k, workers=workers, local=True):
        local = _local_neighbourhoods(index, idx)  # (B, k, 3)
        frame, degenerate = pca_frames(local)
        out[rows] = _finish(frame[:, :, 2].copy(), degenerate)
        if progress is not None:
            progress(len(rows))
    return out


def variation_of(val: np.ndarray) -> np.ndarray:
    """Surface variation lambda_min / sum(lambda) from ascending eigenvalues (B, 3); 0 where
    the sum is 0."""
    tot = val.sum(axis=1)
    lam = np.clip(val[:, 0], 0, None)
    return np.where(tot > 0, lam / np.where(tot > 0, tot, 1.0), 0.0)


def surface_variation(points: np.ndarray, k: int, query_idx: Optional[np.ndarray] = None,
                      index: Optional[KNNIndex] = None, workers: int = -1) -> np.ndarray:
    """(Q,) surface variation lambda_min / sum(lambda) of the ``k``-neighbourhood of each query
    (arguments as :func:`pca_normals`'): 0 on a plane, several hundredths or more at a crease
    or a corner, the noise's share of the spread elsewhere."""
    index, q = _prepare(points, query_idx, index)
    out = np.empty(q.size, dtype=np.float64)
    for rows, _, idx in index.query_batches(q, k, workers=workers, local=True):
        out[rows] = variation_of(np.linalg.eigvalsh(_scatter(_local_neighbourhoods(index, idx))))
    return out


# --------------------------------------------------------------------------------------------------
# n-jet


def _monomial_exponents(order: int):
    """Exponents (i, j), i + j <= order, in the order (0,0), (1,0), (0,1), (2,0), (1,1), (0,2),
    ..."""
    return [(d - j, j) for d in range(order + 1) for j in range(d + 1)]


def jet_order_for(k: int, order: int) -> int:
    """Highest order <= ``order`` that ``k`` neighbours support (0 means: fall back to PCA)."""
    order = int(order)
    while order >= 1 and k < JET_MIN_POINTS[order]:
        order -= 1
    return order


def _jet_batch(local: np.ndarray, order: int) -> np.ndarray:
    """Jet normals for one batch of neighbourhoods ((B, k, 3) relative to the query) -> (B, 3)."""
    frame, degenerate = pca_frames(local)  # (B, 3, 3)
    if order == 0:
        return _finish(frame[:, :, 2].copy(), degenerate)
    loc = np.matmul(local, frame)  # (B, k, 3) in the PCA frame
    radius = np.sqrt(np.max(np.einsum("bki,bki->bk", loc, loc), axis=1))  # (B,)
    radius = np.where(radius > 0.0, radius, 1.0)
    loc = loc / radius[:, None, None]
    x, y, z = loc[..., 0], loc[..., 1], loc[..., 2]  # (B, k) each
    exps = _monomial_exponents(order)
    xp = [np.ones_like(x)]
    yp = [np.ones_like(y)]
    for _ in range(order):
        xp.append(xp[-1] * x)
        yp.append(yp[-1] * y)
    A = np.stack([xp[i] * yp[j] for i, j in exps], axis=-1)  # (B, k, m)
    # Equilibrate columns, then solve the normal equations with a tiny ridge (finite when rank
    # deficient, e.g. collinear or duplicated neighbours; negligible bias otherwise).
    col = np.sqrt(np.einsum("bkm,bkm->bm", A, A))  # (B, m)
    col = np.where(col > 0.0, col, 1.0)
    As = A / col[:, None, :]
    AtA = np.matmul(As.transpose(0, 2, 1), As)  # (B, m, m)
    Atz = np.matmul(As.transpose(0, 2, 1), z[..., None])[..., 0]  # (B, m)
    m = AtA.shape[-1]
    AtA += 1e-10 * np.eye(m)
    coef = np.linalg.solve(AtA, Atz[..., None])[..., 0] / col  # (B, m)
    a10, a01 = coef[:, 1], coef[:, 2]
    n_local = np.stack([-a10, -a01, np.ones_like(a10)], axis=-1)  # (B, 3), Eq. 2 up to scale
    normals = np.einsum("bij,bj->bi", frame, n_local)  # back to world
    return _finish(normals, degenerate)


def jet_normals(
    points: np.ndarray,
    k: int = DEFAULT_JET_K,
    order: int = DEFAULT_JET_ORDER,
    query_idx: Optional[np.ndarray] = None,
    index: Optional[KNNIndex] = None,
    workers: int = -1,
    progress: Progress = None,
) -> np.ndarray:
    """n-jet normals (Cazals & Pouget) at ``query_idx`` (default: every point).

    Parameters are those of :func:`pca_normals`, plus ``order`` (1-4). If fewer than
    ``JET_MIN_POINTS[order]`` neighbours are available (a cloud smaller than that), the highest
    order they support is used, and the PCA normal below 3 neighbours.

    Returns
    -------
    (Q, 3) float64 unit normals, unoriented, world frame.
    """
    order = int(order)
    if order not in JET_MIN_POINTS:
        raise ValueError(f"jet order must be 1, 2, 3 or 4, got {order}")
    index, q = _prepare(points, query_idx, index)
    use_order = jet_order_for(index.effective_k(k), order)
    out = np.empty((q.size, 3), dtype=np.float64)
    # the (B, k, m) design matrix dominates memory: shrink the batch for high orders
    m = max(3, JET_MIN_POINTS.get(use_order, 3))
    bs = batch_size_for(index.effective_k(k) * m // 3)
    for rows, _, idx in index.query_batches(q, k, workers=workers, batch_size=bs, local=True):
        local = _local_neighbourhoods(index, idx)  # (B, k, 3)
        out[rows] = _jet_batch(local, use_order)
        if progress is not None:
            progress(len(rows))
    return out
