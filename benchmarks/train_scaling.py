"""Training throughput on this machine: threads in one process against data-parallel processes.

Runs ``pcnormal.train`` for a few steps in each layout (``--layouts``, as PROCESSESxTHREADS) on
the same synthetic training set (sphere, torus and box clouds with exact normals, written in the
PCPNet layout to a temporary folder), with the campaign's settings: the compiled fast step,
bf16 on AMX CPUs, batch 64, N = 700. The first ``--warmup`` steps (compilation) are left out;
the median patches/s of the rest is reported, from the run's own log. Run it on an idle machine.

    python benchmarks/train_scaling.py                        # 1x1, 1x2, 2x1 (about 6 min)
    python benchmarks/train_scaling.py --layouts 1x1,4x1,1x4 --steps 12
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcnormal.data import synthetic  # noqa: E402
from pcnormal.train import TrainConfig, read_log, train  # noqa: E402


def write_set(folder: Path, points: int = 20_000) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    clouds = {"sphere": synthetic.sphere(points, seed=1), "torus": synthetic.torus(points, seed=2),
              "box": synthetic.box(points, seed=3)}
    for name, (p, n) in clouds.items():
        np.savetxt(folder / f"{name}.xyz", p, fmt="%.7f")
        np.savetxt(folder / f"{name}.normals", n, fmt="%.7f")
    (folder / "train.txt").write_text("".join(f"{k}\n" for k in clouds))
    return folder


def measure(data: Path, run_dir: Path, processes: int, threads: int, args) -> dict:
    cfg = TrainConfig(data=[str(data)], lists=["train.txt"], out=str(run_dir), model=args.model,
                      patch_size=args.n, batch_size=args.batch, patches_per_shape=10_000,
                      epochs=1, max_steps=args.warmup + args.steps, processes=processes,
                      num_threads=threads, log_every=1, precision=args.precision,
                      train_step="compiled", seed=1)
    t0 = time.perf_counter()
    train(cfg)
    wall = time.perf_counter() - t0
    rates = [r["patches_per_s"] for r in read_log(run_dir) if r.get("kind") == "train"]
    rates = rates[args.warmup:]
    return {"layout": f"{processes}x{threads}", "processes": processes, "threads": threads,
            "median_patches_per_s": statistics.median(rates), "min": min(rates), "max": max(rates),
            "steps": len(rates), "wall_s": round(wall, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layouts", default="1x1,1x2,2x1", help="PROCESSESxTHREADS, comma-separated")
    ap.add_argument("--model", default="ours-l", choices=["ours-l", "ours"])
    ap.add_argument("--n", type=int, default=700)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=8, help="measured steps per layout")
    ap.add_argument("--warmup", type=int, default=2, help="steps left out (compilation)")
    ap.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"])
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)
    layouts = [tuple(int(x) for x in lay.lower().split("x")) for lay in args.layouts.split(",")]
    results = []
    with tempfile.TemporaryDirectory(prefix="pcnormal-scaling-") as tmp:
        data = write_set(Path(tmp) / "data")
        for processes, threads in layouts:
            res = measure(data, Path(tmp) / f"run-{processes}x{threads}", processes, threads, args)
            results.append(res)
            print(f"{res['layout']:>6}  {res['median_patches_per_s']:7.1f} patches/s "
                  f"(min {res['min']:.1f}, max {res['max']:.1f}, {res['steps']} steps, "
                  f"{res['wall_s']} s in all)", flush=True)
    base = results[0]["median_patches_per_s"]
    print(f"{args.model}, N = {args.n}, batch {args.batch}; x the first layout: "
          + ", ".join(f"{r['layout']} {r['median_patches_per_s'] / base:.2f}" for r in results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
