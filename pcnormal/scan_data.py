"""Simulated scans of triangle meshes as PCPNet-layout clouds: the scan benchmark.

Users' clouds are scans, not uniform samples of surfaces: a grid of rays, spacing stretched where a
surface is seen at a grazing angle, noise along the line of sight, depth discontinuities at
silhouettes, holes in shadow, views merged after registration. :func:`make_scan_benchmark` scans
every mesh of a folder with the scanner model of :mod:`pcnormal.scans` in four ways, one category
each (:data:`SCAN_KINDS`):

``CamLow`` (``_scan_cam_low``)
    one 640 x 480 depth-camera view (57 x 43 degrees), the object's silhouette filling about 80 %
    of the frame; noise along the ray, sigma 0.05 % of the mesh's diagonal; hits seen at more
    than 80 degrees from head-on are lost with a probability rising to 1 at 89 degrees.
``CamHigh`` (``_scan_cam_high``)
    the same kind of view, noise growing as range squared (sigma 0.2 % of the diagonal at the
    object's centre), the range quantised in steps that grow the same way (0.05 % at the
    centre), grazing losses from 70 to 85 degrees and 2 % of the hits lost at random.
``LiDAR`` (``_scan_lidar``)
    a spinning LiDAR beside the object (two diagonals away): 128 rings over the object's
    elevation range, four times denser along a ring than across (anisotropic spacing), noise
    sigma 0.1 % of the diagonal, grazing losses from 80 to 89 degrees.
``Merged`` (``_scan_merged``)
    three 320 x 240 camera views a third of a turn apart, merged as registered scans are, each
    view moved by a registration error of 0.05 % of the diagonal; noise sigma 0.1 %.

The mesh is first centred and scaled to a unit bounding-box diagonal (as the uniform benchmark's
sampler does; the clouds stay in that object-centred frame). Every view looks at the centre from a
direction drawn per mesh and kind (azimuth uniform, elevation 10-50 degrees). The truth is the
exact normal at each ray's true hit (crease-aware corner normals interpolated, as the uniform
benchmark's), facing the sensor. Each cloud gets a 5,000-point ``.pidx`` and a ``.sensors`` file
(one sensor position per view); the lists are ``testset_scan_*.txt`` and ``testset_all.txt``.
One random stream per (seed, mesh, kind): the same meshes and seed give the same files.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from . import scans
from .datasets import (BenchmarkMeshSampler, PathLike, _eval_indices, _write_table,
                       benchmark_corner_normals, find_meshes, read_mesh, write_shape)
from .errors import InputError

__all__ = ["ScanKind", "SCAN_KINDS", "SCAN_LISTS", "scan_clouds", "make_scan_benchmark"]


@dataclass(frozen=True)
class ScanKind:
    suffix: str     # cloud-name suffix (also its category, see pcnormal.evaluate)
    category: str
    list_file: str


SCAN_KINDS = (ScanKind("_scan_cam_low", "CamLow", "testset_scan_cam_low.txt"),
              ScanKind("_scan_cam_high", "CamHigh", "testset_scan_cam_high.txt"),
              ScanKind("_scan_lidar", "LiDAR", "testset_scan_lidar.txt"),
              ScanKind("_scan_merged", "Merged", "testset_scan_merged.txt"))
SCAN_LISTS = tuple((k.list_file, (k.suffix,)) for k in SCAN_KINDS)

#: a camera view is moved until the object's silhouette spans this share of the frame
FILL = 0.8


def _view_direction(rng: np.random.Generator) -> np.ndarray:
    az = rng.uniform(0, 2 * np.pi)
    el = np.radians(rng.uniform(10.0, 50.0))
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def framed_camera(vertices: np.ndarray, faces: np.ndarray, direction: np.ndarray,
                  pixels=(640, 480), fov_deg=(57.0, 43.0), fill: float = FILL) -> scans.Camera:
    """A camera looking at the origin from ``direction``, at the distance where the object's
    silhouette spans ``fill`` of the frame along its tighter side (from a first, coarse view)."""
    dist = 2.0
    for _ in range(2):
        cam = scans.Camera.looking_at(direction * dist, (0.0, 0.0, 0.0), fov_deg=fov_deg,
                                      pixels=(160, 120))
        hits = scans.mesh_raycast(vertices, faces, cam)
        if len(hits.ray) == 0:
            break
        rows, cols = cam.shape
        r, c = hits.ray // cols, hits.ray % cols
        # half-extent of the silhouette about the frame's centre, as a share of the half frame
        share = max(np.abs(r - (rows - 1) / 2).max() / ((rows - 1) / 2),
                    np.abs(c - (cols - 1) / 2).max() / ((cols - 1) / 2))
        # angular size ~ 1 / distance (small angles); the second pass corrects the first
        dist *= share / fill
    return scans.Camera.looking_at(direction * dist, (0.0, 0.0, 0.0), fov_deg=fov_deg,
                                   pixels=pixels)


def _lidar(vertices: np.ndarray, direction: np.ndarray, distance: float = 2.0,
           rings: int = 128, anisotropy: int = 4) -> scans.Lidar:
    pos = direction * distance
    rel = vertices - pos
    el = np.degrees(np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1])))
    lo, hi = float(el.min()), float(el.max())
    pad = 0.05 * (hi - lo)
    spacing = (hi - lo + 2 * pad) / (rings - 1)
    steps = int(round(360.0 / (spacing / anisotropy)))
    return scans.Lidar(tuple(pos), rings=rings, elevation_deg=(lo - pad, hi + pad),
                       azimuth_steps=steps)


def scan_clouds(name: str, vertices: np.ndarray, faces: np.ndarray,
                corner_normals: np.ndarray, seed: int = 0):
    """``[(cloud name, Scan), ...]``: the four scans of :data:`SCAN_KINDS` of one mesh
    (``vertices`` already normalised), each from its own stream ``default_rng([seed,
    crc32(name), kind])``."""
    out = []
    for i, kind in enumerate(SCAN_KINDS):
        rng = np.random.default_rng([seed, zlib.crc32(name.encode()), i])
        direction = _view_direction(rng)
        args = dict(vertices=vertices, faces=faces, corner_normals=corner_normals, rng=rng)
        if kind.category == "CamLow":
            cam = framed_camera(vertices, faces, direction)
            scan = scans.scan_mesh(sensor=cam, noise=scans.ScanNoise(
                sigma=0.0005, grazing_deg=(80.0, 89.0)), **args)
        elif kind.category == "CamHigh":
            cam = framed_camera(vertices, faces, direction)
            r2 = float(np.dot(cam.position, cam.position))   # centre range squared
            scan = scans.scan_mesh(sensor=cam, noise=scans.ScanNoise(
                sigma_r2=0.002 / r2, quantum_r2=0.0005 / r2, grazing_deg=(70.0, 85.0),
                dropout=0.02), **args)
        elif kind.category == "LiDAR":
            scan = scans.scan_mesh(sensor=_lidar(vertices, direction), noise=scans.ScanNoise(
                sigma=0.001, grazing_deg=(80.0, 89.0)), **args)
        else:
            views = []
            for j in range(3):
                a = 2 * np.pi * j / 3
                rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0],
                                [0, 0, 1]])
                cam = framed_camera(vertices, faces, rot @ direction, pixels=(320, 240))
                views.append(scans.scan_mesh(sensor=cam, noise=scans.ScanNoise(
                    sigma=0.001, grazing_deg=(80.0, 89.0)), **args))
            scan = scans.merge_scans(views, registration_sigma=0.0005, rng=rng)
        out.append((name + kind.suffix, scan))
    return out


def make_scan_benchmark(out_dir: PathLike, meshes_dir: PathLike, seed: int = 0,
                        progress: Optional[Callable[[int], None]] = None) -> list[str]:
    """Write the scan benchmark of the module doc for every mesh in ``meshes_dir`` (sorted by
    name) to ``out_dir``; every mesh is read and checked before anything is written.
    ``progress(1)`` after each mesh. Returns the names of the clouds written."""
    if seed < 0:
        raise InputError(f"--seed must be >= 0 for a benchmark, got {seed}")
    meshes = find_meshes(meshes_dir)
    samplers = [BenchmarkMeshSampler(*read_mesh(p, keep_degenerate=True), path=p)
                for p in meshes]
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{out_dir}: cannot create output folder ({err})") from None
    written = []
    for path, sampler in zip(meshes, samplers):
        v, f = sampler.vertices, sampler.faces
        area2, cn = benchmark_corner_normals(v, f)
        good = area2 > 0
        for cloud, scan in scan_clouds(path.stem, v, f[good], cn[good], seed):
            if len(scan.points) < 200:
                raise InputError(f"{path}: a scan of this mesh returned only "
                                 f"{len(scan.points)} points")
            rng = np.random.default_rng([seed, zlib.crc32(cloud.encode())])
            write_shape(out_dir, cloud, scan.points, scan.normals,
                        _eval_indices(len(scan.points), rng))
            _write_table(out_dir / f"{cloud}.sensors", scan.sensors, "%.6f")
            written.append(cloud)
        if progress is not None:
            progress(1)
    names = [p.stem for p in meshes]
    every = []
    for list_name, suffixes in SCAN_LISTS:
        listed = [n + s for s in suffixes for n in names]
        (out_dir / list_name).write_text("".join(f"{n}\n" for n in listed))
        every += listed
    (out_dir / "testset_all.txt").write_text("".join(f"{n}\n" for n in every))
    return written
