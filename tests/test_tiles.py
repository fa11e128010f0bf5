"""Tiled estimation (pcnormal.tiles): tiles and halos, the halo check, tiled == untiled, Dask."""
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from pcnormal import PcnormalError, estimate, estimate_tiled
from pcnormal.data import synthetic
from pcnormal.tiles import first_halo, make_tiling
from pcnormal.tiles.cells import MemoryCells
from pcnormal.tiles.run import tile_args
from pcnormal.tiles.tasks import estimate_tile


@pytest.fixture(scope="module")
def torus():
    p, n = synthetic.torus(12000, seed=3)
    return p + np.array([5e5, 4e6, 100.0]), n          # LiDAR-like offsets


@pytest.fixture(scope="module")
def box():
    return synthetic.box(12000, seed=4)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", a, b)), 0, 1)))


def test_tiles_cover_every_point_once(torus):
    p, _ = torus
    tiling = make_tiling(p, tile_points=1500)
    assert len(tiling.tiles) >= 4
    own = np.concatenate([t.own for t in tiling.tiles])
    assert np.array_equal(np.sort(own), np.arange(len(p)))          # each point exactly once
    for t in tiling.tiles:
        assert np.all(p[t.own] >= t.lo) and np.all(p[t.own] <= t.hi)
    mean = len(p) / len(tiling.tiles)
    assert 500 < mean < 4500                                         # about the target size
    assert len(make_tiling(p, tile_points=len(p)).tiles) == 1


@pytest.mark.parametrize("method,k", [("pca", 30), ("jet", 20)])
@pytest.mark.parametrize("shape", ["torus", "box"])
def test_tiled_equals_untiled_bitwise(method, k, shape, request):
    p, n = request.getfixturevalue(shape)
    untiled = estimate(p, method=method, k=k)
    stats = {}
    tiled = estimate_tiled(p, method=method, k=k, tile_points=2000, stats=stats)
    assert stats["tiles"] >= 4
    assert np.array_equal(tiled, untiled)                            # bit for bit
    assert np.median(_angle_deg(tiled, n)) < 5.0                     # and right


def test_halo_check_triggers_and_fixes_a_small_halo(torus):
    p, _ = torus
    untiled = estimate(p, method="pca", k=30)
    stats = {}
    tiled = estimate_tiled(p, method="pca", k=30, tile_points=2000, halo=1e-3, stats=stats)
    assert stats["reruns"] > 0
    assert np.array_equal(tiled, untiled)
    # the check is what makes it right: the same small halo, unchecked (k=None), is wrong at the
    # tile edges, and checked, it refuses the tile
    cells = MemoryCells(p, tile_points=2000)
    t = max(range(len(cells.tiling.tiles)), key=lambda t: cells.tiling.tiles[t].n_own)
    own, args = tile_args(cells, t, 1e-3, 30)
    normals, failing = estimate_tile(*args, "pca", {"k": 30})
    assert normals is None and failing[0] > 0 and failing[1] > 1e-3
    unchecked, _ = estimate_tile(*args[:-1], None, "pca", {"k": 30})
    assert not np.array_equal(unchecked, untiled[own])
    # the farthest neighbour a failing point lacked is a halo that holds every neighbourhood
    own, wide = tile_args(cells, t, 1.05 * failing[1], 30)
    normals, again = estimate_tile(*wide, "pca", {"k": 30})
    assert again is None and np.array_equal(normals, untiled[own])
    own, good = tile_args(cells, t, first_halo(p, len(p), 30), 30)
    normals, failing = estimate_tile(*good, "pca", {"k": 30})
    assert failing is None and np.array_equal(normals, untiled[own])


def test_orientation_of_the_assembled_cloud(torus):
    p, n = torus
    untiled = estimate(p, method="pca", k=30, orient="outward")
    stats = {}
    tiled = estimate_tiled(p, method="pca", k=30, tile_points=2000, orient="outward",
                           stats=stats)
    assert stats["tiles"] >= 4 and stats["nodes"] >= stats["tiles"] and stats["parts"] >= 1
    assert np.allclose(np.abs(np.einsum("ij,ij->i", tiled, untiled)), 1.0)
    agree = np.mean(np.einsum("ij,ij->i", tiled, untiled) > 0)
    assert agree > 0.995, agree
    assert np.mean(np.einsum("ij,ij->i", tiled, n) > 0) > 0.995


@pytest.mark.parametrize("shape", ["torus", "box"])
def test_mst_across_tiles_is_as_consistent_as_untiled(shape):
    p, n = getattr(synthetic, shape)(30000, seed=7)
    diag = np.linalg.norm(p.max(0) - p.min(0))
    p = p + np.random.default_rng(1).normal(scale=0.006 * diag, size=p.shape)   # 0.6 % noise
    untiled = estimate(p, method="pca", k=30, orient="mst")
    stats = {}
    tiled = estimate_tiled(p, method="pca", k=30, tile_points=4000, orient="mst", stats=stats)
    assert stats["tiles"] >= 6 and stats["parts"] == 1          # stitched into one part
    right_u = np.mean(np.einsum("ij,ij->i", untiled, n) > 0)
    right_t = np.mean(np.einsum("ij,ij->i", tiled, n) > 0)
    assert right_u > 0.99 and right_t > right_u - 0.005, (right_u, right_t)
    assert np.mean(np.einsum("ij,ij->i", tiled, untiled) > 0) > 0.995


def test_stitching_undoes_the_signs_a_tile_chose(torus):
    """The input signs of one tile are arbitrary: flipping every input normal of one tile's own
    points must not change the stitched result."""
    from pcnormal.tiles import orient_tiled

    p, n = torus
    base = estimate(p, method="pca", k=30)
    tiling = make_tiling(p, tile_points=2000)
    flipped = base.copy()
    flipped[tiling.tiles[len(tiling.tiles) // 2].own] *= -1.0
    a = orient_tiled(p, base, orient="mst", tile_points=2000)
    b = orient_tiled(p, flipped, orient="mst", tile_points=2000)
    assert np.allclose(a, b)
    assert np.mean(np.einsum("ij,ij->i", a, n) > 0) > 0.995
    assert np.allclose(np.abs(np.einsum("ij,ij->i", a, base)), 1.0)   # directions kept


def test_mambahfit_per_point_tiled_equals_untiled(tiny_weights):
    p, _ = synthetic.torus(1000, seed=5)
    kw = dict(weights=tiny_weights, quality="exact", device="cpu", precision="fp32", threads=1)
    untiled = estimate(p, method="mambahfit", **kw)
    stats = {}
    tiled = estimate_tiled(p, method="mambahfit", tile_points=300, stats=stats, **kw)
    assert stats["tiles"] >= 3
    # the same patches; the network's float32 batches differ (measured max 2e-7 here, 1.1e-6
    # on 6000 points)
    assert np.abs(tiled - untiled).max() < 1e-5


def test_mambahfit_whole_cloud_runs_per_tile(tiny_weights):
    p, _ = synthetic.torus(1000, seed=5)
    kw = dict(weights=tiny_weights, device="cpu", precision="fp32", threads=1)
    stats = {}
    tiled = estimate_tiled(p, method="mambahfit", tile_points=300, stats=stats, **kw)
    assert stats["tiles"] >= 3 and np.allclose(np.linalg.norm(tiled, axis=1), 1.0)
    # each tile is the whole-cloud run on its points + halo, answered at its own points
    from pcnormal.tiles.grid import FrameIndex

    own, args = tile_args(MemoryCells(p, tile_points=300), 0, stats["halo"], None)
    direct = estimate(args[0], method="mambahfit", query_indices=np.arange(args[1]),
                      index=FrameIndex(args[0], args[2]), whole_cloud=True,
                      cloud_points=len(p), **kw)
    assert np.array_equal(tiled[own], direct)


def test_mambahfit_per_point_patch_size_sets_the_halo(tiny_weights):
    from pcnormal.tiles import neighbourhood_size

    assert neighbourhood_size("mambahfit", {"weights": tiny_weights, "quality": "exact"}) == 64
    assert neighbourhood_size("mambahfit", {"weights": tiny_weights}) is None
    assert neighbourhood_size("pca", {}) == 150 and neighbourhood_size("jet", {"k": 12}) == 12


def test_missing_dask_is_one_line(torus, monkeypatch):
    p, _ = torus
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(PcnormalError) as err:
        estimate_tiled(p, method="pca", workers=2)
    msg = str(err.value)
    assert "\n" not in msg and "'distributed'" in msg and "pcnormal[dask]" in msg


def test_bad_arguments(torus):
    p, _ = torus
    with pytest.raises(PcnormalError, match="workers"):
        estimate_tiled(p, method="pca", workers=0)
    with pytest.raises(PcnormalError, match="query_indices"):
        estimate_tiled(p, method="pca", query_indices=[0, 1])


def _untiled_and_tiled(tmp_path, src, ext, k, tiles):
    """The output bytes of `pcnormal estimate SRC --method pca -k K` untiled and with ``tiles``
    options (o0.EXT, oN.EXT), and the tiled run's result."""
    from pcnormal.cli.main import cli

    outs = []
    for extra in ([], tiles):
        out = tmp_path / f"o{len(extra)}.{ext}"
        res = CliRunner().invoke(cli, ["estimate", str(src), "-o", str(out), "--method", "pca",
                                       "-k", str(k), *extra], catch_exceptions=False)
        assert res.exit_code == 0, res.output
        outs.append(out.read_bytes())
    return outs, res


def test_cli_tile_points_equals_untiled(tmp_path, torus):
    from pcnormal.cli.main import cli

    p, _ = torus
    src = tmp_path / "t.xyz"
    np.savetxt(src, p[:6000])
    outs, res = _untiled_and_tiled(tmp_path, src, "xyz", 20, ["--tile-points", "1500"])
    assert outs[0] == outs[1]
    assert "tile 1/" in res.output and "tiles" in res.output
    res = CliRunner().invoke(cli, ["estimate", str(src), "--method", "pca", "--workers", "2",
                                   "--query-indices", str(src)])
    assert res.exit_code != 0 and "--query-indices" in res.output


def test_local_cluster_two_workers(torus):
    pytest.importorskip("distributed")
    p, _ = torus
    untiled = estimate(p, method="pca", k=30)
    stats = {}
    done = []
    tiled = estimate_tiled(p, method="pca", k=30, tile_points=3000, workers=2, stats=stats,
                           tile_done=lambda what, i, n: done.append((what, i, n)))
    assert np.array_equal(tiled, untiled)
    n = stats["tiles"]
    assert done == [("estimate", i, n) for i in range(n + 1)]      # the start, then each tile


def test_existing_scheduler_library_and_cli(tmp_path, torus):
    distributed = pytest.importorskip("distributed")
    from pcnormal.cli.main import cli

    p, _ = torus
    p = p[:6000]
    untiled = estimate(p, method="pca", k=20)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        tiled = estimate_tiled(p, method="pca", k=20, tile_points=2000,
                               scheduler=cluster.scheduler_address)
        assert np.array_equal(tiled, untiled)
        src, out = tmp_path / "t.xyz", tmp_path / "o.xyz"
        np.savetxt(src, p)
        res = CliRunner().invoke(cli, ["estimate", str(src), "-o", str(out), "--method", "pca",
                                       "-k", "20", "--scheduler", cluster.scheduler_address],
                                 catch_exceptions=False)
        assert res.exit_code == 0, res.output
    normals = np.loadtxt(out)[:, 3:6]
    assert np.allclose(np.abs(np.einsum("ij,ij->i", normals, untiled)), 1.0, atol=1e-6)


def _las_with_intensity(path, points):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets = points.min(axis=0)
    header.scales = np.array([1e-4, 1e-4, 1e-4])
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = (np.arange(len(points)) % 65535).astype(np.uint16)
    las.write(str(path))


@pytest.mark.parametrize("ext", ["las", "ply"])
def test_files_in_tiles_write_what_the_untiled_run_writes(tmp_path, torus, ext):
    """Streamed tiles (estimate_files): the output file is byte for byte the untiled CLI's,
    every dimension kept, and the scratch folder is gone afterwards."""
    from pcnormal import io
    from pcnormal.io.cloud import PointCloud

    p, _ = torus
    src = tmp_path / f"t.{ext}"
    if ext == "las":
        _las_with_intensity(src, p)
    else:
        props = np.empty(len(p), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("quality", "f4")])
        for i, c in enumerate("xyz"):
            props[c] = p[:, i]
        props["quality"] = np.arange(len(p), dtype=np.float32)
        io.write(PointCloud(p, properties=props, fmt="ply"), None, src)
    src_bytes = src.read_bytes()
    work = tmp_path / "work"                                       # created by the run
    outs, res = _untiled_and_tiled(tmp_path, src, ext, 30,
                                   ["--tile-points", "2000", "--work-dir", str(work)])
    assert outs[0] == outs[1]
    assert "tiles: read" in res.output and "estimate: tile 1/" in res.output
    assert list(work.iterdir()) == [] and src.read_bytes() == src_bytes
    got = io.read(tmp_path / f"o4.{ext}")
    assert len(got) == len(p) and got.normals is not None


def test_one_cloud_halos_cross_files(tmp_path, torus):
    """--one-cloud: two LAS files split through the torus are one cloud; each file's output
    holds the untiled whole cloud's normals at its points (PCA: exactly, up to float32)."""
    from pcnormal import io
    from pcnormal.cli.main import cli

    p, _ = torus
    left = p[:, 0] < np.median(p[:, 0])
    paths = [tmp_path / "a.las", tmp_path / "b.las"]
    _las_with_intensity(paths[0], p[left])
    _las_with_intensity(paths[1], p[~left])
    q = np.concatenate([io.read(x).points for x in paths])        # as the files store them
    whole = estimate(q, method="pca", k=30, orient="outward").astype(np.float32)
    (tmp_path / "out").mkdir()
    (tmp_path / "sep").mkdir()
    res = CliRunner().invoke(cli, ["estimate", *map(str, paths), "-o", str(tmp_path / "out"),
                                   "--method", "pca", "-k", "30", "--orient", "outward",
                                   "--one-cloud", "--tile-points", "3000"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    got = np.concatenate([io.read(tmp_path / "out" / f"{x.stem}_normals.las").normals
                          for x in paths])
    assert np.array_equal(np.abs(got), np.abs(whole))                 # directions: exact
    assert np.mean(np.einsum("ij,ij->i", got, whole) > 0) > 0.995     # signs: stitched
    # each file on its own: the points at the cut lack half their neighbourhood
    res = CliRunner().invoke(cli, ["estimate", *map(str, paths), "-o", str(tmp_path / "sep"),
                                   "--method", "pca", "-k", "30", "--tile-points", "3000"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    sep = np.concatenate([io.read(tmp_path / "sep" / f"{x.stem}_normals.las").normals
                          for x in paths])
    assert not np.array_equal(np.abs(sep), np.abs(whole))


def test_files_in_tiles_bad_input_is_one_line_and_writes_nothing(tmp_path):
    from pcnormal.cli.main import cli

    bad = tmp_path / "bad.las"
    bad.write_bytes(b"LASF" + b"\0" * 50)
    out = tmp_path / "o.las"
    res = CliRunner().invoke(cli, ["estimate", str(bad), "-o", str(out), "--method", "pca",
                                   "--tile-points", "1000"])
    assert res.exit_code != 0 and "bad.las" in res.output
    assert not out.exists() and sorted(x.name for x in tmp_path.iterdir()) == ["bad.las"]


@pytest.mark.parametrize("extra", [[], ["--tile-points", "1000"]], ids=["untiled", "tiled"])
def test_a_missing_output_folder_is_one_line_and_creates_nothing(tmp_path, torus, extra):
    from pcnormal.cli.main import cli

    src = tmp_path / "t.xyz"
    np.savetxt(src, torus[0][:3000])
    other = tmp_path / "u.xyz"
    np.savetxt(other, torus[0][3000:6000])
    for args, message in (([str(src), "-o", str(tmp_path / "missing" / "dir" / "o.ply")],
                           "does not exist"),
                          ([str(src), str(other), "-o", str(tmp_path / "missing")],
                           "missing: output folder does not exist")):
        res = CliRunner().invoke(cli, ["estimate", *args, "--method", "pca", *extra])
        assert res.exit_code == 1 and message in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1
        assert sorted(x.name for x in tmp_path.iterdir()) == ["t.xyz", "u.xyz"]


def test_unreachable_scheduler_is_one_line(torus, monkeypatch):
    pytest.importorskip("distributed")
    from pcnormal.tiles import engine

    monkeypatch.setattr(engine, "CONNECT_TIMEOUT", "1s")
    with pytest.raises(PcnormalError) as err:
        estimate_tiled(torus[0][:2000], method="pca", scheduler="tcp://127.0.0.1:1")
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:1" in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("floor", [False, True])
def test_tiles_reject_an_object_centred_origin_as_untiled(floor):
    """The sensor checks (pcnormal.orientation.sensor) on the tiles' summed evidence: a
    single view of an object with the origin just below its base is not in its sensor's frame, tiled
    or not (the orientation of test_orient_parts' object-centred scans)."""
    from pcnormal.data import scans
    from pcnormal.orientation.orient import orient
    from pcnormal.orientation.parts import PartReport
    from pcnormal.tiles import orient_tiled

    boxes = [((-1.0, -1.0, 0.0), (1.0, -0.6, 1.0)), ((-1.0, 0.6, 0.0), (1.0, 1.0, 1.0)),
             ((0.6, -0.6, 0.0), (1.0, 0.6, 1.0))] + ([((-4, -4, -0.2), (4, 4, 0))] if floor else [])
    cam = np.array([-3.0, -2.0, 7.0])
    p, truth = scans.raycast(scans.Scene(boxes=boxes, spheres=[((-0.2, 0.0, 0.35), 0.35)]), cam,
                             scans.camera_rays(-cam + [0, 0, 0.5], pixels=(200, 150),
                                               fov_deg=(30, 24)))
    p = p - [0.0, 0.0, -0.02]
    n = estimate(p, method="pca", k=30)
    rep_u, rep_t = PartReport(), PartReport()
    untiled = orient(p, n, "mst", report=rep_u)
    tiled = orient_tiled(p, n, orient="mst", tile_points=len(p) // 6, orient_report=rep_t)
    assert rep_u.rejected is not None and rep_t.rejected is not None
    assert rep_t.sensor is None and "sensor" not in rep_t.rules
    # the same reason (without the floor: points hidden from there, pcnormal.orientation.sensor
    # .sees_all, on the whole cloud untiled and on the cloud's sample tiled)
    reason = "seen edge-on" if floor else "behind others on their line of sight"
    assert reason in rep_u.why and reason in rep_t.why, (rep_u.why, rep_t.why)
    assert np.mean(np.einsum("ij,ij->i", tiled, untiled) > 0) > 0.995
    assert np.mean(np.einsum("ij,ij->i", tiled, truth) > 0) > 0.99


def _box_network(size=(1.0, 0.8, 0.6)):
    """A stand-in network for synthetic.box: each point's face normal from its own position
    (tiles hand the network their own points, so it cannot look normals up by index); counts
    the patches asked for."""
    import importlib

    half = np.asarray(size) / 2
    asked = []

    def make(points, *args, **kwargs):
        def network(idx, progress=None):
            idx = np.arange(len(points)) if idx is None else np.asarray(idx)
            asked.append(len(idx))
            p = points[idx]
            axis = np.argmax(np.abs(p) / half, axis=1)
            out = np.zeros((len(idx), 3))
            out[np.arange(len(idx)), axis] = np.sign(p[np.arange(len(idx)), axis])
            return out
        return network
    return make, asked, importlib.import_module("pcnormal.estimate")


def test_a_time_budget_is_the_whole_jobs_split_over_the_tiles(box, monkeypatch):
    """The budget's patches are the whole cloud's: tiles together spend about them (their halos'
    neighbours on top), and a budget for every point runs the network once at every point."""
    p, n = box
    make, asked, est = _box_network()
    monkeypatch.setattr(est, "_network", make)
    kw = dict(method="mambahfit", tile_points=3000, time_budget="1m")
    half = estimate_tiled(p, network_rate=len(p) * 0.5 / 60, **kw)
    assert 0.45 * len(p) < sum(asked) < 0.65 * len(p)
    assert np.median(_angle_deg(half, n)) < 1.0
    asked.clear()
    every = estimate_tiled(p, network_rate=len(p) / 60, **kw)
    assert sum(asked) == len(p) and _angle_deg(every, n).max() < 1e-6


@pytest.mark.parametrize("frame", ["centre", "base"])
def test_tiles_find_the_single_view_on_a_sample_as_untiled(frame, monkeypatch):
    """An object-centred single view whose propagation flips the object against its floor (a
    ball sunk a little into it: test_orient_view's "ball"): untiled, the view search re-signs
    the ball; tiled, the sample oriented untiled finds the same view and the guessed parts'
    points follow it (pcnormal.tiles.view), here from a sample of a third of the points."""
    from pcnormal.data import scans
    from pcnormal.orientation.orient import orient
    from pcnormal.orientation.parts import PartReport
    from pcnormal.tiles import orient_tiled
    from pcnormal.tiles import run as tiles_run
    from pcnormal.tiles import view as tiles_view

    cam = np.array([1.5, -2.0, 1.2])
    scene = scans.Scene(boxes=[((-4.0, -4.0, -0.2), (4.0, 4.0, 0.0))],
                        spheres=[((0.0, 0.0, 0.45), 0.5)])
    p, truth = scans.raycast(scene, cam, scans.camera_rays(np.array([0.0, 0.0, 0.3]) - cam,
                                                           pixels=(200, 150), fov_deg=(40, 30)))
    obj = p[:, 2] > 1e-6
    lo, hi = p[obj].min(axis=0), p[obj].max(axis=0)
    p = p - ((lo + hi) / 2 if frame == "centre" else np.r_[(lo[:2] + hi[:2]) / 2, -0.02])
    n = estimate(p, method="pca", k=30)

    def right(o):
        return float(np.mean(np.einsum("ij,ij->i", o, truth) > 0))

    assert right(orient(p, n, "mst")) >= 0.99
    monkeypatch.setattr(tiles_view, "VIEW_SAMPLE", len(p) // 3)
    rep = PartReport()
    tiled = orient_tiled(p, n, orient="mst", tile_points=len(p) // 6, orient_report=rep)
    assert right(tiled) >= 0.99
    assert rep.sensor is None and rep.view is not None and rep.view_flipped > 0.1 * len(p)
    assert "looks like a single view" in rep.summary()
    # without the sample's view the tiled rules keep the propagation's flip: the ball inside out
    monkeypatch.setattr(tiles_run, "follow_sample_view", lambda *a, **k: 0)
    assert right(orient_tiled(p, n, orient="mst", tile_points=len(p) // 6)) < 0.9


def test_the_guessed_parts_of_one_view_follow_the_largest_in_the_report():
    """As untiled (rule ``view (follows)``): the largest guessed part keeps its rule's name, the
    other guessed parts are reported as facing the view; parts with a rule of their own stay."""
    from pcnormal.orientation.parts import PartReport
    from pcnormal.tiles import view as tiles_view

    rep = PartReport(sizes=[100, 5, 50, 200], rules=["up", "outward (guess)", "sensor",
                                                     "outward (guess)"])
    tiles_view._follow_rules(rep, np.array([True, True, False, True]))
    assert rep.rules == ["view (follows)", "view (follows)", "sensor", "outward (guess)"]
    assert "facing the single view as the largest part does" in rep.summary()
