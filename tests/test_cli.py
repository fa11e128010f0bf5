"""The command line, run through click's CliRunner: formats, pipelines, errors, benchmark."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pcnormal import io
from pcnormal.cli.main import cli
from pcnormal.data.evaluate import angle_errors
from pcnormal.data.synthetic import sphere

REPO = Path(__file__).resolve().parents[1]


def write_xyz(path: Path, points: np.ndarray) -> Path:
    np.savetxt(path, points, fmt="%.9f")
    return path


def run(*args, input=None):
    return CliRunner().invoke(cli, [str(a) for a in args], input=input, catch_exceptions=False)


@pytest.fixture(autouse=True)
def heap_calls(monkeypatch):
    """Record the CLI's heap-policy calls instead of changing the test process's heap."""
    calls = []
    monkeypatch.setattr("pcnormal.cli.options.keep_freed_memory", lambda: calls.append(1) or True)
    return calls


@pytest.fixture
def sphere_xyz(tmp_path):
    points, normals = sphere(3000)
    return write_xyz(tmp_path / "ball.xyz", points), normals


def test_version_and_module_entry_point():
    res = run("--version")
    assert res.exit_code == 0 and "pcnormal" in res.output
    out = subprocess.run([sys.executable, "-m", "pcnormal", "--help"], capture_output=True,
                         text=True, cwd=REPO)
    assert out.returncode == 0 and "estimate" in out.stdout


def test_estimate_default_output_beside_input_and_outward_mst(sphere_xyz):
    path, gt = sphere_xyz
    res = run("estimate", path, "--method", "pca", "-k", "20", "--orient", "mst", "--quiet")
    assert res.exit_code == 0, res.output
    out = path.with_name("ball_normals.xyz")
    cloud = io.read(out)
    assert np.allclose(cloud.points, np.loadtxt(path))
    cos = np.einsum("ij,ij->i", cloud.normals, gt)
    assert (cos > 0).mean() == 1.0          # outward, consistently
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).mean() < 2.0
    # A second run refuses to overwrite; --overwrite replaces.
    again = run("estimate", path, "--method", "pca", "--quiet")
    assert again.exit_code == 1 and "already exists" in again.output
    assert run("estimate", path, "--method", "pca", "--quiet", "--overwrite").exit_code == 0


def test_estimate_ply_keeps_properties_and_viewpoint(tmp_path):
    from plyfile import PlyData, PlyElement
    points, gt = sphere(2000, seed=1)
    v = np.empty(len(points), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"),
                                     ("label", "i4")])
    v["x"], v["y"], v["z"] = points.T
    v["red"] = np.arange(len(points)) % 256
    v["label"] = np.arange(len(points))
    src = tmp_path / "in.ply"
    PlyData([PlyElement.describe(v, "vertex")]).write(str(src))
    out = tmp_path / "out.ply"
    res = run("estimate", src, "-o", out, "--method", "jet", "-k", "30", "--orient",
              "viewpoint", "--viewpoint", "0,0,0", "--quiet")
    assert res.exit_code == 0, res.output
    ply = PlyData.read(str(out))["vertex"]
    assert ply["label"].tolist() == v["label"].tolist() and ply["red"].tolist() == v["red"].tolist()
    assert ply["nx"].dtype == np.float32
    n = np.stack([ply["nx"], ply["ny"], ply["nz"]], 1)
    assert (np.einsum("ij,ij->i", n, gt) < 0).all()   # towards the centre: inward


def test_stdin_stdout_pipeline_and_query_indices(tmp_path):
    points, gt = sphere(2500, seed=2)
    text = "\n".join(" ".join(f"{c:.9f}" for c in p) for p in points) + "\n"
    idx = np.array([7, 3, 2000, 11])
    (tmp_path / "q.pidx").write_text("\n".join(map(str, idx)) + "\n")
    res = CliRunner().invoke(cli, ["estimate", "-", "--input-format", "xyz", "-o", "-",
                                   "--format", "xyz", "--method", "pca", "-k", "20",
                                   "--query-indices", str(tmp_path / "q.pidx")],
                             input=text, catch_exceptions=False)
    assert res.exit_code == 0
    rows = np.array([[float(x) for x in line.split()] for line in res.stdout.splitlines()])
    assert rows.shape == (4, 6)                        # only the queried points, in file order
    assert np.allclose(rows[:, :3], points[idx], atol=1e-8)
    assert angle_errors(rows[:, 3:], gt[idx]).max() < 3.0


def test_stdin_needs_a_format():
    res = CliRunner().invoke(cli, ["estimate", "-", "--method", "pca"], input="0 0 0\n")
    assert res.exit_code != 0 and "--input-format" in res.output


@pytest.mark.parametrize("content, message", [
    (None, "no such file"),
    ("", "empty"),
    ("1 2 3\n4 5\n", "column"),
    ("1 2 3\nnan 0 0\n1 1 1\n", "non-finite"),
    ("hello world foo\n", ""),
])
def test_bad_inputs_exit_1_with_one_line_and_no_output(tmp_path, content, message):
    src = tmp_path / "bad.xyz"
    if content is not None:
        src.write_text(content)
    res = run("estimate", src, "--method", "pca")
    assert res.exit_code == 1
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("pcnormal: error:")
    assert "bad.xyz" in lines[0] and message in lines[0]
    assert "Traceback" not in res.output
    assert not (tmp_path / "bad_normals.xyz").exists()
    assert [p.name for p in tmp_path.iterdir()] == ([] if content is None else ["bad.xyz"])


def test_drop_invalid_skips_non_finite_points(tmp_path):
    points, _ = sphere(500, seed=3)
    rows = [" ".join(map(str, p)) for p in points] + ["inf 0 0"]
    src = tmp_path / "c.xyz"
    src.write_text("\n".join(rows) + "\n")
    res = run("estimate", src, "--method", "pca", "-k", "10", "--drop-invalid", "--quiet")
    assert res.exit_code == 0, res.output
    assert len(io.read(tmp_path / "c_normals.xyz")) == 500


def write_mesh(path: Path, vertices, faces) -> Path:
    from plyfile import PlyData, PlyElement

    v = np.array([tuple(x) for x in vertices], dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    f = np.empty(len(faces), dtype=[("vertex_indices", "O")])
    f["vertex_indices"] = [np.asarray(x, dtype=np.int32) for x in faces]
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(str(path))
    return path


def cad_cube(m=10):
    """A unit cube meshed as CAD exports do: each face a fan from its centre to its border, so
    that most vertices lie on the edges."""
    index, vertices, faces = {}, [], []

    def vertex(p):
        key = tuple(np.round(p, 9))
        if key not in index:
            index[key] = len(vertices)
            vertices.append(p)
        return index[key]

    t = np.linspace(0, 1, m + 1)
    for axis in range(3):
        for side in (0.0, 1.0):
            u, w = [a for a in range(3) if a != axis]
            ring = [(a, 0) for a in t[:-1]] + [(1, b) for b in t[:-1]] + \
                [(a, 1) for a in t[::-1][:-1]] + [(0, b) for b in t[::-1][:-1]]
            points = []
            for a, b in ring + [(0.5, 0.5)]:
                p = np.zeros(3)
                p[axis], p[u], p[w] = side, a, b
                points.append(vertex(p))
            centre = points.pop()
            faces += [[centre, points[i], points[(i + 1) % len(points)]]
                      for i in range(len(points))]
    return np.array(vertices), faces


def test_a_mesh_input_says_how_far_its_normals_lie_from_its_faces(tmp_path):
    from pcnormal.data.synthetic import sphere

    cube = write_mesh(tmp_path / "cube.ply", *cad_cube())
    res = run("estimate", cube, "--method", "pca", "-k", "20")
    assert res.exit_code == 0, res.output
    line = next(x for x in res.output.splitlines() if "a mesh" in x)
    assert "its 122 vertices" in line and "its 240 faces kept, unused" in line
    assert float(re.search(r"a median ([0-9.]+) deg", line).group(1)) > 20
    assert "faces' own normals describe this mesh better" in line
    assert len(io.ply_faces(io.read(tmp_path / "cube_normals.ply"))) == 240   # kept
    # a smooth ball meshed through 2,000 random points: a small figure and no advice
    points, _ = sphere(2000, seed=1)
    from scipy.spatial import ConvexHull
    ball = write_mesh(tmp_path / "ball.ply", points, ConvexHull(points).simplices)
    res = run("estimate", ball, "--method", "pca", "-k", "20")
    line = next(x for x in res.output.splitlines() if "a mesh" in x)
    assert float(re.search(r"a median ([0-9.]+) deg", line).group(1)) < 3
    assert "describe this mesh better" not in line
    assert "a mesh" not in run("estimate", ball, "--method", "pca", "-o",
                               tmp_path / "q.ply", "--quiet").output
    # a point cloud says nothing of the kind
    write_xyz(tmp_path / "pts.xyz", points)
    assert "a mesh" not in run("estimate", tmp_path / "pts.xyz", "--method", "pca").output


def depth_frame(path: Path, width=40, height=30, seed=0):
    """An organised PCD frame of the plane z = 3 + x / 2 seen by a camera at the origin, a
    quarter of its pixels empty (NaN); returns the path, the empty mask and the true normal."""
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, width), np.linspace(-0.4, 0.4, height))
    z = 3 / (1 - u / 2)                          # the ray (u, v, 1) meets the plane there
    points = np.column_stack([(u * z).ravel(), (v * z).ravel(), z.ravel()])
    empty = np.random.default_rng(seed).random(len(points)) < 0.25
    points[empty] = np.nan
    io.write(io.PointCloud(points, fmt="pcd", meta={"pcd_organised": (width, height)}), None,
             path)
    normal = np.array([0.5, 0.0, -1.0]) / np.sqrt(1.25)        # facing the camera
    return path, empty, normal


def test_an_organised_frame_keeps_its_empty_pixels(tmp_path):
    src, empty, normal = depth_frame(tmp_path / "frame.pcd")
    res = run("estimate", src, "--method", "pca", "-k", "20", "--orient", "mst")
    assert res.exit_code == 0, res.output
    assert f"organised 40 x 30 frame: its {empty.sum():,} empty pixels" in res.output
    out = io.read(tmp_path / "frame_normals.pcd", keep_frame=True)
    assert out.frame == (40, 30) and len(out) == 1200          # the layout, pixel for pixel
    np.testing.assert_array_equal(io.finite_rows(out), ~empty)
    assert np.isnan(out.normals[empty]).all()
    assert np.degrees(np.arccos(np.clip(out.normals[~empty] @ normal, -1, 1))).max() < 1.0
    # a PLY output cannot hold the layout: the finite points only, in the frame's order
    res = run("estimate", src, "--method", "pca", "-k", "20", "--orient", "mst", "-o",
              tmp_path / "frame.ply")
    assert res.exit_code == 0 and "left out of the PLY output" in res.output
    flat = io.read(tmp_path / "frame.ply")
    np.testing.assert_array_equal(flat.points, out.points[~empty])
    np.testing.assert_allclose(flat.normals, out.normals[~empty], atol=1e-6)
    # query indices are the file's: an empty pixel's row comes back with a NaN normal
    query = [int(np.flatnonzero(empty)[0]), int(np.flatnonzero(~empty)[5])]
    (tmp_path / "q.pidx").write_text("\n".join(map(str, query)) + "\n")
    res = run("estimate", src, "--method", "pca", "-k", "20", "--query-indices",
              tmp_path / "q.pidx", "-o", tmp_path / "q.xyz", "--quiet")
    assert res.exit_code == 0 and res.output == ""
    rows = np.loadtxt(tmp_path / "q.xyz")
    assert rows.shape == (2, 6) and np.isnan(rows[0]).all()
    assert abs(rows[1, 3:] @ normal) > 0.9998
    # tiles cannot keep the layout: a one-line error naming the way out
    res = run("estimate", src, "--method", "pca", "--tile-points", "500", "-o",
              tmp_path / "t.pcd")
    assert res.exit_code == 1 and "organised 40 x 30 frame" in res.output
    assert "--drop-invalid" in res.output and not (tmp_path / "t.pcd").exists()


def test_unknown_extension_and_same_file(tmp_path, sphere_xyz):
    path, _ = sphere_xyz
    weird = tmp_path / "cloud.abc"
    weird.write_text("1 2 3\n")
    res = run("estimate", weird, "--method", "pca")
    assert res.exit_code == 1 and "cloud.abc" in res.output
    res = run("estimate", path, "-o", path, "--method", "pca", "--overwrite")
    assert res.exit_code == 1 and "input" in res.output
    assert np.loadtxt(path).shape == (3000, 3)        # the input is untouched


def test_fewer_points_than_k_warns_and_works(tmp_path):
    points, _ = sphere(12, seed=4)
    src = write_xyz(tmp_path / "tiny.xyz", points)
    res = run("estimate", src, "--method", "pca", "-k", "50")
    assert res.exit_code == 0
    assert "fewer than k" in res.output
    normals = io.read(tmp_path / "tiny_normals.xyz").normals
    assert np.isfinite(normals).all() and np.allclose(np.linalg.norm(normals, axis=1), 1)


@pytest.fixture
def rate_cache(tmp_path, monkeypatch):
    """The rates cache in a fresh folder (PCNORMAL_CACHE_DIR), any size of sample recorded, on a
    loaded machine too (the load check has its own tests in test_rates.py). The C++ kernels are
    loaded first, from the real cache, so that they are not rebuilt there."""
    from pcnormal.estimators import rates
    from pcnormal.models import kernels

    kernels.load()
    monkeypatch.setenv("PCNORMAL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(rates, "MIN_SAMPLE_PATCHES", 1)
    monkeypatch.setattr(rates, "MIN_SAMPLE_SECONDS", 0.0)
    monkeypatch.setattr(rates, "MIN_CPU_SHARE", 0.0)
    return tmp_path / "cache"


def test_long_job_warning_uses_the_rate_measured_on_this_machine(tmp_path, rate_cache,
                                                                 tiny_weights):
    from pcnormal.estimators import rates

    path = write_xyz(tmp_path / "small.xyz", sphere(300)[0])
    args = ["--method", "mambahfit", "--weights", tiny_weights, "--device", "cpu", "--threads", 1]
    key = rates.network_key("cpu", "auto", 1, None, tiny_weights, job="whole-cloud")
    points = rates.dataclasses.replace(key, job="points")
    assert rates.record(key, 40, 20.0)                    # 2 patches/s: minutes for 300 points
    res = run("estimate", path, "-o", tmp_path / "a.xyz", *args, "--time-budget", "0")
    assert res.exit_code == 0, res.output
    from pcnormal.estimators.wholecloud import expected_share, settings_for

    n = int(expected_share(settings_for("balanced"), 300) * 300)   # the network's share
    warning = [line for line in res.output.splitlines() if "network patches" in line]
    assert warning == [f"pcnormal: warning: {path}: MambaH-Fit: up to {n} network patches for "
                       f"300 points (--quality balanced) take up to {n / 2 / 60:.1f} min at 2.0 "
                       "patches/s (measured on this machine, 1 thread, eager); --quality fast "
                       "takes a fraction of that"]
    after = rates.load()[key.text()]                      # this run's rate merged in
    assert after["patches"] > 20 and after["seconds"] != 10.0
    assert points.text() not in rates.load()              # query runs' rate: kept apart
    res = run("estimate", path, "-o", tmp_path / "q.xyz", *args, "--quiet", "--time-budget", 0)
    assert res.exit_code == 0 and res.output == ""        # no warning with --quiet
    rates.record(points, 10 ** 6, 1.0)                    # now fast: nothing to warn about
    res = run("estimate", path, "-o", tmp_path / "f.xyz", *args, "--quality", "exact")
    assert res.exit_code == 0 and "network patches" not in res.output
    assert rates.load()[points.text()]["patches"] > 10 ** 6 / 2    # this run's, under points
    res = run("estimate", path, "-o", tmp_path / "b.xyz", "--method", "pca")
    assert res.exit_code == 0 and "network patches" not in res.output


def test_time_budget_buys_network_points_at_the_stored_rate(tmp_path, rate_cache,
                                                            tiny_weights):
    """The plan line says how many points get the network and why; the budget converts at the
    stored rate (2 patches/s here: nothing is timed to decide); a budget for every point is the
    --quality exact answer; --quality fast takes no budget unless given one."""
    from pcnormal.estimators import rates
    from pcnormal.estimators.wholecloud import plan_patches, settings_for

    path = write_xyz(tmp_path / "small.xyz", sphere(300)[0])
    args = ["--method", "mambahfit", "--weights", tiny_weights, "--device", "cpu", "--threads", 1,
            "--precision", "fp32"]
    key = rates.network_key("cpu", "fp32", 1, None, tiny_weights, job="whole-cloud")
    assert rates.record(key, 40, 20.0)
    plan = plan_patches(settings_for("balanced"), 300)
    assert 120 < plan < 240
    res = run("estimate", path, "-o", tmp_path / "b.xyz", *args, "--time-budget", "2m")
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[0] == (f"pcnormal: {path}: MambaH-Fit balanced: the network at about 240 of 300 "
                        f"points (80.0 %): the time budget 2.0 min buys 240 patches at 2.0 "
                        f"patches/s (measured on this machine, 1 thread, eager), more than the "
                        f"balanced plan's {plan}")
    assert "network at 240 points = 80.0 %" in lines[-1]       # as planned (a 300-point sample)
    assert not any("network patches" in line for line in lines)  # the plan line said the time
    res = run("estimate", path, "-o", tmp_path / "s.xyz", *args, "--time-budget", "60")
    first = res.output.splitlines()[0]
    assert res.exit_code == 0
    assert "the balanced plan; the time budget 60 s buys 120 patches" in first
    # the plan's count is a cap (the refinement runs where neighbours disagree): said so, and kept
    assert f"the network at up to {plan} of 300 points" in first
    done = int(re.search(r"network at (\d+) points", res.output.splitlines()[-1]).group(1))
    assert 0 < done <= plan
    res = run("estimate", path, "-o", tmp_path / "d.xyz", *args)             # default: 3m
    assert "(every point: the --quality exact answer): the time budget 3.0 min buys 360" \
        in res.output.splitlines()[0]
    assert "network at 300 points = 100.0 %" in res.output
    res = run("estimate", path, "-o", tmp_path / "e.xyz", *args, "--quality", "exact")
    assert np.allclose(io.read(tmp_path / "d.xyz").normals, io.read(tmp_path / "e.xyz").normals,
                       atol=1e-6)
    res = run("estimate", path, "-o", tmp_path / "f.xyz", *args, "--quality", "fast")
    assert res.output.splitlines()[0].endswith("the fast plan (no time budget)")
    res = run("estimate", path, "-o", tmp_path / "p.xyz", "--method", "pca", "--time-budget", "1m")
    assert res.exit_code == 0 and "--time-budget applies to --method mambahfit" in res.output


@pytest.mark.parametrize("value", ["2x", "-5", "1h30", "soon"])
def test_a_bad_time_budget_is_a_one_line_usage_error(tmp_path, value):
    path = write_xyz(tmp_path / "small.xyz", sphere(50)[0])
    res = run("estimate", path, "--method", "pca", "--time-budget", value)
    assert res.exit_code == 2
    errors = [line for line in res.output.splitlines() if line.startswith("Error:")]
    assert errors == [f"Error: Invalid value for '--time-budget': {value!r} is not a duration: "
                      "give seconds (90) or a number with a unit s, m or h (90s, 2m, 1h, 1h30m)"]
    assert not (tmp_path / "small_normals.xyz").exists()


def test_durations_in_seconds():
    from pcnormal.errors import PcnormalError
    from pcnormal.estimators.rates import parse_seconds

    for text, seconds in (("90s", 90), ("2m", 120), ("2min", 120), ("1h", 3600), ("150", 150),
                          ("1.5m", 90), ("1h30m", 5400), ("2m30s", 150), ("0", 0), ("off", 0),
                          (45, 45), (2.5, 2.5)):
        assert parse_seconds(text) == seconds, text
    for bad in ("", "m", "2x", "1h30", "-1", "inf", "nan", -3):
        with pytest.raises(PcnormalError, match="is not a duration"):
            parse_seconds(bad)


def test_long_job_warning_threshold_and_text():
    from pcnormal.cli.estimate import LONG_JOB_SECONDS, long_job_message
    from pcnormal.estimators.rates import DEFAULT_CPU_RATE, Rate, RateKey

    measured = Rate(10.0, True, RateKey("cpu x", "ours-l", "auto", 2, True))
    args = ("in.ply", 6000, 100_000, 1, False, "exact", False)
    assert long_job_message("in.ply", LONG_JOB_SECONDS, measured, *args[1:]) is None
    text = long_job_message("in.ply", LONG_JOB_SECONDS + 6, measured, *args[1:])
    assert text == ("in.ply: MambaH-Fit: 6,000 network patches take about 1.1 min at 10.0 "
                    "patches/s (measured on this machine, 2 threads, compiled); --quality "
                    "balanced runs the network where it matters")
    guess = Rate(DEFAULT_CPU_RATE["fp32"], False)
    text = long_job_message("in.ply", 7200, guess, 1234, 5678, 2, True, "fast", False)
    assert text == ("in.ply: MambaH-Fit: up to 1,234 network patches for 5,678 points "
                    "(--quality fast) x 2 views take up to 120 min (2.0 h) at 20.0 patches/s "
                    "(an estimate: no rate measured on this machine yet; `pcnormal info` "
                    "measures one)")
    assert long_job_message("in.ply", None, None, *args[1:]) is None       # a GPU, unmeasured


@pytest.mark.parametrize("content", [b"{broken", b'{"format": "pcnormal-rates", "rates": 5}'])
def test_a_corrupt_rate_cache_never_stops_a_run(tmp_path, rate_cache, tiny_weights, content):
    from pcnormal.estimators import rates

    rate_cache.mkdir()
    (rate_cache / "rates.json").write_bytes(content)
    path = write_xyz(tmp_path / "small.xyz", sphere(300)[0])
    res = run("estimate", path, "-o", tmp_path / "a.xyz", "--method", "mambahfit", "--weights",
              tiny_weights, "--quality", "exact", "--threads", 1)
    assert res.exit_code == 0, res.output
    assert io.read(tmp_path / "a.xyz").normals.shape == (300, 3)
    key = rates.network_key("auto", "auto", 1, None, tiny_weights)
    data = json.loads((rate_cache / "rates.json").read_text())     # replaced by a good one
    assert data["rates"][key.text()]["patches"] == 300 - 64           # all but the first batch


def test_an_unwritable_rate_cache_never_stops_a_run(tmp_path, monkeypatch, tiny_weights):
    from pcnormal.models import kernels

    kernels.load()
    (tmp_path / "file").write_text("a file where the cache folder would be")
    monkeypatch.setenv("PCNORMAL_CACHE_DIR", str(tmp_path / "file" / "cache"))
    path = write_xyz(tmp_path / "small.xyz", sphere(300)[0])
    res = run("estimate", path, "-o", tmp_path / "a.xyz", "--method", "mambahfit", "--weights",
              tiny_weights, "--quality", "exact", "--quiet")
    assert res.exit_code == 0 and res.output == ""
    assert io.read(tmp_path / "a.xyz").normals.shape == (300, 3)


@pytest.mark.skipif(not (REPO / "weights" / "mambahfit-ours-l.safetensors").exists(),
                    reason="shipped weights missing")
def test_default_whole_cloud_run_reports_phases_and_network_share_off_a_terminal(tmp_path):
    path = write_xyz(tmp_path / "ball.xyz", sphere(2000, seed=9)[0])
    # without a time budget: the default's budget buys every point of so small a cloud
    res = run("estimate", path, "-o", tmp_path / "out.xyz", "--time-budget", "0")
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()              # CliRunner's stderr is not a terminal
    for name in ("calibrate", "features", "network", "transfer"):
        assert any(line.startswith(f"pcnormal: {name}: ") for line in lines), res.output
        # each phase's own line says when it ended and how long it took
        done = [line for line in lines if line.startswith(f"pcnormal: {name}: done in ")]
        assert len(done) == 1 and done[0].endswith(" s"), res.output
    assert not any("took" in line for line in lines), res.output
    assert "mambahfit balanced: network at" in lines[-1] and lines[-1].startswith("wrote 2000")
    assert io.read(tmp_path / "out.xyz").normals.shape == (2000, 3)
    res = run("estimate", path, "-o", tmp_path / "q.xyz", "--quiet", "--time-budget", "0")
    assert res.exit_code == 0 and res.output == ""
    res = run("estimate", path, "-o", tmp_path / "bad.xyz", "--quality", "best")
    assert res.exit_code == 2 and "--quality" in res.output
    assert not (tmp_path / "bad.xyz").exists()


@pytest.mark.skipif(not (REPO / "weights" / "mambahfit-ours.safetensors").exists(),
                    reason="Ours weights not shipped")
def test_model_ours_runs_the_shipped_ours_weights(tmp_path):
    pts, nrm = sphere(1500, seed=3)
    path = write_xyz(tmp_path / "ball.xyz", pts)
    q = np.arange(0, 1500, 60)
    (tmp_path / "q.pidx").write_text("".join(f"{i}\n" for i in q))
    res = run("estimate", path, "-o", tmp_path / "out.xyz", "--model", "ours", "--query-indices",
              tmp_path / "q.pidx", "--quiet")
    assert res.exit_code == 0, res.output
    err = angle_errors(io.read(tmp_path / "out.xyz").normals, nrm[q])
    assert err.mean() < 3.0, err


def test_mambahfit_needs_weights_and_runs_with_saved_ones(tmp_path, heap_calls):
    import torch

    from pcnormal.models import build_model, save_weights

    path = write_xyz(tmp_path / "small.xyz", sphere(200, seed=7)[0])
    assert run("estimate", path, "-o", tmp_path / "pca.xyz", "--method", "pca").exit_code == 0
    assert heap_calls == []                     # the heap policy is for the network only
    res = run("estimate", path, "--method", "mambahfit", "--weights", tmp_path / "nope.safetensors")
    assert res.exit_code == 1 and "nope.safetensors" in res.output

    torch.manual_seed(0)
    net = build_model("ours-l", patch_size=64)
    wfile = tmp_path / "tiny.safetensors"
    save_weights(net, wfile)
    for out in ("out.ply", "out.xyz"):
        res = run("estimate", path, "-o", tmp_path / out, "--method", "mambahfit", "--weights",
                  wfile, "--precision", "fp32", "--batch-size", "256", "--quiet")
        assert res.exit_code == 0, res.output
        n = io.read(tmp_path / out).normals
        assert n.shape == (200, 3) and np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    assert len(heap_calls) == 3                 # once per mambahfit run of the CLI
    res = run("estimate", path, "-o", tmp_path / "x.ply", "--method", "mambahfit", "--weights",
              wfile, "--model", "ours")
    assert res.exit_code == 1 and "tiny.safetensors" in res.output
    assert not (tmp_path / "x.ply").exists()
    # --views: the library's flip averaging, through the CLI; classical methods refuse it
    res = run("estimate", path, "-o", tmp_path / "v.xyz", "--method", "mambahfit", "--weights",
              wfile, "--precision", "fp32", "--views", "4", "--quiet", "--time-budget", "0")
    assert res.exit_code == 0, res.output
    from pcnormal.estimate import estimate      # the library's default: no time budget
    want = estimate(io.read(path).points, method="mambahfit", weights=wfile, precision="fp32",
                    views=4)
    got = io.read(tmp_path / "v.xyz").normals
    assert np.abs(np.sum(got * want, axis=1)).min() > 1 - 1e-5
    res = run("estimate", path, "-o", tmp_path / "p.xyz", "--method", "pca", "--views", "2")
    assert res.exit_code == 2 and "--views" in res.output
    assert not (tmp_path / "p.xyz").exists()
    res = run("estimate", path, "-o", tmp_path / "p.xyz", "--views", "5")
    assert res.exit_code == 2 and not (tmp_path / "p.xyz").exists()


def _pcpnet_folder(root: Path) -> Path:
    rng = np.random.default_rng(5)
    names = ["ball", "ball_noise_white_1.00e-02"]
    for name, sigma in zip(names, (0.0, 0.01)):
        p, n = sphere(1500, seed=6)
        np.savetxt(root / f"{name}.xyz", p + rng.normal(scale=sigma, size=p.shape))
        np.savetxt(root / f"{name}.normals", n)
        np.savetxt(root / f"{name}.pidx", np.arange(0, 1500, 7), fmt="%d")
    (root / "testset_all.txt").write_text("\n".join(names) + "\n")
    return root


def test_benchmark_prints_paper_table_and_json(tmp_path, heap_calls):
    data = _pcpnet_folder(tmp_path)
    res = run("benchmark", data, "--method", "pca", "--method", "jet", "-k", "20",
              "--max-queries", "50", "--json", tmp_path / "r.json", "--quiet", "--per-shape")
    assert res.exit_code == 0, res.output
    assert heap_calls == []
    assert "| method | None | Low | Med | High | Stripe | Grad | Avg |" in res.output
    import json
    payload = json.loads((tmp_path / "r.json").read_text())
    assert [r["method"] for r in payload] == ["pca", "jet"]
    pca = payload[0]
    assert pca["shapes"][0]["n_queries"] == 50
    assert pca["table"]["None"] < 2.0 and pca["table"]["None"] < pca["table"]["Low"]
    assert abs(pca["table"]["Avg"] - (pca["table"]["None"] + pca["table"]["Low"]) / 2) < 1e-9


def test_benchmark_views_label_the_mambahfit_row(tmp_path, heap_calls):
    import torch

    from pcnormal.models import build_model, save_weights

    data = _pcpnet_folder(tmp_path)
    torch.manual_seed(0)
    wfile = save_weights(build_model("ours-l", patch_size=64, n_blocks=1),
                         tmp_path / "t.safetensors")
    res = run("benchmark", data, "--method", "pca", "--method", "mambahfit", "--weights", wfile,
              "--views", "2", "--max-queries", "8", "--precision", "fp32", "--quiet",
              "--json", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    assert "| pca | " in res.output and "| mambahfit (2 views) | " in res.output
    assert len(heap_calls) == 1
    import json
    payload = json.loads((tmp_path / "r.json").read_text())
    assert payload[1]["options"]["views"] == 2 and "views" not in payload[0]["options"]


def test_benchmark_quality_scores_the_whole_cloud_pipeline(tmp_path):
    import json

    import torch

    from pcnormal.models import build_model, save_weights

    data = _pcpnet_folder(tmp_path)
    torch.manual_seed(0)
    wfile = save_weights(build_model("ours-l", patch_size=64, n_blocks=1),
                         tmp_path / "t.safetensors")
    res = run("benchmark", data, "--method", "mambahfit", "--weights", wfile, "--quality",
              "balanced", "--max-queries", "8", "--precision", "fp32", "--quiet",
              "--json", tmp_path / "r.json", "--time-budget", "0")
    assert res.exit_code == 0, res.output
    assert "| mambahfit balanced | " in res.output
    assert "| mambahfit balanced network share | None | Low | Avg |" in res.output
    payload = json.loads((tmp_path / "r.json").read_text())
    shares = [s["network_share"] for s in payload[0]["shapes"]]
    assert all(0 < x < 1 for x in shares) and payload[0]["options"]["quality"] == "balanced"
    # the same run at the query points equals a whole-cloud run read at those points
    from pcnormal.data.pcpnet import load_shape
    from pcnormal.estimate import estimate
    shape = load_shape(data, "ball")
    whole = estimate(shape.points, method="mambahfit", weights=wfile, precision="fp32")
    part = estimate(shape.points, method="mambahfit", weights=wfile, precision="fp32",
                    query_indices=shape.pidx[:8], whole_cloud=True)
    assert np.allclose(part, whole[shape.pidx[:8]], atol=1e-6)


def test_compare_two_results_of_a_benchmark(tmp_path):
    data = _pcpnet_folder(tmp_path)
    res = run("benchmark", data, "--method", "pca", "--method", "jet", "-k", "12",
              "--max-queries", "40", "--json", tmp_path / "r.json", "--quiet")
    assert res.exit_code == 0, res.output
    import json
    pca, jet = json.loads((tmp_path / "r.json").read_text())
    res = run("compare", tmp_path / "r.json", tmp_path / "r.json", "--method", "pca",
              "--method", "jet", "--resamples", "200")
    assert res.exit_code == 0, res.output
    rows = {line.split(" | ")[0].lstrip("| "): line for line in res.output.splitlines()}
    assert rows["r.json: pca"].startswith(f"| r.json: pca | {pca['table']['None']:.2f} |")
    diff = jet["table"]["Avg"] - pca["table"]["Avg"]
    assert rows["difference"].endswith(f" | {round(diff, 2) + 0.0:+.2f} |")
    assert "95 % interval" in rows and "clouds of" in res.output
    # A file of two results needs --method; an unknown one is named.
    res = run("compare", tmp_path / "r.json", tmp_path / "r.json")
    assert res.exit_code == 1 and "r.json: holds several results (pca, jet)" in res.output
    res = run("compare", tmp_path / "r.json", tmp_path / "r.json", "--method", "nope")
    assert res.exit_code == 1 and "no result 'nope' (it holds pca, jet)" in res.output
    (tmp_path / "bad.json").write_text("[1, 2]")
    res = run("compare", tmp_path / "r.json", tmp_path / "bad.json", "--method", "pca")
    assert res.exit_code == 1 and "bad.json: not a `pcnormal benchmark --json` file" in res.output


def test_benchmark_errors_let_compare_resample_queries(tmp_path):
    data = _pcpnet_folder(tmp_path)
    res = run("benchmark", data, "--method", "pca", "--method", "jet", "-k", "12",
              "--max-queries", "40", "--json", tmp_path / "e.json", "--errors", "--quiet")
    assert res.exit_code == 0, res.output
    import json
    pca, jet = json.loads((tmp_path / "e.json").read_text())
    for shape in pca["shapes"]:
        errors = np.asarray(shape["errors"])
        assert len(errors) == shape["n_queries"] == 40
        assert np.sqrt(np.mean(errors ** 2)) == pytest.approx(shape["rmse"], abs=1e-3)
    res = run("compare", tmp_path / "e.json", tmp_path / "e.json", "--method", "pca",
              "--method", "jet", "--resamples", "200")
    assert res.exit_code == 0, res.output
    assert "bootstrap over shapes and the query points of each cloud" in res.output
    # A shorter run pairs with the longer one on its first queries: the same points, so PCA
    # against itself differs by exactly nothing (without the pairing, by 40 against 15 queries).
    res = run("benchmark", data, "--method", "pca", "-k", "12", "--max-queries", "15",
              "--json", tmp_path / "short.json", "--errors", "--quiet")
    assert res.exit_code == 0, res.output
    res = run("compare", tmp_path / "e.json", tmp_path / "short.json", "--method", "pca",
              "--resamples", "200")
    assert res.exit_code == 0, res.output
    assert "are compared on the first queries both measured (at least 15;" in res.output
    assert "different query counts in the two files" not in res.output
    diff = next(line for line in res.output.splitlines() if line.startswith("| difference"))
    assert set(diff.strip("| ").split(" | ")[1:]) == {"+0.00"}
    res = run("benchmark", data, "--method", "pca", "--max-queries", "4", "--errors")
    assert res.exit_code == 2 and "give --json too" in res.output


def test_benchmark_missing_list(tmp_path):
    res = run("benchmark", tmp_path, "--list", "nope.txt")
    assert res.exit_code == 1 and "nope.txt" in res.output


def test_several_inputs_into_a_folder_or_beside_each(tmp_path):
    a, gt_a = sphere(1500, seed=2)
    b, gt_b = sphere(1200, seed=3)
    (tmp_path / "x").mkdir()
    pa = write_xyz(tmp_path / "x" / "a.xyz", a)
    pb = write_xyz(tmp_path / "b.xyz", 2.0 * b)
    res = run("estimate", pa, pb, "--method", "pca", "-k", "20", "--orient", "mst",
              "-o", tmp_path / "out", "--quiet")
    assert res.exit_code == 1 and "out: output folder does not exist" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()
    (tmp_path / "out").mkdir()
    res = run("estimate", pa, pb, "--method", "pca", "-k", "20", "--orient", "mst",
              "-o", tmp_path / "out", "--quiet")
    assert res.exit_code == 0, res.output
    for name, gt in (("a_normals.xyz", gt_a), ("b_normals.xyz", gt_b)):
        n = io.read(tmp_path / "out" / name).normals
        assert len(n) == len(gt) and (np.einsum("ij,ij->i", n, gt) > 0.99).all()
    res = run("estimate", pa, pb, "--method", "pca", "--quiet")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "x" / "a_normals.xyz").is_file() and (tmp_path / "b_normals.xyz").is_file()


def test_a_cloud_with_no_surface_is_warned_of(tmp_path):
    t = np.linspace(0, 1, 50)[:, None]
    clouds = {"line": np.hstack([t, 2 * t, 3 - t]), "dot": np.ones((5, 3)),
              "plane": np.hstack([t, t ** 2, 0 * t])}
    for name, points in clouds.items():
        res = run("estimate", write_xyz(tmp_path / f"{name}.xyz", points), "--method", "pca",
                  "-k", "10")
        assert res.exit_code == 0, res.output
        warned = [x for x in res.stderr.splitlines() if "no surface" in x]
        if name == "plane":                         # a curve in a plane: a surface, locally
            assert warned == []
        else:
            where = "on one line" if name == "line" else "at one position"
            assert len(warned) == 1 and f"every point lies {where}" in warned[0]
    res = run("estimate", tmp_path / "line.xyz", "--method", "pca", "--quiet", "-o",
              tmp_path / "q.xyz")
    assert res.exit_code == 0 and res.output == ""


def test_one_input_into_an_existing_folder(tmp_path):
    points, gt = sphere(800, seed=4)
    src = write_xyz(tmp_path / "a.xyz", points)
    (tmp_path / "out").mkdir()
    res = run("estimate", src, "--method", "pca", "-k", "20", "-o", tmp_path / "out", "--quiet")
    assert res.exit_code == 0, res.output
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["a_normals.xyz"]
    assert len(io.read(tmp_path / "out" / "a_normals.xyz")) == 800
    res = run("estimate", src, "--method", "pca", "-o", f"{tmp_path / 'none'}/", "--quiet")
    assert res.exit_code == 1 and "output folder does not exist" in res.stderr
    assert not (tmp_path / "none").exists()
    res = run("estimate", "-", "--input-format", "xyz", "--method", "pca", "-o",
              tmp_path / "out", input=src.read_text())
    assert res.exit_code == 1 and "needs an output file name" in res.stderr


def test_several_inputs_are_checked_before_any_work(tmp_path):
    pa = write_xyz(tmp_path / "a.xyz", sphere(500, seed=4)[0])
    pb = write_xyz(tmp_path / "b.xyz", sphere(500, seed=5)[0])
    (tmp_path / "b_normals.xyz").write_text("keep me\n")
    res = run("estimate", pa, pb, "--method", "pca", "--quiet")
    assert res.exit_code == 1 and "b_normals.xyz: already exists" in res.stderr
    assert not (tmp_path / "a_normals.xyz").exists()          # nothing was computed
    assert (tmp_path / "b_normals.xyz").read_text() == "keep me\n"
    (tmp_path / "sub").mkdir()
    same = write_xyz(tmp_path / "sub" / "a.xyz", sphere(500, seed=6)[0])
    (tmp_path / "o").mkdir()
    (tmp_path / "o2").mkdir()
    res = run("estimate", pa, same, "--method", "pca", "-o", tmp_path / "o", "--quiet")
    assert res.exit_code == 1 and "same output" in res.stderr
    res = run("estimate", pa, pb, "--method", "pca", "-o", pb, "--quiet")
    assert res.exit_code == 1 and "must be a folder" in res.stderr
    for extra, message in ((["-o", "-", "--format", "xyz"], "stdout"),
                           (["--query-indices", pa], "single INPUT")):
        res = run("estimate", pa, pb, "--method", "pca", *extra, "--quiet")
        assert res.exit_code == 2 and message in res.stderr
    # A bad second file stops the batch with its name; the first output is complete.
    bad = tmp_path / "bad.xyz"
    bad.write_text("1 2\n")
    res = run("estimate", pa, bad, "--method", "pca", "-o", tmp_path / "o2", "--quiet")
    assert res.exit_code == 1 and "bad.xyz" in res.stderr
    assert len(io.read(tmp_path / "o2" / "a_normals.xyz").normals) == 500
    assert not (tmp_path / "o2" / "bad_normals.xyz").exists()


def test_several_inputs_refuse_a_file_name_for_the_folder(tmp_path):
    pa = write_xyz(tmp_path / "a.xyz", sphere(300, seed=7)[0])
    pb = write_xyz(tmp_path / "b.xyz", sphere(300, seed=8)[0])
    res = run("estimate", pa, pb, "--method", "pca", "-o", tmp_path / "both.ply", "--quiet")
    assert res.exit_code == 1 and "must be a folder" in res.stderr
    assert not (tmp_path / "both.ply").exists()


def test_cli_choices_match_the_library():
    """The CLI spells some library constants out (so `--help` needs no torch import); they must
    agree."""
    import click

    from pcnormal.estimators.inference import MAX_VIEWS
    from pcnormal.models.config import VARIANTS
    from pcnormal.train import AUGMENTS

    def param(command, name):
        return next(p for p in cli.commands[command].params if p.name == name)

    for command in ("estimate", "benchmark"):
        views = param(command, "views").type
        assert isinstance(views, click.IntRange) and (views.min, views.max) == (1, MAX_VIEWS)
    for command in ("estimate", "benchmark", "train"):
        assert sorted(param(command, "model").type.choices) == sorted(VARIANTS)
    assert sorted(param("train", "augment").type.choices) == sorted(AUGMENTS)
