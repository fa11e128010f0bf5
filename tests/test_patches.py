"""The patch pipeline: neighbours, centring, scaling, PCA frame, back-rotation."""

import numpy as np
import torch

from pcnormal.neighbours import build_tree
from pcnormal.estimators.patches import extract_patches, pca_frames, to_world


def _surface(n=3000, seed=0):
    """A curved, anisotropic surface z = 0.3x² − 0.1y² + 0.2xy with its unit normals."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (n, 2)) * [1.0, 0.6]
    x, y = xy.T
    z = 0.3 * x * x - 0.1 * y * y + 0.2 * x * y
    pts = np.c_[x, y, z]
    nrm = np.c_[-(0.6 * x + 0.2 * y), -(-0.2 * y + 0.2 * x), np.ones(n)]
    return pts, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def _rotation(seed=1):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_patch_is_nearest_first_centred_scaled_and_in_pca_frame():
    pts, nrm = _surface()
    index = build_tree(pts + [1e6, -2e6, 3e5])          # far from the origin: precision kept
    q = np.array([0, 17, 2999])
    p = extract_patches(pts + [1e6, -2e6, 3e5], index, q, patch_size=100, normals=nrm)
    assert p.pos.shape == (3, 100, 3) and p.pos.dtype == np.float32
    assert p.rot.shape == (3, 3, 3) and p.rot.dtype == np.float32
    assert p.normal.shape == (3, 3) and p.normal.dtype == np.float32
    assert (p.idx[:, 0] == q).all()
    np.testing.assert_array_equal(p.pos[:, 0], 0.0)
    r = np.linalg.norm(p.pos.astype(np.float64), axis=2)
    assert np.all(np.diff(r, axis=1) >= -1e-6)          # nearest-first
    np.testing.assert_allclose(r[:, -1], 1.0, atol=1e-6)  # scaled by the farthest neighbour
    # the same patch by hand, in float64
    for j, qi in enumerate(q):
        d = np.linalg.norm(pts - pts[qi], axis=1)
        nb = np.argsort(d, kind="stable")[:100]
        raw = (pts[nb] - pts[qi]) / d[nb].max()
        rot = p.rot[j].astype(np.float64)
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-6)
        np.testing.assert_allclose(p.pos[j], raw @ rot, atol=2e-6)
        var = ((raw - raw.mean(0)) @ rot).var(axis=0)
        assert var[0] >= var[1] >= var[2]               # x largest, z smallest variance
        np.testing.assert_allclose(p.normal[j], nrm[qi] @ rot, atol=1e-6)
    # the frame's z axis is close to the true normal on a smooth surface
    assert np.abs(p.normal[:, 2]).min() > 0.95
    # and back
    np.testing.assert_allclose(to_world(p.normal, p.rot), nrm[q], atol=1e-6)


def test_pca_frame_matches_svd_of_centred_patch():
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(5, 50, 3)) * [3.0, 1.0, 0.1]
    rot = pca_frames(pos)
    for j in range(5):
        u, _, _ = np.linalg.svd((pos[j] - pos[j].mean(0)).T)
        np.testing.assert_allclose(np.abs(rot[j]), np.abs(u), atol=1e-8)  # up to column signs
        s = (pos[j] @ rot[j]).sum(0)
        assert (s >= 0).all()


def test_fewer_points_than_patch_size_repeats_neighbours_cyclically():
    pts, nrm = _surface(n=30)
    index = build_tree(pts)
    p = extract_patches(pts, index, np.array([4, 7]), patch_size=64, normals=nrm)
    assert p.pos.shape == (2, 64, 3)
    assert (p.idx[:, 0] == [4, 7]).all()
    np.testing.assert_array_equal(p.idx[:, 30:60], p.idx[:, :30])
    np.testing.assert_array_equal(p.idx[:, 60:], p.idx[:, :4])
    assert sorted(p.idx[0, :30]) == list(range(30))
    np.testing.assert_allclose(np.linalg.norm(p.pos, axis=2).max(axis=1), 1.0, atol=1e-6)


def test_degenerate_patches_are_finite():
    plane = np.c_[np.random.default_rng(0).uniform(size=(200, 2)), np.zeros(200)]
    same = np.zeros((50, 3))
    line = np.c_[np.linspace(0, 1, 60), np.zeros(60), np.zeros(60)]
    for pts in (plane, same, line, np.r_[plane, plane]):
        p = extract_patches(pts, build_tree(pts), np.arange(3), patch_size=32)
        assert np.isfinite(p.pos).all() and np.isfinite(p.rot).all()
        np.testing.assert_allclose(p.rot[0].T @ p.rot[0], np.eye(3), atol=1e-6)


def test_empty_query():
    pts, _ = _surface(n=100)
    p = extract_patches(pts, build_tree(pts), np.array([], dtype=np.int64), patch_size=32)
    assert p.pos.shape == (0, 32, 3) and p.rot.shape == (0, 3, 3)


def test_rotated_cloud_gives_rotated_patches_frames_and_normals():
    pts, nrm = _surface(n=2000)
    rot = _rotation()
    q = np.arange(0, 2000, 97)
    a = extract_patches(pts, build_tree(pts), q, patch_size=128, normals=nrm)
    b = extract_patches(pts @ rot.T, build_tree(pts @ rot.T), q, patch_size=128,
                        normals=nrm @ rot.T)
    # the patch in its own frame is the same: sign convention and order are geometric
    np.testing.assert_allclose(a.pos, b.pos, atol=1e-5)
    np.testing.assert_allclose(a.normal, b.normal, atol=1e-5)
    np.testing.assert_allclose(b.rot, np.einsum("ij,qjk->qik", rot, a.rot), atol=1e-5)


def test_rotation_invariance_through_the_model():
    from pcnormal.models import build_model

    torch.manual_seed(0)
    model = build_model("ours-l", patch_size=128).eval()
    pts, _ = _surface(n=2000)
    rot = _rotation(2)
    q = np.arange(0, 2000, 131)

    def predict(cloud, q=q):
        p = extract_patches(cloud, build_tree(cloud), q, patch_size=128)
        with torch.no_grad():
            n, _ = model(torch.from_numpy(p.pos))
        return to_world(n.numpy(), p.rot)

    n_a = predict(pts)
    n_b = predict(pts @ rot.T)
    cos = np.abs(np.sum((n_a @ rot.T) * n_b, axis=1))
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.1
    n_d = predict(np.r_[np.zeros((40, 3)), pts[:200]], q=np.arange(0, 240, 7))  # duplicates
    assert np.isfinite(n_d).all()


def test_frame_flips_are_valid_frames_and_their_own_inverse():
    from pcnormal.estimators.patches import FRAME_FLIPS, flip_frames

    np.testing.assert_array_equal(FRAME_FLIPS[0], [1, 1, 1])
    assert len(np.unique(FRAME_FLIPS, axis=0)) == 4 and (FRAME_FLIPS[:, 2] == 1).all()
    pts, nrm = _surface(500, seed=3)
    p = extract_patches(pts, None, np.arange(10), patch_size=64, normals=nrm)
    signs = FRAME_FLIPS[np.arange(10) % 4]
    fpos, fn = flip_frames(p.pos, signs, p.normal)
    # the flipped patch is the same surface seen in the frame R·diag(signs): world normal unchanged
    np.testing.assert_allclose(to_world(fn, p.rot * signs[:, None, :]), nrm[:10], atol=1e-6)
    np.testing.assert_allclose(np.einsum("qni,qji->qnj", fpos, p.rot * signs[:, None, :]),
                               np.einsum("qni,qji->qnj", p.pos, p.rot), atol=1e-6)
    back, nback = flip_frames(fpos, signs, fn)
    np.testing.assert_array_equal(back, p.pos)
    np.testing.assert_array_equal(nback, p.normal)
    one, none = flip_frames(p.pos, FRAME_FLIPS[1])
    assert none is None and (one[..., 0] == -p.pos[..., 0]).all()
