"""Neighbourhoods and the classical estimators (PCA, n-jet) on analytic shapes and degenerate
input."""

import numpy as np
import pytest

from pcnormal.estimators.classical import (
    DEFAULT_JET_K,
    DEFAULT_JET_ORDER,
    DEFAULT_PCA_K,
    jet_normals,
    jet_order_for,
    pca_normals,
    surface_variation,
)
from pcnormal.neighbours import build_tree
from pcnormal.data.synthetic import sphere


def angle_deg(pred, gt):
    """Unoriented angle in degrees, row-wise."""
    gt = gt / np.linalg.norm(gt, axis=1, keepdims=True)
    c = np.abs(np.clip(np.sum(pred * gt, axis=1), -1.0, 1.0))
    return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))


def cylinder(n, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(-1.5, 1.5, n)
    nrm = np.stack([np.cos(t), np.sin(t), np.zeros(n)], axis=1)
    return nrm + np.stack([np.zeros(n), np.zeros(n), z], axis=1), nrm


def plane(n, seed=0):
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-1, 1, (n, 2)), np.zeros(n)]
    return p, np.tile([0.0, 0.0, 1.0], (n, 1))


def assert_unit_finite(n):
    assert np.all(np.isfinite(n))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)


ESTIMATORS = {
    "pca": lambda p, **kw: pca_normals(p, **kw),
    "jet1": lambda p, **kw: jet_normals(p, order=1, **kw),
    "jet2": lambda p, **kw: jet_normals(p, order=2, **kw),
    "jet3": lambda p, **kw: jet_normals(p, order=3, **kw),
    "jet4": lambda p, **kw: jet_normals(p, order=4, **kw),
}


# ------------------------------------------------------------------------------------------------
# defaults and neighbourhoods


def test_defaults_documented():
    assert DEFAULT_JET_ORDER == 2
    assert 3 <= DEFAULT_PCA_K and 6 <= DEFAULT_JET_K


def test_knn_sorted_query_first_and_clamped():
    p, _ = sphere(500)
    index = build_tree(p)
    d, i = index.query(np.arange(500), 8)
    assert d.shape == i.shape == (500, 8) and i.dtype == np.int64
    assert np.all(i[:, 0] == np.arange(500)) and np.all(d[:, 0] == 0)
    assert np.all(np.diff(d, axis=1) >= 0)
    _, i2 = index.query(p[:10] + 1e-4, 8)  # coordinate queries
    assert np.array_equal(i2[:, 0], np.arange(10))
    _, i3 = index.query(np.arange(3), 10_000)  # k larger than the cloud: clamped
    assert i3.shape == (3, 500)


def test_knn_query_first_among_duplicates():
    p = np.repeat(np.random.default_rng(1).normal(size=(50, 3)), 6, axis=0)  # each point 6 times
    index = build_tree(p)
    for k in (3, 10):
        d, i = index.query(np.arange(len(p)), k)
        assert np.all(i[:, 0] == np.arange(len(p)))
        assert np.all(d[:, 0] == 0) and np.all(np.diff(d, axis=1) >= 0)


def test_index_is_centred_float64():
    p, _ = sphere(200)
    off = np.array([5e6, 4e6, 100.0])
    index = build_tree((p + off).astype(np.float32))
    assert index.centred_points.dtype == np.float64
    assert np.all(np.abs(index.centred_points).max(axis=0) < 2.0)
    np.testing.assert_allclose(index.centre, off, atol=0.1)


def test_index_keeps_one_copy_of_the_points():
    p, _ = sphere(500)
    p = p + np.array([3.0, -1.0, 2.0])
    index = build_tree(p)
    assert "centred_points" not in vars(index)          # made on first use only
    np.testing.assert_array_equal(index.centred_points, p - index.centre)   # the same bits
    np.testing.assert_array_equal(index.local_points, index.centred_points[index.order])


def test_batches_cover_queries():
    p, _ = sphere(3000)
    index = build_tree(p)
    q = np.arange(3000)[::-1]
    got = np.full(3000, -1)
    for rows, _, i in index.query_batches(q, 5, batch_size=700):
        assert len(rows) <= 700
        got[rows] = i[:, 0]
    assert np.array_equal(got, q)


# ------------------------------------------------------------------------------------------------
# accuracy on analytic shapes


@pytest.mark.parametrize("shape", [sphere, cylinder, plane])
@pytest.mark.parametrize("method", ["pca", "jet2"])
def test_accuracy_clean(shape, method):
    p, gt = shape(20_000)
    n = ESTIMATORS[method](p, k=30)
    assert_unit_finite(n)
    err = angle_deg(n, gt)
    assert err.mean() < 1.0, err.mean()
    assert np.percentile(err, 99) < 3.0


def test_plane_exact():
    p, gt = plane(5000)
    for method, estimate in ESTIMATORS.items():
        err = angle_deg(estimate(p, k=20), gt)
        assert err.max() < 1e-6, method


def test_surface_variation_is_zero_on_a_plane_and_large_at_a_crease():
    # two half-planes meeting at a right angle along the y axis (z = 0 for x < 0, x = 0 above)
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-1, 1, (2, 4000, 2))
    p = np.r_[np.c_[-np.abs(a[:, 0]), a[:, 1], np.zeros(4000)],
              np.c_[np.zeros(4000), b[:, 1], np.abs(b[:, 0])]]
    v = surface_variation(p, 16)
    dist = np.minimum(np.abs(p[:, 0]) + p[:, 2], 2.0)   # to the crease line
    far, near = v[dist > 0.2], v[dist < 0.01]
    assert far.max() < 1e-12                             # every far neighbourhood is flat
    assert np.median(near) > 0.05                        # the crease's are not
    q = np.arange(0, len(p), 7)                          # queries and a prebuilt index: the same
    np.testing.assert_allclose(surface_variation(None, 16, q, build_tree(p)), v[q], atol=1e-12)


def test_jet_beats_pca_on_curved_sphere():
    p, gt = sphere(10_000)
    e_pca = angle_deg(pca_normals(p, k=50), gt).mean()
    e_jet = angle_deg(jet_normals(p, k=50, order=2), gt).mean()
    assert e_jet < 0.1 * e_pca, (e_jet, e_pca)
    for order in (3, 4):
        assert angle_deg(jet_normals(p, k=50, order=order), gt).mean() < e_pca


def test_noisy_sphere_reasonable():
    p, gt = sphere(10_000)
    p = p + np.random.default_rng(3).normal(scale=0.005, size=p.shape)
    for method in ("pca", "jet2"):
        assert angle_deg(ESTIMATORS[method](p, k=100), gt).mean() < 3.0


# ------------------------------------------------------------------------------------------------
# query subsets, precision far from the origin, progress


@pytest.mark.parametrize("method", ["pca", "jet2", "jet4"])
def test_query_subset_equals_full_rows(method):
    p, _ = cylinder(5000)
    full = ESTIMATORS[method](p, k=25)
    q = np.random.default_rng(2).choice(5000, 777, replace=False)
    sub = ESTIMATORS[method](p, k=25, query_idx=q)
    np.testing.assert_allclose(sub, full[q], atol=1e-12)
    index = build_tree(p)  # prebuilt index gives the same
    np.testing.assert_allclose(ESTIMATORS[method](p, k=25, query_idx=q, index=index), sub,
                               atol=1e-12)


@pytest.mark.parametrize("method", ["pca", "jet2"])
def test_far_from_origin_same_normals(method):
    p, _ = sphere(5000)
    p = p * 10.0  # metres
    off = np.array([5e6, 4e6, 100.0])
    n0 = ESTIMATORS[method](p, k=30)
    n1 = ESTIMATORS[method](p + off, k=30)
    # float64 input at 5e6 m has ~1e-9 m resolution; normals must agree far below a degree
    assert angle_deg(n1, n0).max() < 1e-4


def test_progress_counts_every_query():
    p, _ = sphere(4000)
    seen = []
    pca_normals(p, k=10, progress=seen.append)
    assert sum(seen) == 4000
    seen.clear()
    jet_normals(p, k=10, query_idx=np.arange(123), progress=seen.append)
    assert sum(seen) == 123


def test_bad_arguments():
    p, _ = sphere(100)
    with pytest.raises(ValueError):
        jet_normals(p, order=5)
    with pytest.raises(IndexError):
        pca_normals(p, query_idx=[100])


# ------------------------------------------------------------------------------------------------
# degenerate input: finite unit normals, never NaN


@pytest.mark.parametrize("method", list(ESTIMATORS))
def test_all_identical_points(method):
    p = np.tile([[1.0, 2.0, 3.0]], (40, 1))
    n = ESTIMATORS[method](p, k=10)
    assert_unit_finite(n)
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, 1.0], (40, 1)))


@pytest.mark.parametrize("method", list(ESTIMATORS))
def test_collinear_points(method):
    t = np.linspace(0, 1, 60)[:, None]
    direction = np.array([[1.0, 2.0, -0.5]]) / np.linalg.norm([1.0, 2.0, -0.5])
    p = t * direction + np.array([3.0, -1.0, 2.0])
    n = ESTIMATORS[method](p, k=12)
    assert_unit_finite(n)
    assert np.abs(n @ direction[0]).max() < 1e-6  # perpendicular to the line


@pytest.mark.parametrize("method", list(ESTIMATORS))
def test_coplanar_tilted(method):
    rng = np.random.default_rng(4)
    normal = np.array([0.3, -0.4, 0.866])
    normal /= np.linalg.norm(normal)
    u = np.cross(normal, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    ab = rng.uniform(-1, 1, (500, 2))
    p = ab[:, :1] * u + ab[:, 1:] * v + 7.0
    n = ESTIMATORS[method](p, k=15)
    assert_unit_finite(n)
    assert angle_deg(n, np.tile(normal, (500, 1))).max() < 1e-5


@pytest.mark.parametrize("method", list(ESTIMATORS))
def test_duplicated_points(method):
    p, gt = sphere(2000)
    p2 = np.repeat(p, 4, axis=0)  # every point 4 times
    n = ESTIMATORS[method](p2, k=40)
    assert_unit_finite(n)
    assert angle_deg(n, np.repeat(gt, 4, axis=0)).mean() < 3.0


@pytest.mark.parametrize("method", list(ESTIMATORS))
@pytest.mark.parametrize("n_points", [1, 2, 3, 5, 8, 12])
def test_fewer_points_than_k(method, n_points):
    p, _ = sphere(n_points, seed=n_points)
    n = ESTIMATORS[method](p, k=50)
    assert n.shape == (n_points, 3)
    assert_unit_finite(n)


def test_jet_order_fallback():
    assert jet_order_for(50, 4) == 4
    assert jet_order_for(14, 4) == 3
    assert jet_order_for(9, 4) == 2
    assert jet_order_for(5, 2) == 1
    assert jet_order_for(2, 2) == 0  # PCA
    # a cap of 8 points on a sphere: order 4 falls back to order 2 and is still accurate
    rng = np.random.default_rng(5)
    v = np.c_[rng.uniform(-0.1, 0.1, (8, 2)), np.ones(8)]
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    n = jet_normals(v, k=30, order=4)
    np.testing.assert_allclose(n, jet_normals(v, k=30, order=2))
    assert angle_deg(n, v).max() < 1.0
