"""Face planes (pcnormal.estimators.wholecloud.faceplanes): under noise, flat wide
neighbourhoods' planes decide the normals beside sharp edges and on flat faces; the network is
not spent there."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pcnormal.data.evaluate import angle_errors
from pcnormal.data.synthetic import box, sphere
from pcnormal.estimators import classical, wholecloud as wc
from pcnormal.estimators.wholecloud import noise, transfer, widefit
from pcnormal.estimators.wholecloud.faceplanes import FacePlanes
from pcnormal.neighbours import build_tree


class Oracle:
    """A stand-in network: the exact normals, except ``wrong`` points get ``flip``'s normal
    (the other face's, as the real network gives some points beside a noisy edge)."""

    def __init__(self, normals, wrong=None, flip=None):
        self.normals = np.array(normals, copy=True)
        if wrong is not None:
            self.normals[wrong] = flip[wrong]
        self.asked = 0

    def __call__(self, idx, progress=None):
        self.asked += len(idx)
        return self.normals[idx]


def noisy_cube(n, noise, seed):
    pts, nrm = box(n, size=(1.0, 1.0, 1.0), seed=seed)
    gap = 0.5 - np.abs(pts)
    order = np.argsort(gap, axis=1)
    edge = gap[np.arange(n), order[:, 1]]              # to the nearest edge (before noise)
    other = np.zeros_like(nrm)                          # the nearest other face's normal
    other[np.arange(n), order[:, 1]] = np.sign(pts[np.arange(n), order[:, 1]])
    pts = pts + np.random.default_rng(seed + 1).normal(0, noise * np.sqrt(3), pts.shape)
    return pts, nrm, edge, other


def test_noise_height_is_the_noise_not_the_curvature():
    plane = np.random.default_rng(0).uniform(-1, 1, (20000, 3)) * [1, 1, 0]
    plane[:, 2] = np.random.default_rng(1).normal(0, 0.01, len(plane))
    clean, _ = sphere(20000, seed=2)
    for pts, want in ((plane, 0.01), (clean, 0.0)):
        index = build_tree(pts)
        h2 = wc.multiscale_pca(index, np.arange(0, len(pts), 5))[2]
        assert noise.noise_height(h2, len(pts)) == pytest.approx(want, abs=0.0015)


def test_beside_a_noisy_edge_points_take_their_own_face_and_hedge_where_they_cannot_tell():
    # two half-planes meeting at a right angle along the y axis, 0.5 % noise of the size
    rng = np.random.default_rng(3)
    n, sigma = 40000, 0.005
    u = rng.uniform(0, 1, n)
    face = rng.integers(0, 2, n)
    y = rng.uniform(-1, 1, n)
    pts = np.where(face[:, None] == 0, np.c_[u, y, np.zeros(n)], np.c_[np.zeros(n), y, u])
    nrm = np.where(face[:, None] == 0, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    pts = pts + rng.normal(0, sigma, pts.shape)
    index = build_tree(pts)
    spacing = float(np.median(index.query(np.arange(0, n, 10), 16)[0][:, -1])) / 2.0
    wide = wc.WideFit(index, len(wc.SCALES) - 1, spacing)
    planes = FacePlanes(wide, sigma, wide.edge / widefit.WIDE_EDGE)
    at = index.local_points[index.rank]
    blend = classical.pca_normals(pts, k=448, index=index)    # straddles the edge near it
    out = planes.normals(at, blend, blend)
    err = angle_errors(out, nrm)
    beside = (u > 4 * sigma) & (u < 0.08) & (np.abs(y) < 0.8)
    on = (u < 0.5 * sigma) & (np.abs(y) < 0.8)
    assert beside.sum() > 1000 and on.sum() > 50
    before = angle_errors(blend, nrm)[beside]
    assert np.percentile(err[beside], 95) < 5.0 < np.percentile(before, 50)
    # on the edge itself the position cannot tell the faces apart: a blend, not a guess
    assert np.mean(err[on] > 80) < 0.02 and np.median(err[on]) > 20
    far = (u > 0.3) & (np.abs(y) < 0.7)                      # the faces' interiors
    assert np.median(err[far]) < 0.5


def _cube_run(settings, pts, network):
    rep = wc.WholeCloudReport()
    out = wc.whole_cloud_normals(pts, network, settings, report=rep)
    return out, rep


def test_on_a_noisy_cube_the_default_keeps_the_faces_and_their_edges():
    pts, nrm, edge, other = noisy_cube(40000, 0.003, seed=5)
    # a network that gives the other face's normal to a third of the points beside an edge
    wrong = (edge < 0.02) & (np.random.default_rng(6).random(len(pts)) < 0.3)
    off_settings = wc.settings_for("balanced")
    assert not off_settings.face_planes                       # experimental: off by default
    settings = replace(off_settings, face_planes=True)
    out, rep = _cube_run(settings, pts, Oracle(nrm, wrong, other))
    off, rep_off = _cube_run(off_settings, pts, Oracle(nrm, wrong, other))
    err, err_off = angle_errors(out, nrm), angle_errors(off, nrm)
    pca = angle_errors(classical.pca_normals(pts, k=150), nrm)
    flat = edge > 0.08
    beside = (edge > 0.025) & (edge < 0.08)                   # 5 to 15 noise heights off
    # on the faces both beat PCA at k = 150 (without the planes: the transfer's wide plane
    # within the noise, :data:`wholecloud.FLAT_K`), the planes most
    assert np.median(err[flat]) < np.median(err_off[flat]) < np.median(pca[flat])
    assert np.percentile(err[beside], 90) < 3.0 < np.percentile(err_off[beside], 90)
    # nearer the edge the faces blend (hedged, not guessed): few points take the other face
    assert np.mean(err > 80) < 0.005 < np.mean(err_off > 80)
    # not spent where the planes decide: the crease between network points is no longer
    # refined (the planes carry it), and fewer points by score
    assert rep.n_refined < 0.25 * rep_off.n_refined and rep.n_network < 0.9 * rep_off.n_network


def test_on_a_noisy_face_the_transfer_takes_a_wide_plane_within_the_noise(monkeypatch):
    pts, nrm, edge, _ = noisy_cube(40000, 0.003, seed=5)
    settings = wc.settings_for("balanced")
    out, rep = _cube_run(settings, pts, Oracle(nrm))
    assert rep.k_star < wc.NOISE_LIMITED_K                    # the sharp transfer
    targets = np.random.default_rng(7).choice(len(pts), 60, replace=False)
    part = wc.whole_cloud_normals(pts, Oracle(nrm), settings, targets=targets)
    assert np.array_equal(part, out[targets])                 # the planes' moments as needed
    monkeypatch.setattr(transfer, "FLAT_NOISE", 0.0)                # no plane within the noise
    off, _ = _cube_run(settings, pts, Oracle(nrm))
    err, err_off = angle_errors(out, nrm), angle_errors(off, nrm)
    pca = angle_errors(classical.pca_normals(pts, k=150), nrm)
    flat = edge > 0.08                       # 320 neighbours reach about 0.05 from a point
    assert np.median(err[flat]) < 0.5 * np.median(pca[flat]) < 0.5 * np.median(err_off[flat])
    # beside the edge the wide plane would straddle it: the rule steps aside there
    beside = (edge > 0.01) & (edge < 0.04)
    assert np.percentile(err[beside], 90) < np.percentile(err_off[beside], 90) + 0.5


@pytest.mark.parametrize("tilt, taken", [(3.0, True), (30.0, False)])
def test_a_wide_plane_refines_the_answer_and_never_overturns_it(tilt, taken, monkeypatch):
    # every wide plane said to lie within the noise, but tilted from the truth: one a few
    # degrees off is taken, one far off (a noisy strip narrower than the neighbourhood fits
    # heights within the noise about a plane that is not the surface's) is left alone
    pts, nrm, edge, _ = noisy_cube(20000, 0.003, seed=5)
    settings = wc.settings_for("balanced")
    monkeypatch.setattr(transfer, "FLAT_NOISE", 0.0)
    plain, _ = _cube_run(settings, pts, Oracle(nrm))
    a = np.radians(tilt)
    side = np.cross(nrm, [1.0, 2.0, 3.0])
    tilted = np.cos(a) * nrm + np.sin(a) * side / np.linalg.norm(side, axis=1, keepdims=True)
    monkeypatch.setattr(transfer.FlatPlanes, "__call__",
                        lambda self, rows: (tilted[rows], np.ones(len(rows), bool)))
    out, rep = _cube_run(settings, pts, Oracle(nrm))
    moved = angle_errors(out, plain) > 1e-3
    if taken:
        assert moved.mean() > 0.3
        assert np.allclose(angle_errors(out[moved], nrm[moved]), tilt, atol=1e-3)
    else:       # only answers already about as far off move: none near the truth
        assert moved.mean() < 0.01 and not moved[angle_errors(plain, nrm) < 15.0].any()


def _flat_planes_of(pts):
    """The transfer's wide planes for ``pts`` (at 16 inlier neighbours), or None."""
    index = build_tree(pts)
    h2 = wc.multiscale_pca(index, np.arange(0, len(pts), 5))[2]
    spacing = float(np.median(index.query(np.arange(0, len(pts), 10), 16)[0][:, -1])) / 2.0
    return transfer.flat_planes(index, 16, spacing, h2, workers=1)


def test_a_wide_plane_decides_only_where_positions_are_noisy_and_the_surface_flat():
    pts, nrm = box(20000, seed=7)                             # clean: the crease choice decides
    assert _flat_planes_of(pts) is None
    pts, nrm = sphere(20000, seed=8)                          # noisy, but curved at 320 points
    pts = pts + np.random.default_rng(9).normal(0, 0.004, pts.shape)
    flat = _flat_planes_of(pts)
    assert flat is not None
    assert flat(np.arange(0, len(pts), 7))[1].mean() < 0.05
    # a noisy plane: within the noise nearly everywhere, and its normal is the plane's
    plane = np.random.default_rng(0).uniform(-1, 1, (20000, 3)) * [1, 1, 0]
    plane[:, 2] = np.random.default_rng(1).normal(0, 0.01, len(plane))
    flat = _flat_planes_of(plane)
    inner = np.flatnonzero(np.abs(plane[:, :2]).max(axis=1) < 0.8)
    normals, within = flat(inner)
    assert within.mean() > 0.9
    assert np.median(angle_errors(normals[within], np.array([[0.0, 0.0, 1.0]]))) < 0.5


def test_a_clean_cloud_and_a_curved_noisy_one_are_left_to_the_transfer():
    pts, nrm = box(20000, seed=7)                            # clean: positions pick the face
    settings = replace(wc.settings_for("balanced"), face_planes=True)
    a, _ = _cube_run(settings, pts, Oracle(nrm))
    b, _ = _cube_run(replace(settings, face_planes=False), pts, Oracle(nrm))
    assert np.array_equal(a, b)
    pts, nrm = sphere(20000, seed=8)
    pts = pts + np.random.default_rng(9).normal(0, 0.01, pts.shape)
    a, _ = _cube_run(settings, pts, Oracle(nrm))
    b, _ = _cube_run(replace(settings, face_planes=False), pts, Oracle(nrm))
    # a sphere has no flat neighbourhood at the wide scale: the answers barely move
    assert np.percentile(angle_errors(a, b), 99) < 0.5


def test_a_thin_plate_is_two_sheets_not_noise_and_keeps_no_face_planes():
    # a clean plate two spacings thick (1002_tray_bottom in the training meshes): its wide
    # neighbourhoods' heights are two-valued, not noise about one plane, so the planes stay off
    # (with them its rim took the sides' normal there: 0.74 -> 12.64 deg)
    pts, nrm = box(30000, size=(1.0, 1.0, 0.02), seed=3)
    settings = replace(wc.settings_for("balanced"), face_planes=True)
    a, rep = _cube_run(settings, pts, Oracle(nrm))
    b, _ = _cube_run(replace(settings, face_planes=False), pts, Oracle(nrm))
    assert rep.k_star >= wc.NOISE_LIMITED_K and not rep.face_planes
    assert np.array_equal(a, b)
