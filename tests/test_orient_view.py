"""The single view a cloud with no known sensor was seen from (pcnormal.orientation.view).

Scenes are exact ray casts of an object on a floor (pcnormal.data.scans), in an object-centred
frame (the origin at the object's centre or just below its base), with PCA normals, signs
scrambled; truth: every visible surface faces the real camera.
"""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcnormal.data import scans, synthetic
from pcnormal.estimators.classical import pca_normals
from pcnormal.orientation import orient as orient_module
from pcnormal.orientation import sensor, view
from pcnormal.orientation.orient import consistent_guide, orient
from pcnormal.orientation.parts import PartReport
from pcnormal.orientation.sensor import opposite_cones, smooth_pieces

FLOOR = ((-4.0, -4.0, -0.2), (4.0, 4.0, 0.0))
SCENES = {
    # a ball sunk a little into the floor: the propagation crosses the crease and flips it
    "ball": (scans.Scene(boxes=[FLOOR], spheres=[((0.0, 0.0, 0.45), 0.5)]),
             (1.5, -2.0, 1.2), (0.0, 0.0, 0.3)),
    # two balls, the floor in front of them out of the frame (only their shadow tells)
    "snowman": (scans.Scene(boxes=[FLOOR], spheres=[((0.0, 0.0, 0.5), 0.5),
                                                    ((0.3, 0.2, 1.1), 0.3)]),
                (1.5, -2.0, 1.0), (0.0, 0.0, 0.5)),
    # a box with a ball on it, seen close: little floor, every piece one-sided from below too
    "box": (scans.Scene(boxes=[FLOOR, ((-0.5, -0.5, 0.0), (0.5, 0.5, 0.8))],
                        spheres=[((0.0, 0.0, 0.95), 0.3)]),
            (1.5, -2.0, 1.4), (0.0, 0.0, 0.5)),
    # a ball sunk deeper, meeting the floor at an overhang that PCA at k = 30 blurs
    "sunk": (scans.Scene(boxes=[FLOOR], spheres=[((0.0, 0.0, 0.35), 0.5)]),
             (1.5, -2.0, 1.2), (0.0, 0.0, 0.1)),
}


def _scan(name, frame, normals="pca"):
    scene, cam, aim = SCENES[name]
    cam = np.asarray(cam, dtype=np.float64)
    p, truth = scans.raycast(scene, cam, scans.camera_rays(np.asarray(aim) - cam,
                                                           pixels=(200, 150), fov_deg=(40, 30)))
    obj = p[:, 2] > 1e-6
    lo, hi = p[obj].min(axis=0), p[obj].max(axis=0)
    origin = {"camera": cam, "centre": (lo + hi) / 2,
              "base": np.r_[(lo[:2] + hi[:2]) / 2, -0.02]}[frame]
    n = pca_normals(p, k=30) if normals == "pca" else truth.copy()
    n[np.random.default_rng(0).random(len(n)) < 0.5] *= -1
    return p - origin, n, truth


def _agree(a, b):
    return float(np.mean(np.einsum("ij,ij->i", a, b) > 0))


@pytest.mark.parametrize("name", ["ball", "snowman"])
@pytest.mark.parametrize("frame", ["centre", "base"])
def test_an_object_on_a_floor_is_not_flipped_against_it(name, frame, monkeypatch):
    p, n, truth = _scan(name, frame)
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert _agree(got, truth) >= 0.99
    assert rep.sensor is None and rep.view is not None and rep.view_flipped > 0
    assert "looks like a single view" in rep.summary()
    # without the view the propagation's flip stands: the object inside out against the floor
    monkeypatch.setattr(orient_module, "MIN_VIEW_SHARE", 2.0)
    assert _agree(orient(p, n, "mst"), truth) < 0.7


def test_an_origin_below_a_convex_object_is_rejected_by_a_better_view(monkeypatch):
    p, n, truth = _scan("box", "base")
    monkeypatch.setattr(sensor, "MAX_HIDDEN", 1.0)   # the view alone (the hidden test: below)
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert _agree(got, truth) >= 0.99
    assert rep.rejected is not None and "head-on" in rep.why
    # the older checks alone take it (every piece is one-sided from below, the floor is small)
    monkeypatch.setattr(view, "MAX_SHARE_GAP", 1.0)
    monkeypatch.setattr(view, "MAX_SHARE_GAP_AROUND", 1.0)
    rep = PartReport()
    assert _agree(orient(p, n, "mst", report=rep), truth) < 0.1
    assert rep.sensor is not None and rep.sensor.source == "sensor frame"


@pytest.mark.parametrize("name", ["ball", "box"])
def test_the_real_camera_in_its_own_frame_is_still_the_sensor(name):
    p, n, truth = _scan(name, "camera")
    assert opposite_cones(p)        # nothing behind the camera or beside it
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert rep.sensor is not None and rep.sensor.source == "sensor frame" and not rep.why
    assert _agree(got, truth) >= 0.999


@pytest.mark.parametrize("name", ["snowman", "box"])
@pytest.mark.parametrize("frame", ["camera", "centre"])
def test_sharp_normals_at_a_wedge_do_not_hide_the_view(name, frame):
    # exact normals: where a ball meets what it stands on (an acute wedge) the sign-free guide
    # blends the two sides the short way round and the propagation flips the ball; the pieces
    # are cut at that fold, so the camera is still confirmed (its own frame) or found (centred)
    p, n, truth = _scan(name, frame, normals="exact")
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert (rep.sensor is not None) == (frame == "camera") and not rep.why
    assert _agree(got, truth) >= 0.99


def test_a_sensor_sees_every_point_it_returns():
    hidden = {frame: sensor.hidden_share(p, np.zeros(3), tree=cKDTree(p))
              for frame in ("camera", "centre", "base")
              for p in [_scan("snowman", frame)[0]]}
    assert hidden["camera"] <= sensor.MAX_HIDDEN / 2       # a ray stops at the first surface
    assert hidden["centre"] > 4 * sensor.MAX_HIDDEN        # from inside the ball: the floor
    assert hidden["base"] > 4 * sensor.MAX_HIDDEN          # below it: the floor edge-on
    # two views merged in the first camera's frame: the second view's far side is behind
    scene, cam, aim = SCENES["snowman"]
    views = [scans.raycast(scene, np.asarray(c, dtype=np.float64),
                           scans.camera_rays(np.asarray(aim) - c, pixels=(200, 150),
                                             fov_deg=(40, 30)))[0]
             for c in (cam, (-1.5, 2.0, 1.0))]
    merged = np.concatenate(views) - np.asarray(cam)
    assert sensor.hidden_share(merged, np.zeros(3), tree=cKDTree(merged)) > 4 * sensor.MAX_HIDDEN
    # the same, given each point's spacing instead of a tree
    p = _scan("snowman", "centre")[0]
    spacing = cKDTree(p).query(p, 2)[0][:, 1]
    assert sensor.hidden_share(p, np.zeros(3), spacing) == pytest.approx(hidden["centre"])


def test_an_origin_that_sees_points_behind_others_is_no_sensor():
    # just below the box, lines of sight cross the floor edge-on and the box's far side is
    # behind its near one; the view test sees it too (its own test switches this one off)
    p, n, truth = _scan("box", "base")
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert rep.sensor is None and rep.rejected is not None
    assert "behind others on their line of sight" in rep.why
    assert _agree(got, truth) >= 0.99
    camera = _scan("snowman", "camera")[0]
    assert sensor.sees_all(camera, cKDTree(camera), np.zeros(3)) == (True, "")


def test_a_guessed_sensors_checks_stop_at_the_first_that_fails():
    asked = []

    def check(verdict):
        return lambda: asked.append(verdict) or verdict

    fail, later = (False, "first"), (False, "second")
    assert sensor.first_failing((True, ""), None, check(fail), check(later)) == fail
    assert asked == [fail]                       # the later check was never computed
    assert sensor.first_failing((True, ""), check((True, ""))) == (True, "")
    assert sensor.first_failing(later, check(fail)) == later and asked == [fail, (True, "")]


def test_views_that_see_the_object_through_the_floor_are_out():
    # of equally one-sided positions, one close below the floor sees the box through it (22 %
    # hidden); the camera and a position a little in front of it see (nearly) everything
    p = _scan("box", "centre")[0]
    cam = p[0] - _scan("box", "camera")[0][0]
    floor = p[:, 2].min()
    positions = np.array([cam, 0.9 * cam, [cam[0] / 2, cam[1] / 2, floor - 0.5]])
    spacing = cKDTree(p).query(p, 2)[0][:, 1]
    seeing, limit = view._seeing(p, positions, spacing)
    assert seeing.tolist() == [True, True, False]
    assert limit == pytest.approx(sensor.hidden_share(p, cam, spacing) + view.VIEW_HIDDEN_GAP)


def test_the_pieces_are_cut_where_the_input_normals_fold():
    p, _, truth = _scan("snowman", "camera")
    g, _, _, parent = consistent_guide(p, truth, with_parent=True)
    child = np.nonzero(parent != np.arange(len(p)))[0]
    fold = child[np.abs(np.einsum("ij,ij->i", truth[child], truth[parent[child]])) < 0.7]
    assert len(fold)
    _, smooth = smooth_pieces(p, g, parent)
    _, cut = smooth_pieces(p, g, parent, truth * 3.0)      # unnormalised normals are fine
    assert np.any(smooth[fold] == smooth[parent[fold]])
    assert np.all(cut[fold] != cut[parent[fold]])


def test_the_view_of_an_object_on_terrain_is_above_the_terrain(monkeypatch):
    # a low tray on a floor seen from a low camera, exact normals: from a position far below
    # the floor the pieces are as one-sided (sign-free) and the image has no more holes, but
    # facing it the floor would point down, and the up rule then turns the tray inside out
    scene = scans.Scene(boxes=[FLOOR, ((-0.6, -0.4, 0.0), (0.6, 0.4, 0.12))])
    cam = np.array([1.5, -2.0, 0.6])
    p, truth = scans.raycast(scene, cam, scans.camera_rays(np.array([0.0, 0.0, 0.1]) - cam,
                                                           pixels=(200, 150), fov_deg=(40, 30)))
    obj = p[:, 2] > 1e-6
    p = p - (p[obj].min(axis=0) + p[obj].max(axis=0)) / 2
    n = truth.copy()
    n[np.random.default_rng(0).random(len(n)) < 0.5] *= -1
    floor = p[:, 2].min()
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert rep.sensor is None and rep.view is not None and rep.view.position[2] > floor
    assert rep.rules[0] == "up" and _agree(got, truth) >= 0.999
    plain = orient_module.single_view      # without the terrain's side: the view below

    def below(*args, up=None, **kwargs):
        return plain(*args, **kwargs)
    monkeypatch.setattr(orient_module, "single_view", below)
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert rep.view.position[2] < floor and _agree(got, truth) < 0.95


def test_a_crease_blurred_by_a_wide_fit_does_not_hide_the_camera(monkeypatch):
    # a ball sunk into the floor, in the camera's own frame: PCA at k = 30 turns the normals
    # smoothly the short way round the wedge where it meets the floor, so one smooth piece
    # holds the floor and the ball flipped against it, and the true camera looks two-sided;
    # the points there are far from a plane at 16 neighbours, and the pieces are cut there
    scene = scans.Scene(boxes=[FLOOR], spheres=[((0.0, 0.0, 0.2), 0.3)])
    cam = np.array([1.2, 0.4, 0.5])
    p, truth = scans.raycast(scene, cam, scans.camera_rays(np.array([0.0, 0.0, 0.1]) - cam,
                                                           pixels=(200, 150), fov_deg=(40, 30)))
    p = p - cam
    n = pca_normals(p, k=30)
    n[np.random.default_rng(0).random(len(n)) < 0.5] *= -1
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert rep.sensor is not None and not rep.why
    assert _agree(got, truth) >= 0.99
    monkeypatch.setattr(sensor, "CREASE_VARIATION", np.inf)   # no crease cut
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert rep.sensor is None and _agree(got, truth) < 0.9


@pytest.mark.parametrize("frame", ["centre", "base"])
def test_a_crease_the_propagation_crossed_is_cut_for_the_view(frame, monkeypatch):
    # object-centred: the spanning tree crosses the blurred overhang, so one smooth piece holds
    # the floor and the ball flipped against it, which looks one-sided from behind the ball
    # (where its shadow on the floor shows as holes); the pieces cut at creases too see the
    # camera, whose image has none
    p, n, truth = _scan("sunk", frame)
    rep = PartReport()
    assert _agree(orient(p, n, "mst", report=rep), truth) >= 0.99
    assert rep.sensor is None and rep.view is not None
    # the cut pieces' image has no hole at all: taken however wide the margin that "clearly
    # fewer holes" asks for (the whole pieces' view may show as little as one cell of shadow)
    monkeypatch.setattr(orient_module, "HOLE_TIE", np.inf)
    assert _agree(orient(p, n, "mst"), truth) >= 0.99
    monkeypatch.setattr(orient_module, "image_holes", lambda *a, **k: None)   # whole pieces only
    assert _agree(orient(p, n, "mst"), truth) < 0.8


def test_image_holes_compare_with_the_views_own():
    p, n, _ = _scan("snowman", "centre")
    _, labels, _, parent = consistent_guide(p, n, with_parent=True)
    n_pieces, piece = smooth_pieces(p, n, parent)
    found = view.single_view(p, n, piece, n_pieces, labels)
    assert found.holes == pytest.approx(
        view.image_holes(p, n, piece, n_pieces, found.position, labels))
    behind = 2 * (p.min(axis=0) + p.max(axis=0)) / 2 - found.position
    behind[2] = found.position[2]
    assert view.image_holes(p, n, piece, n_pieces, behind, labels) > found.holes


def test_creases_stand_above_the_noise():
    v = np.r_[np.full(900, 0.02), np.full(100, 0.07), [0.2]]   # a noisy frame: median 0.02
    assert sensor.creases(v).tolist() == [False] * 1000 + [True]
    v = np.r_[np.zeros(900), np.full(101, 0.07)]                # exact: the absolute floor
    assert sensor.creases(v).sum() == 101
    assert sensor.creases(np.zeros(0)).shape == (0,)


def test_resign_makes_a_flipped_object_agree_with_its_floor():
    p, _, truth = _scan("box", "centre")
    flipped = truth.copy()
    flipped[p[:, 2] > p[:, 2].min() + 1e-6] *= -1     # everything but the floor
    _, labels, n_comp, parent = consistent_guide(p, flipped, with_parent=True)
    n_pieces, piece = smooth_pieces(p, flipped, parent)
    assert n_pieces > 1
    found = view.single_view(p, flipped, piece, n_pieces, labels)
    assert found.share >= view.MIN_VIEW_SHARE
    sign = view.resign(flipped, p, piece, n_pieces, labels, n_comp, found)
    assert set(np.unique(sign)) == {-1.0, 1.0}
    fixed = _agree(flipped * sign[:, None], truth)
    assert max(fixed, 1 - fixed) > 0.995


def test_a_cloud_seen_all_round_is_no_single_view():
    p, n = synthetic.sphere(20_000, seed=2)
    keep = p[:, 2] < 0.8                                   # open: a cap cut off
    p, n = p[keep], n[keep]
    g, labels, _, parent = consistent_guide(p, n, with_parent=True)
    n_pieces, piece = smooth_pieces(p, g, parent)
    found = view.single_view(p, g, piece, n_pieces, labels)
    assert found.share < view.MIN_VIEW_SHARE
    rep = PartReport()
    got = orient(p, n * -1, "mst", report=rep)
    assert rep.view is None and _agree(got, n) > 0.99


def _camera_scan(scene, cam, frame_up=None, fov=(50, 38)):
    """A 200 x 150 view of ``scene`` from ``cam`` towards (0, 0, 0.3), PCA normals; the origin
    at the centre of the objects' box, ``frame_up`` x their height above it."""
    cam = np.asarray(cam, dtype=np.float64)
    p, truth = scans.raycast(scene, cam, scans.camera_rays(np.array([0.0, 0.0, 0.3]) - cam,
                                                           pixels=(200, 150), fov_deg=fov))
    obj = p[:, 2] > 1e-6
    lo, hi = p[obj].min(axis=0), p[obj].max(axis=0)
    origin = (lo + hi) / 2 + [0.0, 0.0, (frame_up or 0.0) * (hi[2] - lo[2])]
    return p - origin, pca_normals(p, k=30), truth


def test_an_origin_a_little_above_the_centre_is_rejected(monkeypatch):
    # two balls on a floor, the origin inside the larger one: every piece is one-sided from
    # there (seen from behind), but a position found from the cloud sees slightly more head-on
    scene = scans.Scene(boxes=[FLOOR], spheres=[((-0.4, 0.0, 0.4), 0.4), ((0.45, 0.1, 0.3), 0.3)])
    p, n, truth = _camera_scan(scene, (1.5, -2.0, 1.2), frame_up=0.2)
    monkeypatch.setattr(sensor, "MAX_HIDDEN", 1.0)   # the view alone (the hidden test: below)
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert rep.sensor is None and rep.rejected is not None and "head-on" in rep.why
    assert _agree(got, truth) >= 0.99
    assert not opposite_cones(p)    # the cloud lies around the origin: the strict gap applies
    monkeypatch.setattr(view, "MAX_SHARE_GAP_AROUND", view.MAX_SHARE_GAP)   # the loose one takes it
    rep = PartReport()
    assert _agree(orient(p, n, "mst", report=rep), truth) < 0.9
    assert rep.sensor is not None


def test_a_view_in_front_signs_an_open_object_that_outward_would_turn_inside_out(monkeypatch):
    # a big ball on a floor seen close: most points are the ball, so the part's rule is the
    # outward guess, and the open floor votes "inward" from below
    scene = scans.Scene(boxes=[FLOOR], spheres=[((0.0, 0.0, 0.6), 0.7)])
    p, n, truth = _camera_scan(scene, (1.5, -2.0, 1.4), fov=(40, 30))
    rep = PartReport()
    got = orient(p, n, "mst", report=rep)
    assert rep.rules == ["view"] and rep.view is not None and rep.view.front
    assert "facing the single view" in rep.summary()
    assert _agree(got, truth) >= 0.99
    monkeypatch.setattr(view, "FRONT_HOLES", np.inf)   # the view never counts as in front
    assert _agree(orient(p, n, "mst"), truth) < 0.1


def test_resign_turns_clear_points_of_unsure_pieces_to_the_view():
    rng = np.random.default_rng(3)
    p = np.c_[rng.uniform(-1, 1, (4000, 2)), np.zeros(4000)]
    g = np.tile([0.0, 0.0, 1.0], (4000, 1))
    piece = (p[:, 0] > 0).astype(np.int64)           # 0: left half, 1: right half
    wrong = (piece == 1) & (rng.random(4000) < 0.3)  # the right half is 70 / 30: not sure
    slip = (piece == 0) & (rng.random(4000) < 0.03)  # the left half is 97 / 3: sure
    g[wrong | slip] *= -1
    found = view.View(np.array([0.0, 0.0, 5.0]), 1.0)
    sign = view.resign(g, p, piece, 2, np.zeros(4000, dtype=np.int64), 1, found)
    faces = (g * sign[:, None])[:, 2] > 0
    assert faces[piece == 1].all()                   # every clear point of the unsure piece
    assert not faces[slip].any() and faces[(piece == 0) & ~slip].all()   # a sure one as a whole


def test_small_parts_of_one_view_face_it_as_the_largest_does():
    rng = np.random.default_rng(4)
    big = np.c_[rng.uniform(-1, 1, (3000, 2)), np.zeros(3000)]
    small = np.c_[rng.uniform(2, 2.2, (200, 2)), np.full(200, 0.5)]
    pts = np.r_[big, small]
    guide = np.tile([0.0, 0.0, 1.0], (3200, 1))
    labels = np.r_[np.zeros(3000, np.int64), np.ones(200, np.int64)]
    guessed = np.array([True, True])
    guide[3000:] *= -1                                # the small part faces away from the view
    for anchor_vote in (1.0, -1.0):
        vote = np.array([anchor_vote, 1.0])           # its own rule says "keep"
        orient_module._follow_view(pts, guide, labels, 2, guessed, np.array([False, True]),
                                   vote, view.View(np.array([0.0, 0.0, 4.0]), 1.0))
        # the large part keeps its sign; the small one ends facing the view as the large one
        assert vote[0] == anchor_vote
        assert np.sign(vote[1]) * guide[3000, 2] == np.sign(vote[0]) * guide[0, 2]


def test_a_lidar_sweep_lies_in_a_band_around_its_sensor():
    sensor = np.array([3.0, 0.5, 1.8])
    p, _ = scans.raycast(scans.street_scene(0), sensor, scans.lidar_rays(rings=16),
                         max_range=60.0)
    assert opposite_cones(p - sensor)               # nothing straight up or down


def test_tiles_reject_an_origin_that_sees_points_behind_others_as_untiled(monkeypatch):
    from pcnormal.tiles import orient_tiled

    p, n, truth = _scan("box", "base")
    rep = PartReport()
    orient_tiled(p, n, orient="mst", tile_points=len(p) // 6, orient_report=rep)
    assert rep.sensor is None and rep.rejected is not None
    assert "behind others on their line of sight" in rep.why
    monkeypatch.setattr(sensor, "MAX_HIDDEN", 1.0)   # the tiles' evidence alone takes it
    rep = PartReport()
    orient_tiled(p, n, orient="mst", tile_points=len(p) // 6, orient_report=rep)
    assert rep.sensor is not None
    monkeypatch.undo()
    p, n, truth = _scan("box", "camera")   # the camera itself sees every point
    rep = PartReport()
    got = orient_tiled(p, n, orient="mst", tile_points=len(p) // 6, orient_report=rep)
    assert rep.sensor is not None and not rep.why
    assert _agree(got, truth) >= 0.99
