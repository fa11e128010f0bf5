"""Normals for surface reconstruction: pcnormal's normals into Open3D's screened Poisson.

Estimates normals on the example torus, orients them (``mst``: consistent, outward), runs
Open3D's screened Poisson reconstruction and scores the mesh against the exact torus (ring
radius 0.35, tube radius 0.12, see make_examples.py): the distance of its vertices to the true
surface, and whether the mesh is the right shape (volume against the torus's 2π²Rr²). The same
normals left unoriented (``--orient none``) show why orientation is a step of its own: Poisson
needs every normal to point to the same side.

    pip install -e '.[open3d]'     # open3d-cpu; on Debian it needs the system's libusb-1.0-0
    python examples/poisson.py                       # PCA k = 20, mst orientation
    python examples/poisson.py --method mambahfit    # the shipped learned model (about 2 min)
    python examples/poisson.py --orient none         # the failure case
    # a scan-sized cloud: the default estimate on the command line, then Poisson on its output
    python examples/make_examples.py --points 100000 --out /tmp/torus100k.ply
    pcnormal estimate /tmp/torus100k.ply --orient mst -o /tmp/torus100k_normals.ply
    python examples/poisson.py --normals /tmp/torus100k_normals.ply --depth 8

Writes the mesh to /tmp/torus_poisson.ply (or --out).
"""
import argparse

import numpy as np

import pcnormal
from pcnormal import io

RING, TUBE = 0.35, 0.12


def torus_distance(p: np.ndarray) -> np.ndarray:
    """Distance of points to the example's exact torus surface."""
    ring = np.hypot(p[:, 0], p[:, 1]) - RING
    return np.abs(np.hypot(ring, p[:, 2]) - TUBE)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cloud", default="examples/torus.ply")
    ap.add_argument("--method", default="pca", choices=("pca", "jet", "mambahfit"))
    ap.add_argument("-k", type=int, default=None, help="neighbours for pca/jet [default: 20]")
    ap.add_argument("--orient", default="mst", choices=("mst", "none"))
    ap.add_argument("--depth", type=int, default=7, help="Poisson octree depth")
    ap.add_argument("--trim", type=float, default=0.0,
                    help="drop this fraction of the least-supported vertices (open scans: ~0.05)")
    ap.add_argument("--out", default="/tmp/torus_poisson.ply")
    ap.add_argument("--normals", default=None,
                    help="a cloud with oriented normals (e.g. pcnormal estimate's output): "
                         "reconstruct from it instead of estimating")
    args = ap.parse_args()
    try:
        import open3d as o3d
    except ImportError as exc:
        raise SystemExit(f"this example needs open3d: pip install -e '.[open3d]' ({exc})")

    if args.normals is not None:
        cloud = io.read(args.normals)
        if cloud.normals is None:
            raise SystemExit(f"{args.normals}: no normals in this file")
        normals, args.method = cloud.normals, f"normals of {args.normals}"
    else:
        cloud = io.read(args.cloud)
        k = args.k if args.k is not None else (20 if args.method != "mambahfit" else None)
        normals = pcnormal.estimate(cloud.points, method=args.method, k=k, orient=args.orient)

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=args.depth)
    if args.trim > 0:  # Poisson closes open scans with unsupported surface: trim it
        density = np.asarray(density)
        mesh.remove_vertices_by_mask(density < np.quantile(density, args.trim))
    o3d.io.write_triangle_mesh(args.out, mesh)

    verts = np.asarray(mesh.vertices)
    dist = torus_distance(verts)
    diag = np.linalg.norm(cloud.points.max(0) - cloud.points.min(0))
    volume = mesh.get_volume() if mesh.is_watertight() else float("nan")
    how = (args.method if args.normals is not None
           else f"{args.method} normals, orient {args.orient}")
    print(f"{how}: {len(mesh.triangles)} triangles, "
          f"vertex distance to the true torus: mean {100 * dist.mean() / diag:.3f} %, "
          f"max {100 * dist.max() / diag:.2f} % of the bbox diagonal; "
          f"watertight {mesh.is_watertight()}, volume {volume:.4f} "
          f"(exact {2 * np.pi ** 2 * RING * TUBE ** 2:.4f}); mesh: {args.out}")


if __name__ == "__main__":
    main()
