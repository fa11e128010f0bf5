"""LAS/LAZ through pcnormal.io (laspy): round trips that keep every dimension, normals as extra
bytes, conversion to and from the other formats, pipelines and bad files."""
from __future__ import annotations

import sys

import numpy as np
import pytest
from click.testing import CliRunner

from pcnormal import io as pio
from pcnormal.cli.main import cli
from pcnormal.errors import InputError
from pcnormal.data.evaluate import angle_errors
from pcnormal.data.synthetic import sphere

laspy = pytest.importorskip("laspy")

P = 400
CENTRE = (512_345.0, 4_012_345.0, 250.0)          # UTM-sized coordinates


def make_las(path, point_format=3, version="1.2", n=P, normals=None, normal_names=None):
    """A LAS/LAZ file (by extension) of a sphere of radius 10 m around CENTRE, mm scale, with
    intensity, classification, 16-bit colour and GPS time; returns (LasData, exact normals)."""
    points, exact = sphere(n, radius=10.0, seed=3, centre=CENTRE)
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = [0.001, 0.001, 0.001]
    header.offsets = [512_000.0, 4_012_000.0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.intensity = (np.arange(n) * 37) % 65_536
    las.classification = np.where(np.arange(n) % 3 == 0, 2, 6)
    las.gps_time = np.linspace(1e5, 1e5 + 10.0, n)
    las.red = (np.arange(n) * 160) % 65_536
    las.green = np.full(n, 1234)
    las.blue = np.full(n, 65_535)
    las.vlrs.append(laspy.VLR(user_id="pcnormal-test", record_id=7, record_data=b"survey 12"))
    if normals is not None:
        las.add_extra_dims([laspy.ExtraBytesParams(name=nm, type=np.float32)
                            for nm in normal_names])
        for i, nm in enumerate(normal_names):
            las[nm] = normals[:, i].astype(np.float32)
    las.write(str(path))
    return laspy.read(str(path)), exact


def dims(las):
    return {d: np.asarray(las[d]) for d in las.point_format.dimension_names}


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_las_round_trip_keeps_every_dimension_and_adds_normals(tmp_path, ext):
    src, exact = make_las(tmp_path / f"scan.{ext}")
    cloud = pio.read(tmp_path / f"scan.{ext}")
    assert cloud.fmt == "las" and len(cloud) == P and cloud.normals is None
    # the scaled coordinates, exactly as laspy computes them from the stored integers
    assert np.array_equal(cloud.points[:, 0], np.asarray(src.x))
    assert np.abs(cloud.points - sphere(P, radius=10.0, seed=3, centre=CENTRE)[0]).max() <= 5e-4
    out = tmp_path / f"scan_normals.{ext}"
    pio.write(cloud, exact, out)
    back = laspy.read(str(out))
    assert back.header.are_points_compressed == (ext == "laz")
    assert back.header.version == src.header.version
    assert back.header.point_format.id == src.header.point_format.id
    assert np.allclose(back.header.scales, src.header.scales)
    assert np.allclose(back.header.offsets, src.header.offsets)
    before, after = dims(src), dims(back)
    for name, values in before.items():               # X Y Z and every other dimension, unchanged
        assert np.array_equal(after[name], values), name
    assert list(back.point_format.extra_dimension_names) == ["NormalX", "NormalY", "NormalZ"]
    kept = [v for v in back.vlrs if v.user_id == "pcnormal-test"]
    assert len(kept) == 1 and kept[0].record_data == b"survey 12"          # the file's VLRs too
    again = pio.read(out)
    assert np.allclose(again.normals, exact, atol=1e-6)
    # the cloud read first is unchanged by the write (its header gained no dimensions)
    assert list(cloud.meta["las"].point_format.extra_dimension_names) == []


@pytest.mark.parametrize("names", [("NormalX", "NormalY", "NormalZ"), ("nx", "ny", "nz"),
                                   ("normal_x", "normal_y", "normal_z")])
def test_las_reads_normals_and_replaces_them_in_place(tmp_path, names):
    _, exact = make_las(tmp_path / "scan.las")
    make_las(tmp_path / "with.las", normals=exact, normal_names=names)
    cloud = pio.read(tmp_path / "with.las")
    assert np.allclose(cloud.normals, exact, atol=1e-6)
    pio.write(cloud, -exact, tmp_path / "flipped.las")
    back = laspy.read(str(tmp_path / "flipped.las"))
    assert list(back.point_format.extra_dimension_names) == list(names)   # no second triple
    assert np.allclose(pio.read(tmp_path / "flipped.las").normals, -exact, atol=1e-6)


def test_las_subset_keeps_the_chosen_points_dimensions(tmp_path):
    src, exact = make_las(tmp_path / "scan.las")
    idx = np.array([7, 3, 300, 0])
    part = pio.read(tmp_path / "scan.las").take(idx)
    pio.write(part, exact[idx], tmp_path / "part.las")
    back = laspy.read(str(tmp_path / "part.las"))
    assert back.header.point_count == 4
    for name in ("X", "Y", "Z", "intensity", "classification", "gps_time", "red"):
        assert np.array_equal(np.asarray(back[name]), np.asarray(src[name])[idx]), name
    assert np.allclose(back.header.mins, np.asarray(pio.read(tmp_path / "part.las").points).min(0))


def test_las_properties_are_built_on_first_access_and_follow_a_subset(tmp_path):
    src, _ = make_las(tmp_path / "scan.las")
    cloud = pio.read(tmp_path / "scan.las")
    assert cloud._properties is None                     # not held twice until asked for
    idx = np.array([5, 2, 399])
    part = cloud.take(idx)
    assert part._properties is None
    props = cloud.properties
    assert props is cloud.properties                     # built once
    assert np.array_equal(props["x"], cloud.points[:, 0])
    assert np.array_equal(props["intensity"], np.asarray(src.intensity))
    assert np.array_equal(props["gps_time"], np.asarray(src.gps_time))
    sub = part.properties
    assert np.array_equal(sub, props[idx])
    assert np.array_equal(cloud.take(idx).properties, sub)          # sliced once built


def test_las_to_ply_and_back(tmp_path):
    src, exact = make_las(tmp_path / "scan.las")
    pio.write(pio.read(tmp_path / "scan.las"), exact, tmp_path / "scan.ply")
    ply = pio.read(tmp_path / "scan.ply")
    names = ply.properties.dtype.names
    assert {"intensity", "classification", "gps_time", "nx", "ny", "nz"} <= set(names)
    assert ply.properties["red"].dtype == np.uint8                     # 16-bit colour, high byte
    assert np.array_equal(ply.properties["red"], (np.asarray(src.red) >> 8).astype(np.uint8))
    assert np.array_equal(ply.properties["intensity"], np.asarray(src.intensity))
    assert np.array_equal(ply.points, pio.read(tmp_path / "scan.las").points)
    pio.write(ply, None, tmp_path / "again.laz")
    back = laspy.read(str(tmp_path / "again.laz"))
    assert back.header.point_format.id == 7 and back.header.version.minor == 4
    assert np.array_equal(np.asarray(back.intensity), np.asarray(src.intensity))
    assert np.array_equal(np.asarray(back.classification), np.asarray(src.classification))
    assert np.array_equal(np.asarray(back.red), (np.asarray(src.red) >> 8) * 257)
    again = pio.read(tmp_path / "again.laz")
    assert np.abs(again.points - ply.points).max() <= 1e-8      # the scale the writer chose
    assert np.allclose(again.normals, exact, atol=1e-6)


@pytest.mark.parametrize("centre, finest", [(CENTRE, 1e-6), ((0.0, 0.0, 0.0), 1e-8)])
def test_xyz_to_las_keeps_float64_coordinates_to_the_chosen_scale(tmp_path, centre, finest):
    points, normals = sphere(P, radius=10.0, seed=5, centre=centre)
    pio.write(pio.PointCloud(points=points), normals, tmp_path / "a.las")
    back = laspy.read(str(tmp_path / "a.las"))
    assert back.header.point_format.id == 6
    scales = np.asarray(back.header.scales)
    extent = points.max(0) - points.min(0)
    assert np.all(extent / scales <= 2e9)                                    # fits in int32
    assert np.all(scales <= finest)              # micrometres at UTM, 10 nm for a 20 m object
    got = pio.read(tmp_path / "a.las")
    assert np.all(np.abs(got.points - points) <= 0.51 * scales)
    assert np.allclose(got.normals, normals, atol=1e-6)


def test_las_errors_are_one_line_and_leave_no_file(tmp_path, monkeypatch):
    bad = tmp_path / "bad.las"
    bad.write_bytes(b"LASF" + b"\0" * 50)
    with pytest.raises(InputError, match=r"bad\.las: not a readable LAS/LAZ file"):
        pio.read(bad)
    other = tmp_path / "notlas.laz"
    other.write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    with pytest.raises(InputError, match=r"notlas\.laz: not a readable LAS/LAZ file"):
        pio.read(other)
    make_las(tmp_path / "scan.las")
    make_las(tmp_path / "scan.laz")
    for ext in ("las", "laz"):
        whole = (tmp_path / f"scan.{ext}").read_bytes()
        (tmp_path / f"cut.{ext}").write_bytes(whole[: len(whole) // 2])
        with pytest.raises(InputError, match=rf"cut\.{ext}: truncated LAS/LAZ file \(.*{P}"):
            pio.read(tmp_path / f"cut.{ext}")
    cloud = pio.read(tmp_path / "scan.las")
    far = cloud.take(np.arange(P))
    far.points = far.points + np.array([0.0, 0.0, 1e7])     # beyond the file's int32 range
    with pytest.raises(InputError, match="do not fit the LAS file's scale and offset"):
        pio.write(far, None, tmp_path / "far.las")
    assert not (tmp_path / "far.las").exists() and len(list(tmp_path.glob(".*tmp"))) == 0
    monkeypatch.setitem(sys.modules, "laspy", None)              # laspy not installed
    with pytest.raises(InputError, match=r"scan\.las: LAS/LAZ needs laspy"):
        pio.read(tmp_path / "scan.las")


def test_cli_estimate_las_file_and_pipeline(tmp_path):
    src, exact = make_las(tmp_path / "scan.laz", n=2000)
    res = CliRunner().invoke(cli, ["estimate", str(tmp_path / "scan.laz"), "--method", "pca",
                                   "-k", "20", "--orient", "mst", "--quiet"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    out = tmp_path / "scan_normals.laz"
    back = laspy.read(str(out))
    assert back.header.are_points_compressed
    assert np.array_equal(np.asarray(back.intensity), np.asarray(src.intensity))
    got = pio.read(out).normals
    assert np.degrees(np.arccos(np.clip((got * exact).sum(1), -1, 1))).mean() < 3.0  # outward
    # stdin LAS to stdout XYZ, and XYZ on stdin to LAS on stdout
    res = CliRunner().invoke(cli, ["estimate", "-", "--input-format", "laz", "-o", "-",
                                   "--format", "xyz", "--method", "pca", "-k", "20", "--quiet"],
                             input=(tmp_path / "scan.laz").read_bytes(), catch_exceptions=False)
    assert res.exit_code == 0
    table = np.loadtxt(res.stdout_bytes.decode().splitlines())
    assert table.shape == (2000, 6)
    assert angle_errors(table[:, 3:], exact).mean() < 3.0
    res = CliRunner().invoke(cli, ["estimate", "-", "--input-format", "xyz", "-o", "-",
                                   "--format", "las", "--method", "pca", "-k", "20", "--quiet"],
                             input=res.stdout_bytes, catch_exceptions=False)
    assert res.exit_code == 0 and res.stdout_bytes[:4] == b"LASF"
    (tmp_path / "piped.las").write_bytes(res.stdout_bytes)
    assert len(pio.read(tmp_path / "piped.las")) == 2000
