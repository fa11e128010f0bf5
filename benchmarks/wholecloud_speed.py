"""Whole-file runs of `pcnormal estimate`: the default (whole-cloud) MambaH-Fit against PCA.

    python benchmarks/wholecloud_speed.py CLOUD.xyz [CLOUD2.xyz ...] --quality balanced fast
        [--normals-suffix .normals] [--sample 2000] [--exact-sample] [--json out.json]

Each CLOUD is a PCPNet-layout ``NAME.xyz`` with its exact ``NAME.normals`` beside it (as
`pcnormal make-dataset` writes them). For each cloud, in one run, one after the other on the same
machine: ``pcnormal estimate CLOUD --method pca`` and ``pcnormal estimate CLOUD --quality Q`` for
each Q, each as its own process (wall time, and peak resident memory of the whole process from
``resource`` accounting in a fresh parent per run), then the RMSE (unoriented, degrees) of each
output against the exact normals on a fixed random sample of ``--sample`` points; with
``--exact-sample`` also the every-point network (``--quality exact``) at those sample points
(through ``--query-indices``), the reference the whole-cloud run is meant to match.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcnormal import io  # noqa: E402
from pcnormal.data.evaluate import angle_errors, rmse  # noqa: E402


def run_estimate(args: list[str]) -> dict:
    """One `pcnormal estimate` process: wall seconds, peak RSS (MiB), its stderr summary."""
    # a fresh parent per run, so that its RUSAGE_CHILDREN peak is this run's alone
    wrapper = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True); "
               "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", wrapper, sys.executable, "-m", "pcnormal",
                           "estimate", *args], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"pcnormal estimate {' '.join(args)} failed:\n{proc.stderr}")
    peak_kib = int(proc.stdout.split()[-1])
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    return {"seconds": wall, "peak_mib": peak_kib / 1024.0,
            "summary": lines[-1] if lines else "", "stderr": proc.stderr}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("clouds", nargs="+", type=Path)
    ap.add_argument("--quality", nargs="+", default=["balanced", "fast"])
    ap.add_argument("--sample", type=int, default=2000)
    ap.add_argument("--exact-sample", action="store_true")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    extra = [] if a.threads is None else ["--threads", str(a.threads)]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for cloud in a.clouds:
            gt = np.loadtxt(cloud.with_suffix(".normals"), dtype=np.float64)
            n = len(gt)
            rng = np.random.default_rng(0)
            sample = np.sort(rng.choice(n, min(a.sample, n), replace=False))
            row = {"cloud": cloud.name, "points": n, "runs": {}}
            jobs = [("pca", ["--method", "pca"])]
            jobs += [(q, ["--quality", q]) for q in a.quality]
            for label, opts in jobs:
                out = tmp / f"{label}.ply"
                r = run_estimate([str(cloud), "-o", str(out), *opts, *extra])
                normals = io.read(out).normals
                r["rmse_sample"] = rmse(angle_errors(normals[sample], gt[sample]))
                r.pop("stderr")
                row["runs"][label] = r
                print(f"{cloud.name} {label}: {r['seconds']:.1f} s, peak {r['peak_mib']:.0f} MiB,"
                      f" RMSE {r['rmse_sample']:.2f} | {r['summary']}", flush=True)
                out.unlink()
            if a.exact_sample:
                pidx = tmp / "sample.pidx"
                pidx.write_text("".join(f"{i}\n" for i in sample))
                out = tmp / "exact.ply"
                r = run_estimate([str(cloud), "-o", str(out), "--query-indices", str(pidx),
                                  *extra])
                normals = io.read(out).normals
                r["rmse_sample"] = rmse(angle_errors(normals, gt[sample]))
                r.pop("stderr")
                out.unlink()
                row["runs"]["exact@sample"] = r
                print(f"{cloud.name} exact at the {len(sample)} sample points: "
                      f"RMSE {r['rmse_sample']:.2f} ({r['seconds']:.1f} s)", flush=True)
            results.append(row)
    if a.json:
        a.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
