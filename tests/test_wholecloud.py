"""The whole-cloud pipeline (pcnormal.estimators.wholecloud): the network at a few points, its
accuracy carried to the rest. Most tests use an oracle "network" (the exact normals of an analytic
shape), so that what is tested is where the network runs and how its answers are carried."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pcnormal.estimators import classical, wholecloud as wc
from pcnormal.estimators.wholecloud import calibration, noise, transfer
from pcnormal.errors import PcnormalError
from pcnormal.estimate import estimate
from pcnormal.data.evaluate import angle_errors
from pcnormal.neighbours import build_tree
from pcnormal.data.synthetic import box, sphere

REPO = Path(__file__).resolve().parents[1]
WEIGHTS = REPO / "weights" / "mambahfit-ours-l.safetensors"


class Oracle:
    """A stand-in network that returns the exact normals and records where it was asked."""

    def __init__(self, normals):
        self.normals = normals
        self.asked = []

    def __call__(self, idx, progress=None):
        self.asked.append(np.asarray(idx).copy())
        if progress is not None:
            progress(len(idx))
        return self.normals[idx]

    @property
    def all_asked(self):
        return np.concatenate(self.asked) if self.asked else np.zeros(0, np.int64)


def edge_distance(points, size=(1.0, 0.8, 0.6)):
    """Distance of each point on the box surface to the nearest box edge."""
    half = np.asarray(size) / 2
    gap = half - np.abs(points)                  # (P, 3): 0 along the face's own axis
    return np.sort(gap, axis=1)[:, 1]            # the second smallest: to the nearest edge


def run(points, normals, settings, targets=None):
    oracle = Oracle(normals)
    rep = wc.WholeCloudReport()
    out = wc.whole_cloud_normals(points, oracle, settings, targets=targets, report=rep)
    return out, rep, oracle


def test_cube_edges_take_their_own_face_normal():
    pts, nrm = box(30000, seed=1)
    out, rep, oracle = run(pts, nrm, wc.settings_for("balanced"))
    err = angle_errors(out, nrm)
    pca = angle_errors(classical.pca_normals(pts, k=12), nrm)
    near = edge_distance(pts) < 0.01             # within about two point spacings of an edge
    assert near.sum() > 500
    assert np.percentile(err[near], 99) < 1.0, np.percentile(err[near], 99)
    assert np.percentile(pca[near], 50) > 5.0    # where a small plane fit mixes the faces
    assert rep.network_share < 0.3               # the faces' interiors are transferred
    assert len(np.unique(oracle.all_asked)) == rep.n_network
    assert rep.k_star == 12                      # clean: the smallest scale agrees best


def test_at_a_small_budget_points_on_an_edge_still_take_their_own_face_normal():
    # the network runs at few of the edge points: the others choose among their neighbours'
    # normals (network and classical), and where two faces fit about as well, by the plane
    # through the point itself
    pts, nrm = box(30000, seed=1)
    out, rep, _ = run(pts, nrm, wc.Settings(budget=0.02))
    err = angle_errors(out, nrm)
    near = edge_distance(pts) < 0.01
    assert rep.network_share < 0.06
    assert np.percentile(err[near], 95) < 5.0, np.percentile(err[near], 95)   # (was 79)
    assert np.sqrt(np.mean(err ** 2)) < 4.0


def test_sphere_and_noisy_plane_need_little_network_and_stay_accurate():
    pts, nrm = sphere(20000, seed=2)
    out, rep, _ = run(pts, nrm, wc.settings_for("balanced"))
    err = angle_errors(out, nrm)
    # the oracle makes k* wide here; the wide fit's blend of centre moments tilts a few points
    # of a curved surface by a degree or more (each point's own fit: max 1.0)
    assert np.percentile(err, 99) < 1.5 and err.max() < 5.0, (np.percentile(err, 99), err.max())
    plane = _noisy_plane(20000, 0.01, seed=3)
    up = np.tile([0.0, 0.0, 1.0], (20000, 1))
    out, rep, _ = run(plane, up, wc.settings_for("balanced"))
    err = angle_errors(out, up)
    small = angle_errors(classical.pca_normals(plane, k=12), up)
    assert rep.k_star >= 96                      # the noise calls for a wide neighbourhood
    assert np.sqrt(np.mean(err ** 2)) < 3.0 < np.sqrt(np.mean(small ** 2))


def test_seeds_are_a_sparse_subset_spread_over_the_surface():
    pts, nrm = sphere(20000, seed=4)
    settings = wc.Settings(budget=0.0, seed_ratio=0.01, refine=0.0)
    out, rep, oracle = run(pts, nrm, settings)
    asked = np.unique(oracle.all_asked)
    assert 0.004 * len(pts) < rep.n_seeds < 0.03 * len(pts)
    assert rep.n_network == len(asked) <= rep.n_seeds + wc.CALIBRATION
    # every point has a seed within about one seed spacing (the sphere's area is 4 pi)
    d, _ = build_tree(pts[asked]).query(pts, 1)
    assert d.max() < 1.5 * np.sqrt(4 * np.pi / rep.n_seeds)


def test_refinement_adds_network_points_where_network_normals_disagree():
    pts, nrm = box(30000, seed=5)
    base = wc.Settings(budget=0.04, seed_ratio=0.005, refine=0.0)
    more = wc.Settings(budget=0.04, seed_ratio=0.005, refine=0.2)
    out0, rep0, _ = run(pts, nrm, base)
    out1, rep1, _ = run(pts, nrm, more)
    assert rep0.n_refined == 0 and rep1.n_refined > 0
    assert rep1.n_network == rep0.n_network + rep1.n_refined
    assert np.median(edge_distance(pts[rep1.refined])) < 0.02   # next to the edges
    e0, e1 = angle_errors(out0, nrm), angle_errors(out1, nrm)
    assert np.sqrt(np.mean(e1 ** 2)) < np.sqrt(np.mean(e0 ** 2))


@pytest.mark.parametrize("quality", ["fast", "balanced"])
def test_targets_give_exactly_the_full_runs_answer(quality):
    pts, nrm = box(15000, seed=6)
    full, rep_full, _ = run(pts, nrm, wc.settings_for(quality))
    targets = np.random.default_rng(7).choice(len(pts), 60, replace=False)
    part, rep_part, oracle = run(pts, nrm, wc.settings_for(quality), targets=targets)
    assert np.array_equal(part, full[targets])
    assert len(np.unique(oracle.all_asked)) < rep_full.n_network     # it computed less


def test_bad_quality_is_one_clear_error():
    with pytest.raises(PcnormalError, match="unknown quality 'best'"):
        wc.settings_for("best")
    with pytest.raises(PcnormalError, match="unknown quality"):
        estimate(np.zeros((10, 3)), method="pca", quality="slow")


@pytest.mark.skipif(not WEIGHTS.exists(), reason="shipped weights missing")
def test_exact_is_per_point_inference_and_default_matches_its_targets():
    pts, _ = sphere(400, seed=8)
    exact = estimate(pts, method="mambahfit", quality="exact", precision="fp32")
    # per-point inference: a point's answer does not depend on the others asked for with it
    # (to rounding: on two idle threads torch splits batches of other sizes differently)
    some = np.arange(7, 400, 13)
    every = estimate(pts, method="mambahfit", query_indices=some, precision="fp32")
    np.testing.assert_allclose(exact[some], every, rtol=0, atol=1e-6)
    rep = wc.WholeCloudReport()
    whole = estimate(pts, method="mambahfit", precision="fp32", report=rep)
    assert 0 < rep.n_network < 400
    q = np.array([3, 50, 222, 399])
    part = estimate(pts, method="mambahfit", precision="fp32", query_indices=q, whole_cloud=True)
    assert np.allclose(part, whole[q], atol=1e-6)
    per_point = estimate(pts, method="mambahfit", precision="fp32", query_indices=q)
    np.testing.assert_allclose(per_point, exact[q], rtol=0, atol=1e-6)   # per-point meaning


def test_shares_fall_with_density_and_fast_is_capped():
    bal = wc.settings_for("balanced")
    b100k = wc.shares(bal, 100_000)
    assert b100k == (bal.budget, bal.seed_ratio, bal.refine)
    assert wc.shares(bal, 20_000) == b100k                       # small clouds keep them
    b1m = wc.shares(bal, 1_000_000)
    assert np.allclose(np.array(b1m) * np.sqrt(10), b100k)       # 1/sqrt(points)
    fast = wc.settings_for("fast")
    assert sum(wc.shares(fast, 10_000_000)) * 10_000_000 <= fast.max_patches + 1e-6
    assert wc.expected_share(bal, 1_000_000) < wc.expected_share(bal, 100_000)
    assert wc.settings_for("exact") is None


def test_a_tile_spends_the_whole_clouds_share():
    """A tile of a 10M-point cloud (cloud_points) runs the network at the whole cloud's share,
    not at the share of a cloud its own size (100 % under REF_POINTS)."""
    pts, nrm = box(20000, seed=2)
    settings = wc.settings_for("balanced")
    alone = wc.WholeCloudReport()
    wc.whole_cloud_normals(pts, Oracle(nrm), settings, report=alone)
    tile = wc.WholeCloudReport()
    out = wc.whole_cloud_normals(pts, Oracle(nrm), settings, report=tile,
                                 cloud_points=10_000_000)
    expect = sum(wc.shares(settings, 10_000_000)) * len(pts)
    assert tile.n_network < 0.25 * alone.n_network
    assert tile.n_network <= expect + wc.CALIBRATION + 1
    assert np.median(angle_errors(out, nrm)) < 2.0


def _normals_at(angles_deg: np.ndarray) -> np.ndarray:
    """Unit normals tilted by ``angles_deg`` (degrees) from +z about the x axis."""
    a = np.radians(angles_deg)
    return np.stack([np.zeros_like(a), np.sin(a), np.cos(a)], axis=-1)


def test_calibration_counts_a_wrong_seed_once_however_wrong():
    rng = np.random.default_rng(3)
    c = 192
    net = _normals_at(np.zeros(c))
    # clean CAD: the sharp scale is far off at a few crease seeds, the wider one less far off
    # at more of them (its neighbourhoods straddle more creases); elsewhere both agree
    u = rng.random(c)
    sharp = np.where(u < 0.08, rng.uniform(20, 60, c), rng.uniform(0, 1, c))
    wide = np.where(u < 0.12, rng.uniform(15, 40, c), rng.uniform(0, 1, c))
    pca = np.stack([_normals_at(sharp), _normals_at(wide)])
    sin2 = 1.0 - np.abs(pca[..., 2]) ** 2
    assert sin2[1].mean() < sin2[0].mean()          # the plain mean would take the wide scale
    assert calibration.choose_scale(pca, net) == 0
    # noise: the sharp scale is off everywhere, the wide one is not: the wide one is chosen
    noisy = np.stack([_normals_at(rng.uniform(5, 15, c)), _normals_at(rng.uniform(0, 3, c))])
    assert calibration.choose_scale(noisy, net) == 1


def test_calibration_keeps_the_sharp_scale_where_the_noise_limited_one_hardly_wins():
    # every scale's normals a fixed angle off at every seed: 160 beats 96 by 5 % -> 96 (the sharp
    # transfer keeps noisy edges); by 30 % -> 160
    c = 192
    net = _normals_at(np.zeros(c))
    i96, i160 = wc.SCALES.index(96), wc.SCALES.index(wc.NOISE_LIMITED_K)
    for ratio, want in ((1.05, i96), (1.3, i160)):
        deg = np.full(len(wc.SCALES), 12.0)
        deg[i160] = 3.0
        deg[i96] = np.degrees(np.arcsin(np.sqrt(ratio) * np.sin(np.radians(3.0))))
        pca = np.stack([_normals_at(np.full(c, d)) for d in deg])
        assert calibration.choose_scale(pca, net) == want, ratio


def _thin_shell(n: int, gap: float, seed: int):
    """Half a cylinder (radius 1, length 1) as two layers ``gap`` apart, with its normals."""
    rng = np.random.default_rng(seed)
    angle, z = rng.uniform(0, np.pi, n), rng.uniform(0, 1, n)
    r = np.where(rng.random(n) < 0.5, 1.0, 1.0 + gap)
    normals = np.stack([np.cos(angle), np.sin(angle), np.zeros(n)], axis=1)
    return normals * r[:, None] + np.stack([0 * z, 0 * z, z], axis=1), normals


def test_a_clean_thin_shell_keeps_the_wide_scale():
    # two layers about 1.7 spacings apart: the small fits straddle both almost everywhere, so the
    # calibration's wide scale is right although the cloud is clean (taking the smallest scale
    # on clean clouds, tried in docs/wholecloud.md, gave 28 deg here)
    pts, nrm = _thin_shell(20000, 0.03, seed=1)
    out, rep, _ = run(pts, nrm, wc.settings_for("balanced"))
    err = angle_errors(out, nrm)
    small = angle_errors(classical.pca_normals(pts, k=12), nrm)
    assert rep.k_star >= wc.NOISE_LIMITED_K
    assert np.sqrt(np.mean(err ** 2)) < 3.0 < np.sqrt(np.mean(small ** 2)) / 3


def test_a_thin_plates_rim_gets_the_network_and_its_sides_keep_their_normal():
    # a clean plate two spacings thick calibrates to a noise-limited k* (small fits straddle
    # both sides), whose fit does not see the rim: the score's rim term puts the network there,
    # and the sides beside the rim do not take its correction (before: the rim took the sides'
    # normal, median 89.5 deg)
    pts, nrm = box(30000, size=(1.0, 1.0, 0.02), seed=3)
    out, rep, _ = run(pts, nrm, wc.settings_for("balanced"))
    err = angle_errors(out, nrm)
    rim = np.abs(nrm[:, 2]) < 0.5
    assert rep.k_star >= wc.NOISE_LIMITED_K
    assert np.median(err[rim]) < 1.0 and np.percentile(err[rim], 90) < 5.0
    assert np.percentile(err[~rim], 99) < 5.0
    assert np.sqrt(np.mean(err ** 2)) < 6.0


def _noisy_plane(n: int, sigma: float, seed: int):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-1, 1, (n, 2)), rng.normal(0, sigma, n)]


def _own_and_wide(points, k=448, every=7):
    """The k-scale (and the next smaller) PCA at every ``every``-th point: each point's own
    fit and :class:`wholecloud.WideFit`'s, with its number of centres."""
    index = build_tree(points)
    ks = wc.SCALES.index(k)
    idx = np.arange(0, len(points), every)
    spacing = float(np.median(index.query(idx[:2000], 16)[0][:, -1])) / 2
    fit = wc.WideFit(index, ks, spacing, workers=1)
    wide, wide_var, _, _ = fit.fit(idx)
    own, own_var, _ = wc.multiscale_pca(index, idx, scales=wc.SCALES[ks - 1:ks + 1])
    return idx, own, own_var, wide, wide_var, len(fit.centres)


def _rms(a):
    return float(np.sqrt(np.mean(a ** 2)))


def test_wide_fit_is_as_accurate_as_each_points_own_fit_under_noise():
    """Where k* is noise-limited the centre-moment fit averages the same noise as every
    point's own k*-neighbour fit, from a sparse cover of centres: on a noisy plane it is as
    accurate; on a noisy sphere nearly so (a little of the kernel's curvature bias is left;
    without the centring of the weights it is 80 % worse); on a clean plane it is exact."""
    rng = np.random.default_rng(12)
    plane = _noisy_plane(30000, 0.01, seed=12)
    idx, own, _, wide, _, n_centres = _own_and_wide(plane)
    assert 0.01 * len(plane) < n_centres < 0.1 * len(plane)      # a sparse cover
    assert wide.shape == own.shape == (2, len(idx), 3)
    up = np.tile([0.0, 0.0, 1.0], (len(idx), 1))
    assert _rms(angle_errors(wide[1], up)) <= 1.05 * _rms(angle_errors(own[1], up))

    pts, nrm = sphere(30000, seed=11)
    pts = pts + rng.normal(0, 0.01, pts.shape)
    idx, own, _, wide, _, _ = _own_and_wide(pts)
    assert _rms(angle_errors(wide[1], nrm[idx])) <= 1.15 * _rms(angle_errors(own[1], nrm[idx]))

    flat = np.c_[rng.uniform(-1, 1, (20000, 2)), np.zeros(20000)]
    idx, _, _, wide, wide_var, _ = _own_and_wide(flat)
    assert np.abs(np.abs(wide[:, :, 2]) - 1).max() < 1e-9 and wide_var.max() < 1e-12


def test_both_qualities_use_the_wide_fit_when_noise_limited_and_targets_match_the_full_run():
    plane = _noisy_plane(20000, 0.01, seed=13)
    up = np.tile([0.0, 0.0, 1.0], (len(plane), 1))
    settings = wc.settings_for("fast")
    assert settings.wide_fit and wc.settings_for("balanced").wide_fit
    full, rep, _ = run(plane, up, settings)
    assert rep.k_star >= wc.NOISE_LIMITED_K and 0 < rep.wide_centres < 0.1 * len(plane)
    _, own, _ = run(plane, up, wc.Settings(wide_fit=False))
    assert own.k_star >= wc.NOISE_LIMITED_K and own.wide_centres == 0
    targets = np.random.default_rng(14).choice(len(plane), 50, replace=False)
    part, _, _ = run(plane, up, settings, targets=targets)
    assert np.array_equal(part, full[targets])
    assert np.sqrt(np.mean(angle_errors(full, up) ** 2)) < 3.0


# the time budget (Settings.min_patches: seconds x the network's rate, converted up front) -------

def _budgeted(min_patches, quality="balanced"):
    from dataclasses import replace

    return replace(wc.settings_for(quality), min_patches=min_patches)


def test_a_budget_for_every_point_is_the_network_everywhere_as_exact():
    pts, nrm = box(3000, seed=3)
    out, rep, oracle = run(pts, nrm, _budgeted(3000))
    assert rep.n_network == 3000 and np.array_equal(np.sort(oracle.all_asked), np.arange(3000))
    assert np.array_equal(out, nrm)               # the network's answer at every point, as is
    q = np.array([5, 77, 2999])
    part, _, asked = run(pts, nrm, _budgeted(10 ** 6), targets=q)
    assert np.array_equal(part, nrm[q]) and np.array_equal(asked.all_asked, q)   # only those


def test_below_the_plans_cost_a_budget_changes_nothing():
    pts, nrm = box(3000, seed=3)
    plain, rep0, o0 = run(pts, nrm, wc.settings_for("balanced"))
    assert rep0.n_network <= wc.plan_patches(wc.settings_for("balanced"), 3000)
    small, rep1, o1 = run(pts, nrm, _budgeted(wc.plan_patches(wc.settings_for("balanced"), 3000)))
    assert np.array_equal(small, plain) and rep1.n_budget == 0
    assert np.array_equal(np.sort(o0.all_asked), np.sort(o1.all_asked))


def test_the_largest_network_call_is_what_decides_compiling():
    """largest_call: the plan's main call, not its total (calibration and refinement are calls
    of their own, and compiling is decided per call); a time budget's top-up where larger."""
    from pcnormal.estimators.inference import COMPILE_MIN_QUERIES

    for quality in ("balanced", "fast"):
        settings = wc.settings_for(quality)
        pts, nrm = box(20000, seed=5)
        _, _, oracle = run(pts, nrm, settings)
        calls = [len(a) for a in oracle.asked]
        assert len(calls) >= 2 and max(calls) <= wc.largest_call(settings, 20000)
        assert wc.largest_call(settings, 20000) < wc.plan_patches(settings, 20000)
    fast = wc.settings_for("fast")                  # a 175k-point depth frame at --quality fast:
    assert wc.largest_call(fast, 175_178) < COMPILE_MIN_QUERIES <= wc.plan_patches(fast, 175_178)
    balanced = wc.settings_for("balanced")
    main = wc.largest_call(balanced, 5000)
    assert wc.largest_call(balanced, 5000, bought=10 ** 6) == 5000 - main > main


@pytest.mark.parametrize("n, tolerance", [(3000, 0.001), (20000, 0.03)])
def test_network_points_follow_budget_times_rate(monkeypatch, n, tolerance):
    """Through :func:`pcnormal.estimate` with an injected rate (nothing timed): the network runs
    at budget x rate / views points, to the sampling error of the fixed statistics sample
    (exact where the cloud is no larger than the sample; 3 % of the points, about four standard
    errors of a 4,000-point sample, above it)."""
    import importlib

    est = importlib.import_module("pcnormal.estimate")      # the module, not the function
    pts, nrm = box(n, seed=5)
    oracle = Oracle(nrm)
    monkeypatch.setattr(est, "_network", lambda *a, **k: oracle)
    for seconds, rate, views, share in (("1m", n * 0.4 / 60, 1, 0.4), (90, n * 0.6 / 45, 2, 0.6)):
        oracle.asked.clear()
        rep = wc.WholeCloudReport()
        estimate(pts, method="mambahfit", time_budget=seconds, network_rate=rate, views=views,
                 report=rep)
        want = wc.budget_patches(rest_seconds := wc_seconds(seconds), rate, views)
        assert want == pytest.approx(share * n, abs=1) and rest_seconds > 0
        assert abs(rep.n_network - want) <= tolerance * n, (rep.n_network, want)
        assert rep.n_network == len(np.unique(oracle.all_asked)) and rep.n_budget > 0


def wc_seconds(value):
    from pcnormal.estimators.rates import parse_seconds

    return parse_seconds(value)


@pytest.mark.parametrize("cloud", ["box", "noisy sphere"])
def test_a_larger_budget_runs_a_superset_and_is_never_worse(cloud):
    """The budget only adds network points, in the order of the score: each larger budget's
    network points contain the smaller one's, and with a network that is right everywhere the
    error never grows (on a clean box, k* = 12; on a noisy sphere, a noise-limited k*)."""
    if cloud == "box":
        pts, nrm = box(3000, seed=3)
    else:
        pts, nrm = sphere(3000, seed=4)
        pts = pts + np.random.default_rng(4).normal(0, 0.03, pts.shape)
    before, worst, ks = None, np.inf, set()
    for patches in (None, 700, 1200, 2000, 2800, 3000):
        out, rep, oracle = run(pts, nrm, _budgeted(patches))
        asked = np.unique(oracle.all_asked)
        if before is not None:
            assert np.isin(before, asked).all()
        rms = np.sqrt(np.mean(angle_errors(out, nrm) ** 2))
        assert rms <= worst + 1e-9, (patches, rms, worst)
        before, worst = asked, rms
        ks.add(rep.k_star)
    assert worst < 1e-5                                       # the network everywhere
    assert (max(ks) >= wc.NOISE_LIMITED_K) == (cloud != "box")


@pytest.mark.parametrize("quality, patches", [("balanced", 5000), ("fast", 2500)])
def test_targets_give_exactly_the_full_runs_answer_with_a_budget(quality, patches):
    pts, nrm = box(15000, seed=6)
    settings = _budgeted(patches, quality)
    full, rep_full, _ = run(pts, nrm, settings)
    assert rep_full.n_budget > 0
    targets = np.random.default_rng(7).choice(len(pts), 60, replace=False)
    part, rep_part, oracle = run(pts, nrm, settings, targets=targets)
    assert np.array_equal(part, full[targets])
    assert len(np.unique(oracle.all_asked)) < rep_full.n_network
    assert rep_part.n_network == pytest.approx(rep_full.n_network, rel=0.25)   # estimated


def test_a_tile_spends_its_share_of_the_whole_clouds_budget():
    pts, nrm = box(20000, seed=2)
    tile = wc.WholeCloudReport()
    wc.whole_cloud_normals(pts, Oracle(nrm), _budgeted(5_000_000), report=tile,
                           cloud_points=10_000_000)          # half the cloud's points
    assert tile.n_network == pytest.approx(0.5 * len(pts), rel=0.03)


def _tilted(normal, degrees, n, rng):
    """``n`` unit vectors each ``degrees`` from ``normal`` (about the z axis), azimuth random."""
    phi = rng.uniform(0, 2 * np.pi, n)
    t = np.radians(degrees)
    v = np.c_[np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.full(n, np.cos(t))]
    return v * np.sign(normal[2])


def _transfer_on_a_plane(ki, network_share, seed=1, degrees=4.0, pool=False):
    """The transfer at 200 points of a clean plane z = 0 whose candidate normals (the network's
    and every point's own k*-scale normal) are each ``degrees`` off the truth in a random
    direction: the answers' errors, and the rows' own normals' errors."""
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(-1, 1, (5000, 2)), np.zeros(5000)]
    index = build_tree(pts)
    up = np.array([0.0, 0.0, 1.0])
    netn = _tilted(up, degrees, 5000, rng)
    own_all = _tilted(up, degrees, 5000, rng)
    have = rng.random(5000) < network_share
    rows = np.flatnonzero(~have)[:200]
    out = transfer.transfer(index, rows, own_all[rows], have, netn, lambda i: own_all[i], 16, ki,
                            0.0, 1, pool=pool)
    truth = np.tile(up, (len(rows), 1))
    return angle_errors(out, truth), angle_errors(own_all[rows], truth)


def test_the_sharp_transfer_averages_candidates_that_fit_about_as_well():
    # on one face every candidate fits the neighbourhood nearly as well as the best: their
    # (weighted) mean is far closer to the truth than any one of them (a hard choice keeps the
    # chosen one's 4 deg)
    err, own = _transfer_on_a_plane(ki=16, network_share=0.3)
    assert np.allclose(own, 4.0)
    assert np.median(err) < 2.0, np.median(err)


def test_the_noise_limited_transfer_starts_from_its_neighbours_mean():
    # no network point nearby: the answer is the mean of the neighbours' k*-scale normals, not
    # the row's own one alone
    err, own = _transfer_on_a_plane(ki=wc.NOISE_LIMITED_K, network_share=0.0)
    assert np.median(err) < 2.0, np.median(err)


def test_under_noise_the_transfer_pools_the_network_normals_with_the_wide_ones():
    # network and wide normals both 8 deg off at random: pooled, the 16 neighbours' wide normals
    # and the network's among them average out; adding the network's mean correction to the
    # wide normals' mean adds the network's noise instead
    pooled, _ = _transfer_on_a_plane(ki=wc.NOISE_LIMITED_K, network_share=0.3, degrees=8.0,
                                     pool=True)
    corrected, _ = _transfer_on_a_plane(ki=wc.NOISE_LIMITED_K, network_share=0.3, degrees=8.0)
    assert np.median(pooled) < 0.6 * np.median(corrected), (pooled, corrected)


def test_height_kurtosis_tells_noise_from_two_sheets():
    plane = _noisy_plane(20000, 0.01, seed=3)
    shell, _ = _thin_shell(20000, 0.03, seed=1)
    idx = np.arange(0, 20000, 100)
    noisy = noise.height_kurtosis(build_tree(plane), idx, wc.NOISE_LIMITED_K, 1)
    sheets = noise.height_kurtosis(build_tree(shell), idx, wc.NOISE_LIMITED_K, 1)
    assert sheets < noise.TWO_SHEETS_KURTOSIS < noisy, (sheets, noisy)
    assert abs(noisy - 3.0) < 0.5 and sheets < 1.5


def _crease(dense: int, seed: int, n: int = 3000, degrees: float = 60.0):
    """Two faces meeting at the y axis: z = 0 for x < 0 (``n`` points) and a face rising at
    ``degrees`` for x > 0 sampled ``dense`` times as densely; points, normals, and n."""
    rng = np.random.default_rng(seed)
    t = np.radians(degrees)
    flat = np.c_[rng.uniform(-1, 0, n), rng.uniform(-1, 1, n), np.zeros(n)]
    u, y = rng.uniform(0, 1, dense * n), rng.uniform(-1, 1, dense * n)
    rising = np.c_[u * np.cos(t), y, u * np.sin(t)]
    normals = np.r_[np.tile([0.0, 0.0, 1.0], (n, 1)),
                    np.tile([-np.sin(t), 0.0, np.cos(t)], (dense * n, 1))]
    return np.r_[flat, rising], normals, n


def test_a_densely_sampled_face_does_not_outvote_a_sparse_one_at_a_crease():
    # points of the sparse face within a neighbourhood of the crease, their candidates the exact
    # normals of their neighbours' faces, positions a little noisy (the crease's own-plane test
    # off): counted by point, the dense face fits more of each neighbourhood; counted by the
    # surface each point stands for, the point's own face does
    pts, nrm, n = _crease(dense=4, seed=0)
    index = build_tree(pts)
    d16, _ = index.query(np.arange(n), 16)
    rows = np.flatnonzero((pts[:n, 0] > -d16[:, -1]) & (np.abs(pts[:n, 1]) < 0.8))
    none = np.zeros(len(pts), dtype=bool)
    out = transfer.transfer(index, rows, nrm[rows], none, nrm, lambda i: nrm[i], 16, 16, 0.01, 1)
    err = angle_errors(out, nrm[rows])
    assert len(rows) > 100
    assert np.median(err) < 1.5 and np.mean(err > 30) < 0.18, (np.median(err), np.mean(err > 30))


def test_area_weights_follow_the_sampling_density_and_are_clipped():
    pts, _, n = _crease(dense=4, seed=0)
    index = build_tree(pts)
    _, nb = index.query(np.array([0, n]), 16)
    mixed = np.r_[nb[0, :8], nb[1, :8]][None]        # 8 sparse-face points, 8 dense-face ones
    w = transfer.area_weights(transfer.areas(index, 1)(mixed))[0]
    assert np.median(w[:8]) > 2.5 * np.median(w[8:])
    assert w.max() <= transfer.DENSITY_CLIP and w.min() >= 1 / transfer.DENSITY_CLIP


def _bowl_scores(steps):
    """Inlier scores, by :func:`transfer.curved_scores`, of two candidate planes through the apex
    of the clean bowl z = (x^2 + y^2) / 2 whose 16 neighbours all lie on one side (0 < x < 0.3,
    as beside a density stripe): the tangent there, and the normal at the neighbours' centroid."""
    rng = np.random.default_rng(4)
    xy = np.c_[rng.uniform(0.0, 0.3, 16), rng.uniform(-0.15, 0.15, 16)]
    loc = np.c_[xy, 0.5 * (xy ** 2).sum(axis=1)][None]                  # (1, 16, 3)
    cx, cy = xy.mean(axis=0)
    tilted = np.array([-cx, -cy, 1.0]) / np.sqrt(1 + cx * cx + cy * cy)
    cands = np.array([[0.0, 0.0, 1.0], tilted])[None]                   # (1, 2, 3)
    hgt = np.einsum("rki,rci->rck", loc, cands)
    area = np.ones((1, 1, 16))
    tau = np.array([[0.1 * np.linalg.norm(loc[0], axis=1).max()]])
    return (transfer.curved_scores(hgt, loc, area, tau, steps=steps) * area).sum(axis=2)[0]


def test_the_sharp_transfers_fit_prefers_the_tangent_on_a_curved_surface():
    # a plane tilted towards where the neighbours crowd fits their heights better than the
    # tangent at the point (the old score chose it); with a bowl allowed, the tangent leaves
    # nothing unexplained and wins
    plane_only = _bowl_scores(steps=0)
    curved = _bowl_scores(steps=transfer.CURVED_STEPS)
    assert plane_only[1] > plane_only[0], plane_only
    assert curved[0] > curved[1] and curved[0] > 15.9, curved


def test_the_bowl_changes_nothing_on_a_plane():
    # clean plane: every height is 0 about the candidate plane, with or without the bowl
    rng = np.random.default_rng(0)
    loc = np.concatenate([rng.uniform(-1, 1, (3, 16, 2)), np.zeros((3, 16, 1))], axis=2)
    cands = np.tile([0.0, 0.0, 1.0], (3, 4, 1))
    hgt = np.einsum("rki,rci->rck", loc, cands)
    out = transfer.curved_scores(hgt, loc, np.ones((3, 1, 16)), np.full((3, 1), 0.1))
    assert np.allclose(out, 1.0)


def test_the_bowl_scores_are_the_same_on_any_number_of_threads(monkeypatch):
    """Rows are independent: chunks on two threads give exactly the one-thread answer (the
    heights over the candidates' planes and their bowl scores)."""
    rng = np.random.default_rng(3)
    r, c, k = 23, 5, 24
    loc = rng.normal(size=(r, k, 3))
    cands = rng.normal(size=(r, c, 3))
    cands /= np.linalg.norm(cands, axis=2, keepdims=True)
    hgt = transfer.heights(loc, cands, workers=1)
    # the heights over each candidate's plane: offset . normal
    assert np.allclose(hgt[7, 2], loc[7] @ cands[7, 2], rtol=0, atol=1e-12)
    area = rng.uniform(0.5, 2.0, (r, 1, k))
    tau = rng.uniform(0.2, 1.0, (r, 1))
    one = transfer.curved_scores(hgt, loc, area, tau, workers=1)
    monkeypatch.setattr(transfer, "CURVED_ROWS", 4)                  # six chunks of rows
    assert np.array_equal(transfer.heights(loc, cands, workers=2), hgt)
    two = transfer.curved_scores(hgt, loc, area, tau, workers=2)
    assert np.array_equal(one, two) and np.isfinite(one).all() and one.max() <= 1.0
