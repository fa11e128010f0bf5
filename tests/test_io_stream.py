"""Chunked reading and writing (pcnormal.io.stream): chunks() gives exactly io.read's points,
write_like() writes exactly io.write's bytes, in bounded memory, atomically."""
from __future__ import annotations

import os
import tracemalloc

import numpy as np
import plyfile
import pytest

from pcnormal import io as pio
from pcnormal.errors import InputError
from pcnormal.io import formats, stream

laspy = pytest.importorskip("laspy")

N = 60
CENTRE = np.array([512_345.0, 4_012_345.0, 250.0])


def has_lazrs() -> bool:
    try:
        import lazrs  # noqa: F401
    except ImportError:
        return False
    return True


needs_laz = pytest.mark.skipif(not has_lazrs(), reason="LAZ needs lazrs")


def cloud_points(n=N, seed=0):
    rng = np.random.default_rng(seed)
    return CENTRE + rng.normal(size=(n, 3)) * [30.0, 20.0, 5.0]


def file_normals(n=N, seed=1):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def make_las(path, n=N, version="1.2", point_format=3, extra=False, normals=False, seed=0):
    """A LAS/LAZ file (by extension): mm scale, intensity, classification, returns, GPS time,
    colour; with ``extra`` two extra-bytes dimensions, with ``normals`` NormalX/Y/Z."""
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = [0.001, 0.001, 0.001]
    header.offsets = [512_000.0, 4_012_000.0, 0.0]
    las = laspy.LasData(header)
    pts = cloud_points(n, seed)
    las.x, las.y, las.z = pts.T
    las.intensity = (np.arange(n) * 37) % 65_536
    las.classification = np.where(np.arange(n) % 3 == 0, 2, 6)
    las.return_number = 1 + np.arange(n) % 3
    las.number_of_returns = np.full(n, 3)
    las.gps_time = np.linspace(1e5, 1e5 + 10.0, n)
    las.red = (np.arange(n) * 160) % 65_536
    las.green = np.full(n, 1234)
    las.blue = np.full(n, 65_535)
    las.vlrs.append(laspy.VLR(user_id="pcnormal-test", record_id=7, record_data=b"survey 12"))
    if extra:
        las.add_extra_dims([laspy.ExtraBytesParams(name="amplitude", type=np.float32),
                            laspy.ExtraBytesParams(name="label", type=np.uint16)])
        las.amplitude = np.cos(np.arange(n)).astype(np.float32) * 40
        las.label = np.arange(n) % 7
    if normals:
        las.add_extra_dims([laspy.ExtraBytesParams(name=c, type=np.float32)
                            for c in ("NormalX", "NormalY", "NormalZ")])
        for i, c in enumerate(("NormalX", "NormalY", "NormalZ")):
            las[c] = file_normals(n, seed + 5)[:, i].astype(np.float32)
    las.write(str(path))
    return path


def vertex_array(n=N, colour=True, intensity=True, normals=False, xyz_type="f4", seed=0,
                 nan_rows=()):
    fields = [(c, xyz_type) for c in "xyz"]
    if normals:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    if colour:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if intensity:
        fields += [("intensity", "f4")]
    v = np.zeros(n, dtype=fields)
    pts = cloud_points(n, seed) - CENTRE if xyz_type == "f4" else cloud_points(n, seed)
    for i, c in enumerate("xyz"):
        v[c] = pts[:, i]
    if normals:
        for i, c in enumerate(("nx", "ny", "nz")):
            v[c] = file_normals(n, seed + 5)[:, i]
    if colour:
        v["red"], v["green"], v["blue"] = np.arange(n) % 256, 7, 255 - np.arange(n) % 256
    if intensity:
        v["intensity"] = np.arange(n) * 0.5
    for r in nan_rows:
        v["y"][r] = np.nan
    return v


def make_ply(path, vertex, byte_order="<", text=False, faces=None, before=False,
             comments=("made by the stream tests",)):
    """A PLY of ``vertex``; ``faces`` "tri" (triangles) or "mixed" (3 and 4 corners) after it,
    ``before`` a fixed-size "camera" element before it."""
    elements = []
    if before:
        cam = np.array([(1.0, 2.0, 3.0, 7), (4.0, 5.0, 6.0, 8)],
                       dtype=[("px", "f8"), ("py", "f8"), ("pz", "f8"), ("id", "i2")])
        elements.append(plyfile.PlyElement.describe(cam, "camera"))
    elements.append(plyfile.PlyElement.describe(vertex, "vertex", comments=["vertex note"]))
    n = len(vertex)
    if faces:
        rows = []
        for i in range(n - 3):
            corners = [i, i + 1, i + 2] + ([i + 3] if faces == "mixed" and i % 2 else [])
            rows.append((np.array(corners, dtype=np.int32), i % 5))
        face = np.empty(len(rows), dtype=[("vertex_indices", "O"), ("flag", "u1")])
        face[:] = rows
        elements.append(plyfile.PlyElement.describe(face, "face",
                                                    val_types={"vertex_indices": "i4"}))
        tag = np.array([(0.25, 9)], dtype=[("weight", "f4"), ("code", "u4")])
        elements.append(plyfile.PlyElement.describe(tag, "tag"))
    plyfile.PlyData(elements, text=text, byte_order=byte_order, comments=list(comments),
                    obj_info=["stream obj"]).write(str(path))
    return path


def concat(source, rows):
    starts, parts = [], []
    for start, xyz, keep in source.chunks(rows):
        assert xyz.dtype == np.float64 and xyz.flags.c_contiguous and xyz.shape[1] == 3
        assert keep is None
        starts.append(start)
        parts.append(xyz)
    return starts, np.concatenate(parts)


def source_file(kind, tmp_path):
    """A small file of each kind, and whether it streams."""
    if kind == "las":
        return make_las(tmp_path / "a.las", extra=True), True
    if kind == "laz":
        return make_las(tmp_path / "a.laz", version="1.4", point_format=7), True
    if kind == "ply_le":
        return make_ply(tmp_path / "le.ply", vertex_array(xyz_type="f8")), True
    if kind == "ply_be":
        return make_ply(tmp_path / "be.ply", vertex_array(), byte_order=">", before=True), True
    if kind == "ply_face":
        return make_ply(tmp_path / "face.ply", vertex_array(), faces="mixed"), True
    if kind == "ply_ascii":
        return make_ply(tmp_path / "text.ply", vertex_array(), text=True), False
    if kind == "ply_vertex_list":
        v = vertex_array(colour=False)
        w = np.empty(len(v), dtype=v.dtype.descr + [("tags", "O")])
        for name in v.dtype.names:
            w[name] = v[name]
        w["tags"] = [np.arange(i % 3, dtype=np.int32) for i in range(len(v))]
        return make_ply(tmp_path / "vlist.ply", w), False
    cloud = pio.PointCloud(cloud_points(), file_normals())
    path = tmp_path / f"a.{kind}"
    pio.write(cloud, None, path)
    return path, False


KINDS = ["las", pytest.param("laz", marks=needs_laz), "ply_le", "ply_be", "ply_face",
         "ply_ascii", "ply_vertex_list", "xyz", "pcd"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("rows", [1, 7, N + 5])
def test_chunks_equal_read_points(tmp_path, kind, rows):
    path, streams = source_file(kind, tmp_path)
    src = pio.open_source(path)
    assert src.streamable is streams and src.n_rows == N and src.path == path
    assert src.fmt == {"ply_le": "ply", "ply_be": "ply", "ply_face": "ply", "ply_ascii": "ply",
                       "ply_vertex_list": "ply"}.get(kind, kind)
    starts, xyz = concat(src, rows)
    assert starts == list(range(0, N, rows))
    assert np.array_equal(xyz, pio.read(path).points)
    assert np.array_equal(concat(src, rows)[1], xyz)        # a source can be read again


def test_reexports_and_bad_rows(tmp_path):
    assert pio.open_source is stream.open_source and pio.Source is stream.Source
    assert pio.write_like is stream.write_like
    src = pio.open_source(source_file("ply_le", tmp_path)[0])
    for rows in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="rows must be a positive integer"):
            next(src.chunks(rows))


def test_pcd_source_keeps_meta(tmp_path):
    cloud = pio.PointCloud(cloud_points(), None)
    pcd = tmp_path / "v.pcd"
    pio.write(cloud, None, pcd)
    text = pcd.read_bytes().replace(b"VIEWPOINT 0 0 0 1 0 0 0", b"VIEWPOINT 1 2 3 1 0 0 0")
    pcd.write_bytes(text)
    src = pio.open_source(pcd)
    assert not src.streamable
    assert src.meta["pcd_viewpoint"] == pio.read(pcd).meta["pcd_viewpoint"]


def same_bytes_as_write(tmp_path, path, out_name, rows, fmt=None, drop_invalid=False, seed=3,
                        monkeypatch=None):
    """write_like's output and io.write's, compared byte for byte."""
    src = pio.open_source(path, drop_invalid=drop_invalid)
    normals = file_normals(src.n_rows, seed)
    expect, got = tmp_path / ("expect_" + out_name), tmp_path / ("got_" + out_name)
    cloud = pio.read(path, drop_invalid=drop_invalid)
    if drop_invalid:
        normals = normals[np.isfinite(rows_with_nan(path)).all(axis=1)]
    pio.write(cloud, normals, expect, fmt)
    normals = file_normals(src.n_rows, seed)
    calls = []

    def normals_of(a, b):
        calls.append((a, b))
        return normals[a:b]

    def no_whole_read(*args, **kwargs):
        raise AssertionError("read whole")

    if monkeypatch is not None:     # a streamed write: the file is never read whole
        with monkeypatch.context() as m:
            m.setattr(formats, "_read_unchecked", no_whole_read)
            pio.write_like(src, got, fmt, normals_of, rows=rows)
    else:
        pio.write_like(src, got, fmt, normals_of, rows=rows)
    assert calls == [(a, min(a + rows, src.n_rows)) for a in range(0, src.n_rows, rows)]
    assert got.read_bytes() == expect.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    return got


def rows_with_nan(path):
    """Every file row's coordinates, the dropped ones as NaN rows (from chunks' keep masks)."""
    whole = pio.open_source(path, drop_invalid=True)
    rows = np.full((whole.n_rows, 3), np.nan)
    for start, xyz, keep in whole.chunks(11):
        n = len(keep) if keep is not None else len(xyz)
        idx = np.arange(start, start + n) if keep is None else start + np.flatnonzero(keep)
        rows[idx] = xyz
    return rows


LAS_PAIRS = [("a.las", "o.las"), pytest.param("a.laz", "o.laz", marks=needs_laz),
             pytest.param("a.las", "o.laz", marks=needs_laz),
             pytest.param("a.laz", "o.las", marks=needs_laz)]


@pytest.mark.parametrize("src_name, out_name", LAS_PAIRS)
@pytest.mark.parametrize("variant", ["plain_12", "extra_normals_14"])
def test_write_like_las_bytes_equal_io_write(tmp_path, monkeypatch, src_name, out_name, variant):
    if variant == "plain_12":
        path = make_las(tmp_path / src_name)
    else:
        path = make_las(tmp_path / src_name, version="1.4", point_format=7, extra=True,
                        normals=True)
    for rows, block in ((7, 1 << 15), (N, 1 << 15), (7, 3)):    # blocks within a chunk too
        monkeypatch.setattr(stream, "_BLOCK", block)
        got = same_bytes_as_write(tmp_path, path, f"{rows}_{block}_{out_name}", rows,
                                  monkeypatch=monkeypatch)
        back = pio.read(got)
        assert np.allclose(back.normals, file_normals(N, 3), atol=1e-6)


def test_write_like_las_with_evlr(tmp_path, monkeypatch):
    path = make_las(tmp_path / "e.las", version="1.4", point_format=7)
    las = laspy.read(str(path))
    evlr = laspy.VLR(user_id="pcnormal-evlr", record_id=3, record_data=b"x" * 100)
    las.evlrs = laspy.vlrs.vlrlist.VLRList([evlr])
    las.write(str(path))
    got = same_bytes_as_write(tmp_path, path, "e.las", 13, monkeypatch=monkeypatch)
    assert laspy.read(str(got)).evlrs[0].record_data == b"x" * 100


PLY_CASES = {
    "le_colour_intensity": dict(vertex=dict(), ply=dict()),
    "be_existing_normals": dict(vertex=dict(normals=True), ply=dict(byte_order=">")),
    "le_double_faces_before": dict(vertex=dict(xyz_type="f8", normals=True),
                                   ply=dict(faces="tri", before=True)),
    "be_faces": dict(vertex=dict(), ply=dict(byte_order=">", faces="tri", before=True)),
}


@pytest.mark.parametrize("case", sorted(PLY_CASES))
@pytest.mark.parametrize("rows, block", [(7, 1 << 15), (N + 1, 1 << 15), (7, 3)])
def test_write_like_binary_ply_bytes_equal_io_write(tmp_path, monkeypatch, case, rows, block):
    monkeypatch.setattr(stream, "_BLOCK", block)
    spec = PLY_CASES[case]
    path = make_ply(tmp_path / "in.ply", vertex_array(**spec["vertex"]), **spec["ply"])
    got = same_bytes_as_write(tmp_path, path, "out.ply", rows, monkeypatch=monkeypatch)
    back = pio.read(got)
    assert np.allclose(back.normals, file_normals(N, 3), atol=1e-6)
    assert np.array_equal(back.points, pio.read(path).points)


@pytest.mark.parametrize("order", ["<", ">"])
def test_write_like_drop_invalid_ply(tmp_path, monkeypatch, order):
    nan_rows = (0, 8, 9, 30)
    path = make_ply(tmp_path / "nan.ply", vertex_array(nan_rows=nan_rows), byte_order=order,
                    faces="tri", before=True)
    src = pio.open_source(path, drop_invalid=True)
    seen = {}
    for start, xyz, keep in src.chunks(10):
        seen[start] = (len(xyz), None if keep is None else np.flatnonzero(~keep) + start)
    assert seen[0][0] == 7 and list(seen[0][1]) == [0, 8, 9]
    assert seen[30][0] == 9 and list(seen[30][1]) == [30]
    assert seen[10] == (10, None)
    got = same_bytes_as_write(tmp_path, path, "nan_out.ply", 10, drop_invalid=True,
                              monkeypatch=monkeypatch)
    back = plyfile.PlyData.read(str(got))
    assert [e.name for e in back.elements] == ["camera", "vertex", "tag"]   # faces dropped
    assert back["vertex"].count == N - len(nan_rows)
    # the count may come from an earlier full pass of chunks() (no second pass): same bytes
    src2 = pio.open_source(path, drop_invalid=True)
    for _ in src2.chunks(100):
        pass
    again = tmp_path / "again.ply"
    pio.write_like(src2, again, None, lambda a, b: file_normals(N, 3)[a:b], rows=10)
    assert again.read_bytes() == got.read_bytes()


def test_non_finite_without_drop_invalid(tmp_path):
    path = make_ply(tmp_path / "nan.ply", vertex_array(nan_rows=(23, 24)))
    src = pio.open_source(path)                   # the header only: no error yet
    with pytest.raises(InputError) as err:
        list(src.chunks(10))
    msg = str(err.value)
    assert msg.startswith(str(path)) and "first at index 23" in msg and "--drop-invalid" in msg
    out = tmp_path / "out.ply"
    with pytest.raises(InputError, match="first at index 23"):
        pio.write_like(src, out, None, lambda a, b: np.zeros((b - a, 3)), rows=10)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nan.ply"]
    allnan = make_ply(tmp_path / "allnan.ply", vertex_array(n=5, nan_rows=range(5)))
    with pytest.raises(InputError, match="all 5 points have non-finite"):
        list(pio.open_source(allnan, drop_invalid=True).chunks(2))


@pytest.mark.parametrize("kind", ["xyz", "ply_ascii", "ply_vertex_list"])
def test_write_like_falls_back_to_io_write(tmp_path, kind):
    path, _ = source_file(kind, tmp_path)
    ext = "xyz" if kind == "xyz" else "ply"
    same_bytes_as_write(tmp_path, path, f"out.{ext}", 7)


def test_write_like_fallbacks_for_other_outputs_and_mixed_faces(tmp_path):
    mixed = make_ply(tmp_path / "mixed.ply", vertex_array(), faces="mixed")
    same_bytes_as_write(tmp_path, mixed, "mixed_out.ply", 9)      # lists of varying length
    las = make_las(tmp_path / "a.las", extra=True)
    same_bytes_as_write(tmp_path, las, "las_to.ply", 9)
    with pytest.warns(UserWarning):
        same_bytes_as_write(tmp_path, mixed, "ply_to.las", 9)    # LAS drops the list property


def test_drop_invalid_fallback_xyz(tmp_path):
    pts = cloud_points()
    pts[[3, 40]] = np.inf
    path = tmp_path / "inf.xyz"
    path.write_text("\n".join(" ".join(repr(float(v)) for v in p) for p in pts) + "\n")
    src = pio.open_source(path, drop_invalid=True)
    assert not src.streamable and src.n_rows == N
    keeps = [(s, k) for s, _, k in src.chunks(20)]
    assert [s for s, _ in keeps] == [0, 20, 40]
    assert list(np.flatnonzero(~keeps[0][1])) == [3] and keeps[1][1] is None
    same_bytes_as_write(tmp_path, path, "inf_out.xyz", 20, drop_invalid=True)
    with pytest.raises(InputError, match="first at index 3"):
        pio.open_source(path)                     # read whole: io.read's error at once


@pytest.mark.parametrize("kind", ["las", "ply_le"])
def test_no_output_when_normals_of_raises(tmp_path, kind):
    path, _ = source_file(kind, tmp_path)
    src = pio.open_source(path)
    out = tmp_path / ("out" + path.suffix)

    def normals_of(a, b):
        if a >= 14:
            raise RuntimeError("network failed")
        return np.zeros((b - a, 3))

    with pytest.raises(RuntimeError, match="network failed"):
        pio.write_like(src, out, None, normals_of, rows=7)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    with pytest.raises(ValueError, match="shape"):
        pio.write_like(src, out, None, lambda a, b: np.zeros((b - a, 2)), rows=7)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


@pytest.mark.parametrize("kind", ["las", "ply_le", "xyz"])
def test_refuses_input_and_existing_output(tmp_path, kind):
    path, _ = source_file(kind, tmp_path)
    src = pio.open_source(path)
    before = path.read_bytes()
    called = []

    def normals_of(a, b):
        called.append(a)
        return np.zeros((b - a, 3))

    for overwrite in (False, True):
        with pytest.raises(InputError, match="would overwrite the input"):
            pio.write_like(src, path, None, normals_of, overwrite=overwrite)
    assert path.read_bytes() == before
    out = tmp_path / ("exists" + path.suffix)
    out.write_bytes(b"keep me")
    with pytest.raises(InputError, match="already exists"):
        pio.write_like(src, out, None, normals_of)
    assert out.read_bytes() == b"keep me" and called == []         # refused before any work
    pio.write_like(src, out, None, normals_of, overwrite=True)
    assert np.array_equal(pio.read(out).points, pio.read(path).points)


def test_open_source_errors(tmp_path):
    def fails(path, *fragments, **kw):
        with pytest.raises(InputError) as err:
            pio.open_source(path, **kw)
        msg = str(err.value)
        assert msg.startswith(str(path)) and "\n" not in msg
        for fragment in fragments:
            assert fragment in msg
        return msg

    fails(tmp_path / "missing.ply", "no such file")
    (tmp_path / "empty.las").write_bytes(b"")
    fails(tmp_path / "empty.las", "empty file")
    (tmp_path / "a.foo").write_text("1 2 3\n")
    fails(tmp_path / "a.foo", "unknown file format")
    fails(tmp_path / "a.foo", "unknown format", fmt="obj")
    noz = make_ply(tmp_path / "noz.ply", np.zeros(3, dtype=[("x", "f4"), ("y", "f4")]))
    fails(noz, "no z property")
    good = make_ply(tmp_path / "cut.ply", vertex_array())
    data = good.read_bytes()
    good.write_bytes(data[:-40])
    fails(good, "truncated PLY data")
    (tmp_path / "junk.ply").write_bytes(b"not a ply\n")
    fails(tmp_path / "junk.ply", "not a valid PLY file")
    las = make_las(tmp_path / "cut.las")
    las.write_bytes(las.read_bytes()[:-50])
    fails(las, "truncated LAS/LAZ file")
    (tmp_path / "junk.las").write_bytes(b"LASF" + b"\0" * 50)
    fails(tmp_path / "junk.las", "not a readable LAS/LAZ file")
    if has_lazrs():                               # a LAZ cut short fails when read
        laz = make_las(tmp_path / "cut.laz", n=3000)
        laz.write_bytes(laz.read_bytes()[:-4000])
        with pytest.raises(InputError, match="truncated LAS/LAZ file"):
            pio.read(laz)
        with pytest.raises(InputError, match="truncated LAS/LAZ file"):
            list(pio.open_source(laz).chunks(500))


def big_ply(path, n):
    """A binary PLY of n rows: float32 x y z and intensity (16 bytes a row), written fast."""
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n"
              "property float y\nproperty float z\nproperty float intensity\nend_header\n")
    rows = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    t = np.arange(n, dtype=np.float32)
    rows["x"], rows["y"], rows["z"], rows["intensity"] = t * 1e-3, np.sin(t), np.cos(t), t % 97
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        rows.tofile(f)
    return path


def test_streaming_memory_stays_bounded(tmp_path):
    n, rows = 2_000_000, 100_000
    path = big_ply(tmp_path / "big.ply", n)
    size = os.path.getsize(path)
    src = pio.open_source(path)
    assert src.streamable

    tracemalloc.start()
    try:
        total, last = 0, None
        for start, xyz, _ in src.chunks(rows):
            total += len(xyz)
            last = xyz[-1].copy()
        del xyz
        _, peak_read = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        up = np.array([0.0, 0.0, 1.0], dtype=np.float32)
        pio.write_like(src, tmp_path / "out.ply", None,
                       lambda a, b: np.broadcast_to(up, (b - a, 3)).copy(), rows=rows)
        _, peak_write = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    print(f"peak traced: chunks {peak_read / 1e6:.1f} MB, write_like {peak_write / 1e6:.1f} MB, "
          f"file {size / 1e6:.1f} MB")
    assert total == n and np.array_equal(last, [(n - 1) * np.float32(1e-3),
                                                np.sin(np.float32(n - 1)),
                                                np.cos(np.float32(n - 1))])
    assert peak_read < size / 4, (peak_read, size)
    assert peak_write < size / 4, (peak_write, size)
    out = tmp_path / "out.ply"
    assert os.path.getsize(out) > size                       # x y z intensity nx ny nz
    back = np.memmap(out, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                 ("intensity", "<f4"), ("nx", "<f4"), ("ny", "<f4"),
                                 ("nz", "<f4")], mode="r",
                     offset=os.path.getsize(out) - n * 28, shape=(n,))
    assert back["nz"][-1] == 1.0 and back["intensity"][12345] == np.float32(12345 % 97)
    del back


def test_explicit_format_and_fallback_conversion(tmp_path):
    ply = make_ply(tmp_path / "scan.ply", vertex_array())
    odd = tmp_path / "scan.dat"
    odd.write_bytes(ply.read_bytes())
    src = pio.open_source(odd, fmt="ply")
    assert src.streamable and src.fmt == "ply"
    normals = file_normals(N, 4)
    for out_name in ("streamed.ply", "converted.pcd"):      # streamed, then io.read + io.write
        expect, got = tmp_path / ("expect_" + out_name), tmp_path / ("got_" + out_name)
        pio.write(pio.read(odd, fmt="ply"), normals, expect)
        pio.write_like(src, got, None, lambda a, b: normals[a:b], rows=8)
        assert got.read_bytes() == expect.read_bytes()
