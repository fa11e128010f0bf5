"""PCPNet-layout reading and writing, mesh sampling and the dev test set (pcnormal.data)."""
from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from pcnormal.data import benchmark as bm, meshes as ms, pcpnet as pp
from pcnormal.errors import InputError
from pcnormal.data.synthetic import sphere


def write_cloud(folder, name, points, normals, pidx=None):
    np.savetxt(folder / f"{name}.xyz", points, fmt="%.6f")
    np.savetxt(folder / f"{name}.normals", normals, fmt="%.6f")
    if pidx is not None:
        np.savetxt(folder / f"{name}.pidx", pidx, fmt="%d")


def sphere_cloud(n, seed=0):
    return sphere(n, radius=0.5, seed=seed)


@pytest.fixture()
def pcpnet_dir(tmp_path):
    p, n = sphere_cloud(300)
    write_cloud(tmp_path, "ball", p, 2.0 * n, pidx=np.arange(0, 300, 3))
    write_cloud(tmp_path, "ball2", p[:200], n[:200])
    (tmp_path / "list.txt").write_text("# a comment\nball\n\n  ball2  \n")
    return tmp_path


# ----------------------------------------------------------------------------------- reading

def test_read_list_skips_blanks_and_comments(pcpnet_dir):
    assert pp.read_list(pcpnet_dir / "list.txt") == ["ball", "ball2"]


def test_load_shape_roundtrip(pcpnet_dir):
    s = pp.load_shape(pcpnet_dir, "ball")
    p, n = sphere_cloud(300)
    assert s.points.dtype == np.float64 and s.points.shape == (300, 3)
    np.testing.assert_allclose(s.points, p, atol=1e-6)
    assert s.normals.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-6)  # rescaled
    np.testing.assert_allclose(s.normals, n, atol=1e-5)
    assert s.pidx.dtype == np.int64 and list(s.pidx[:3]) == [0, 3, 6]
    assert pp.load_shape(pcpnet_dir, "ball2").pidx is None
    assert not s.points.flags.writeable


def test_load_dataset_list_inside_folder_or_path(pcpnet_dir):
    a = pp.load_dataset(pcpnet_dir, "list.txt")
    b = pp.load_dataset(pcpnet_dir, pcpnet_dir / "list.txt")
    assert [s.name for s in a] == [s.name for s in b] == ["ball", "ball2"]


def test_cache_dir_is_used_and_data_folder_untouched(pcpnet_dir, tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    before = sorted(os.listdir(pcpnet_dir))
    pp.set_memory_cache_bytes(0)  # force a real read
    try:
        s1 = pp.load_shape(pcpnet_dir, "ball", cache_dir=cache)
        assert any(f.endswith(".npy") for f in os.listdir(cache))
        s2 = pp.load_shape(pcpnet_dir, "ball", cache_dir=cache)   # from the sidecar
        np.testing.assert_array_equal(s1.points, s2.points)
    finally:
        pp.set_memory_cache_bytes(1 << 30)
    assert sorted(os.listdir(pcpnet_dir)) == before


def test_read_only_folder(pcpnet_dir):
    os.chmod(pcpnet_dir, stat.S_IRUSR | stat.S_IXUSR)
    try:
        assert len(pp.load_shape(pcpnet_dir, "ball2")) == 200
    finally:
        os.chmod(pcpnet_dir, stat.S_IRWXU)


@pytest.mark.parametrize("case, message", [
    ("no_folder", "dataset folder not found"),
    ("no_list", "list file not found"),
    ("empty_list", "names no shapes"),
    ("no_xyz", "ghost.xyz: missing"),
    ("no_normals", "ball.normals: missing"),
    ("count", "99 normals for 100 points"),
    ("nan", "non-finite"),
    ("token", "is not a number"),
    ("columns", "has 2 values, expected 3"),
    ("zero_normal", "zero-length normal"),
    ("pidx_range", "index out of range"),
    ("twice", "listed twice"),
])
def test_bad_datasets_give_clear_errors(tmp_path, case, message):
    p, n = sphere_cloud(100)
    folder = tmp_path / "data"
    folder.mkdir()
    names = "ball\n"
    if case == "no_folder":
        folder = tmp_path / "nowhere"
    elif case == "no_xyz":
        names = "ghost\n"
    elif case == "no_normals":
        np.savetxt(folder / "ball.xyz", p)
    elif case == "count":
        write_cloud(folder, "ball", p, n[:99])
    elif case == "nan":
        p[5, 1] = np.nan
        write_cloud(folder, "ball", p, n)
    elif case == "token":
        write_cloud(folder, "ball", p, n)
        text = (folder / "ball.xyz").read_text().splitlines()
        text[3] = "0.1 abc 0.3"
        (folder / "ball.xyz").write_text("\n".join(text) + "\n")
    elif case == "columns":
        write_cloud(folder, "ball", p, n)
        text = (folder / "ball.normals").read_text().splitlines()
        text[7] = "0.1 0.2"
        (folder / "ball.normals").write_text("\n".join(text) + "\n")
    elif case == "zero_normal":
        n[10] = 0
        write_cloud(folder, "ball", p, n)
    elif case == "pidx_range":
        write_cloud(folder, "ball", p, n, pidx=[0, 100])
    elif case == "twice":
        write_cloud(folder, "ball", p, n)
        names = "ball\nball\n"
    else:
        write_cloud(folder, "ball", p, n)
    if case == "empty_list":
        names = "# nothing\n\n"
    if case != "no_list" and folder.exists():
        (folder / "list.txt").write_text(names)
    with pytest.raises(InputError, match=message):
        pp.load_dataset(folder, "list.txt")


# ----------------------------------------------------------------------------------- meshes

CUBE_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float) * 2.0
CUBE_QUADS = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]


def write_ply(path, vertices, faces):
    from plyfile import PlyData, PlyElement

    v = np.array([tuple(x) for x in vertices], dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    f = np.empty(len(faces), dtype=[("vertex_indices", "O")])
    f["vertex_indices"] = [np.asarray(x, dtype=np.int32) for x in faces]
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(str(path))


def icosphere(levels=2):
    t = (1 + 5 ** 0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
         [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
         [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    v = [np.array(x, float) / np.linalg.norm(x) for x in v]

    def mid(a, b, cache):
        key = (min(a, b), max(a, b))
        if key not in cache:
            m = v[a] + v[b]
            v.append(m / np.linalg.norm(m))
            cache[key] = len(v) - 1
        return cache[key]

    for _ in range(levels):
        cache, nf = {}, []
        for a, b, c in f:
            ab, bc, ca = mid(a, b, cache), mid(b, c, cache), mid(c, a, cache)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        f = nf
    return np.array(v), np.array(f)


@pytest.fixture()
def mesh_dir(tmp_path):
    folder = tmp_path / "meshes"
    folder.mkdir()
    write_ply(folder / "cube.ply", CUBE_V, CUBE_QUADS)           # quads: fanned into triangles
    v, f = icosphere(3)
    write_ply(folder / "ball.ply", v * 3 + 1, f)
    return folder


def test_read_mesh_formats_agree(tmp_path):
    v = CUBE_V
    obj = tmp_path / "c.obj"
    obj.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in v)
                   + "".join("f " + " ".join(str(i + 1) for i in q) + "\n" for q in CUBE_QUADS))
    off = tmp_path / "c.off"
    off.write_text("OFF\n8 6 0\n" + "".join(f"{a} {b} {c}\n" for a, b, c in v)
                   + "".join("4 " + " ".join(map(str, q)) + "\n" for q in CUBE_QUADS))
    write_ply(tmp_path / "c.ply", v, CUBE_QUADS)
    meshes = [ms.read_mesh(tmp_path / f"c.{ext}") for ext in ("ply", "obj", "off")]
    for verts, faces in meshes:
        assert faces.shape == (12, 3)
        np.testing.assert_array_equal(verts, v)
        np.testing.assert_array_equal(faces, meshes[0][1])


def test_cube_normals_stay_sharp_and_sphere_smooth(mesh_dir):
    rng = np.random.default_rng(0)
    v, f = ms.read_mesh(mesh_dir / "cube.ply")
    p, n = ms.MeshSampler(v, f).sample(5000, rng)
    # Every sample's normal is exactly a face's axis, even right at the edges.
    np.testing.assert_allclose(np.abs(n).max(axis=1), 1.0, atol=1e-9)
    axis = np.abs(n).argmax(axis=1)
    on_face = np.abs(np.abs(p[np.arange(len(p)), axis]) - 0.5 / np.sqrt(3)) < 1e-9
    assert on_face.all()  # and the normal's axis is the face the point lies on
    v, f = ms.read_mesh(mesh_dir / "ball.ply")
    p, n = ms.MeshSampler(v, f).sample(5000, rng)
    radial = p / np.linalg.norm(p, axis=1, keepdims=True)
    cos = np.abs(np.einsum("nd,nd->n", n, radial))
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 3.0     # smooth, close to exact


def test_face_agreement_takes_the_nearest_face_of_each_vertex():
    faces = [np.asarray(q) for q in CUBE_QUADS]           # quads: fanned into triangles
    axis = np.sign(CUBE_V - 1.0) * np.array([1.0, 0, 0])  # each corner's own x face, outward
    np.testing.assert_allclose(ms.face_agreement(CUBE_V, faces, axis), 0.0, atol=1e-6)
    np.testing.assert_allclose(ms.face_agreement(CUBE_V, faces, -axis), 0.0, atol=1e-6)
    tilt = np.radians(10.0)                               # 10 deg from x towards z: 80 from z
    turned = np.tile([np.cos(tilt), 0.0, np.sin(tilt)], (8, 1))
    np.testing.assert_allclose(ms.face_agreement(CUBE_V, faces, turned), 10.0, atol=1e-6)
    diagonal = np.tile([1.0, 1.0, 1.0], (8, 1)) / np.sqrt(3)
    np.testing.assert_allclose(ms.face_agreement(CUBE_V, faces, diagonal),
                               np.degrees(np.arccos(1 / np.sqrt(3))), atol=1e-6)
    # a lone vertex, a face naming a vertex that is not there and a degenerate one count nowhere
    more = np.vstack([CUBE_V, [[5.0, 5.0, 5.0]]])
    broken = faces + [np.array([0, 1, 99]), np.array([8, 8, 8])]
    got = ms.face_agreement(more, broken, np.vstack([turned, [[0.0, 0.0, 1.0]]]))
    np.testing.assert_allclose(got, 10.0, atol=1e-6)
    assert len(got) == 8 and len(ms.face_agreement(CUBE_V, [], axis)) == 0


def test_make_dataset_layout(mesh_dir, tmp_path):
    out = tmp_path / "out"
    calls = []
    names = ms.make_dataset(mesh_dir, out, points=3000, seed=1, density_variants=True,
                            progress=calls.append)
    assert calls == [1, 1]
    base = ["ball", "ball_noise_white_1.00e-02", "ball_noise_white_5.00e-02",
            "ball_noise_white_1.00e-01", "ball_ddist_minmax", "ball_ddist_minmax_layers"]
    assert names[:6] == base and len(names) == 12
    assert pp.read_list(out / "trainingset_all.txt") == names
    assert pp.read_list(out / "trainingset_no_noise.txt") == ["ball", "cube"]
    assert len(pp.read_list(out / "trainingset_whitenoise.txt")) == 8
    shapes = {s.name: s for s in pp.load_dataset(out, "trainingset_all.txt", require_pidx=True)}
    clean = shapes["ball"]
    assert len(clean) == 3000 and len(np.unique(clean.pidx)) == 3000  # min(5000, P)
    lo, hi = clean.points.min(0), clean.points.max(0)
    assert abs(np.linalg.norm(hi - lo) - 1.0) < 0.02 and np.abs((lo + hi) / 2).max() < 0.01
    for suffix, sigma in pp.NOISE_LEVELS:
        noisy = shapes["ball" + suffix]
        np.testing.assert_array_equal(noisy.normals, clean.normals)
        assert abs(np.std(noisy.points - clean.points) / sigma - 1.0) < 0.05
    for suffix, _ in pp.DENSITY_VARIANTS:
        assert len(shapes["ball" + suffix]) == 3000
    import json
    manifest = json.loads((out / "make_dataset.json").read_text())
    assert manifest["shapes"]["ball"]["centre"] == pytest.approx([1, 1, 1], abs=1e-9)
    assert manifest["shapes"]["ball"]["diagonal"] == pytest.approx(6 * np.sqrt(3), rel=1e-3)


def test_density_gradient_is_a_gradient(mesh_dir):
    v, f = ms.read_mesh(mesh_dir / "ball.ply")
    sampler = ms.MeshSampler(v, f)
    rng = np.random.default_rng(3)
    p, _ = sampler.sample_density(20000, "gradient", rng)
    uniform, _ = sampler.sample(20000, np.random.default_rng(4))
    # Somewhere along an axis the density is far from uniform: compare octant-ish halves.
    best = max(abs(np.mean(p @ d > 0) - np.mean(uniform @ d > 0))
               for d in np.eye(3).tolist() + (-np.eye(3)).tolist())
    assert best > 0.1


def test_make_dataset_deterministic_and_variant_independent(mesh_dir, tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    ms.make_dataset(mesh_dir, a, points=500, seed=7)
    ms.make_dataset(mesh_dir, b, points=500, seed=7, density_variants=True)
    ms.make_dataset(mesh_dir, c, points=500, seed=8)
    for name in ("cube.xyz", "cube_noise_white_1.00e-01.xyz", "ball.normals", "ball.pidx"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    assert (a / "cube.xyz").read_bytes() != (c / "cube.xyz").read_bytes()
    mem = {s.name: s for s in ms.sample_mesh_shapes(mesh_dir, points=500, seed=7)}
    np.testing.assert_allclose(mem["cube"].points, pp.load_shape(a, "cube").points, atol=6e-7)


def test_make_dataset_errors(tmp_path):
    with pytest.raises(InputError, match="mesh folder not found"):
        ms.make_dataset(tmp_path / "none", tmp_path / "out")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("hi")
    with pytest.raises(InputError, match="no .ply, .obj or .off meshes"):
        ms.make_dataset(empty, tmp_path / "out")
    cloud = tmp_path / "cloud"
    cloud.mkdir()
    from plyfile import PlyData, PlyElement
    v = np.array([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0)], dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    PlyData([PlyElement.describe(v, "vertex")]).write(str(cloud / "pts.ply"))
    with pytest.raises(InputError, match="pts.ply: mesh has no faces"):
        ms.make_dataset(cloud, tmp_path / "out")
    bad = tmp_path / "bad"
    bad.mkdir()
    write_ply(bad / "tri.ply", CUBE_V[:3], [[0, 1, 7]])
    with pytest.raises(InputError, match="vertex that does not exist"):
        ms.make_dataset(bad, tmp_path / "out")


def test_stretched_copy_is_a_new_shape_with_exact_normals(mesh_dir, tmp_path):
    """A stretched ball is an ellipsoid: its clouds carry the ellipsoid's normals, not the
    ball's radial ones, and the unstretched clouds are the same with or without copies."""
    out, plain = tmp_path / "out", tmp_path / "plain"
    calls = []
    names = ms.make_dataset(mesh_dir, out, points=4000, seed=2, stretched_copies=2,
                            max_stretch=2.0, progress=calls.append)
    ms.make_dataset(mesh_dir, plain, points=4000, seed=2)
    assert calls == [1] * 6                                   # 2 meshes x (itself + 2 copies)
    assert names[:8] == ["ball", "ball_noise_white_1.00e-02", "ball_noise_white_5.00e-02",
                         "ball_noise_white_1.00e-01", "ball_stretch1",
                         "ball_stretch1_noise_white_1.00e-02", "ball_stretch1_noise_white_5.00e-02",
                         "ball_stretch1_noise_white_1.00e-01"]
    assert len(names) == 24
    assert pp.read_list(out / "trainingset_no_noise.txt") == [
        "ball", "ball_stretch1", "ball_stretch2", "cube", "cube_stretch1", "cube_stretch2"]
    for name in ("ball.xyz", "cube_noise_white_1.00e-01.xyz", "ball.normals"):
        assert (out / name).read_bytes() == (plain / name).read_bytes()
    import json
    manifest = json.loads((out / "make_dataset.json").read_text())
    assert manifest["stretched_copies"] == 2 and manifest["max_stretch"] == 2.0
    a1 = np.array(manifest["shapes"]["ball_stretch1"]["stretch"])
    a2 = np.array(manifest["shapes"]["ball_stretch2"]["stretch"])
    assert not np.allclose(a1, a2)
    for a in (a1, a2):
        np.testing.assert_allclose(a, a.T)
        assert np.all(np.linalg.eigvalsh(a) >= 0.5 - 1e-12) and np.all(np.linalg.eigvalsh(a) <= 2.0)
    info = manifest["shapes"]["ball_stretch1"]
    s = pp.load_shape(out, "ball_stretch1")
    # The ball is 3 u + 1 (|u| = 1); stretched, w = A (3 u + 1); w = p * diagonal + centre.
    w = s.points * info["diagonal"] + np.array(info["centre"])
    inv = np.linalg.inv(a1)
    exact = (inv @ (w @ inv.T - 1.0).T).T                     # gradient of |A^-1 w - 1|^2
    exact /= np.linalg.norm(exact, axis=1, keepdims=True)

    def worst(n):
        return np.degrees(np.arccos(np.clip(np.abs(np.einsum("nd,nd->n", n, exact)), 0, 1))).max()

    assert worst(s.normals) < 3.0
    centre = (a1 @ np.ones(3) - np.array(info["centre"])) / info["diagonal"]
    radial = s.points - centre
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert worst(radial) > 5.0                                # so the check above can fail
    mem = {x.name: x for x in ms.sample_mesh_shapes(mesh_dir, points=4000, seed=2,
                                                    stretched_copies=2, max_stretch=2.0)}
    assert sorted(mem) == sorted(names)
    np.testing.assert_allclose(mem["cube_stretch2"].points,
                               pp.load_shape(out, "cube_stretch2").points, atol=6e-7)


def test_stretched_copies_errors(mesh_dir, tmp_path):
    with pytest.raises(InputError, match="largest stretch must be >= 1"):
        ms.make_dataset(mesh_dir, tmp_path / "a", points=100, stretched_copies=1, max_stretch=0.5)
    with pytest.raises(InputError, match="stretched copies must be an integer >= 0"):
        ms.sample_mesh_shapes(mesh_dir, points=100, stretched_copies=-1)
    assert not (tmp_path / "a").exists()


# --------------------------------------------------------------------------------- benchmark

BENCH_SUFFIXES = ["", "_noise_white_1.00e-02", "_noise_white_5.00e-02", "_noise_white_1.00e-01",
                  "_ddist_minmax", "_ddist_minmax_layers"]
BENCH_LISTS = ["testset_all.txt", "testset_high_noise.txt", "testset_low_noise.txt",
               "testset_med_noise.txt", "testset_no_noise.txt", "testset_vardensity_gradient.txt",
               "testset_vardensity_striped.txt"]


def run_make_dataset(*args):
    from click.testing import CliRunner

    from pcnormal.cli.main import cli

    return CliRunner().invoke(cli, ["make-dataset", *map(str, args)], catch_exceptions=False)


@pytest.fixture()
def bench_meshes(tmp_path):
    """Triangle meshes the lab's make_benchmark.py reads too: a cube (with a face that repeats a
    vertex and a vertex no face uses, both of which the benchmark keeps) and a ball."""
    folder = tmp_path / "bench_meshes"
    folder.mkdir()
    tris = [[q[0], q[i], q[i + 1]] for q in CUBE_QUADS for i in (1, 2)] + [[0, 0, 1]]
    write_ply(folder / "tri.ply", np.vstack([CUBE_V, [[2.5, 2.5, 2.5]]]), tris)
    v, f = icosphere(2)
    write_ply(folder / "ball.ply", v * 3 + 1, f)
    return folder


def folder_digest(folder):
    import hashlib

    h = hashlib.sha1()
    for path in sorted(folder.iterdir()):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


# What the lab's builder writes for bench_meshes: ``python make_benchmark.py --meshes MESHES
# --analytic --out OUT --seed 1 --points 1500`` (numpy 2.4), every file's name and bytes.  The
# README's dev benchmark is that script's output, so a change here means it cannot be rebuilt.
LAB_DIGEST = "09061aa389d0e36b3a81fec6cfc49a924b24cb2e"


def test_benchmark_is_the_lab_builders_byte_for_byte(bench_meshes, tmp_path):
    out = tmp_path / "bench"
    res = run_make_dataset(bench_meshes, out, "--benchmark", "--analytic", "--seed", 1,
                           "--points", 1500, "-q")
    assert res.exit_code == 0, res.output
    shapes = ["ball", "tri"] + list(bm.ANALYTIC_SHAPES)
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [n + s + e for n in shapes for s in BENCH_SUFFIXES for e in (".xyz", ".normals", ".pidx")]
        + BENCH_LISTS)
    assert folder_digest(out) == LAB_DIGEST


def test_benchmark_layout_lists_pidx_noise_and_density(bench_meshes, tmp_path):
    out = tmp_path / "bench"
    names = bm.make_benchmark(out, bench_meshes, points=6000, seed=3)
    assert names == [m + s for m in ("ball", "tri") for s in BENCH_SUFFIXES]
    assert pp.read_list(out / "testset_no_noise.txt") == ["ball", "tri"]
    assert pp.read_list(out / "testset_low_noise.txt") == ["ball_noise_white_1.00e-02",
                                                           "tri_noise_white_1.00e-02"]
    assert pp.read_list(out / "testset_vardensity_striped.txt") == [
        "ball_ddist_minmax_layers", "tri_ddist_minmax_layers"]
    assert pp.read_list(out / "testset_all.txt") == [m + s for s in BENCH_SUFFIXES
                                                     for m in ("ball", "tri")]
    shapes = {s.name: s for s in pp.load_dataset(out, "testset_all.txt", require_pidx=True)}
    for name, shape in shapes.items():
        assert len(shape.pidx) == min(5000, len(shape)) == len(np.unique(shape.pidx))
        assert shape.pidx.min() >= 0 and shape.pidx.max() < len(shape)
        assert np.all(np.diff(shape.pidx) > 0)
    for mesh in ("ball", "tri"):
        clean = shapes[mesh]
        assert len(clean) == 6000
        lo, hi = clean.points.min(0), clean.points.max(0)      # its own sample's unit box
        assert abs(np.linalg.norm(hi - lo) - 1.0) < 2e-6 and np.abs(lo + hi).max() < 2e-6
        for suffix, sigma in pp.NOISE_LEVELS:
            noisy = shapes[mesh + suffix]
            np.testing.assert_array_equal(noisy.normals, clean.normals)
            assert abs(np.std(noisy.points - clean.points) / sigma - 1.0) < 0.05
        # a density copy keeps a subset of the clean cloud's lines, in order
        lines = (out / f"{mesh}.xyz").read_text().splitlines()
        nlines = (out / f"{mesh}.normals").read_text().splitlines()
        for suffix, _ in pp.DENSITY_VARIANTS:
            kept = (out / f"{mesh}{suffix}.xyz").read_text().splitlines()
            assert 0.4 * 6000 < len(kept) < 0.75 * 6000
            where = {line: i for i, line in enumerate(lines)}
            idx = np.array([where[line] for line in kept])
            assert np.all(np.diff(idx) > 0)
            assert [nlines[i] for i in idx] == (
                out / f"{mesh}{suffix}.normals").read_text().splitlines()
    # the cube's normals stay sharp: each is a face axis
    np.testing.assert_allclose(np.abs(shapes["tri"].normals).max(axis=1), 1.0, atol=1e-6)


def test_density_keep_follows_the_profile():
    x = np.linspace(0.0, 1.0, 200_001)
    line = np.stack([x, 2 * x, -x], axis=1)          # t along any axis is x or 1 - x
    for kind, profile in (("gradient", lambda t: 1 - 0.9 * t),
                          ("striped", lambda t: np.where(np.floor(t * 10) % 2 == 0, 1, 0.15))):
        keep = bm._density_keep(line, kind, np.random.default_rng(0))
        bins = np.minimum((x * 20).astype(int), 19)
        rate = np.bincount(bins, weights=keep) / np.bincount(bins)
        centre = (np.arange(20) + 0.5) / 20
        expect = profile(centre)
        assert (np.abs(rate - expect).max() < 0.02
                or np.abs(rate - expect[::-1]).max() < 0.02), (kind, rate.round(2))
    with pytest.raises(ValueError, match="unknown density kind"):
        bm._density_keep(line, "ramp", np.random.default_rng(0))


def test_benchmark_deterministic_and_per_shape(bench_meshes, tmp_path):
    a, b, c, d = (tmp_path / x for x in "abcd")
    for out, seed in ((a, 5), (b, 5), (c, 6)):
        bm.make_benchmark(out, bench_meshes, points=400, seed=seed)
    assert folder_digest(a) == folder_digest(b)
    assert (a / "ball.xyz").read_bytes() != (c / "ball.xyz").read_bytes()
    # a shape's clouds depend on its name and the seed only: not on the other shapes
    (bench_meshes / "tri.ply").unlink()
    bm.make_benchmark(d, bench_meshes, analytic=True, points=400, seed=5)
    for suffix in BENCH_SUFFIXES:
        for ext in (".xyz", ".normals", ".pidx"):
            name = f"ball{suffix}{ext}"
            assert (a / name).read_bytes() == (d / name).read_bytes()


def test_benchmark_corner_normals_match_and_chunking_is_exact(bench_meshes):
    v, f = ms.read_mesh(bench_meshes / "ball.ply")
    v = bm.benchmark_normalise(v)
    area2, cn = bm.benchmark_corner_normals(v, f)
    for slots in (1, 5, 777):
        a, c = bm.benchmark_corner_normals(v, f, max_slots=slots)
        assert np.array_equal(a, area2) and np.array_equal(c, cn)
    a, c = ms.corner_normals(v, f)
    np.testing.assert_allclose(a, area2, rtol=1e-12)
    np.testing.assert_allclose(c, cn, atol=1e-12)
    assert not np.array_equal(cn, np.repeat(c[:, :1], 3, axis=1))   # smooth: corners differ


def test_benchmark_analytic_shapes_have_exact_normals(tmp_path):
    out = tmp_path / "bench"
    calls = []
    names = bm.make_benchmark(out, analytic=True, points=3000, seed=0, progress=calls.append)
    assert calls == [1] * 4 and len(names) == 24
    assert pp.read_list(out / "testset_no_noise.txt") == list(bm.ANALYTIC_SHAPES)
    shapes = {}
    for name in bm.ANALYTIC_SHAPES:
        s = shapes[name] = pp.load_shape(out, name)
        assert len(s) == 3000
        lo, hi = s.points.min(0), s.points.max(0)
        assert abs(np.linalg.norm(hi - lo) - 1.0) < 2e-6 and np.abs(lo + hi).max() < 2e-6
    p = shapes["sphere_analytic"]                         # radial normals
    radial = p.points / np.linalg.norm(p.points, axis=1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", radial, p.normals)), 1, atol=1e-4)
    t = shapes["torus_analytic"]                          # tube centre + r * normal on the ring
    scale = 0.47 / np.abs(t.points[:, :2]).max()          # the sample's box, not the exact one
    ring = t.points * scale - 0.12 * t.normals
    np.testing.assert_allclose(np.linalg.norm(ring[:, :2], axis=1), 0.35, atol=2e-3)
    np.testing.assert_allclose(ring[:, 2], 0, atol=2e-3)
    c = shapes["cylinder_analytic"]                       # rims stay sharp: axis or radial
    cap = np.abs(c.normals[:, 2]) > 0.5
    assert 0.1 < cap.mean() < 0.3                         # 2 pi r^2 / (2 pi r^2 + 2 pi r h)
    np.testing.assert_allclose(np.abs(c.normals[cap, 2]), 1, atol=1e-6)
    np.testing.assert_allclose(c.normals[~cap, 2], 0, atol=1e-6)
    sh = shapes["sheet_analytic"]                         # unit (-dz/dx, -dz/dy, 1)
    x, y = (sh.points[:, :2] / (sh.points[:, :2].max(0) - sh.points[:, :2].min(0))).T
    dzdx = 0.2 * np.cos(2.5 * x) * np.cos(2.5 * y)
    dzdy = -0.2 * np.sin(2.5 * x) * np.sin(2.5 * y)
    expect = np.stack([-dzdx, -dzdy, np.ones_like(x)], axis=1)
    expect /= np.linalg.norm(expect, axis=1, keepdims=True)
    np.testing.assert_allclose(sh.normals, expect, atol=3e-3)
    g = pp.load_shape(out, "sphere_analytic_ddist_minmax")
    assert 0.4 * 3000 < len(g) < 0.75 * 3000
    best = max(abs(np.mean(g.points @ d > 0) - 0.5)
               for d in np.eye(3).tolist() + (-np.eye(3)).tolist())
    assert best > 0.1                                      # a density gradient


def test_benchmark_errors(mesh_dir, tmp_path):
    res = run_make_dataset(mesh_dir, tmp_path / "x", "--analytic")
    assert res.exit_code == 2 and "--analytic applies to --benchmark" in res.output
    res = run_make_dataset(mesh_dir, tmp_path / "x", "--benchmark", "--stretched-copies", 1)
    assert res.exit_code == 2 and "--stretched-copies" in res.output
    with pytest.raises(InputError, match="nothing to build"):
        bm.make_benchmark(tmp_path / "y")
    with pytest.raises(InputError, match="--seed must be >= 0"):
        bm.make_benchmark(tmp_path / "y", mesh_dir, seed=-1)
    clash = tmp_path / "clash"
    clash.mkdir()
    write_ply(clash / "sphere_analytic.ply", CUBE_V, CUBE_QUADS)
    with pytest.raises(InputError, match="name of an analytic shape"):
        bm.make_benchmark(tmp_path / "z", clash, analytic=True)
    # a bad mesh anywhere in the folder stops the build before anything is written
    flat = tmp_path / "flat"
    flat.mkdir()
    write_ply(flat / "a_good.ply", CUBE_V, CUBE_QUADS)
    write_ply(flat / "b_flat.ply", [[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]])
    res = run_make_dataset(flat, tmp_path / "w", "--benchmark")
    assert res.exit_code != 0 and "b_flat.ply: mesh has zero surface area" in res.output
    write_ply(flat / "b_flat.ply", [[1, 1, 1], [1, 1, 1], [1, 1, 1]], [[0, 1, 2]])
    with pytest.raises(InputError, match="b_flat.ply: mesh has zero extent"):
        bm.make_benchmark(tmp_path / "w", flat)
    for folder in "xyzw":
        assert not (tmp_path / folder).exists()
