"""Where estimators go wrong on scans: RMSE by the kind of point, from `pcnormal benchmark --json
--errors` results on the scan benchmark (`pcnormal make-dataset --benchmark --scans`).

Bins, per query point of the single-view clouds (CamLow, CamHigh, LiDAR; merged clouds are left
out since the view of a point is not stored):
  incidence   angle between the true normal and the line of sight to the sensor: <45, 45-70, >70
  jump        next to a depth discontinuity: among the 64 nearest neighbours, a range that differs
              from the point's by more than 5 median neighbour spacings (a silhouette, where one
              neighbourhood holds a near and a far surface)
  feature     the true normal varies by more than 20 degrees among the 64 nearest neighbours

Usage::

    python benchmarks/scan_errors.py SCAN_DIR classical.json exact.json [more.json ...]

Each method of the JSON files (rows of `pcnormal benchmark`) is one column; a "tuned" method (the
best k per cloud) is scored with the errors of the k it chose for each cloud.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.spatial import cKDTree

from pcnormal.data.pcpnet import load_shape
from pcnormal.data.evaluate import category_of


def bins(data_dir, name, query):
    shape = load_shape(data_dir, name)
    p, n = shape.points, shape.normals
    sensor = np.loadtxt(f"{data_dir}/{name}.sensors", ndmin=2)[0]
    sight = sensor - p[query]
    rng = np.linalg.norm(sight, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", n[query], sight)) / rng
    inc = np.degrees(np.arccos(np.clip(cos, 0, 1)))
    tree = cKDTree(p)
    dist, nb = tree.query(p[query], k=65)
    spacing = np.median(dist[:, 1:9], axis=1)
    ranges = np.linalg.norm(p[nb[:, 1:]] - sensor, axis=2)
    jump = (np.abs(ranges - rng[:, None]).max(axis=1) > 5 * spacing)
    var = np.degrees(np.arccos(np.clip(np.abs(np.einsum("qkd,qd->qk", n[nb[:, 1:]], n[query])),
                                       0, 1))).max(axis=1)
    return {"incidence < 45": inc < 45, "incidence 45-70": (inc >= 45) & (inc <= 70),
            "incidence > 70": inc > 70, "jump edge": jump, "not at a jump": ~jump,
            "feature (> 20 deg)": var > 20, "flat (<= 20 deg)": var <= 20}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_dir")
    ap.add_argument("results", nargs="+")
    args = ap.parse_args()
    methods = {}
    for path in args.results:
        for res in json.load(open(path)):
            methods[res["method"]] = res
    by_method = {m: {s["name"]: s for s in r["shapes"]} for m, r in methods.items()}
    first = next(iter(methods.values()))
    names = [s["name"] for s in first["shapes"] if category_of(s["name"]) != "Merged"]
    sq = {m: {} for m in methods}
    counts = {}
    for name in names:
        k = by_method[next(iter(methods))][name]["n_queries"]
        query = load_shape(args.data_dir, name).pidx[:k]
        masks = bins(args.data_dir, name, query)
        for m, r in methods.items():
            shape = by_method[m][name]
            if "chosen" in r["options"]:   # a tuned row: the chosen k's errors
                shape = by_method[r["options"]["chosen"][name]][name]
            e = np.square(np.asarray(shape["errors"]))
            for b, mask in masks.items():
                sq[m].setdefault(b, []).append(e[mask])
        for b, mask in masks.items():
            counts[b] = counts.get(b, 0) + int(mask.sum())
    total = sum(counts[b] for b in ("incidence < 45", "incidence 45-70", "incidence > 70"))
    cols = list(methods)
    print("| points | share | " + " | ".join(cols) + " |")
    print("|---|---|" + "---|" * len(cols))
    for b in counts:
        cells = [f"{np.sqrt(np.concatenate(sq[m][b]).mean()):.2f}" if counts[b] else "—"
                 for m in cols]
        print(f"| {b} | {100 * counts[b] / total:.1f} % | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
