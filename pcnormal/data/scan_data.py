"""Simulated scans of triangle meshes as PCPNet-layout clouds: the scan benchmark and scan
training sets.

Users' clouds are scans, not uniform samples of surfaces: a grid of rays, spacing stretched where a
surface is seen at a grazing angle, noise along the line of sight, depth discontinuities at
silhouettes, holes in shadow, views merged after registration. :func:`make_scan_benchmark` scans
every mesh of a folder with the scanner model of :mod:`pcnormal.data.scans` in four ways, one
category each (:data:`SCAN_KINDS`):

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

:func:`make_scan_dataset` writes training clouds instead (``make-dataset --scans`` without
``--benchmark``): per mesh, ``scans_per_mesh`` scans whose sensor and noise are drawn from ranges
that hold the benchmark's settings and go past them (:func:`training_scan_settings`), so that
training sees scanners in general rather than the benchmark's four. Meshes are normalised as the
training sampler normalises them, with its crease-aware normals; never give it the dev meshes.
"""
from __future__ import annotations

import json
import zlib
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from . import scans
from .benchmark import BenchmarkMeshSampler, _eval_indices, benchmark_corner_normals
from .meshes import corner_normals, find_meshes, normalisation, read_mesh
from .pcpnet import PathLike, _write_table, output_folder, write_shape, write_test_lists
from ..errors import InputError

__all__ = ["ScanKind", "SCAN_KINDS", "SCAN_LISTS", "scan_clouds", "make_scan_benchmark",
           "training_scan_settings", "make_scan_dataset"]


@dataclass(frozen=True)
class ScanKind:
    suffix: str     # cloud-name suffix (also its category, see pcnormal.data.evaluate)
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
    out_dir = output_folder(out_dir)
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
    write_test_lists(out_dir, [p.stem for p in meshes], SCAN_LISTS)
    return written


# --------------------------------------------------------------------------------------------------
# Training scans


def training_scan_settings(rng: np.random.Generator) -> dict:
    """One training scan's sensor and noise, drawn: a depth camera (55 %; 240-480 rows, the
    object filling 50-90 % of the frame), a spinning LiDAR (25 %; 1.5-4 diagonals away, 48-160
    rings over the object, 2-8 times denser along a ring) or 2-4 merged camera views (20 %);
    noise along the ray log-uniform from 0.02 % to 0.5 % of the diagonal, for cameras half the
    time growing as range squared (sigma at the object's centre) and a third of the time with
    range quantisation; grazing losses from 65-85 degrees to 85-89.5; up to 5 % random
    losses; registration errors up to 0.1 % for merged views. Values in the mesh's
    unit-diagonal frame."""
    kind = rng.choice(["camera", "lidar", "merged"], p=[0.55, 0.25, 0.2])
    start = float(rng.uniform(65.0, 85.0))
    out = {"kind": str(kind), "direction": _view_direction(rng).tolist(),
           "sigma": float(np.exp(rng.uniform(np.log(0.0002), np.log(0.005)))),
           "sigma_grows": bool(kind != "lidar" and rng.random() < 0.5),
           "quantum": float(rng.uniform(0.0001, 0.0008)) if rng.random() < 1 / 3 else 0.0,
           "grazing_deg": [start, float(rng.uniform(max(start + 2.0, 85.0), 89.5))],
           "dropout": float(rng.uniform(0.0, 0.05))}
    if kind == "lidar":
        out.update(distance=float(rng.uniform(1.5, 4.0)), rings=int(rng.integers(48, 161)),
                   anisotropy=int(rng.integers(2, 9)))
    else:
        rows = int(rng.integers(240, 481))
        out.update(pixels=[rows * 4 // 3, rows], fill=float(rng.uniform(0.5, 0.9)),
                   views=int(rng.integers(2, 5)) if kind == "merged" else 1,
                   registration=float(rng.uniform(0.0, 0.001)) if kind == "merged" else 0.0)
    return out


def _training_scan(vertices, faces, cn, settings: dict, rng: np.random.Generator) -> scans.Scan:
    d = np.asarray(settings["direction"])
    if settings["kind"] == "lidar":
        sensor = _lidar(vertices, d, settings["distance"], settings["rings"],
                        settings["anisotropy"])
        noise = scans.ScanNoise(sigma=settings["sigma"], quantum=settings["quantum"],
                                grazing_deg=tuple(settings["grazing_deg"]),
                                dropout=settings["dropout"])
        return scans.scan_mesh(vertices, faces, sensor, noise, rng, cn)
    views = []
    for j in range(settings["views"]):
        a = 2 * np.pi * j / settings["views"]
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        cam = framed_camera(vertices, faces, rot @ d, pixels=tuple(settings["pixels"]),
                            fill=settings["fill"])
        if settings["sigma_grows"]:
            r2 = float(np.dot(cam.position, cam.position))
            noise = scans.ScanNoise(sigma_r2=settings["sigma"] / r2,
                                    quantum_r2=settings["quantum"] / r2,
                                    grazing_deg=tuple(settings["grazing_deg"]),
                                    dropout=settings["dropout"])
        else:
            noise = scans.ScanNoise(sigma=settings["sigma"], quantum=settings["quantum"],
                                    grazing_deg=tuple(settings["grazing_deg"]),
                                    dropout=settings["dropout"])
        views.append(scans.scan_mesh(vertices, faces, cam, noise, rng, cn))
    return scans.merge_scans(views, registration_sigma=settings["registration"], rng=rng)


def make_scan_dataset(meshes_dir: PathLike, out_dir: PathLike, scans_per_mesh: int = 4,
                      seed: int = 0, progress: Optional[Callable[[int], None]] = None,
                      min_points: int = 2000) -> list[str]:
    """Write ``scans_per_mesh`` training scans of every mesh in ``meshes_dir`` to ``out_dir``
    as ``NAME_scan{j}`` (``.xyz``, ``.normals``, a 5,000-point ``.pidx``, ``.sensors``), each
    from its own stream ``default_rng([seed, crc32(NAME), j])``, with ``trainingset_all.txt``
    and ``make_dataset.json`` (every scan's settings). A scan that returns fewer than
    ``min_points`` points is drawn again (its settings say which draw it is).
    ``progress(1)`` after each mesh. Returns the names of the clouds written."""
    if scans_per_mesh < 1:
        raise InputError(f"--scans-per-mesh must be positive, got {scans_per_mesh}")
    meshes = find_meshes(meshes_dir)
    prepared = []
    for path in meshes:
        v, f = read_mesh(path)
        centre, diagonal = normalisation(v, f)
        if not diagonal > 0:
            raise InputError(f"{path}: mesh has zero extent")
        prepared.append((path, (v - centre) / diagonal, f))
    out_dir = output_folder(out_dir)
    written, manifest = [], {"seed": seed, "scans_per_mesh": scans_per_mesh, "scans": {}}
    for path, v, f in prepared:
        area2, cn = corner_normals(v, f)
        good = area2 > 0
        faces, cn = f[good], cn[good]
        for j in range(scans_per_mesh):
            name = f"{path.stem}_scan{j}"
            rng = np.random.default_rng([seed, zlib.crc32(path.stem.encode()), j])
            for attempt in range(10):
                settings = training_scan_settings(rng)
                scan = _training_scan(v, faces, cn, settings, rng)
                if len(scan.points) >= min_points:
                    break
            else:
                raise InputError(f"{path}: ten scans in a row returned under {min_points} points")
            settings["draw"], settings["points"] = attempt, int(len(scan.points))
            write_shape(out_dir, name, scan.points, scan.normals,
                        _eval_indices(len(scan.points), rng))
            _write_table(out_dir / f"{name}.sensors", scan.sensors, "%.6f")
            manifest["scans"][name] = settings
            written.append(name)
        if progress is not None:
            progress(1)
    (out_dir / "trainingset_all.txt").write_text("".join(f"{n}\n" for n in written))
    (out_dir / "make_dataset.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return written
