"""The transfer: the network's accuracy carried to the points it did not run at."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Optional

import numpy as np

from ...neighbours import KNNIndex, batch_slices
from ...runtime.threads import worker_count
from .multiscale import NOISE_LIMITED_K, SCALES, abs_cos, unit
from .noise import noise_height
from .widefit import WideFit

#: the crease choice of :func:`transfer`: candidates scoring at least this share of the best's
#: inlier score are the shortlist; one of them this many degrees from the best marks a crease;
#: there the plane through the point decides, with this width (× the inlier neighbourhood's
#: radius), where it is at least twice the cloud's noise height
CREASE_SHORTLIST = 0.3
CREASE_ANGLE = 20.0
CREASE_WIDTH = 0.03
#: on two sheets (:data:`.noise.TWO_SHEETS_KURTOSIS`: the noise-limited transfer without
#: pooling), a network neighbour's correction counts for a point by a Gaussian of the point's
#: height over that neighbour's network plane, this many point spacings wide: the sheets are
#: clean, so positions tell a plate's rim from its sides (a 1 x 1 x 0.02 plate with an exact
#: network: RMSE 17.7 -> 3.9 deg with the rim's score)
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
#: FLAT_NOISE times the cloud's noise height squared, :func:`.noise.noise_height`), that plane's
#: normal is the point's: on a noisy face it averages FLAT_K points' noise where the k*-scale fits
#: average k* (a noisy cube: flat-face median error 1.9 -> 0.5 deg). It refines the answer, never
#: overturns it: a plane more than FLAT_AGREE degrees from the point's answer is left alone (a
#: strip of surface narrower than the neighbourhood, a noisy thin blade: heights within the
#: noise about a plane that is not the surface's)
FLAT_K = 320
FLAT_NOISE = 1.5
FLAT_AGREE = 10.0
#: the sharp transfer scores each candidate's plane with a bowl allowed: heights over it as
#: c + a |u|^2 (u the offset along the plane), fitted in this many reweighted least-squares
#: steps from the inlier weights. On a curved surface the tangent plane at the point leaves a
#: bowl; a plane tilted towards the side the neighbours crowd on (density stripes, gradients)
#: fits their heights better, and without the bowl it outscored the tangent (the 21 training
#: meshes chose 2 of 1, 2, 3)
CURVED_STEPS = 2
#: rows scored at a time by each thread of :func:`curved_scores` (its temporaries: about 6 x
#: rows x C x k single-precision numbers a thread)
CURVED_ROWS = 2048


def positions_blurred(noise: float, spacing: float, ki: int) -> bool:
    """Whether a noise height ``noise`` hides which face a point lies on: twice it above the
    crease choice's width (:data:`CREASE_WIDTH`) at the typical radius of ``ki`` neighbours
    (16 neighbours: 2 ``spacing``)."""
    return bool(2.0 * noise > CREASE_WIDTH * 2.0 * spacing * np.sqrt(ki / 16))


def areas(index: KNNIndex, workers: int,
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


def area_weights(area: np.ndarray) -> np.ndarray:
    """(R, k) weights of neighbourhoods whose points' areas are ``area`` (R, k): each over the
    row's mean, clipped to [1 / :data:`DENSITY_CLIP`, :data:`DENSITY_CLIP`]."""
    area = area / np.maximum(area.mean(axis=1, keepdims=True), 1e-300)
    return np.clip(area, 1.0 / DENSITY_CLIP, DENSITY_CLIP)


class FlatPlanes:
    """The wide plane of :data:`FLAT_K` neighbours at any point (from a :class:`WideFit`'s
    centre moments) and the noise it is judged against."""

    def __init__(self, wide: WideFit, noise: float):
        self.wide, self.noise = wide, noise

    def __call__(self, rows: np.ndarray):
        """(normals (R, 3), mask (R,)): the wide planes at ``rows``, and where one lies within
        the noise."""
        fit = self.wide.fit(rows)
        return fit.normals[-1], fit.height2[-1] <= FLAT_NOISE * self.noise ** 2


def flat_planes(index: KNNIndex, ki: int, spacing: float, h2: np.ndarray,
                workers: int) -> Optional[FlatPlanes]:
    """:class:`FlatPlanes` for the sharp transfer of a noisy cloud (noise height, from the
    sample's heights ``h2``, above half the crease choice's width at a typical ``ki``-radius:
    positions cannot pick a face), else None (a clean cloud: the crease choice decides)."""
    noise = noise_height(h2, index.n_points)
    if not positions_blurred(noise, spacing, ki):
        return None
    return FlatPlanes(WideFit(index, SCALES.index(FLAT_K), spacing, workers, below=False), noise)


def plane_scores(hgt: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """(R, C, k) float32 Gaussian inlier weights of the neighbours' heights ``hgt`` (R, C, k)
    over each candidate's plane through the row, about their median; ``tau`` (R, 1) the
    Gaussian's width."""
    h = np.asarray(hgt, np.float32)
    t = np.asarray(tau, np.float32)[:, :, None]
    return np.exp(-np.square((h - np.median(h, axis=2, keepdims=True)) / t))


def curved_scores(hgt: np.ndarray, loc: np.ndarray, area: np.ndarray, tau: np.ndarray,
                  steps: int = CURVED_STEPS, workers: int = 1) -> np.ndarray:
    """(R, C, k) float32 Gaussian inlier weights of the neighbours' heights ``hgt`` (R, C, k)
    over each candidate's plane through the row, about a bowl c + a |u|^2 fitted to them:
    starting from :func:`plane_scores`, each of ``steps`` steps fits c and a by least squares
    weighted by the last weights times ``area`` (R, 1, k), then weighs the heights' residuals
    anew. ``loc`` (R, k, 3) are the neighbours' offsets from the row, ``tau`` (R, 1) the
    Gaussian's width. Single precision: heights are within a few hundred widths of 0 and the
    fit's sums are over at most a few hundred neighbours. Rows are independent: chunks of
    :data:`CURVED_ROWS` run on ``workers`` threads (numpy releases the GIL in these loops), the
    answer the same for any number."""
    out = np.empty(hgt.shape, np.float32)

    def chunk(sl: slice) -> None:
        out[sl] = _curved_chunk(hgt[sl], loc[sl], area[sl], tau[sl], steps)

    _by_rows(chunk, len(hgt), workers)
    return out


def heights(loc: np.ndarray, cands: np.ndarray, workers: int = 1) -> np.ndarray:
    """(R, C, k) float64 heights of the offsets ``loc`` (R, k, 3) over the planes through the
    row with normals ``cands`` (R, C, 3); chunks of :data:`CURVED_ROWS` rows on ``workers``
    threads, the same numbers for any number."""
    out = np.empty((len(loc), cands.shape[1], loc.shape[1]), np.float64)

    def chunk(sl: slice) -> None:
        np.einsum("rki,rci->rck", loc[sl], cands[sl], out=out[sl])

    _by_rows(chunk, len(loc), workers)
    return out


def _by_rows(chunk: Callable[[slice], None], n_rows: int, workers: int) -> None:
    """``chunk(rows)`` for slices of :data:`CURVED_ROWS` rows, on ``workers`` threads (numpy
    releases the GIL in its loops)."""
    slices = list(batch_slices(n_rows, CURVED_ROWS))
    threads = min(worker_count(workers), len(slices))
    if threads <= 1:
        for sl in slices:
            chunk(sl)
    else:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            list(pool.map(chunk, slices))


def _curved_chunk(hgt, loc, area, tau, steps: int) -> np.ndarray:
    """:func:`curved_scores` of one chunk of rows."""
    h = np.asarray(hgt, np.float32)
    t = np.asarray(tau, np.float32)[:, :, None]
    fit = plane_scores(h, tau)
    if not steps:
        return fit
    ar = np.asarray(area, np.float32)
    lc = np.asarray(loc, np.float32)
    u2 = np.einsum("rki,rki->rk", lc, lc)[:, None, :] - h * h
    for _ in range(int(steps)):
        w = fit * ar
        wu = w * u2
        sw = w.sum(axis=2, dtype=np.float64)
        su = wu.sum(axis=2, dtype=np.float64)
        sh = np.einsum("rck,rck->rc", w, h).astype(np.float64)
        suu = np.einsum("rck,rck->rc", wu, u2).astype(np.float64)
        suh = np.einsum("rck,rck->rc", wu, h).astype(np.float64)
        det = sw * suu - su * su
        ok = det > 1e-5 * np.maximum(sw * suu, 1e-300)
        a = np.where(ok, (sw * suh - su * sh) / np.where(ok, det, 1.0), 0.0)
        c = (sh - a * su) / np.maximum(sw, 1e-300)
        res = h - c[:, :, None].astype(np.float32)
        res -= a[:, :, None].astype(np.float32) * u2
        res /= t
        fit = np.exp(-np.square(res))
    return fit


def transfer(index: KNNIndex, rows: np.ndarray, own: np.ndarray, have: np.ndarray,
             netn: np.ndarray, nks_of, kt: int, ki: int, sigma: float,
             workers: int, pool: bool = False,
             area_of: Optional[Callable[[np.ndarray], np.ndarray]] = None,
             flat: Optional[FlatPlanes] = None) -> np.ndarray:
    """Normals (R, 3) at non-network ``rows`` from their own k*-scale normal ``own`` and the
    network normals among their ``kt`` nearest neighbours.

    Where the classical fit is sharp (k* below :data:`NOISE_LIMITED_K`) the row scores its own
    normal, those network normals and those neighbours' own k*-scale normals by how well its
    ``ki`` nearest neighbours fit each one's plane (a Gaussian inlier score of their heights
    over it about a fitted bowl, :func:`curved_scores`, each neighbour counted by the surface
    it stands for: :func:`area_weights`), and takes their mean weighted by how close each score
    comes to the best's (:data:`SOFT_CHOICE`): a point beside a crease takes its own face's
    normal, and where candidates on one face fit about as well their errors average out. Where
    shortlisted candidates far apart fit about as well (a point on the crease) and positions
    are precise, the plane through the point itself decides (see :data:`CREASE_SHORTLIST`);
    where they are not, a wide plane within the noise (``flat``, :data:`FLAT_K`) decides where
    there is one.
    Where the fit is noise-limited, choosing by fit would chase the noise; instead, with
    ``pool`` (the cloud's noise is noise: :data:`.noise.TWO_SHEETS_KURTOSIS`), the mean of the
    ``kt`` neighbours' k*-scale normals (the row's own among them) and of the network normals among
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
            return unit(nk.sum(axis=1) + (nt * mask[:, :, None]).sum(axis=1))
        # each network neighbour's correction counts by how nearly the row lies on its
        # plane: beside a plate's rim, the sides' points do not take the rim's correction
        off = np.take(index.local_points, index.rank[nbt], axis=0)
        off -= np.take(index.local_points, index.rank[rows], axis=0)[:, None, :]
        hgt = np.einsum("rki,rki->rk", off, nt)
        tau = SHEET_WIDTH * d[:, kt - 1:kt] / (2.0 * np.sqrt(kt / 16.0))   # spacings
        on = np.exp(-(hgt / np.maximum(tau, 1e-300)) ** 2) * mask
        delta = ((nt - nk) * on[:, :, None]).sum(axis=1)
        base = unit(nk.sum(axis=1))                         # k*-scale normals, their mean
        return unit(base + delta / np.maximum(mask.sum(axis=1), 1)[:, None])
    # candidates: the row's own normal, its neighbours' network normals and their own
    # k*-scale normals (a neighbour further into the row's face has a clean one)
    cands = np.concatenate([own[:, None, :], netn[nbt], nks_of(nbt)], axis=1)   # (R, C, 3)
    valid = np.concatenate([np.ones((r, 1), bool), mask, np.ones((r, kt), bool)], axis=1)
    cen = index.local_points
    loc = np.take(cen, index.rank[nb[:, :ki]], axis=0)
    loc -= np.take(cen, index.rank[rows], axis=0)[:, None, :]             # (R, ki, 3)
    tau = np.maximum(np.maximum(d[:, ki - 1:ki] * 0.1, 2.0 * sigma), 1e-300)   # (R, 1)
    hgt = heights(loc, cands, workers)                                      # (R, C, ki)
    area_of = area_of or areas(index, workers)
    area = area_weights(area_of(nb[:, :ki]))[:, None, :]                # (R, 1, ki)
    # each candidate's score, a bowl allowed (:func:`curved_scores`)
    area32 = area.astype(np.float32)
    fit = np.einsum("rck,rck->rc", curved_scores(hgt, loc, area32, tau, workers=workers),
                    area32)
    fit = np.where(valid, fit.astype(np.float64), -np.inf)
    best = np.argmax(fit, axis=1)
    hard = cands[np.arange(r), best]
    # the candidates weighed by how close their score comes to the best's (sign-aligned to it):
    # neighbours on one face average out their noise, and where two faces fit about as well
    # the answer hedges between them rather than guessing
    w = np.exp(SOFT_CHOICE * (fit / np.maximum(fit[np.arange(r), best], 1e-300)[:, None] - 1.0))
    w *= np.where(np.einsum("rci,ri->rc", cands, hard) < 0, -1.0, 1.0)
    out = unit(np.einsum("rc,rci->ri", w, cands))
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
            within &= abs_cos(normals, out[b]) >= np.cos(np.radians(FLAT_AGREE))
            out[b[within]] = normals[within]
    return out
