"""Orientation per part: closed parts outward, open ones (single-view scans) towards the sensor.

Scenes come from :mod:`pcnormal.data.scans` (exact ray casts, so the truth is exact: a visible
surface faces the sensor) and :mod:`pcnormal.data.synthetic`; normals are PCA's, signs scrambled.
"""
import numpy as np
import pytest
from click.testing import CliRunner

from pcnormal import io
from pcnormal.data import scans, synthetic
from pcnormal.estimators.classical import pca_normals
from pcnormal.cli.main import cli
from pcnormal.estimate import estimate
from pcnormal.neighbours import build_tree
from pcnormal.orientation.orient import orient
from pcnormal.orientation.parts import GRAZING_COS, PartReport, boundary_mask
from pcnormal.orientation.sensor import file_viewpoint, find_sensor, in_sensor_frame


def _scrambled(points, k=30, seed=0):
    n = pca_normals(points, k=k)
    flip = np.random.default_rng(seed).random(len(n)) < 0.5
    n[flip] *= -1
    return n


def _agree(a, b):
    return float(np.mean(np.einsum("ij,ij->i", a, b) > 0))


def _scene_floor_box():
    return scans.Scene(boxes=[((-3.0, -3.0, -0.2), (3.0, 3.0, 0.0)),   # floor slab
                              ((-0.8, -0.8, 0.0), (0.8, 0.8, 1.2))])   # a box on it


def test_open_cap_scanned_from_outside_faces_the_sensor_in_its_frame():
    # a camera at the origin sees the near cap of a ball: an open surface in its sensor frame
    scene = scans.Scene(spheres=[((0.0, 0.0, 3.0), 1.0)])
    p, truth = scans.raycast(scene, (0, 0, 0), scans.camera_rays((0, 0, 1), up=(0, 1, 0),
                                                                 pixels=(120, 90)))
    assert len(p) > 3000
    rep = PartReport()
    got = orient(p, _scrambled(p), "mst", report=rep)
    assert _agree(got, truth) > 0.99
    assert rep.sensor is not None and rep.sensor.source == "sensor frame"
    assert "sensor" in rep.rules


def test_bowl_seen_from_above_faces_the_viewpoint_where_outward_fails():
    p, n = synthetic.sphere(20_000, seed=3)
    keep = p[:, 2] < -0.1
    p, n = p[keep], n[keep]
    vp = (0.0, 0.0, 2.0)
    truth = scans.face_sensor(p, n, vp)            # the inside of the bowl
    normals = _scrambled(p)
    assert _agree(orient(p, normals, "outward"), truth) < 0.01
    rep = PartReport()
    got = orient(p, normals, "mst", viewpoint=vp, report=rep)
    assert _agree(got, truth) > 0.99
    assert rep.rules == ["sensor"] and rep.sensor.source == "given"


@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.0), (2.0, 2.0, 2.0)])
def test_closed_sphere_stays_outward(centre):
    # at the origin the origin is not a sensor (seen in every direction); in the positive octant
    # it looks like one (an empty cone of directions), but the propagated normals split both
    # ways from it, so it is not taken; and a closed part is outward regardless
    p, n = synthetic.sphere(20_000, centre=centre, seed=1)
    rep = PartReport()
    got = orient(p, _scrambled(p), "mst", report=rep)
    assert _agree(got, n) == 1.0
    assert rep.rules == ["outward"] and rep.sensor is None
    assert (rep.rejected is not None) == (centre != (0.0, 0.0, 0.0))


def test_floor_and_box_both_face_the_sensor():
    cam = np.array([0.0, -4.0, 2.0])
    dirs = scans.camera_rays(-cam + [0, 0, 0.4], pixels=(160, 120))
    p, truth = scans.raycast(_scene_floor_box(), cam, dirs)
    floor = p[:, 2] < 1e-6
    assert floor.sum() > 2000 and (~floor).sum() > 2000
    normals = _scrambled(p)
    for pts, vp in ((p, cam), (p - cam, None)):    # world frame + viewpoint; sensor frame
        got = orient(pts, normals, "mst", viewpoint=vp)
        assert _agree(got[floor], truth[floor]) > 0.99
        assert _agree(got[~floor], truth[~floor]) > 0.99


def test_closed_room_around_the_viewpoint_faces_it():
    p, n = synthetic.box(30_000, size=(4.0, 3.0, 2.5), seed=2)
    rep = PartReport()
    got = orient(p, _scrambled(p), "mst", viewpoint=(0.3, 0.2, 0.1), report=rep)
    assert rep.rules == ["inward"]
    assert _agree(got, -n) > 0.999


def test_open_terrain_with_no_sensor_points_up():
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 100, (20_000, 2)) + [500_000.0, 4_000_000.0]   # UTM-like, no sensor
    z = 2 * np.sin(xy[:, 0] / 15) + np.cos(xy[:, 1] / 9)
    p = np.c_[xy, z]
    rep = PartReport()
    got = orient(p, _scrambled(p), "mst", report=rep)
    assert rep.sensor is None and rep.rules == ["up"]
    assert np.mean(got[:, 2] > 0) > 0.999


def test_boundary_mask_finds_the_edge_of_a_patch_not_its_inside():
    rng = np.random.default_rng(5)
    p = np.c_[rng.uniform(0, 1, (20_000, 2)), np.zeros(20_000)]
    index = build_tree(p)
    guide = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    local = index.local_points + index.centre
    hits = boundary_mask(index, guide, np.arange(len(p)))
    edge = np.min(np.c_[local[:, :2], 1 - local[:, :2]], axis=1)
    assert hits[edge < 0.002].mean() > 0.9
    assert hits[edge > 0.05].mean() < 1e-3


def test_sensor_rules():
    p, _ = scans.raycast(_scene_floor_box(), (0, -4, 2), scans.camera_rays((0, 4, -1.6)))
    assert in_sensor_frame(p - [0, -4, 2])
    assert not in_sensor_frame(synthetic.sphere(5000)[0])
    assert not in_sensor_frame(synthetic.sphere(5000, centre=(100, 0, 0))[0])
    assert file_viewpoint({"pcd_viewpoint": "0 0 0 1 0 0 0"}) is None
    assert np.allclose(file_viewpoint({"pcd_viewpoint": "1 2 3 1 0 0 0"}), [1, 2, 3])
    assert find_sensor(p, viewpoint=(1, 1, 1)).source == "given"
    assert find_sensor(p, meta={"pcd_viewpoint": "0 -4 2 1 0 0 0"}).source == "file"


def test_query_indices_take_the_whole_cloud_signs():
    p, n = synthetic.torus(20_000, seed=6)
    q = np.random.default_rng(7).choice(len(p), 300, replace=False)
    whole = estimate(p, method="pca", orient="mst")
    sub = estimate(p, method="pca", orient="mst", query_indices=q)
    assert np.array_equal(np.sign(np.einsum("ij,ij->i", sub, whole[q])), np.ones(len(q)))
    assert _agree(sub, n[q]) == 1.0


def _write_pcd(path, points, viewpoint):
    lines = ["VERSION 0.7", "FIELDS x y z", "SIZE 4 4 4", "TYPE F F F", "COUNT 1 1 1",
             f"WIDTH {len(points)}", "HEIGHT 1", f"VIEWPOINT {viewpoint}",
             f"POINTS {len(points)}", "DATA ascii"]
    body = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in points)
    path.write_text("\n".join(lines) + "\n" + body + "\n")


def test_cli_uses_the_files_viewpoint_and_says_which_rule(tmp_path):
    cam = np.array([0.0, -4.0, 2.0])
    dirs = scans.camera_rays(-cam + [0, 0, 0.4], pixels=(100, 75))
    p, truth = scans.raycast(_scene_floor_box(), cam, dirs)
    p = p + [100.0, 50.0, 0.0]                         # world frame, far from the origin
    src = tmp_path / "scan.pcd"
    _write_pcd(src, p, "100 46 2 1 0 0 0")
    out = tmp_path / "out.ply"
    run = CliRunner().invoke(cli, ["estimate", str(src), "-o", str(out), "--method", "pca",
                                   "-k", "20", "--orient", "mst"])
    assert run.exit_code == 0, run.output
    assert "towards the file's viewpoint 100,46,2" in run.output
    got = io.read(out).normals
    assert _agree(got, truth) > 0.99


# --- object-centred frames (issue 54): the origin inside or just below an object is no sensor


def _u_block(floor):
    """A U-shaped block (three boxes) with a ball inside the U, optionally on a floor slab."""
    boxes = [((-1.0, -1.0, 0.0), (1.0, -0.6, 1.0)), ((-1.0, 0.6, 0.0), (1.0, 1.0, 1.0)),
             ((0.6, -0.6, 0.0), (1.0, 0.6, 1.0))]
    if floor:
        boxes.append(((-4.0, -4.0, -0.2), (4.0, 4.0, 0.0)))
    return scans.Scene(boxes=boxes, spheres=[((-0.2, 0.0, 0.35), 0.35)])


def _object_scan(floor, frame):
    """A single view of the U block from far above (a scanner along +z, slightly oblique), in an
    object-centred frame: origin at the object's centre or just below its base."""
    cam = np.array([-3.0, -2.0, 7.0])
    dirs = scans.camera_rays(-cam + [0, 0, 0.5], pixels=(200, 150), fov_deg=(30, 24))
    p, truth = scans.raycast(_u_block(floor), cam, dirs)
    obj = p[:, 2] > 1e-6
    lo, hi = p[obj].min(axis=0), p[obj].max(axis=0)
    origin = {"centre": (lo + hi) / 2, "base": np.r_[(lo[:2] + hi[:2]) / 2, -0.02]}[frame]
    return p - origin, truth


@pytest.mark.parametrize("floor", [False, True])
@pytest.mark.parametrize("frame", ["centre", "base"])
def test_object_centred_scan_faces_the_real_scanner(floor, frame):
    p, truth = _object_scan(floor, frame)
    normals = _scrambled(p)
    rep = PartReport()
    got = orient(p, normals, "mst", report=rep)
    assert _agree(got, truth) >= 0.99
    assert "sensor" not in rep.rules and rep.sensor is None
    if frame == "base":        # the origin passes the sensor-frame test, and the check rejects it
        assert in_sensor_frame(p)
        assert rep.rejected is not None and rep.rejected.source == "sensor frame"
        line = rep.summary()
        assert line.startswith("the origin is not taken as the sensor: from it ")
        # without a floor: the U's walls hide the ball's far side from below; cut at the
        # creases (pcnormal.orientation.sensor.creases) its pieces look one-sided from there
        reasons = (("seen edge-on",) if floor
                   else ("the normals split", "behind others on their line of sight"))
        assert any(r in line for r in reasons), line
        # facing the origin (the rule before the check, or the origin given) turns it inside out
        assert _agree(orient(p, normals, "mst", viewpoint=(0, 0, 0)), truth) < 0.5


def test_a_given_viewpoint_is_obeyed_even_where_the_origin_is_rejected():
    p, truth = _object_scan(False, "base")
    normals = _scrambled(p)
    for vp, want in (((0.0, 0.0, 0.0), -1), ((0.0, 0.0, 50.0), 1)):
        rep = PartReport()
        got = orient(p, normals, "mst", viewpoint=vp, report=rep)
        assert rep.sensor.source == "given" and rep.rejected is None
        assert set(rep.rules) == {"sensor"}
        v = np.asarray(vp) - p
        cos = np.einsum("ij,ij->i", got, v) / np.linalg.norm(v, axis=1)
        clear = np.abs(cos) > GRAZING_COS                # each normal faces the viewpoint,
        assert clear.mean() > 0.5 and np.all(cos[clear] > 0)   # unless seen edge-on
        assert _agree(got, want * truth) > (0.99 if want > 0 else 0.5)


def test_sensor_evidence_of_real_and_false_origins():
    from pcnormal.orientation.orient import consistent_guide
    from pcnormal.orientation.sensor import confirms, sensor_evidence

    cam = np.array([0.0, -4.0, 2.0])
    p, _ = scans.raycast(_scene_floor_box(), cam, scans.camera_rays(-cam + [0, 0, 0.4],
                                                                    pixels=(160, 120)))
    cases = {"camera": p - cam, "base": p - [0.0, 0.0, -0.01],
             "u-base": _object_scan(False, "base")[0]}
    got = {}
    for name, q in cases.items():
        g, _, _, parent = consistent_guide(q, _scrambled(q), with_parent=True)
        ev = sensor_evidence(q, g, parent, np.zeros(3))
        assert ev[0] == len(q) and ev[0] >= ev[1] >= ev[2] >= ev[3] >= ev[2] / 2
        got[name] = confirms(ev)
    assert got["camera"] == (True, "")
    assert not got["base"][0] and "edge-on" in got["base"][1]
    assert not got["u-base"][0] and "split" in got["u-base"][1]


def test_cli_says_the_origin_was_rejected(tmp_path):
    p, truth = _object_scan(True, "base")
    src = tmp_path / "scan.pcd"
    _write_pcd(src, p, "0 0 0 1 0 0 0")               # PCL's default viewpoint says nothing
    out = tmp_path / "out.ply"
    run = CliRunner().invoke(cli, ["estimate", str(src), "-o", str(out), "--method", "pca",
                                   "-k", "30", "--orient", "mst"])
    assert run.exit_code == 0, run.output
    assert "the origin is not taken as the sensor" in run.output
    assert _agree(io.read(out).normals, truth) >= 0.99
