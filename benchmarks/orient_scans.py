"""Orientation of single-view scans and of sparse queries, by estimator: today's rule against the
per-part rule of ``--orient mst``.

Clouds, each with an exact orientation truth:
  street-N   a synthetic 64-ring LiDAR sweep (pcnormal.data.scans.street_scene: ground, house
  fronts,
             cars, posts, bushes) from sensor position N, in the sensor's frame (60 m range);
             truth: the ray-cast surface normal, facing the sensor
  MESH-vN    a depth-camera view (320 x 240, 60 x 45 degrees) of a mesh from --meshes standing on
             a floor, in the camera's frame: the exact first hit of each ray on the mesh and
             its exact (crease-aware) normal; truth as above
  MESH-vN-centre, MESH-vN-base, MESH-vN-above
             the same view in an object-centred frame (a turntable or photogrammetry scan, a CAD
             export): the origin at the centre of the mesh's bounding box, just below its
             base (BELOW_BASE x its height under the floor, at the box's centre in x and y), or
             above the centre (ABOVE_CENTRE x its height); the sensor-frame rule must not take
             that origin for the sensor. The normals are estimated once per view (in the
             camera's frame) and oriented in each frame
  REAL       real depth frames (--real: PCD files with the sensor at the origin, e.g. the PCL
             sample frames); truth: a correct normal faces the sensor, n . (0 - p) > 0
Orientations: ``outward`` (every part outward: what ``--orient mst`` did before parts) and
``mst`` (closed parts outward, open parts towards the sensor; no --viewpoint given, so the
sensor comes from the cloud: the origin of a sensor-frame cloud). Score: % of normals correct.

Queries (``--queries``): each mesh sampled at 100k points (clean and at sigma = 0.6 % of the
bbox diagonal), 2,500 random query points; ``--orient mst`` with the query points alone, before
(orienting the queries among themselves) and now (propagating over the whole cloud), scored
against the exact outward normals, with the whole-cloud run's score beside it.

Usage::

    python benchmarks/orient_scans.py --meshes MESH_DIR --real PCD_DIR --out orient.json
    python benchmarks/orient_scans.py --estimators pca,jet          # no network: minutes
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from pcnormal import io
from pcnormal.data import scans
from pcnormal.data.meshes import MeshSampler, read_mesh
from pcnormal.estimate import estimate
from pcnormal.orientation.orient import orient

STREET_SENSORS = [(3.0, 0.5, 1.8), (-20.0, -2.0, 1.8), (25.0, 3.0, 1.8)]
VIEW_AZIMUTHS = (0.3, 2.2)
#: the object-centred frame "-base": the origin this far below the base (x the object's height)
BELOW_BASE = 0.02
#: the object-centred frame "-above": the origin this far above the centre (x the height)
ABOVE_CENTRE = 0.3


def street_scans():
    scene = scans.street_scene(0)
    for i, s in enumerate(STREET_SENSORS):
        p, n = scans.raycast(scene, s, scans.lidar_rays(), max_range=60.0)
        yield f"street-{i}", p - np.asarray(s), n, {"": np.zeros(3)}


def mesh_scans(mesh: Path):
    """Two camera views of ``mesh`` (normalised) on a 2 x 2 floor: the exact first hit of each
    ray (:func:`pcnormal.data.scans.mesh_raycast`) with its exact normal (crease-aware), and the
    frames to orient it in (offsets subtracted from the points, in the camera's frame)."""
    sampler = MeshSampler(*read_mesh(mesh))
    v, f = sampler.vertices, sampler.faces
    z0 = v[:, 2].min()
    floor = np.array([[-1.0, -1.0, z0], [1.0, -1.0, z0], [1.0, 1.0, z0], [-1.0, 1.0, z0]])
    verts = np.r_[v, floor]
    faces = np.r_[f, np.array([[0, 1, 2], [0, 2, 3]]) + len(v)]
    corner = np.r_[sampler.corner_n, np.tile([0.0, 0.0, 1.0], (2, 3, 1))]
    lo, hi = v.min(axis=0), v.max(axis=0)
    height = hi[2] - lo[2]
    origins = {"-centre": (lo + hi) / 2,
               "-base": np.r_[(lo[:2] + hi[:2]) / 2, z0 - BELOW_BASE * height],
               "-above": (lo + hi) / 2 + [0.0, 0.0, ABOVE_CENTRE * height]}
    for j, az in enumerate(VIEW_AZIMUTHS):
        cam = np.array([1.3 * np.cos(az), 1.3 * np.sin(az), z0 + 0.6])
        camera = scans.Camera(tuple(cam), tuple(-cam + [0.0, 0.0, 0.3 * z0]),
                              fov_deg=(60.0, 45.0), pixels=(320, 240))
        hits = scans.mesh_raycast(verts, faces, camera, corner_normals=corner)
        frames = {"": np.zeros(3), **{k: o - cam for k, o in origins.items()}}
        yield f"{mesh.stem}-v{j}", hits.points - cam, hits.normals, frames


def real_frames(folder: Path):
    for f in sorted(folder.glob("*.pcd")):
        c = io.read(f, drop_invalid=True)
        yield f.stem, c.points, None, {"": np.zeros(3)}


def _normals(points, method, quality):
    return estimate(points, method=method, quality=quality)


def _score(points, oriented, truth):
    ref = -points if truth is None else truth
    return 100.0 * float(np.mean(np.einsum("ij,ij->i", oriented, ref) > 0))


def run_scans(clouds, estimators, quality, rows):
    for name, p, truth, frames in clouds:
        normals = {}
        times = {}
        for method in estimators:
            t = time.perf_counter()
            normals[method] = _normals(p, method, quality)
            times[method] = round(time.perf_counter() - t, 1)
        for suffix, offset in frames.items():
            q = p - offset
            row = {"cloud": name + suffix, "points": len(p)}
            for method in estimators:
                row[f"{method} s"] = times[method]
                for mode in ("outward", "mst"):
                    got = orient(q, normals[method], mode)
                    row[f"{method} {mode}"] = round(_score(q, got, truth), 2)
                    if truth is not None:        # the real frames' criterion, for comparison
                        row[f"{method} {mode} facing"] = round(_score(q, got, None), 2)
            rows.append(row)
            print(json.dumps(row), flush=True)


def run_queries(meshes, estimators, quality, rows, seed=0):
    rng = np.random.default_rng(seed)
    for mesh in meshes:
        v, f = read_mesh(mesh)
        p0, n = MeshSampler(v, f).sample(100_000, np.random.default_rng(seed))
        for sigma in (0.0, 0.006):
            p = p0 + rng.normal(size=p0.shape) * sigma
            q = rng.choice(len(p), 2500, replace=False)
            row = {"cloud": f"{mesh.stem} sigma {sigma}"}
            for method in estimators:
                got = estimate(p, method=method, orient="mst", query_indices=q, quality="exact")
                before = orient(p[q], got, "outward")
                row[f"{method} before"] = round(_score(None, before, n[q]), 2)
                row[f"{method} now"] = round(_score(None, got, n[q]), 2)
                if method != "mambahfit":
                    whole = estimate(p, method=method, orient="mst")
                    row[f"{method} whole"] = round(_score(None, whole, n), 2)
            rows.append(row)
            print(json.dumps(row), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--meshes", type=Path, nargs="*", default=[],
                    help="mesh files (PLY/OBJ/OFF) for the camera views and the queries")
    ap.add_argument("--real", type=Path, default=None, help="folder of real PCD frames")
    ap.add_argument("--estimators", default="pca,jet,mambahfit")
    ap.add_argument("--quality", default="fast", help="MambaH-Fit's --quality on the scans")
    ap.add_argument("--queries", action="store_true", help="also the sparse-query table")
    ap.add_argument("--no-scans", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    estimators = args.estimators.split(",")
    rows, qrows = [], []
    if not args.no_scans:
        clouds = list(street_scans())
        for m in args.meshes:
            clouds += list(mesh_scans(m))
        if args.real is not None:
            clouds += list(real_frames(args.real))
        run_scans(clouds, estimators, args.quality, rows)
    if args.queries:
        run_queries(args.meshes, estimators, args.quality, qrows)
    result = {"machine": platform.processor() or platform.machine(), "scans": rows,
              "queries": qrows, "quality": args.quality}
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
