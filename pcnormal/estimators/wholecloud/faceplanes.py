"""Face planes: under noise, the planes of flat wide neighbourhoods decide the normals near them.

On a noisy man-made object the answer at a point beside a sharp edge is the normal of the face it
lies on, and which face that is can only be told from where the point lies: within the noise of one
face's plane and off the other's. Neither a fit around the point (its neighbourhood straddles the
edge and blurs the two faces over a zone a neighbourhood wide) nor the network (which, at 0.3 %
noise, gives a tenth of the points it runs at beside a cube's edges the other face's normal) says
that reliably. The planes that do are those of *flat* wide neighbourhoods nearby, which lie on one
face each: a neighbourhood that contains the point and does not cross the edge (neighbourhood
shifting).

:class:`FacePlanes` takes the centres of a :class:`.widefit.WideFit` at the
two widest scales; a centre's neighbourhood is *flat* when its mean squared height above its plane
is what noise alone leaves on a plane (within :data:`FLAT` standard deviations). Each point weighs
the flat neighbourhoods of the centres within :data:`REACH` neighbourhood radii by how well its own
position fits their plane (a Gaussian of its height over it, width :data:`WIDTH` × the noise
height), and its normal becomes the weighted mean of their normals and of its current answer
(weight :data:`PRIOR`): in a face's interior the mean of several wide fits (far below one fit's
noise), beside an edge the face the point lies on, and where its position cannot tell the faces
apart (within about the noise of both planes) a blend of them rather than a guess (a guess is 90°
off half the time there). Where no flat neighbourhood is near (curved surfaces) the current answer
stands.

Experimental: off in the shipped qualities (``Settings.face_planes``; ``pcnormal.estimate(...,
face_planes=True)``): on the benchmarks' noisy man-made shapes they lose about as much as they
win (docs/wholecloud.md, "Noisy sharp edges"). A plate a few point spacings thick would read as
noise about one plane (its rim then takes its sides' normal); the whole-cloud pipeline keeps them
off there (two-valued heights, :data:`.noise.TWO_SHEETS_KURTOSIS`).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from ...neighbours import KNNIndex, batch_slices
from .multiscale import SCALES, abs_cos
from .noise import noise_height
from .settings import Settings
from .transfer import positions_blurred
from .widefit import WIDE_EDGE, WideFit

__all__ = ["FacePlanes", "EXPLAINED", "FLAT", "WIDTH", "REACH", "PRIOR", "CENTRES"]

#: a neighbourhood of k points is flat when its mean squared height above its plane is within
#: this many standard deviations of what noise alone gives: at most (1 + FLAT sqrt(2 / k)) times
#: the cloud's noise height² (a noisy plane's is about 1 ± sqrt(2 / k))
FLAT = 5.0
#: a point's height above a flat neighbourhood's plane is weighed by a Gaussian of this many
#: noise heights
WIDTH = 1.5
#: the centres within this many (widest-scale) neighbourhood radii of the point take part
REACH = 1.5
#: the weight of the point's current answer (a plane the point lies exactly on weighs 1)
PRIOR = 1.0
#: nearest centres looked at per point
CENTRES = 32
#: where the planes' weight is at least this (the current answer then moves the result by at
#: most a fifth of the way), the network is not run: it would change little
EXPLAINED = 4.0


class FacePlanes:
    """The flat neighbourhoods of ``wide``'s centres (a
    :class:`.widefit.WideFit` at the widest scales; moments computed
    on demand) as planes for points near them: ``sigma`` is the cloud's noise height,
    ``radius`` the widest scale's neighbourhood radius."""

    def __init__(self, wide, sigma: float, radius: float, workers: int = -1):
        self.wide, self.sigma, self.radius, self.workers = wide, float(sigma), radius, workers

    def _planes(self, at: np.ndarray):
        """Per point of ``at`` (B, 3): the candidate planes' normals (B, C, 3) and weights
        (B, C): a Gaussian of the point's height over each flat neighbourhood's plane."""
        wide = self.wide
        m = min(CENTRES, len(wide.centres))
        dist, j = wide.tree.query(at, m, workers=self.workers)
        dist, j = dist.reshape(-1, m), j.reshape(-1, m)
        u, inv = np.unique(j, return_inverse=True)
        inv = inv.reshape(j.shape)
        wide._moments(u)
        reach = dist <= REACH * self.radius
        normals, weights = [], []
        for k, cov, means in zip(wide.scales, wide.cov, wide.means):
            val, vec = np.linalg.eigh(cov[u])                        # each centre once
            normal = vec[:, :, 0][inv]                               # (B, m, 3)
            limit = (1.0 + FLAT * np.sqrt(2.0 / k)) * self.sigma ** 2
            flat = (np.clip(val[:, 0], 0, None) <= limit)[inv]
            hgt = np.einsum("bmi,bmi->bm", at[:, None, :] - means[j], normal)
            normals.append(normal)
            weights.append(np.exp(-0.5 * (hgt / (WIDTH * self.sigma)) ** 2) * (flat & reach))
        return np.concatenate(normals, axis=1), np.concatenate(weights, axis=1)

    def _usable(self, at: np.ndarray) -> bool:
        return len(self.wide.centres) > 0 and self.sigma > 0 and len(at) > 0

    def support(self, at: np.ndarray) -> np.ndarray:
        """The planes' total weight at each point of ``at`` (Q,): against :data:`PRIOR`, how
        much they decide its normal (0 where no flat neighbourhood is near)."""
        out = np.zeros(len(at))
        if self._usable(at):
            for sl in batch_slices(len(at), 32768):
                out[sl] = self._planes(at[sl])[1].sum(axis=1)
        return out

    def normals(self, at: np.ndarray, current: np.ndarray, own: np.ndarray) -> np.ndarray:
        """Unit normals (Q, 3) at ``at``: the weighted mean of the planes' normals and the
        ``current`` answers (weight :data:`PRIOR`), the planes' normals sign-aligned to each
        point's own k*-scale normal ``own`` (beside an edge it lies between the two faces, so
        both faces' normals align with it)."""
        out = np.array(current, dtype=np.float64, copy=True)
        if not self._usable(at):
            return out
        for sl in batch_slices(len(at), 32768):
            normal, w = self._planes(at[sl])
            o = own[sl]
            normal *= np.where(np.einsum("bmi,bi->bm", normal, o) < 0, -1.0, 1.0)[:, :, None]
            cur = out[sl] * np.where(np.einsum("bi,bi->b", out[sl], o) < 0, -1.0, 1.0)[:, None]
            v = np.einsum("bm,bmi->bi", w, normal) + PRIOR * cur
            out[sl] = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
        return out


#: face planes are used where, at the calibration seeds they would decide (at least
#: PLANES_SEEDS of them), they agree with the network better than this share of the k*-scale
#: fit's disagreement (the median sin² of the angle)
PLANES_MARGIN = 0.5
PLANES_SEEDS = 16


def confirmed_planes(settings: Settings, index: KNNIndex, ks: int, spacing: float,
                     sigma: float, h2: np.ndarray, wide: Optional[WideFit], workers: int,
                     cal: np.ndarray, net: np.ndarray, fit: np.ndarray):
    """The :class:`FacePlanes` of a noisy cloud whose network confirms them, else None (a
    clean cloud, a curved one, or ``settings.face_planes`` off). The caller does not ask for a
    thin plate (heights two-valued, :data:`.noise.TWO_SHEETS_KURTOSIS`): its two sides are not
    noise about one plane.

    Noisy: the network agrees best with a classical fit wider than the smallest (k* > 12), and
    the crease choice's width (:data:`.transfer.CREASE_WIDTH` × the transfer's neighbourhood
    radius) is below twice the noise height (:func:`.noise.noise_height` of the sample's heights
    ``h2``, at most the k*-scale height ``sigma``): a point's position cannot pick its face by
    the plane through it. Confirmed: at the calibration seeds ``cal`` the planes would decide, their
    normals are closer to the network's ``net`` than :data:`PLANES_MARGIN` times the k*-scale
    fit's ``fit`` (on a curved noisy surface the noise hides the curvature of a wide
    neighbourhood, and the planes' mean blurs what the network gets right)."""
    if not settings.face_planes or ks == 0:
        return None
    sigma = min(sigma, noise_height(h2, index.n_points))
    ki = min(max(settings.inlier_k, SCALES[ks]), index.n_points)
    if not positions_blurred(sigma, spacing, ki):
        return None
    top = len(SCALES) - 1
    wide = wide if wide is not None and wide.scales[-1] == SCALES[top] \
        else WideFit(index, top, spacing, workers)
    planes = FacePlanes(wide, sigma, wide.edge / WIDE_EDGE, workers)
    decided = explained(planes, index, cal)
    if np.count_nonzero(decided) < PLANES_SEEDS:
        return None
    at = index.local_points[index.rank[cal[decided]]]
    own = fit[decided]

    def disagreement(normals):       # the median: seeds on an edge, where the network is
        return float(np.median(1.0 - abs_cos(normals, net[decided]) ** 2))   # wrong, aside

    if disagreement(planes.normals(at, own, own)) >= PLANES_MARGIN * disagreement(own):
        return None
    return planes


def explained(planes, index: KNNIndex, idx: np.ndarray) -> np.ndarray:
    """Where the face planes decide the normal (support at least
    :data:`EXPLAINED`): no network there."""
    return planes.support(index.local_points[index.rank[idx]]) >= EXPLAINED
