"""Library use, arrays in and arrays out: estimate, orient and score normals on the example torus.

Run from the repository root: ``python examples/api.py``.
"""
import numpy as np

import pcnormal
from pcnormal import io
from pcnormal.data.evaluate import angle_errors, rmse

cloud = io.read("examples/torus.ply")                 # points (P, 3) float64; colours kept
truth = np.loadtxt("examples/torus_gt.xyz")[:, 3:]    # exact outward normals

for method, k in (("pca", 20), ("jet", 20)):
    normals = pcnormal.estimate(cloud.points, method=method, k=k, orient="mst")
    err = angle_errors(normals, truth)                          # unoriented, degrees
    outward = np.mean(np.einsum("ij,ij->i", normals, truth) > 0)
    print(f"{method}: RMSE {rmse(err):.2f} deg, {100 * outward:.1f}% pointing outward")

io.write(cloud, normals, "/tmp/torus_jet.ply", overwrite=True)   # colours and intensity kept
