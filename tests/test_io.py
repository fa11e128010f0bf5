"""Tests for pcnormal.io: every reader/writer round trip, property preservation, precision far
from the origin, stdin/stdout, atomic writes, query indices and every kind of bad input."""

from __future__ import annotations

import io
import os
import struct
import sys
from pathlib import Path

import numpy as np
import plyfile
import pytest

from pcnormal import io as pio
from pcnormal.errors import InputError

RNG_SEED = 1234
P = 40


# --------------------------------------------------------------------------------------------
# helpers: build input files independently of pcnormal.io's writers
# --------------------------------------------------------------------------------------------


def rng():
    return np.random.default_rng(RNG_SEED)


def unit(v):
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def ply_vertices(n=P, xyz_type="f4"):
    r = rng()
    v = np.empty(n, dtype=[("x", xyz_type), ("y", xyz_type), ("z", xyz_type),
                           ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                           ("intensity", "f4"), ("label", "i4")])
    xyz = r.normal(size=(n, 3))
    for i, c in enumerate("xyz"):
        v[c] = xyz[:, i]
    for c in ("red", "green", "blue"):
        v[c] = r.integers(0, 256, n)
    v["intensity"] = r.random(n)
    v["label"] = r.integers(-3, 100, n)
    return v


def ply_faces():
    f = np.empty(3, dtype=[("vertex_indices", "O")])
    f["vertex_indices"] = [np.array(t, dtype="i4") for t in ([0, 1, 2], [2, 3, 4], [4, 5, 6, 7])]
    return f


def make_ply(path, vertices, *, text=False, byte_order="<", faces=True, comments=("made here",),
             extra_elements=()):
    elements = [plyfile.PlyElement.describe(vertices, "vertex")]
    if faces:
        elements.append(plyfile.PlyElement.describe(ply_faces(), "face",
                                                    val_types={"vertex_indices": "i4"}))
    elements.extend(extra_elements)
    plyfile.PlyData(elements, text=text, byte_order=byte_order,
                    comments=list(comments), obj_info=["pcnormal test"]).write(str(path))
    return path


PCD_FIELDS = [  # name, TYPE, SIZE, COUNT
    ("x", "F", 4, 1), ("y", "F", 4, 1), ("z", "F", 4, 1),
    ("rgb", "F", 4, 1), ("intensity", "F", 4, 1), ("hist", "U", 2, 3),
]
_NP = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4",
       ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4"}


def pcd_dtype(fields):
    return np.dtype([(n, _NP[(t, s)]) if c == 1 else (n, _NP[(t, s)], (c,))
                     for n, t, s, c in fields])


def pcd_points(n=P, fields=PCD_FIELDS):
    r = rng()
    arr = np.zeros(n, dtype=pcd_dtype(fields))
    xyz = r.normal(size=(n, 3))
    for i, c in enumerate("xyz"):
        arr[c] = xyz[:, i]
    names = arr.dtype.names
    if "rgb" in names:
        colours = r.integers(0, 256, (n, 3)).astype(np.uint32)
        # PCL's PointXYZRGB stores alpha 255 in the top byte of the packed float
        bits = (np.uint32(255) << 24) | (colours[:, 0] << 16) | (colours[:, 1] << 8) | colours[:, 2]
        arr["rgb"] = bits.view(np.float32)
    if "intensity" in names:
        arr["intensity"] = r.random(n)
    if "hist" in names:
        arr["hist"] = r.integers(0, 60000, (n, 3))
    for c in ("normal_x", "normal_y", "normal_z"):
        if c in names:
            arr[c] = r.normal(size=n)
    return arr


def lzf_literals(raw: bytes) -> bytes:
    """The trivial LZF encoding: literal runs only (obviously correct, no back references)."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def lzf_compress(raw: bytes) -> bytes:
    """A small greedy LZF compressor (test-only) producing literals and back references."""
    out, lit = bytearray(), bytearray()
    table: dict = {}
    i, n = 0, len(raw)

    def flush():
        for j in range(0, len(lit), 32):
            chunk = lit[j:j + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        lit.clear()

    while i < n:
        length = 0
        if i + 3 <= n:
            key = raw[i:i + 3]
            cand = table.get(key)
            table[key] = i
            if cand is not None and i - cand - 1 < 8192:
                limit = min(264, n - i)
                while length < limit and raw[cand + length] == raw[i + length]:
                    length += 1
                off = i - cand - 1
        if length >= 3:
            flush()
            code = length - 2
            if code < 7:
                out.append((code << 5) | (off >> 8))
            else:
                out.append((7 << 5) | (off >> 8))
                out.append(code - 7)
            out.append(off & 0xFF)
            i += length
        else:
            lit.append(raw[i])
            i += 1
    flush()
    return bytes(out)


def make_pcd(path, arr, fields=PCD_FIELDS, encoding="binary", *, width=None, height=1,
             points=None, compressor=lzf_compress, truncate=0):
    n = len(arr)
    width = n if width is None else width
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(f[0] for f in fields)}\n"
        f"SIZE {' '.join(str(f[2]) for f in fields)}\n"
        f"TYPE {' '.join(f[1] for f in fields)}\n"
        f"COUNT {' '.join(str(f[3]) for f in fields)}\n"
        f"WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n if points is None else points}\nDATA {encoding}\n"
    ).encode()
    if encoding == "binary":
        body = arr.tobytes()
    elif encoding == "binary_compressed":
        raw = b"".join(np.ascontiguousarray(arr[name]).tobytes() for name in arr.dtype.names)
        comp = compressor(raw)
        body = struct.pack("<II", len(comp), len(raw)) + comp
    else:
        rows = []
        for rec in arr:
            tokens = []
            for name, _, _, count in fields:
                value = rec[name]
                if name == "rgb":
                    tokens.append(str(int(np.float32(value).view(np.uint32))))
                elif count > 1:
                    tokens.extend(str(int(v)) for v in value)
                else:
                    tokens.append(repr(float(value)))
            rows.append(" ".join(tokens))
        body = ("\n".join(rows) + "\n").encode()
    if truncate:
        body = body[:-truncate]
    path.write_bytes(header + body)
    return path


def write_xyz(path, points, normals=None, sep=" "):
    rows = points if normals is None else np.hstack([points, normals])
    path.write_text("\n".join(sep.join(repr(float(v)) for v in r) for r in rows) + "\n")
    return path


def raw_bytes(a):
    """The bytes of an array (compares packed colours bit for bit, NaN patterns included)."""
    return np.frombuffer(np.ascontiguousarray(a).tobytes(), dtype=np.uint8)


def assert_input_error(excinfo, name, *fragments):
    msg = str(excinfo.value)
    assert "\n" not in msg
    assert msg.startswith(str(name)), msg
    for frag in fragments:
        assert frag in msg, msg


def expect_error(call, name, *fragments):
    with pytest.raises(InputError) as excinfo:
        call()
    assert_input_error(excinfo, name, *fragments)
    return str(excinfo.value)


# --------------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------------

PLY_ENCODINGS = {"ascii": (True, "="), "binary_le": (False, "<"), "binary_be": (False, ">")}


@pytest.mark.parametrize("encoding", sorted(PLY_ENCODINGS))
@pytest.mark.parametrize("binary_out", [True, False])
def test_ply_round_trip_keeps_every_property(tmp_path, encoding, binary_out):
    text, order = PLY_ENCODINGS[encoding]
    v = ply_vertices()
    src = make_ply(tmp_path / "scan.ply", v, text=text, byte_order=order)
    cloud = pio.read(src)
    assert len(cloud) == P and cloud.fmt == "ply" and cloud.normals is None
    assert cloud.points.dtype == np.float64
    np.testing.assert_array_equal(cloud.points, np.column_stack([v[c] for c in "xyz"]))

    normals = unit(rng().normal(size=(P, 3)))
    out = tmp_path / "out.ply"
    pio.write(cloud, normals, out, binary=binary_out)
    ply = plyfile.PlyData.read(str(out))
    assert ply.text == (not binary_out)
    if binary_out:
        assert ply.byte_order == "<"
    vertex = ply["vertex"]
    assert [p.name for p in vertex.properties] == list(v.dtype.names) + ["nx", "ny", "nz"]
    for name in v.dtype.names:
        assert vertex.data.dtype[name].newbyteorder("=") == v.dtype[name]
        np.testing.assert_array_equal(vertex.data[name], v[name])
    for i, c in enumerate(("nx", "ny", "nz")):
        assert vertex.data.dtype[c].kind == "f" and vertex.data.dtype[c].itemsize == 4
        np.testing.assert_array_equal(vertex.data[c], normals[:, i].astype(np.float32))
    faces = ply["face"].data["vertex_indices"]
    assert [list(f) for f in faces] == [list(f) for f in ply_faces()["vertex_indices"]]
    assert ply.comments == ["made here"] and ply.obj_info == ["pcnormal test"]

    back = pio.read(out)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_allclose(back.normals, normals, atol=1e-7)


def test_ply_replaces_existing_normals_in_place(tmp_path):
    v = np.empty(5, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("nx", "f8"), ("ny", "f8"),
                           ("nz", "f8"), ("quality", "f4")])
    for c in v.dtype.names:
        v[c] = np.arange(5) + 0.5
    src = make_ply(tmp_path / "n.ply", v, faces=False)
    cloud = pio.read(src)
    np.testing.assert_array_equal(cloud.normals, np.full((5, 3), 0.5) + np.arange(5)[:, None])
    out = tmp_path / "o.ply"
    pio.write(cloud, np.tile([0.0, 0.0, 1.0], (5, 1)), out)
    vertex = plyfile.PlyData.read(str(out))["vertex"]
    assert [p.name for p in vertex.properties] == ["x", "y", "z", "nx", "ny", "nz", "quality"]
    assert vertex.data.dtype["nx"] == np.float32 and vertex.data.dtype["x"] == np.float64
    np.testing.assert_array_equal(vertex.data["nz"], 1.0)


def test_ply_normal_x_names_and_integer_coordinates(tmp_path):
    v = np.zeros(4, dtype=[("x", "i2"), ("y", "i2"), ("z", "u1"), ("normal_x", "f4"),
                           ("normal_y", "f4"), ("normal_z", "f4")])
    v["x"], v["y"], v["z"], v["normal_z"] = [1, -2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12], 1
    cloud = pio.read(make_ply(tmp_path / "i.ply", v, faces=False))
    np.testing.assert_array_equal(cloud.points[:, 0], [1, -2, 3, 4])
    np.testing.assert_array_equal(cloud.normals, np.tile([0, 0, 1.0], (4, 1)))
    out = tmp_path / "o.ply"
    pio.write(cloud, None, out)  # writes the cloud's own normals
    data = plyfile.PlyData.read(str(out))["vertex"].data
    assert data.dtype.names == ("x", "y", "z", "nx", "ny", "nz")
    assert data.dtype["x"] == np.int16
    np.testing.assert_array_equal(data["nz"], 1)


def test_ply_keeps_unrelated_elements_and_list_vertex_property(tmp_path):
    v = np.empty(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("tags", "O")])
    v["x"] = v["y"] = v["z"] = [1, 2, 3]
    v["tags"] = [np.array([1, 2], "u2"), np.array([], "u2"), np.array([7], "u2")]
    vertex = plyfile.PlyElement.describe(v, "vertex", len_types={"tags": "u2"},
                                         val_types={"tags": "u2"})
    cam = plyfile.PlyElement.describe(np.array([(1.5, 2.5)], dtype=[("fx", "f4"), ("fy", "f4")]),
                                      "camera")
    src = tmp_path / "l.ply"
    plyfile.PlyData([vertex, cam]).write(str(src))
    cloud = pio.read(src)
    out = tmp_path / "o.ply"
    pio.write(cloud.take([2, 0]), np.eye(3)[:2], out)
    ply = plyfile.PlyData.read(str(out))
    tags = ply["vertex"].properties[3]
    assert isinstance(tags, plyfile.PlyListProperty) and tags.val_dtype.endswith("u2")
    assert [list(t) for t in ply["vertex"].data["tags"]] == [[7], [1, 2]]
    assert ply["camera"].data["fx"][0] == np.float32(1.5)


# --------------------------------------------------------------------------------------------
# XYZ / TXT
# --------------------------------------------------------------------------------------------


def test_xyz_without_normals_comments_blank_lines(tmp_path):
    src = tmp_path / "a.xyz"
    src.write_text("# header comment\n\n1 2 3\n  4\t5 6   # inline\n\n7 8 9\n# end\n")
    cloud = pio.read(src)
    np.testing.assert_array_equal(cloud.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    assert cloud.normals is None and cloud.fmt == "xyz" and cloud.properties is None
    out = tmp_path / "a_out.xyz"
    pio.write(cloud, None, out)
    assert out.read_text().splitlines() == ["1.0 2.0 3.0", "4.0 5.0 6.0", "7.0 8.0 9.0"]


def test_xyz_with_normals_and_commas(tmp_path):
    pts = rng().normal(size=(10, 3))
    nrm = unit(rng().normal(size=(10, 3)))
    cloud = pio.read(write_xyz(tmp_path / "a.txt", pts, nrm, sep=", "))
    np.testing.assert_array_equal(cloud.points, pts)
    np.testing.assert_array_equal(cloud.normals, nrm)
    new = unit(rng().normal(size=(10, 3)))
    out = tmp_path / "b.xyz"
    pio.write(cloud, new, out)
    back = pio.read(out)
    np.testing.assert_array_equal(back.points, pts)
    np.testing.assert_allclose(back.normals, new, atol=1e-8)
    assert len(out.read_text().splitlines()[0].split()) == 6


def write_text(path, text):
    path.write_text(text)
    return path


def test_text_columns_beyond_xyz_are_kept_and_only_unit_triples_are_normals(tmp_path):
    pts = rng().normal(size=(20, 3))
    nrm = unit(rng().normal(size=(20, 3)))
    rgb = rng().integers(0, 256, size=(20, 3))
    level = rng().random(20)

    def table(*cols, sep=" "):
        return "\n".join(sep.join(map(repr, row)) for row in
                         zip(*[c.tolist() for c in np.column_stack(cols).T])) + "\n"

    # x y z r g b: colours, not normals; a new normal is appended and the colours stay
    src = write_text(tmp_path / "rgb.xyz", table(pts, rgb))
    cloud = pio.read(src)
    assert cloud.normals is None
    assert cloud.properties.dtype.names == ("x", "y", "z", "column_4", "column_5", "column_6")
    new = unit(rng().normal(size=(20, 3)))
    pio.write(cloud, new, tmp_path / "out.xyz")
    back = np.loadtxt(tmp_path / "out.xyz")
    np.testing.assert_array_equal(back[:, :6], np.column_stack([pts, rgb]))
    np.testing.assert_allclose(back[:, 6:], new, atol=1e-8)
    # x y z intensity r g b nx ny nz: the unit triple is found wherever it is, replaced in place
    src = write_text(tmp_path / "nine.txt", table(pts, level, rgb, nrm))
    cloud = pio.read(src)
    np.testing.assert_array_equal(cloud.normals, nrm)
    pio.write(cloud, new, tmp_path / "nine_out.txt")
    back = np.loadtxt(tmp_path / "nine_out.txt")
    assert back.shape == (20, 10)
    np.testing.assert_array_equal(back[:, :7], np.column_stack([pts, level, rgb]))
    np.testing.assert_allclose(back[:, 7:], new, atol=1e-8)
    # a CloudCompare header names the columns wherever they are; commas and header come back
    text = "//Intensity,X,Y,Z,R,G,B\n" + table(level, pts, rgb, sep=",")
    cloud = pio.read(write_text(tmp_path / "cc.csv", text))
    np.testing.assert_array_equal(cloud.points, pts)
    names = cloud.properties.dtype.names
    assert names == ("Intensity", "x", "y", "z", "red", "green", "blue")
    assert cloud.properties["red"].dtype == np.uint8
    pio.write(cloud, new, tmp_path / "cc_out.csv")
    lines = (tmp_path / "cc_out.csv").read_text().splitlines()
    assert lines[0] == "//Intensity,X,Y,Z,R,G,B,nx,ny,nz" and len(lines) == 21
    assert pio.read(tmp_path / "cc_out.csv").normals is not None
    # ... and a PLY output holds them as properties, colour as PLY's uchar red green blue
    pio.write(cloud, new, tmp_path / "cc.ply")
    ply = plyfile.PlyData.read(str(tmp_path / "cc.ply"))["vertex"].data
    np.testing.assert_array_equal(ply["Intensity"], level)
    np.testing.assert_array_equal(np.column_stack([ply[c] for c in ("red", "green", "blue")]),
                                  rgb)
    # PTS: the count line is skipped and written back
    src = write_text(tmp_path / "s.pts", "20\n" + table(pts, np.round(level * 100), rgb))
    cloud = pio.read(src)
    np.testing.assert_array_equal(cloud.points, pts)
    assert cloud.properties["column_4"].dtype == np.int32
    pio.write(cloud, new, tmp_path / "s_out.pts")
    lines = (tmp_path / "s_out.pts").read_text().splitlines()
    assert lines[0] == "20" and len(lines[1].split()) == 10
    # plain x y z nx ny nz (with commas) still has no properties and writes spaces
    cloud = pio.read(write_text(tmp_path / "plain.txt", table(pts, nrm, sep=",")))
    assert cloud.properties is None
    np.testing.assert_array_equal(cloud.normals, nrm)


# --------------------------------------------------------------------------------------------
# Far from the origin (UTM-sized coordinates)
# --------------------------------------------------------------------------------------------


def far_points(n=200):
    r = rng()
    return np.column_stack([5e6 + r.random(n) * 10, 3e6 + r.random(n) * 10, 100 + r.random(n)])


@pytest.mark.parametrize("fmt", ["xyz", "ply", "pcd"])
@pytest.mark.parametrize("binary", [True, False])
def test_far_from_origin_survives_round_trip(tmp_path, fmt, binary):
    pts = far_points()
    src = write_xyz(tmp_path / "utm.xyz", pts)
    cloud = pio.read(src)
    np.testing.assert_array_equal(cloud.points, pts)
    out = tmp_path / f"utm_out.{fmt}"
    normals = unit(rng().normal(size=pts.shape))
    pio.write(cloud, normals, out, binary=binary)
    back = pio.read(out)
    assert np.abs(back.points - pts).max() <= 1e-6
    np.testing.assert_array_equal(back.points, pts)  # in fact bit for bit
    if fmt == "ply":
        data = plyfile.PlyData.read(str(out))["vertex"].data
        assert data.dtype["x"] == np.float64 and data.dtype["nx"] == np.float32
    # and once more through the written file as a source
    again = tmp_path / f"utm_again.{fmt}"
    pio.write(back, None, again, binary=binary)
    np.testing.assert_array_equal(pio.read(again).points, pts)


def test_far_from_origin_double_ply_source(tmp_path):
    pts = far_points(50)
    v = np.empty(50, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "u2")])
    for i, c in enumerate("xyz"):
        v[c] = pts[:, i]
    v["intensity"] = np.arange(50)
    cloud = pio.read(make_ply(tmp_path / "d.ply", v, text=True, faces=False))
    np.testing.assert_array_equal(cloud.points, pts)
    for fmt in ("ply", "xyz", "pcd"):
        out = tmp_path / f"d_out.{fmt}"
        pio.write(cloud, np.tile([0, 0, 1.0], (50, 1)), out)
        np.testing.assert_array_equal(pio.read(out).points, pts)


# --------------------------------------------------------------------------------------------
# PCD and LZF
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_reads_all_encodings(tmp_path, encoding):
    arr = pcd_points()
    cloud = pio.read(make_pcd(tmp_path / "c.pcd", arr, encoding=encoding))
    assert cloud.fmt == "pcd" and len(cloud) == P and cloud.normals is None
    np.testing.assert_array_equal(cloud.points, np.column_stack([arr[c] for c in "xyz"]))
    assert cloud.properties.dtype.names == arr.dtype.names
    for name in arr.dtype.names:
        np.testing.assert_array_equal(raw_bytes(cloud.properties[name]), raw_bytes(arr[name]))


@pytest.mark.parametrize("binary", [True, False])
def test_pcd_round_trip_keeps_fields_and_writes_pcl_normals(tmp_path, binary):
    arr = pcd_points()
    cloud = pio.read(make_pcd(tmp_path / "c.pcd", arr, encoding="binary_compressed"))
    normals = unit(rng().normal(size=(P, 3)))
    out = tmp_path / "o.pcd"
    pio.write(cloud, normals, out, binary=binary)
    head = out.read_bytes().split(b"DATA")[0].decode()
    assert "FIELDS x y z rgb intensity hist normal_x normal_y normal_z" in head
    assert "COUNT 1 1 1 1 1 3 1 1 1" in head and "TYPE F F F F F U F F F" in head
    assert out.read_bytes().split(b"DATA ")[1].startswith(b"binary\n" if binary else b"ascii\n")
    back = pio.read(out)
    for name in arr.dtype.names:
        np.testing.assert_array_equal(raw_bytes(back.properties[name]), raw_bytes(arr[name]))
    np.testing.assert_array_equal(back.normals, normals.astype(np.float32))
    # replacing normals keeps their position and does not duplicate them
    out2 = tmp_path / "o2.pcd"
    pio.write(back, -normals, out2, binary=binary)
    assert pio.read(out2).properties.dtype.names == back.properties.dtype.names


def test_pcd_padding_fields_dropped_and_organised_kept(tmp_path):
    fields = [("x", "F", 4, 1), ("y", "F", 4, 1), ("z", "F", 4, 1), ("_", "U", 1, 4),
              ("normal_x", "F", 4, 1), ("normal_y", "F", 4, 1), ("normal_z", "F", 4, 1),
              ("curvature", "F", 4, 1)]
    arr = pcd_points(12, fields)
    src = make_pcd(tmp_path / "org.pcd", arr, fields, width=4, height=3)
    cloud = pio.read(src)
    assert "_" not in cloud.properties.dtype.names
    np.testing.assert_array_equal(cloud.normals,
                                  np.column_stack([arr[f"normal_{c}"] for c in "xyz"]))
    out = tmp_path / "o.pcd"
    pio.write(cloud, cloud.normals, out)
    text = out.read_bytes().split(b"DATA")[0].decode()
    assert "WIDTH 4\nHEIGHT 3" in text and "curvature" in text
    out2 = tmp_path / "o2.pcd"
    pio.write(cloud.take([0, 5]), None, out2)
    assert "WIDTH 2\nHEIGHT 1" in out2.read_bytes().split(b"DATA")[0].decode()


def test_pcd_binary_compressed_from_literal_only_stream(tmp_path):
    # The compressed body here is produced by the trivially correct literal-only encoder, so
    # the reader is checked against LZF data that no compressor of ours produced.
    arr = pcd_points()
    cloud = pio.read(make_pcd(tmp_path / "lit.pcd", arr, encoding="binary_compressed",
                              compressor=lzf_literals))
    np.testing.assert_array_equal(cloud.properties["hist"], arr["hist"])


def test_pcd_binary_compressed_as_pcl_writes_it(tmp_path):
    # PCL compresses with liblzf itself: an organised depth frame whose invalid pixels are NaN
    # (long runs, so the stream is mostly back references), with a label and packed rgba.
    import lzf

    fields = [("label", "U", 4, 1), ("x", "F", 4, 1), ("y", "F", 4, 1), ("z", "F", 4, 1),
              ("rgba", "U", 4, 1)]
    width, height = 32, 24
    r = rng()
    arr = np.zeros(width * height, dtype=[("label", "<u4"), ("x", "<f4"), ("y", "<f4"),
                                          ("z", "<f4"), ("rgba", "<u4")])
    arr["label"] = r.integers(0, 5, len(arr))
    for c in "xyz":
        arr[c] = r.normal(size=len(arr))
    arr["rgba"] = r.integers(0, 2**32, len(arr), dtype=np.uint64)
    invalid = np.zeros((height, width), bool)
    invalid[:8] = True
    invalid[:, :5] = True
    invalid = invalid.ravel()
    for c in "xyz":
        arr[c][invalid] = np.nan
    f = make_pcd(tmp_path / "frame.pcd", arr, fields, encoding="binary_compressed",
                 width=width, height=height,
                 compressor=lambda raw: lzf.compress(raw, 2 * len(raw)))
    stream = f.read_bytes().split(b"binary_compressed\n", 1)[1][8:]
    assert len(stream) < len(arr.tobytes()) * 0.8        # the NaN runs did compress
    expect_error(lambda: pio.read(f), f, "non-finite", "--drop-invalid")
    cloud = pio.read(f, drop_invalid=True)
    keep = arr[~invalid]
    assert len(cloud) == len(keep) and "pcd_organised" not in cloud.meta
    np.testing.assert_array_equal(raw_bytes(cloud.properties), raw_bytes(keep))
    np.testing.assert_array_equal(cloud.points,
                                  np.column_stack([keep[c].astype(np.float64) for c in "xyz"]))
    # keep_frame: the frame whole, empty pixels and all, and finite_rows tells them apart
    frame = pio.read(f, keep_frame=True)
    assert frame.frame == (width, height) and len(frame) == width * height
    np.testing.assert_array_equal(pio.finite_rows(frame), ~invalid)
    np.testing.assert_array_equal(raw_bytes(frame.properties), raw_bytes(arr))
    assert pio.finite_rows(cloud) is None
    # an unorganised cloud with the same points is still an error with keep_frame
    flat = make_pcd(tmp_path / "flat.pcd", arr, fields)
    expect_error(lambda: pio.read(flat, keep_frame=True), flat, "non-finite", "--drop-invalid")


def test_pcd_binary_compressed_without_lzf_module(tmp_path, monkeypatch):
    f = make_pcd(tmp_path / "c.pcd", pcd_points(), encoding="binary_compressed")
    monkeypatch.setitem(sys.modules, "lzf", None)        # import lzf raises ImportError
    expect_error(lambda: pio.read(f), f, "needs the lzf module", "python-neo-lzf")
    g = make_pcd(tmp_path / "b.pcd", pcd_points(), encoding="binary")   # other data still reads
    assert len(pio.read(g)) == P


def test_lzf_decompress_hand_built_stream():
    stream = bytes(
        [0x02]) + b"abc" + bytes([          # literal run "abc"
            0x80, 0x02,                     # back ref: length (4+2)=6, distance 3 (overlapping)
            0x01]) + b"XY" + bytes([        # literal run "XY"
                0xE0, 0x0B, 0x00,           # back ref: length 7+11+2=20, distance 1 ("Y" * 20)
                0x20, 0x1C,                 # back ref: length 3, distance 29 -> "cab"
            ])
    expected = b"abc" + b"abcabc" + b"XY" + b"Y" * 20 + b"cab"
    assert bytes(pio.lzf_decompress(stream, len(expected))) == expected


def test_lzf_decompress_far_reference_high_offset_bits():
    block = bytes(range(256)) + bytes(range(44))  # 300 distinct-ish bytes
    stream = lzf_literals(block) + bytes([0x40 | 0x01, 0x2B])  # length 4, distance 0x12B+1=300
    assert bytes(pio.lzf_decompress(stream, 304)) == block + block[:4]


def test_lzf_round_trip_with_test_compressor():
    r = rng()
    raw = (np.repeat(r.integers(0, 5, 3000), 3).astype(np.uint8).tobytes()
           + r.integers(0, 256, 2000).astype(np.uint8).tobytes() + b"\0" * 5000)
    comp = lzf_compress(raw)
    assert len(comp) < len(raw) // 2 and any(b >= 0x20 for b in comp[:10] + comp[-10:])
    assert bytes(pio.lzf_decompress(comp, len(raw))) == raw


@pytest.mark.parametrize("stream,out_len", [
    (bytes([0x05]) + b"ab", 6),                    # literal run past end of input
    (bytes([0x00]) + b"a" + bytes([0x20, 0x05]), 4),  # reference before start of output
    (bytes([0x00]) + b"a" + bytes([0x20]), 4),     # reference missing its offset byte
    (bytes([0x01]) + b"ab", 5),                    # output shorter than declared
    (bytes([0x02]) + b"abc", 2),                   # output longer than declared
])
def test_lzf_decompress_rejects_corrupt_streams(stream, out_len):
    with pytest.raises(ValueError):
        pio.lzf_decompress(stream, out_len)


# --------------------------------------------------------------------------------------------
# Across formats
# --------------------------------------------------------------------------------------------


def source_cloud(tmp_path, fmt):
    if fmt == "ply":
        return pio.read(make_ply(tmp_path / "src.ply", ply_vertices()))
    if fmt == "pcd":
        return pio.read(make_pcd(tmp_path / "src.pcd", pcd_points()))
    return pio.read(write_xyz(tmp_path / "src.xyz", rng().normal(size=(P, 3))))


@pytest.mark.parametrize("src", ["ply", "xyz", "pcd"])
@pytest.mark.parametrize("dst", ["ply", "xyz", "pcd"])
def test_every_reader_writer_combination(tmp_path, src, dst):
    cloud = source_cloud(tmp_path, src)
    normals = unit(rng().normal(size=(P, 3)))
    out = tmp_path / f"out.{dst}"
    pio.write(cloud, normals, out)
    back = pio.read(out)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_allclose(back.normals, normals, atol=1e-7)
    if dst != "xyz" and src != "xyz":
        names = set(back.properties.dtype.names)
        assert {"intensity"} <= names


def test_colours_convert_between_ply_and_pcd(tmp_path):
    v = ply_vertices()
    cloud = pio.read(make_ply(tmp_path / "c.ply", v))
    pio.write(cloud, None, tmp_path / "c.pcd")
    pcd = pio.read(tmp_path / "c.pcd")
    assert "rgb" in pcd.properties.dtype.names and "red" not in pcd.properties.dtype.names
    bits = pcd.properties["rgb"].view(np.uint32)
    np.testing.assert_array_equal((bits >> 16) & 255, v["red"])
    np.testing.assert_array_equal(bits & 255, v["blue"])
    pio.write(pcd, None, tmp_path / "back.ply")
    data = plyfile.PlyData.read(str(tmp_path / "back.ply"))["vertex"].data
    for c in ("red", "green", "blue", "intensity", "label"):
        np.testing.assert_array_equal(data[c], v[c])
    assert data.dtype["red"] == np.uint8


def test_pcd_to_ply_flattens_count_fields(tmp_path):
    arr = pcd_points()
    cloud = pio.read(make_pcd(tmp_path / "h.pcd", arr))
    pio.write(cloud, None, tmp_path / "h.ply")
    data = plyfile.PlyData.read(str(tmp_path / "h.ply"))["vertex"].data
    for j in range(3):
        np.testing.assert_array_equal(data[f"hist_{j}"], arr["hist"][:, j])
    bits = arr["rgb"].view(np.uint32)
    np.testing.assert_array_equal(data["green"], (bits >> 8) & 255)


def test_ply_list_properties_dropped_for_pcd_with_warning(tmp_path):
    v = np.empty(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("tags", "O")])
    v["x"] = v["y"] = v["z"] = [1, 2]
    v["tags"] = [np.array([1], "i4"), np.array([2, 3], "i4")]
    src = tmp_path / "t.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")]).write(str(src))
    with pytest.warns(UserWarning, match="tags"):
        pio.write(pio.read(src), None, tmp_path / "t.pcd")
    assert pio.read(tmp_path / "t.pcd").properties.dtype.names == ("x", "y", "z")


# --------------------------------------------------------------------------------------------
# stdin / stdout
# --------------------------------------------------------------------------------------------


class _Stream:
    def __init__(self, data=b""):
        self.buffer = io.BytesIO(data)


@pytest.mark.parametrize("fmt", ["ply", "xyz", "pcd"])
def test_stdin_and_stdout(tmp_path, monkeypatch, fmt):
    cloud = source_cloud(tmp_path, fmt)
    normals = unit(rng().normal(size=(P, 3)))
    stdout = _Stream()
    monkeypatch.setattr(sys, "stdout", stdout)
    pio.write(cloud, normals, "-", fmt)
    data = stdout.buffer.getvalue()
    assert data
    monkeypatch.setattr(sys, "stdin", _Stream(data))
    back = pio.read("-", fmt)
    assert back.source is None
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_allclose(back.normals, normals, atol=1e-7)


def test_ascii_ply_from_stdin(tmp_path, monkeypatch):
    v = ply_vertices()
    data = make_ply(tmp_path / "a.ply", v, text=True).read_bytes()
    monkeypatch.setattr(sys, "stdin", _Stream(data))
    cloud = pio.read("-", "ply")
    np.testing.assert_array_equal(cloud.properties["label"], v["label"])
    assert any(e is not None and e.name == "face" for e in cloud.meta["ply_elements"])


def test_stdout_defaults_to_source_format(tmp_path, monkeypatch):
    cloud = source_cloud(tmp_path, "ply")
    stdout = _Stream()
    monkeypatch.setattr(sys, "stdout", stdout)
    pio.write(cloud, None, "-")
    assert stdout.buffer.getvalue().startswith(b"ply\n")


def test_stdin_needs_format_and_data(monkeypatch):
    monkeypatch.setattr(sys, "stdin", _Stream(b"1 2 3\n"))
    expect_error(lambda: pio.read("-"), "<stdin>", "--input-format")
    monkeypatch.setattr(sys, "stdin", _Stream(b""))
    expect_error(lambda: pio.read("-", "xyz"), "<stdin>", "empty")
    cloud = pio.PointCloud(np.zeros((1, 3)))
    expect_error(lambda: pio.write(cloud, None, "-"), "<stdout>", "--format")


# --------------------------------------------------------------------------------------------
# Writing: atomic, overwrite, same file, paths
# --------------------------------------------------------------------------------------------


def test_atomic_write_leaves_nothing_on_failure(tmp_path, monkeypatch):
    cloud = source_cloud(tmp_path, "xyz")
    before = set(os.listdir(tmp_path))

    def broken(cloud, normals, f, *rest):
        f.write(b"partial data")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(pio.formats, "_write_xyz", broken)
    with pytest.raises(RuntimeError):
        pio.write(cloud, None, tmp_path / "out.xyz")
    assert set(os.listdir(tmp_path)) == before
    # an existing file survives a failed overwrite untouched
    target = tmp_path / "keep.xyz"
    target.write_text("1 2 3\n")
    with pytest.raises(RuntimeError):
        pio.write(cloud, None, target, overwrite=True)
    assert target.read_text() == "1 2 3\n"
    assert set(os.listdir(tmp_path)) == before | {"keep.xyz"}


def test_write_os_error_becomes_input_error_and_cleans_up(tmp_path, monkeypatch):
    cloud = source_cloud(tmp_path, "xyz")
    before = set(os.listdir(tmp_path))

    def broken(cloud, normals, f, *rest):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pio.formats, "_write_xyz", broken)
    out = tmp_path / "out.xyz"
    expect_error(lambda: pio.write(cloud, None, out), out, "No space left")
    assert set(os.listdir(tmp_path)) == before


def test_refuses_overwrite_unless_asked(tmp_path):
    cloud = source_cloud(tmp_path, "xyz")
    out = tmp_path / "exists.ply"
    out.write_bytes(b"old")
    expect_error(lambda: pio.write(cloud, None, out), out, "already exists", "--overwrite")
    assert out.read_bytes() == b"old"
    pio.write(cloud, None, out, overwrite=True)
    assert out.read_bytes().startswith(b"ply\n")


def test_written_file_has_normal_permissions(tmp_path):
    cloud = source_cloud(tmp_path, "xyz")
    out = tmp_path / "perm.xyz"
    old = os.umask(0o022)
    try:
        pio.write(cloud, None, out)
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o644


def test_never_writes_over_the_input(tmp_path):
    cloud = source_cloud(tmp_path, "ply")
    src = tmp_path / "src.ply"
    before = src.read_bytes()
    expect_error(lambda: pio.write(cloud, None, src, overwrite=True), src, "input")
    expect_error(lambda: pio.check_not_same(src, tmp_path / "." / "src.ply"), tmp_path, "input")
    assert src.read_bytes() == before
    pio.check_not_same(src, tmp_path / "other.ply")
    pio.check_not_same("-", "-")


def test_write_into_missing_folder_or_directory(tmp_path):
    cloud = source_cloud(tmp_path, "xyz")
    expect_error(lambda: pio.write(cloud, None, tmp_path / "nope" / "o.xyz"), tmp_path,
                 "does not exist")
    (tmp_path / "d.ply").mkdir()
    expect_error(lambda: pio.write(cloud, None, tmp_path / "d.ply"), tmp_path, "directory")
    expect_error(lambda: pio.write(cloud, None, tmp_path / "o.e57"), tmp_path, "unknown")


def test_write_checks_normals_shape(tmp_path):
    cloud = source_cloud(tmp_path, "xyz")
    with pytest.raises(ValueError):
        pio.write(cloud, np.zeros((P - 1, 3)), tmp_path / "o.xyz")


def test_default_output_path(tmp_path):
    assert pio.default_output_path(tmp_path / "scan.ply") == tmp_path / "scan_normals.ply"
    assert pio.default_output_path("a/b.txt") == Path("a/b_normals.txt")
    assert pio.default_output_path("b.txt", "xyz") == Path("b_normals.txt")
    assert pio.default_output_path("b.PLY", "pcd") == Path("b_normals.pcd")
    expect_error(lambda: pio.default_output_path("-"), "<stdin>", "-o")


# --------------------------------------------------------------------------------------------
# take()
# --------------------------------------------------------------------------------------------


def test_take_subsets_in_index_order(tmp_path):
    v = ply_vertices()
    cloud = pio.read(make_ply(tmp_path / "t.ply", v))
    idx = np.array([5, 0, 5, 39])
    sub = cloud.take(idx)
    assert len(sub) == 4 and sub.source == cloud.source
    np.testing.assert_array_equal(sub.points, cloud.points[idx])
    np.testing.assert_array_equal(sub.properties["label"], v["label"][idx])
    out = tmp_path / "sub.ply"
    pio.write(sub, np.tile([1.0, 0, 0], (4, 1)), out)
    ply = plyfile.PlyData.read(str(out))
    assert "face" not in ply and ply.comments == ["made here"]
    np.testing.assert_array_equal(ply["vertex"].data["red"], v["red"][idx])
    # the identity keeps faces; a boolean mask works too
    assert any(e is not None and e.name == "face"
               for e in cloud.take(np.arange(P)).meta["ply_elements"])
    mask = np.zeros(P, bool)
    mask[[3, 1]] = True
    np.testing.assert_array_equal(cloud.take(mask).points, cloud.points[[1, 3]])


def test_point_cloud_from_arrays(tmp_path):
    pts = rng().normal(size=(6, 3)).astype(np.float32)
    cloud = pio.PointCloud(pts)
    assert cloud.points.dtype == np.float64 and len(cloud) == 6
    with pytest.raises(ValueError):
        pio.PointCloud(np.zeros((4, 2)))
    pio.write(cloud, np.eye(3)[[0, 1, 2, 0, 1, 2]], tmp_path / "arr.ply")
    assert plyfile.PlyData.read(str(tmp_path / "arr.ply"))["vertex"].data.dtype["x"] == "f8"


# --------------------------------------------------------------------------------------------
# read_indices
# --------------------------------------------------------------------------------------------


def test_read_indices(tmp_path):
    f = tmp_path / "q.pidx"
    f.write_text("3\n0\n\n  7 \n3\n")
    idx = pio.read_indices(f, 8)
    assert idx.dtype == np.int64
    np.testing.assert_array_equal(idx, [3, 0, 7, 3])


@pytest.mark.parametrize("text,fragment", [
    ("1\n2.5\n", "line 2"),
    ("1\nabc\n", "not an integer"),
    ("1\n2 3\n", "line 2"),
    ("0\n\n-1\n", "line 3: negative"),
    ("0\n9\n10\n", "line 2: index 9 >= number of points 9 (2 invalid of 3"),
    ("\n\n", "no indices"),
])
def test_read_indices_rejects_bad_lines(tmp_path, text, fragment):
    f = tmp_path / "bad.pidx"
    f.write_text(text)
    expect_error(lambda: pio.read_indices(f, 9), f, fragment)


def test_read_indices_missing_or_empty(tmp_path):
    expect_error(lambda: pio.read_indices(tmp_path / "none.pidx", 5), tmp_path, "no such file")
    (tmp_path / "e.pidx").write_bytes(b"")
    expect_error(lambda: pio.read_indices(tmp_path / "e.pidx", 5), tmp_path, "empty")


# --------------------------------------------------------------------------------------------
# Bad input: each a one-line InputError naming the file
# --------------------------------------------------------------------------------------------


def test_missing_file_directory_unknown_extension(tmp_path):
    expect_error(lambda: pio.read(tmp_path / "none.ply"), tmp_path / "none.ply", "no such file")
    (tmp_path / "dir.ply").mkdir()
    expect_error(lambda: pio.read(tmp_path / "dir.ply"), tmp_path / "dir.ply", "directory")
    e57 = tmp_path / "scan.e57"
    e57.write_bytes(b"ASTM-E57....")
    expect_error(lambda: pio.read(e57), e57, "unknown file format", ".e57")
    noext = tmp_path / "scan"
    noext.write_text("1 2 3\n")
    expect_error(lambda: pio.read(noext), noext, "no extension")
    assert len(pio.read(noext, "xyz")) == 1  # fmt overrides
    expect_error(lambda: pio.read(noext, "e57"), noext, "unknown format")


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root can read any file")
def test_unreadable_file(tmp_path):
    f = write_xyz(tmp_path / "locked.xyz", np.zeros((2, 3)))
    f.chmod(0)
    try:
        expect_error(lambda: pio.read(f), f, "permission denied")
    finally:
        f.chmod(0o644)


def test_unreadable_file_simulated(tmp_path, monkeypatch):
    f = write_xyz(tmp_path / "locked.xyz", np.zeros((2, 3)))

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(pio.files, "open", denied, raising=False)  # where input is opened
    expect_error(lambda: pio.read(f), f, "permission denied")


@pytest.mark.parametrize("ext", ["ply", "xyz", "txt", "pcd"])
def test_empty_file(tmp_path, ext):
    f = tmp_path / f"empty.{ext}"
    f.write_bytes(b"")
    expect_error(lambda: pio.read(f), f, "empty file")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes here")
def test_a_named_pipe_is_read_although_its_size_is_zero(tmp_path):
    # a shell's <(...) is such a pipe: its st_size is 0 whatever it will carry
    import threading

    fifo = tmp_path / "cloud.xyz"
    for payload, error in ((b"1 2 3\n4 5 6\n7 8 10\n", None), (b"", "empty file")):
        os.mkfifo(fifo)
        writer = threading.Thread(target=fifo.write_bytes, args=(payload,))
        writer.start()
        try:
            if error is None:
                np.testing.assert_array_equal(pio.read(fifo).points[2], [7, 8, 10])
            else:
                expect_error(lambda: pio.read(fifo), fifo, error)
        finally:
            writer.join(timeout=10)
            fifo.unlink()


def test_text_without_points(tmp_path):
    f = tmp_path / "c.xyz"
    f.write_text("# only a comment\n\n   \n")
    expect_error(lambda: pio.read(f), f, "no points")


def test_header_without_points(tmp_path):
    v = np.empty(0, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    f = make_ply(tmp_path / "zero.ply", v, faces=False)
    expect_error(lambda: pio.read(f), f, "no points")
    g = make_pcd(tmp_path / "zero.pcd", pcd_points(0))
    expect_error(lambda: pio.read(g), g, "no points")


def test_ply_without_xyz_or_vertex(tmp_path):
    v = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("intensity", "f4")])
    f = make_ply(tmp_path / "noz.ply", v, faces=False)
    expect_error(lambda: pio.read(f), f, "no z property")
    other = plyfile.PlyElement.describe(np.zeros(2, dtype=[("a", "f4")]), "thing")
    g = tmp_path / "nov.ply"
    plyfile.PlyData([other]).write(str(g))
    expect_error(lambda: pio.read(g), g, "no 'vertex' element")
    h = tmp_path / "nopcd.pcd"
    make_pcd(h, np.zeros(2, pcd_dtype([("x", "F", 4, 1), ("y", "F", 4, 1)])),
             [("x", "F", 4, 1), ("y", "F", 4, 1)])
    expect_error(lambda: pio.read(h), h, "no 'z' field")


def test_wrong_column_count(tmp_path):
    f = tmp_path / "two.xyz"
    f.write_text("# c\n1 2\n5 6\n")
    expect_error(lambda: pio.read(f), f, "line 2 has 2 columns", "at least 3")
    g = tmp_path / "mixed.xyz"
    g.write_text("1 2 3\n4 5 6\n\n7 8\n")
    expect_error(lambda: pio.read(g), g, "line 4 has 2 columns, expected 3")
    h = tmp_path / "header.csv"
    h.write_text("x,y,z,i\n1,2,3,4\n1,2,3\n")
    expect_error(lambda: pio.read(h), h, "line 3 has 3 columns, expected 4")
    arr = pcd_points(3)
    h = make_pcd(tmp_path / "cols.pcd", arr, encoding="ascii")
    lines = h.read_text().splitlines()
    lines[-1] = lines[-1] + " 99"
    h.write_text("\n".join(lines) + "\n")
    expect_error(lambda: pio.read(h), h, "line 14 has 9 columns, expected 8")


@pytest.mark.parametrize("encoding", ["binary_le", "binary_be", "ascii"])
def test_truncated_ply(tmp_path, encoding):
    text, order = PLY_ENCODINGS[encoding]
    f = make_ply(tmp_path / "cut.ply", ply_vertices(), text=text, byte_order=order, faces=False)
    data = f.read_bytes()
    if text:  # drop the last ten lines
        f.write_bytes(b"\n".join(data.split(b"\n")[:-11]) + b"\n")
    else:
        f.write_bytes(data[:-100])
    expect_error(lambda: pio.read(f), f, "truncated PLY data")
    # a line cut short is reported too
    if text:
        f.write_bytes(data[:-9])
        expect_error(lambda: pio.read(f), f, "not a valid PLY file", "early end-of-line")


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed", "ascii"])
def test_truncated_pcd(tmp_path, encoding):
    arr = pcd_points()
    cut = {"binary": 7, "binary_compressed": 7, "ascii": 300}[encoding]
    f = make_pcd(tmp_path / "cut.pcd", arr, encoding=encoding, truncate=cut)
    expect_error(lambda: pio.read(f), f, "truncated")
    g = make_pcd(tmp_path / "short.pcd", arr, encoding=encoding, points=P + 5)
    expect_error(lambda: pio.read(g), g)


def test_pcd_corrupt_compressed_and_bad_header(tmp_path):
    arr = pcd_points()
    f = make_pcd(tmp_path / "bad.pcd", arr, encoding="binary_compressed",
                 compressor=lambda raw: bytes([0x20, 0xFF]) + lzf_literals(raw))
    expect_error(lambda: pio.read(f), f, "corrupt binary_compressed")
    # a header that claims far more points than its compressed bytes can hold: refused before
    # the output is allocated (LZF expands at most 88-fold)
    big = tmp_path / "big.pcd"
    n = 100_000_000
    head = make_pcd(tmp_path / "one.pcd", arr[:1], encoding="binary").read_bytes()
    head = head.split(b"DATA binary\n")[0].replace(b"WIDTH 1", f"WIDTH {n}".encode())
    head = head.replace(b"POINTS 1", f"POINTS {n}".encode())
    raw = n * arr.dtype.itemsize
    big.write_bytes(head + b"DATA binary_compressed\n" + struct.pack("<II", 64, raw)
                    + bytes(64))
    expect_error(lambda: pio.read(big), big, "corrupt binary_compressed", "cannot hold")
    g = tmp_path / "hdr.pcd"
    g.write_text("VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\n"
                 "DATA ascii\n1 2 3\n")
    expect_error(lambda: pio.read(g), g, "SIZE has 2 values")
    h = tmp_path / "nodata.pcd"
    h.write_text("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n")
    expect_error(lambda: pio.read(h), h, "no DATA line")
    k = tmp_path / "type.pcd"
    k.write_text("FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n")
    expect_error(lambda: pio.read(k), k, "unsupported TYPE F SIZE 3")
    m = tmp_path / "enc.pcd"
    m.write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA zip\n")
    expect_error(lambda: pio.read(m), m, "unknown PCD DATA")


def test_non_finite_coordinates(tmp_path):
    pts = rng().normal(size=(10, 3))
    pts[3, 1] = np.nan
    pts[7, 0] = np.inf
    f = write_xyz(tmp_path / "nan.xyz", pts)
    expect_error(lambda: pio.read(f), f, "2 points have non-finite coordinates",
                 "first at index 3", "--drop-invalid")
    cloud = pio.read(f, drop_invalid=True)
    keep = [0, 1, 2, 4, 5, 6, 8, 9]
    np.testing.assert_array_equal(cloud.points, pts[keep])


def test_drop_invalid_drops_properties_too(tmp_path):
    v = ply_vertices(6)
    v["y"][2] = np.nan
    f = make_ply(tmp_path / "nan.ply", v)
    expect_error(lambda: pio.read(f), f, "1 point has non-finite", "index 2")
    cloud = pio.read(f, drop_invalid=True)
    assert len(cloud) == 5
    np.testing.assert_array_equal(cloud.properties["label"], v["label"][[0, 1, 3, 4, 5]])
    arr = pcd_points(5)
    arr["z"] = np.nan
    g = make_pcd(tmp_path / "allnan.pcd", arr)
    expect_error(lambda: pio.read(g, drop_invalid=True), g, "all 5 points")


def test_garbage_input(tmp_path):
    f = tmp_path / "words.xyz"
    f.write_text("1 2 3\n4 five 6\n")
    expect_error(lambda: pio.read(f), f, "line 2", "'five' is not a number")
    g = tmp_path / "header.txt"
    g.write_text("x y z\n1 2 3\n4 y 6\n")
    expect_error(lambda: pio.read(g), g, "line 3", "'y' is not a number")
    expect_error(lambda: pio.read(write_text(tmp_path / "only.txt", "x y z\n")),
                 tmp_path / "only.txt", "no points")
    noise = bytes(rng().integers(0, 256, 500).astype(np.uint8))
    for ext, fragment in (("ply", "not a valid PLY"), ("pcd", "PCD"), ("xyz", "line")):
        h = tmp_path / f"noise.{ext}"
        h.write_bytes(noise)
        expect_error(lambda: pio.read(h), h, fragment)


def test_duplicates_are_not_io_errors(tmp_path):
    f = tmp_path / "dup.xyz"
    f.write_text("1 1 1\n1 1 1\n1 1 1\n")
    assert len(pio.read(f)) == 3
