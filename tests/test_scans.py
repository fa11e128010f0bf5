"""The scanner model (pcnormal.data.scans: mesh ray casting, noise, dropouts, merged views) and the
scan benchmark (pcnormal.data.scan_data, `make-dataset --benchmark --scans`)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pcnormal.data import scans
from pcnormal.cli.main import cli
from pcnormal.data.pcpnet import load_shape, read_list

sys.path.insert(0, str(Path(__file__).parent))
from test_datasets import CUBE_QUADS, CUBE_V, icosphere, write_ply  # noqa: E402

CUBE_TRIS = np.array([[q[0], q[i], q[i + 1]] for q in CUBE_QUADS for i in (1, 2)])
BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def cube():
    """The cube of test_datasets scaled to [-1, 1]^3, as 12 triangles."""
    v = np.asarray(CUBE_V, dtype=np.float64)
    return 2 * (v - v.min(0)) / (v.max(0) - v.min(0)) - 1, CUBE_TRIS


def plane(half=4.0):
    """The square z = 0, |x|, |y| <= half, as two triangles."""
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


SENSORS = [scans.Camera.looking_at((4.0, 3.0, 2.0), (0, 0, 0), pixels=(160, 120)),
           scans.Lidar((3.0, 0.5, 0.2), rings=32, elevation_deg=(-30, 30), azimuth_steps=720),
           scans.Lidar((-2.53, -1.97, 3.11), rings=16, elevation_deg=(-80, -5), azimuth_steps=360)]


@pytest.mark.parametrize("sensor", SENSORS, ids=["camera", "lidar", "lidar-above"])
def test_mesh_hits_are_the_analytic_box_hits(sensor):
    v, f = cube()
    hits = scans.mesh_raycast(v, f, sensor)
    p, n = scans.raycast(scans.Scene(boxes=[BOX]), sensor.position, sensor.directions())
    # the analytic cast returns the rays that hit in ray order, as the mesh cast does
    assert len(hits.points) == len(p) > 100
    np.testing.assert_allclose(hits.points, p, atol=1e-12)
    np.testing.assert_allclose(hits.normals, n, atol=1e-12)       # exact, facing the sensor
    np.testing.assert_allclose(hits.range, np.linalg.norm(p - sensor.position, axis=1))
    d = sensor.directions()[hits.ray]
    np.testing.assert_allclose(hits.cos, np.abs(np.einsum("ij,ij->i", n, d)), atol=1e-12)


def test_every_ray_from_inside_a_closed_mesh_hits_it():
    # rays that pass over the poles and across the azimuth seam, from inside: no crack anywhere
    v, f = cube()
    lidar = scans.Lidar((0.1, 0.2, 0.3), rings=33, elevation_deg=(-89, 89), azimuth_steps=720)
    hits = scans.mesh_raycast(v, f, lidar)
    assert len(hits.ray) == lidar.rings * lidar.azimuth_steps
    assert np.abs(np.abs(hits.points).max(axis=1) - 1).max() < 1e-12   # on the cube's faces
    np.testing.assert_array_less(0, np.einsum("ij,ij->i", hits.normals,
                                              np.subtract(lidar.position, hits.points)))


def test_sphere_hits_lie_on_their_triangles_with_interpolated_normals():
    v, f = icosphere(3)
    cam = scans.Camera.looking_at((0.5, -3.0, 1.0), (0, 0, 0), pixels=(200, 150))
    corner = v[f]                                   # a unit sphere's vertex normals are radial
    hits = scans.mesh_raycast(v, f, cam, corner_normals=corner)
    tri = v[f[hits.face]]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    assert np.abs(np.einsum("ij,ij->i", hits.points - tri[:, 0], fn)).max() < 1e-12
    # the interpolated normal is nearly radial (within the mesh's faceting) and faces the camera
    radial = hits.points / np.linalg.norm(hits.points, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", hits.normals, radial), -1,
                                        1))).max() < 1.0
    # the nearest of several candidate triangles wins: only the front of the sphere is seen
    # (up to the faceting at the silhouette)
    sight = np.subtract(cam.position, hits.points)
    sight /= np.linalg.norm(sight, axis=1, keepdims=True)
    assert (np.einsum("ij,ij->i", radial, sight) > -0.1).all()


def test_noise_is_along_the_ray_with_the_stated_sigma():
    v, f = plane()
    cam = scans.Camera.looking_at((0.3, 0.2, 2.0), (0, 0, 0), pixels=(200, 150),
                                  fov_deg=(40, 30))
    clean = scans.scan_mesh(v, f, cam, rng=np.random.default_rng(0))
    sigma = 0.01
    noisy = scans.scan_mesh(v, f, cam, scans.ScanNoise(sigma=sigma), np.random.default_rng(0))
    assert len(noisy.points) == len(clean.points) == 200 * 150
    offset = noisy.points - clean.points
    d = clean.points - cam.position
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    along = np.einsum("ij,ij->i", offset, d)
    assert np.abs(offset - along[:, None] * d).max() < 1e-12       # no sideways component
    assert abs(along.std() / sigma - 1) < 0.03 and abs(along.mean()) < 3 * sigma / 173
    np.testing.assert_allclose(noisy.normals, clean.normals)       # truth: the true hit's


def test_noise_and_quantum_that_grow_as_range_squared():
    v, f = plane(20.0)
    cam = scans.Camera.looking_at((0.0, -6.0, 1.0), (0, 0, 0), pixels=(120, 90),
                                  fov_deg=(40, 30))
    clean = scans.scan_mesh(v, f, cam)
    a = 0.002
    noisy = scans.scan_mesh(v, f, cam, scans.ScanNoise(sigma_r2=a), np.random.default_rng(1))
    r = clean.range
    z = (np.linalg.norm(noisy.points - cam.position, axis=1) - r) / (a * r * r)
    assert abs(z.std() - 1) < 0.05                                  # sigma = a r^2 everywhere
    near, far = r < np.median(r), r >= np.median(r)
    assert np.std((z * a * r * r)[far]) > 2 * np.std((z * a * r * r)[near])
    q = 0.01
    quant = scans.scan_mesh(v, f, cam, scans.ScanNoise(quantum=q))
    measured = np.linalg.norm(quant.points - cam.position, axis=1)
    steps = measured / q
    assert np.abs(steps - np.round(steps)).max() < 1e-6
    assert np.abs(measured - r).max() <= q / 2 + 1e-9
    quant2 = scans.scan_mesh(v, f, cam, scans.ScanNoise(quantum_r2=q / 36))
    step2 = q / 36 * r * r
    m2 = np.linalg.norm(quant2.points - cam.position, axis=1)
    assert np.abs(m2 / step2 - np.round(m2 / step2)).max() < 1e-6


def test_grazing_range_and_random_dropouts():
    v, f = plane(50.0)
    cam = scans.Camera.looking_at((0.0, 0.0, 1.0), (0, 8.0, 0), pixels=(200, 150),
                                  fov_deg=(60, 70))
    clean = scans.scan_mesh(v, f, cam)
    inc = clean.incidence_deg
    assert inc.min() < 60 and inc.max() > 86
    lost = scans.scan_mesh(v, f, cam, scans.ScanNoise(grazing_deg=(70.0, 85.0)),
                           np.random.default_rng(2))
    kept = np.isin(clean.ray, lost.ray)
    assert kept[inc < 70].all() and not kept[inc > 85].any()
    mid = (inc > 76) & (inc < 79)                                   # p(lost) 0.4-0.6
    assert 0.3 < kept[mid].mean() < 0.7
    far = scans.scan_mesh(v, f, cam, scans.ScanNoise(max_range=10.0))
    np.testing.assert_array_equal(far.ray, clean.ray[clean.range <= 10.0])
    some = scans.scan_mesh(v, f, cam, scans.ScanNoise(dropout=0.25), np.random.default_rng(3))
    assert abs(len(some.range) / len(clean.range) - 0.75) < 0.01


def test_scans_reproduce_from_their_seed_and_views_merge():
    v, f = icosphere(2)
    cams = [scans.Camera.looking_at(3 * np.array([np.cos(a), np.sin(a), 0.3]), (0, 0, 0),
                                    pixels=(80, 60)) for a in (0.0, 2.1, 4.2)]
    noise = scans.ScanNoise(sigma=0.01, grazing_deg=(60, 85), dropout=0.1)

    def views(seed):
        rng = np.random.default_rng(seed)
        return [scans.scan_mesh(v, f, c, noise, rng) for c in cams]

    a, b, c = views(5), views(5), views(6)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.points, y.points)
    assert not np.array_equal(a[0].points[:50], c[0].points[:50])
    merged = scans.merge_scans(a)
    assert len(merged.points) == sum(len(s.points) for s in a)
    np.testing.assert_array_equal(np.bincount(merged.view), [len(s.points) for s in a])
    np.testing.assert_array_equal(merged.sensors, [c.position for c in cams])
    np.testing.assert_array_equal(merged.points[:len(a[0].points)], a[0].points)
    moved = scans.merge_scans(a, registration_sigma=0.01, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(moved.points[:len(a[0].points)], a[0].points)  # first stays
    shift = np.linalg.norm(moved.points - merged.points, axis=1)[len(a[0].points):]
    assert 0 < np.median(shift) < 0.1
    np.testing.assert_allclose(np.linalg.norm(moved.normals, axis=1), 1.0)


@pytest.fixture()
def scan_meshes(tmp_path):
    folder = tmp_path / "meshes"
    folder.mkdir()
    write_ply(folder / "cube.ply", CUBE_V, CUBE_QUADS)
    v, f = icosphere(3)
    write_ply(folder / "ball.ply", v * 3 + 1, f)
    return folder


def run(*args):
    return CliRunner().invoke(cli, [*map(str, args)], catch_exceptions=False)


def test_scan_benchmark_is_a_pcpnet_layout_that_benchmark_reads(scan_meshes, tmp_path):
    out = tmp_path / "scans"
    res = run("make-dataset", scan_meshes, out, "--benchmark", "--scans", "--seed", 1, "-q")
    assert res.exit_code == 0, res.output
    kinds = ["_scan_cam_low", "_scan_cam_high", "_scan_lidar", "_scan_merged"]
    names = [m + k for k in kinds for m in ("ball", "cube")]
    assert read_list(out / "testset_all.txt") == names
    assert read_list(out / "testset_scan_lidar.txt") == ["ball_scan_lidar", "cube_scan_lidar"]
    for name in names:
        shape = load_shape(out, name)
        assert len(shape.points) > 5000
        assert len(shape.pidx) == 5000 and len(np.unique(shape.pidx)) == 5000
        sensors = np.loadtxt(out / f"{name}.sensors", ndmin=2)
        assert len(sensors) == (3 if name.endswith("merged") else 1)
        if name.startswith("cube") and not name.endswith("merged"):
            # object-centred unit-diagonal frame; the cube's exact normals are axis-aligned
            # (a merged view's move by its registration error turns its normals with it)
            assert abs(np.abs(shape.points).max() - 0.5 / 3 ** 0.5) < 0.01
            assert np.allclose(np.sort(np.abs(shape.normals), axis=1)[:, :2], 0, atol=1e-5)
    bench = run("benchmark", out, "--method", "pca", "-k", 12, "-k", 40, "--max-queries", 300,
                "-q")
    assert bench.exit_code == 0, bench.output
    head = bench.output.splitlines()[0]
    assert head == "| method | CamLow | CamHigh | LiDAR | Merged | Avg |"
    table = bench.output.split("\n\n")[0].splitlines()[2:]     # the RMSE table's rows
    rows = {line.split(" | ")[0][2:]: [float(x) for x in line.strip(" |").split(" | ")[1:]]
            for line in table}
    tuned = rows["pca tuned (best of k = 12, 40)"]
    per_k = zip(rows["pca k=12"], rows["pca k=40"])
    assert all(t <= min(a, b) + 1e-9 for t, (a, b) in zip(tuned, per_k))
    # the same seed, the same clouds: the cube's scans drawn again in memory
    from pcnormal.data.benchmark import BenchmarkMeshSampler, benchmark_corner_normals
    from pcnormal.data.meshes import read_mesh
    from pcnormal.data.scan_data import scan_clouds

    sampler = BenchmarkMeshSampler(*read_mesh(scan_meshes / "cube.ply", keep_degenerate=True))
    _, cn = benchmark_corner_normals(sampler.vertices, sampler.faces)
    for name, scan in scan_clouds("cube", sampler.vertices, sampler.faces, cn, seed=1):
        np.testing.assert_allclose(load_shape(out, name).points, scan.points, atol=1e-6)


def test_scan_usage_errors(scan_meshes, tmp_path):
    for extra in (["--benchmark", "--analytic"], ["--points", "500"], ["--density-variants"]):
        res = run("make-dataset", scan_meshes, tmp_path / "o", "--scans", *extra)
        assert res.exit_code == 2 and "--scans takes none of" in res.output
    assert not (tmp_path / "o").exists()


def test_training_scans_are_drawn_per_mesh_and_reproduce(scan_meshes, tmp_path):
    import json

    out = tmp_path / "train"
    res = run("make-dataset", scan_meshes, out, "--scans", "--scans-per-mesh", 2, "--seed", 4,
              "-q")
    assert res.exit_code == 0, res.output
    names = [f"{m}_scan{j}" for m in ("ball", "cube") for j in range(2)]
    assert read_list(out / "trainingset_all.txt") == names
    manifest = json.loads((out / "make_dataset.json").read_text())
    assert sorted(manifest["scans"]) == sorted(names)
    for name in names:
        shape = load_shape(out, name)
        settings = manifest["scans"][name]
        assert settings["points"] == len(shape.points) >= 2000
        assert settings["kind"] in ("camera", "lidar", "merged")
        np.testing.assert_allclose(np.linalg.norm(shape.normals, axis=1), 1.0, atol=1e-5)
    # each scan its own draw; the same seed, the same files
    assert len({json.dumps(manifest["scans"][n]["direction"]) for n in names}) == len(names)
    again = tmp_path / "again"
    run("make-dataset", scan_meshes, again, "--scans", "--scans-per-mesh", 2, "--seed", 4, "-q")
    assert (again / "cube_scan1.xyz").read_bytes() == (out / "cube_scan1.xyz").read_bytes()
