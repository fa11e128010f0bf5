"""pcnormal.data.synthetic: the analytic clouds lie on their surfaces, with exact outward unit
normals."""

import numpy as np
import pytest

from pcnormal.data.synthetic import box, sphere, torus

SHAPES = {"sphere": sphere, "torus": torus, "box": box}


@pytest.mark.parametrize("name", SHAPES)
def test_shapes_dtypes_and_unit_normals(name):
    p, n = SHAPES[name](5000)
    assert p.shape == n.shape == (5000, 3)
    assert p.dtype == n.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("name", SHAPES)
def test_seeds_reproduce_and_generators_are_accepted(name):
    f = SHAPES[name]
    a, b = f(1000, seed=7), f(1000, seed=7)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    c = f(1000, seed=np.random.default_rng(7))
    np.testing.assert_array_equal(a[0], c[0])
    assert not np.array_equal(a[0], f(1000, seed=8)[0])
    rng = np.random.default_rng(7)  # a Generator is advanced: two calls give two clouds
    assert not np.array_equal(f(1000, seed=rng)[0], f(1000, seed=rng)[0])


@pytest.mark.parametrize("name", SHAPES)
def test_empty(name):
    p, n = SHAPES[name](0)
    assert p.shape == n.shape == (0, 3)


def test_sphere_radius_centre_outward():
    c = np.array([3.0, -1.0, 2.0])
    p, n = sphere(4000, radius=0.7, centre=c, seed=2)
    np.testing.assert_allclose(np.linalg.norm(p - c, axis=1), 0.7, rtol=1e-12)
    np.testing.assert_allclose(n, (p - c) / 0.7, atol=1e-12)


@pytest.mark.parametrize("R, r", [(1.0, 0.4), (0.35, 0.12), (2.0, 1.5)])
def test_torus_implicit_equation_and_gradient_normals(R, r):
    p, n = torus(20_000, R=R, r=r, seed=1)
    assert len(p) == 20_000
    x, y, z = p.T
    rho = np.hypot(x, y)
    np.testing.assert_allclose((rho - R) ** 2 + z**2, r**2, atol=1e-9)
    # gradient of F = (rho - R)^2 + z^2 - r^2, up to the factor 2
    grad = np.stack([(rho - R) * x / rho, (rho - R) * y / rho, z], axis=1)
    np.testing.assert_allclose(n, grad / np.linalg.norm(grad, axis=1, keepdims=True), atol=1e-9)


@pytest.mark.parametrize("R, r", [(1.0, 0.4), (2.0, 1.5)])
def test_torus_is_area_uniform(R, r):
    # The area element is r (R + r cos v) du dv; the outer half (rho > R) is cos v > 0, so its
    # share of the area is  int_{-pi/2}^{pi/2} (R + r cos v) dv / int_0^{2pi} (R + r cos v) dv
    #                     = (pi R + 2 r) / (2 pi R) = 1/2 + r / (pi R).
    # (uniform (u, v) without the rejection would give 1/2.)
    n = 20_000
    p, _ = torus(n, R=R, r=r, seed=3)
    frac = 0.5 + r / (np.pi * R)
    se = np.sqrt(frac * (1 - frac) / n)
    assert abs(np.mean(np.hypot(p[:, 0], p[:, 1]) > R) - frac) < 5 * se
    # and uniform in u: each quadrant of the ring holds a quarter
    quad = np.floor(np.arctan2(p[:, 1], p[:, 0]) / (np.pi / 2)).astype(int) % 4
    assert np.all(np.abs(np.bincount(quad, minlength=4) / n - 0.25) < 5 * np.sqrt(0.25 * 0.75 / n))


def test_box_points_on_faces_with_face_normals_and_area_uniform():
    size = np.array([1.0, 0.8, 0.6])
    n = 20_000
    p, nrm = box(n, size=tuple(size), seed=4)
    half = size / 2
    assert np.all(np.abs(p) <= half + 1e-12)  # inside the box ...
    axis = np.argmax(np.abs(nrm), axis=1)
    # ... normals are face normals: one +-1 axis entry, the rest zero
    assert set(np.unique(nrm)) <= {-1.0, 0.0, 1.0}
    np.testing.assert_array_equal(np.abs(nrm).sum(axis=1), 1.0)
    # ... and each point lies on the face its normal names
    rows = np.arange(n)
    np.testing.assert_array_equal(p[rows, axis], nrm[rows, axis] * half[axis])
    # faces drawn by area: +x/-x, +y/-y, +z/-z each with share (area of one face) / (total area)
    area = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    share = np.r_[area, area] / (2 * area.sum())
    face = axis + 3 * (nrm[rows, axis] < 0)
    got = np.bincount(face, minlength=6) / n
    assert np.all(np.abs(got - share) < 5 * np.sqrt(share * (1 - share) / n))
    # uniform within a face: the +z face's x coordinate is uniform on [-0.5, 0.5]
    xs = p[face == 2, 0]
    assert abs(np.mean(xs)) < 5 * np.sqrt(1 / 12 / len(xs))
