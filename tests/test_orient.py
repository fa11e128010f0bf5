"""Orientation: none / viewpoint / up, and MST propagation with an outward global sign."""

import numpy as np
import pytest

from pcnormal.estimators.classical import pca_normals
from pcnormal.neighbours import build_tree
from pcnormal.orientation.orient import _path_products, _path_products_reference, orient
from pcnormal.data.synthetic import box, sphere, torus


def scramble(n, seed=1):
    return n * np.where(np.random.default_rng(seed).random(len(n)) < 0.5, -1.0, 1.0)[:, None]


def outward(oriented, gt):
    """Fraction of normals agreeing in sign with the true outward normal (global sign included)."""
    return float(np.mean(np.sum(oriented * gt, axis=1) > 0))


# ------------------------------------------------------------------------------------------------
# simple modes


def test_none_keeps_signs_and_copies():
    p, gt = sphere(200)
    n = scramble(gt)
    out = orient(p, n, "none")
    np.testing.assert_array_equal(out, n)
    assert out is not n


def test_viewpoint_default_origin_and_given():
    p, gt = sphere(2000, centre=(0.0, 0.0, 0.0))
    out = orient(p, scramble(gt), "viewpoint")  # scanner at the centre: all face inwards
    assert np.all(np.sum(out * -p, axis=1) >= 0)
    vp = np.array([0.0, 0.0, 10.0])
    out = orient(p, scramble(gt), "viewpoint", viewpoint=vp)
    assert np.all(np.sum(out * (vp - p), axis=1) >= 0)
    np.testing.assert_allclose(np.abs(out), np.abs(gt))  # directions unchanged


def test_viewpoint_far_from_origin():
    off = np.array([5e6, 4e6, 100.0])
    p, gt = sphere(2000, centre=off, radius=10.0)
    out = orient(p, scramble(gt), "viewpoint", viewpoint=off + [0.0, 0.0, 1000.0])
    assert np.all(out[p[:, 2] > off[2] + 1.0][:, 2] > 0)  # the upper half faces the high scanner


def test_up():
    p, gt = sphere(1000)
    out = orient(p, scramble(gt), "up")
    assert np.all(out[:, 2] >= 0)


def test_unknown_mode_and_shapes():
    p, gt = sphere(10)
    with pytest.raises(ValueError):
        orient(p, gt, "random")
    with pytest.raises(ValueError):
        orient(p, gt[:5], "up")


# ------------------------------------------------------------------------------------------------
# mst


def test_path_products_match_reference():
    rng = np.random.default_rng(0)
    n = 3000
    parent = np.arange(n)
    for i in range(1, n):  # random forest: each node hangs under an earlier one, or is a root
        parent[i] = i if rng.random() < 0.01 else rng.integers(0, i)
    rel = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    rel[parent == np.arange(n)] = 1.0
    np.testing.assert_array_equal(_path_products(parent, rel),
                                  _path_products_reference(parent, rel))


def test_mst_sphere_outward():
    p, gt = sphere(20_000)
    n = scramble(pca_normals(p, k=20))
    out = orient(p, n, "mst")
    assert outward(out, gt) >= 0.99
    np.testing.assert_allclose(np.abs(np.sum(out * n, axis=1)), 1.0)  # only signs change


def test_mst_torus_outward():
    p, gt = torus(20_000)
    out = orient(p, scramble(pca_normals(p, k=20)), "mst")
    assert outward(out, gt) >= 0.99


def test_mst_noisy_torus_outward():
    p, gt = torus(20_000, seed=3)
    p = p + np.random.default_rng(4).normal(scale=0.006 * 2.98,
                                            size=p.shape)  # 0.6% of the diagonal
    out = orient(p, scramble(pca_normals(p, k=100)), "mst")
    assert outward(out, gt) >= 0.99


def test_mst_box_sharp_edges_outward():
    p, gt = box(20_000)
    out = orient(p, scramble(pca_normals(p, k=20)), "mst")
    assert outward(out, gt) >= 0.99


def test_mst_two_disjoint_spheres_each_outward():
    p1, g1 = sphere(10_000, centre=(-3.0, 0.0, 0.0), seed=1)
    p2, g2 = sphere(10_000, centre=(3.0, 1.0, 0.5), radius=0.7, seed=2)
    p = np.r_[p1, p2]
    n = scramble(pca_normals(p, k=20))
    n[:10_000] *= -1.0  # make the two components disagree to begin with
    out = orient(p, n, "mst")
    assert outward(out[:10_000], g1) >= 0.99
    assert outward(out[10_000:], g2) >= 0.99


def test_mst_with_viewpoint_sets_global_sign():
    p, gt = sphere(10_000)
    out = orient(p, scramble(pca_normals(p, k=20)), "mst", viewpoint=(0.0, 0.0, 0.0))
    assert outward(out, -gt) >= 0.99  # consistent, and facing the centre


def test_mst_prebuilt_index_and_far_from_origin():
    off = np.array([5e6, 4e6, 100.0])
    p, gt = torus(10_000)
    n = scramble(pca_normals(p, k=20))
    a = orient(p, n, "mst")
    b = orient(p * 10 + off, n, "mst", index=build_tree(p * 10 + off))
    np.testing.assert_array_equal(a, b)
    assert outward(a, gt) >= 0.99


def test_mst_progress():
    p, gt = sphere(3000)
    seen = []
    orient(p, gt, "mst", progress=seen.append)
    assert sum(seen) == 3000


@pytest.mark.parametrize("n_points", [1, 2, 3, 7])
def test_mst_tiny_clouds(n_points):
    p, gt = sphere(n_points)
    out = orient(p, scramble(gt), "mst")
    assert out.shape == (n_points, 3) and np.all(np.isfinite(out))
    np.testing.assert_allclose(np.abs(out), np.abs(gt))


def test_mst_duplicates_and_zero_normals():
    p, gt = sphere(2000)
    p = np.repeat(p, 3, axis=0)
    n = scramble(np.repeat(gt, 3, axis=0))
    n[::50] = 0.0  # undefined normals stay zero, and do not break the propagation
    out = orient(p, n, "mst")
    assert np.all(np.isfinite(out))
    assert np.all(out[::50] == 0.0)
    ok = np.ones(len(p), dtype=bool)
    ok[::50] = False
    assert outward(out[ok], np.repeat(gt, 3, axis=0)[ok]) >= 0.99
