"""Scaling of tiled estimation (issue 44): ``pcnormal estimate --workers N --tile-points M``
against the untiled run, on a synthetic LiDAR-like cloud written as LAS and binary PLY.

Cloud (``--points``, default 10M; fixed seed)
    A grid of 50 m x 50 m blocks (about 100k points each) on a UTM-like offset (500 km E,
    4000 km N, 100 m up): a ground plane, and on a 4 x 4 grid of slots per block buildings
    (boxes standing on the ground: walls and roof, no floor; the ground under them is left out),
    tree crowns (spheres floating 1-4 m above it) and rings (tori lying flat above it), from
    :mod:`pcnormal.data.synthetic`. One point density over every surface (about 40 points/m2 at
    100k points per block), isotropic Gaussian noise ``--noise`` (5 mm). The exact normals are
    outward (ground: up) and kept in ``truth.npy`` beside the clouds. Generated block by block
    (memory of one block, about 100 MB, plus the writers' buffers): ``cloud.las`` (point format
    1, 1 mm scale, with ``intensity`` and ``classification`` set per surface, so that keeping
    every dimension is visible) and ``cloud.ply`` (binary little-endian, double x y z, ushort
    intensity, uchar classification). An earlier cloud in ``--out`` with the same settings is
    reused.

Runs, each its own process ``python -m pcnormal estimate IN -o OUT --method M --orient O
--overwrite`` (plus ``--workers N --tile-points T --threads 1`` when tiled; the CLI's flags
only, so the tiles' internals may change), per format, method and orientation: untiled (the
CLI's default threads: every free core), then each ``--workers`` value. ``--workers 1`` runs
the tiles in the client process, ``N > 1`` on a local Dask cluster of N processes of one thread
each; ``--threads 1`` (``--tile-threads``) makes one worker one core in both, so the scaling is
per worker.

Measured per run
    wall s        the process from start to exit (Python start-up and imports included)
    fixed s       the wall time of the same command on a ``--fixed-points`` (5,000) cloud of the
                  same kind, run just before it: start-up, imports, the local cluster's start
                  and close; ``net`` = wall - fixed
    estimate s    the CLI's own "wrote ... in X s" (estimation and orientation, no read/write)
    speed-up      wall (net speed-up: net) of workers=1 over this run's
    client GiB    peak resident memory (RSS) of the ``pcnormal`` process, polled every
                  ``--poll`` s (psutil)
    worker GiB    the largest peak RSS of any process below it (Dask's worker processes)
    sum GiB       the largest sum of RSS over the client and all its descendants at one poll
                  (RSS counts shared library pages once per process: an upper bound)
    RMSE / mean   unoriented angle error (degrees) against the exact normals, every point
    max|d|        tiled runs: the largest coordinate difference to the untiled run's normals up
                  to sign (PCA and jet: 0, bitwise equal); ``bitwise %`` the share of points
                  whose three stored values equal the untiled run's exactly (sign included)
    sign agree %  tiled runs: the share of points whose sign agrees with the untiled run's
    correct %     the share oriented like the truth (dot with the exact normal > 0, as
                  benchmarks/orient_bench.py and orient_scans.py score); not meaningful with
                  ``--orient none`` (the estimator's arbitrary signs)
    dims kept     intensity and classification of the output equal the input's
The tiles' balance (own points of the largest and smallest tile) is printed first, from this
checkout's ``pcnormal.tiles.make_tiling`` where it exists as today: an uneven tiling caps the
speed-up whatever the workers.

``--paper``: an estimate for 100M and 1B points on 2, 8, 32 and 128 workers from these
measurements, by Amdahl's law ``wall(n, W) = f + n * s + n / (W * r)``: ``f`` the measured fixed
cost of the largest ``--workers`` run, ``s`` the client's serial seconds per point and ``r`` one
worker's points per second, the least-squares fit of ``net = n * s + (n / r) / W`` over the
tiled runs (two runs, two unknowns); the client's memory as its peak on the small cloud plus its
measured peak bytes per point times ``n`` (an upper bound: RSS counts the resident pages of the
client's memory-mapped scratch arrays). The model and its assumptions are printed with the numbers.

Usage::

    python benchmarks/tiles_scale.py --out /data/tiles-bench --json tiles.json --paper
    python benchmarks/tiles_scale.py --points 300000 --tile-points 100000 --orient mst,none
    python benchmarks/tiles_scale.py --points 20000 --tile-points 8000 --methods jet,mambahfit

The subprocesses run this checkout's ``pcnormal`` (its root first on ``PYTHONPATH``).
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pcnormal import io  # noqa: E402
from pcnormal.data import synthetic  # noqa: E402
from pcnormal.data.evaluate import angle_errors, rmse  # noqa: E402

BLOCK = 50.0                          # block side, metres
SLOTS = 4                             # objects on a SLOTS x SLOTS grid of slots per block
BLOCK_POINTS = 100_000                # points per block, about
ORIGIN = np.array([500_000.0, 4_000_000.0, 100.0])
CLASSES = {"ground": 2, "building": 6, "tree": 5, "ring": 1}
INTENSITY = {"ground": (800, 100), "building": (1500, 200), "tree": (400, 80), "ring": (2500, 150)}
GIB = 2.0 ** 30
PAPER_POINTS = (100_000_000, 1_000_000_000)
PAPER_WORKERS = (2, 8, 32, 128)
MIN_NET_S = 10.0                      # shorter runs are mostly timing noise for the fit


# ---------------------------------------------------------------------------------------------
# the synthetic cloud

def _layout(rng: np.random.Generator) -> list:
    """The objects of one block: (kind, params) on the slot grid (coordinates in the block)."""
    slot = BLOCK / SLOTS
    objects = []
    for i in range(SLOTS):
        for j in range(SLOTS):
            cx, cy = (i + 0.5) * slot, (j + 0.5) * slot
            kind = rng.choice(["none", "building", "tree", "ring"], p=[0.2, 0.35, 0.3, 0.15])
            if kind == "building":
                w, d, h = rng.uniform(5, 10), rng.uniform(5, 10), rng.uniform(4, 15)
                jx, jy = (slot - w) / 2 - 0.5, (slot - d) / 2 - 0.5
                objects.append(("building", (cx + rng.uniform(-jx, jx), cy + rng.uniform(-jy, jy),
                                             w, d, h)))
            elif kind == "tree":
                r = rng.uniform(1.5, 3.0)
                objects.append(("tree", (cx, cy, r + rng.uniform(1.0, 4.0), r)))
            elif kind == "ring":
                big, small = rng.uniform(2.0, 3.5), rng.uniform(0.6, 1.2)
                objects.append(("ring", (cx, cy, small + rng.uniform(0.2, 1.0), big, small)))
    return objects


def _area(kind: str, p) -> float:
    if kind == "building":
        w, d, h = p[2:]
        return 2 * (w + d) * h + w * d
    if kind == "tree":
        return 4 * math.pi * p[3] ** 2
    return 4 * math.pi ** 2 * p[3] * p[4]


def _ground(rng, n: int, buildings: list) -> tuple:
    """n points uniform on the block, outside the buildings' footprints."""
    got, have = [], 0
    while have < n:
        xy = rng.uniform(0, BLOCK, (2 * (n - have) + 100, 2))
        keep = np.ones(len(xy), dtype=bool)
        for cx, cy, w, d, _ in buildings:
            keep &= ~((np.abs(xy[:, 0] - cx) < w / 2) & (np.abs(xy[:, 1] - cy) < d / 2))
        got.append(xy[keep])
        have += int(keep.sum())
    xy = np.concatenate(got)[:n]
    pts = np.c_[xy, np.zeros(n)]
    nrm = np.tile([0.0, 0.0, 1.0], (n, 1))
    return pts, nrm


def _building(rng, n: int, p) -> tuple:
    """n points on the walls and roof of a box standing on z = 0 (synthetic.box, floor left
    out)."""
    cx, cy, w, d, h = p
    pts, nrm, have = [], [], 0
    while have < n:
        q, m = synthetic.box(int(1.3 * (n - have)) + 50, size=(w, d, h), seed=rng)
        keep = m[:, 2] > -0.5
        pts.append(q[keep])
        nrm.append(m[keep])
        have += int(keep.sum())
    q, m = np.concatenate(pts)[:n], np.concatenate(nrm)[:n]
    return q + [cx, cy, h / 2], m


def block_cloud(seed: int, index: int, n: int, noise: float) -> tuple:
    """Block ``index``: (points in block coordinates, exact normals, kind per point (str))."""
    rng = np.random.default_rng([seed, index])
    objects = _layout(rng)
    buildings = [p for k, p in objects if k == "building"]
    ground_area = BLOCK ** 2 - sum(w * d for _, _, w, d, _ in buildings)
    areas = np.array([ground_area] + [_area(k, p) for k, p in objects])
    counts = rng.multinomial(n, areas / areas.sum())
    parts = [_ground(rng, int(counts[0]), buildings) + ("ground",)]
    for (kind, p), m in zip(objects, counts[1:]):
        m = int(m)
        if m == 0:
            continue
        if kind == "building":
            q, v = _building(rng, m, p)
        elif kind == "tree":
            q, v = synthetic.sphere(m, radius=p[3], seed=rng, centre=p[:3])
        else:
            q, v = synthetic.torus(m, R=p[3], r=p[4], seed=rng)
            q = q + p[:3]
        parts.append((q, v, kind))
    pts = np.concatenate([q for q, _, _ in parts])
    nrm = np.concatenate([v for _, v, _ in parts])
    kinds = np.concatenate([np.full(len(q), k, dtype=object) for q, _, k in parts])
    if noise > 0:
        pts = pts + rng.normal(0.0, noise, pts.shape)
    return pts, nrm, kinds, rng


def _block_counts(n: int) -> tuple:
    """(grid side G, points per block for the G*G blocks, in order)."""
    g = max(1, round(math.sqrt(n / BLOCK_POINTS)))
    base, extra = divmod(n, g * g)
    return g, [base + (1 if b < extra else 0) for b in range(g * g)]


def generate(folder: Path, n: int, seed: int, noise: float, formats: list) -> dict:
    """Write cloud.las / cloud.ply and truth.npy in ``folder`` (reused if present with the same
    settings). Returns the paths and whether anything was written."""
    meta_path = folder / "cloud.json"
    want = {"points": n, "seed": seed, "noise": noise, "version": 2}
    paths = {"las": folder / "cloud.las", "ply": folder / "cloud.ply",
             "truth": folder / "truth.npy", "intensity": folder / "intensity.npy",
             "classification": folder / "classification.npy"}
    have = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    if have == want and all(paths[k].exists()
                            for k in (*formats, "truth", "intensity", "classification")):
        return {"paths": paths, "written": [], "seconds": 0.0,
                "blocks": len(_block_counts(n)[1])}
    import laspy

    t0 = time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    meta_path.unlink(missing_ok=True)
    needed = list(formats)
    for f in ("las", "ply"):            # never a cloud of other settings beside the new one
        if f not in needed:
            paths[f].unlink(missing_ok=True)
    g, counts = _block_counts(n)
    truth = np.lib.format.open_memmap(paths["truth"], mode="w+", dtype=np.float64, shape=(n, 3))
    inten = np.lib.format.open_memmap(paths["intensity"], mode="w+", dtype=np.uint16,
                                      shape=(n,))
    klass = np.lib.format.open_memmap(paths["classification"], mode="w+", dtype=np.uint8,
                                      shape=(n,))
    las_writer = ply_file = None
    if "las" in needed:
        header = laspy.LasHeader(point_format=1, version="1.2")
        header.scales = np.array([0.001, 0.001, 0.001])
        header.offsets = ORIGIN.copy()
        las_writer = laspy.open(paths["las"], mode="w", header=header)
    ply_dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<u2"),
                          ("classification", "u1")])
    if "ply" in needed:
        ply_file = open(paths["ply"], "wb")
        ply_file.write(("ply\nformat binary_little_endian 1.0\n"
                        "comment pcnormal benchmarks/tiles_scale.py synthetic LiDAR tiles\n"
                        f"element vertex {n}\nproperty double x\nproperty double y\n"
                        "property double z\nproperty ushort intensity\n"
                        "property uchar classification\nend_header\n").encode("ascii"))
    try:
        at = 0
        for b, m in enumerate(counts):
            pts, nrm, kinds, rng = block_cloud(seed, b, m, noise)
            pts = pts + ORIGIN + [(b // g) * BLOCK, (b % g) * BLOCK, 0.0]
            cls = np.zeros(m, dtype=np.uint8)
            val = np.zeros(m)
            for kind, c in CLASSES.items():
                sel = kinds == kind
                cls[sel] = c
                mu, sd = INTENSITY[kind]
                val[sel] = rng.normal(mu, sd, int(sel.sum()))
            val = np.clip(np.rint(val), 0, 65535).astype(np.uint16)
            truth[at:at + m], inten[at:at + m], klass[at:at + m] = nrm, val, cls
            at += m
            if las_writer is not None:
                rec = laspy.ScaleAwarePointRecord.zeros(m, header=las_writer.header)
                rec.x, rec.y, rec.z = pts[:, 0], pts[:, 1], pts[:, 2]
                rec.intensity, rec.classification = val, cls
                las_writer.write_points(rec)
            if ply_file is not None:
                rows = np.empty(m, dtype=ply_dtype)
                rows["x"], rows["y"], rows["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
                rows["intensity"], rows["classification"] = val, cls
                ply_file.write(rows.tobytes())
    finally:
        if las_writer is not None:
            las_writer.close()
        if ply_file is not None:
            ply_file.close()
    truth.flush()
    inten.flush()
    klass.flush()
    del truth, inten, klass
    meta_path.write_text(json.dumps(want))
    return {"paths": paths, "written": needed, "seconds": time.perf_counter() - t0,
            "blocks": len(counts)}


# ---------------------------------------------------------------------------------------------
# one run of the CLI, with its memory

_TILE_LINE = re.compile(r"tiles?:? (?:\d+/)?(\d+)")
_WROTE_LINE = re.compile(r"wrote \d+ normals \((.*)\).* in ([0-9.]+) s")
_TILES_IN = re.compile(r"in (\d+) tiles")
_PHASE_LINE = re.compile(r"^pcnormal: tiles: (\w+): ")


def run_cli(args: list, poll: float, timeout: float | None = None) -> dict:
    """``python -m pcnormal ARGS`` in its own process: wall seconds, peak RSS of the process and
    of each descendant, the largest RSS sum at one poll, time-stamped stderr lines."""
    import psutil

    lines = []
    env = dict(os.environ)              # this checkout's pcnormal, whatever is installed
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([env["PYTHONPATH"]]
                                                       if env.get("PYTHONPATH") else []))
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "pcnormal", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, errors="replace", env=env)

    def read_stderr():
        for line in proc.stderr:
            lines.append((time.perf_counter() - t0, line.rstrip("\n")))

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    client_peak, sum_peak, peaks, names = 0, 0, {}, {}
    try:
        me = psutil.Process(proc.pid)
        while proc.poll() is None:
            if timeout is not None and time.perf_counter() - t0 > timeout:
                proc.kill()
                break
            try:
                rss = me.memory_info().rss
                kids = me.children(recursive=True)
            except psutil.NoSuchProcess:
                break
            total = rss
            for kid in kids:
                try:
                    r = kid.memory_info().rss
                    if kid.pid not in names:
                        names[kid.pid] = " ".join(kid.cmdline())[:160]
                except psutil.Error:
                    continue
                peaks[kid.pid] = max(peaks.get(kid.pid, 0), r)
                total += r
            client_peak = max(client_peak, rss)
            sum_peak = max(sum_peak, total)
            time.sleep(poll)
    except psutil.NoSuchProcess:
        pass
    rc = proc.wait()
    wall = time.perf_counter() - t0
    reader.join(timeout=5)
    out = {"rc": rc, "wall_s": wall, "client_peak_bytes": client_peak,
           "worker_peak_bytes": max(peaks.values(), default=0), "sum_peak_bytes": sum_peak,
           "descendants": [{"pid": p, "peak_bytes": peaks[p], "cmdline": names.get(p, "")}
                           for p in sorted(peaks)],
           "stderr_tail": [text for _, text in lines[-15:]]}
    out.update(_phases(lines))
    return out


def _phases(lines: list) -> dict:
    """Tiles and the CLI's own estimate seconds from its stderr (None where not printed), and
    ``phase_s``: the seconds of each tile phase (read, estimate, orient, write: from the time
    its line appeared to the next phase's, the last one to the ``wrote`` line)."""
    tiles, estimate_s = None, None
    starts = [(t, m.group(1)) for t, text in lines for m in [_PHASE_LINE.search(text)] if m]
    end = next((t for t, text in lines if _WROTE_LINE.search(text)), None)
    phase_s = {}
    for i, (t, name) in enumerate(starts):
        stop = starts[i + 1][0] if i + 1 < len(starts) else end
        if stop is not None:
            phase_s[name] = stop - t
    for _, text in lines:
        m = _WROTE_LINE.search(text)
        if m:
            estimate_s = float(m.group(2))
            t = _TILES_IN.search(m.group(1))
            tiles = int(t.group(1)) if t else 1
        m = _TILE_LINE.search(text)
        if m and tiles is None:
            tiles = int(m.group(1))
    return {"tiles": tiles, "estimate_s": estimate_s, "phase_s": phase_s or None}


# ---------------------------------------------------------------------------------------------
# scoring

def _output_dims(path: Path, fmt: str) -> tuple:
    if fmt == "las":
        import laspy

        las = laspy.read(path)
        return np.asarray(las.intensity), np.asarray(las.classification)
    from plyfile import PlyData

    v = PlyData.read(str(path), mmap=True)["vertex"]
    return np.asarray(v["intensity"]), np.asarray(v["classification"])


def score(out_path: Path, fmt: str, paths: dict, untiled: np.ndarray | None,
          run: dict) -> np.ndarray:
    """Fill ``run`` with the scores of the output file; returns its normals."""
    normals = io.read(out_path).normals
    truth = np.load(paths["truth"], mmap_mode="r")
    if normals is None or len(normals) != len(truth):
        raise SystemExit(f"{out_path}: no normals or {0 if normals is None else len(normals)} "
                         f"points for {len(truth)}")
    err = angle_errors(normals, truth)
    run["rmse_deg"] = rmse(err)
    run["mean_deg"] = float(err.mean())
    del err
    run["correct_pct"] = 100.0 * float(np.mean(np.einsum("ij,ij->i", normals, truth) > 0))
    inten, klass = _output_dims(out_path, fmt)
    run["dims_kept"] = bool(np.array_equal(inten, np.load(paths["intensity"], mmap_mode="r"))
                            and np.array_equal(klass, np.load(paths["classification"],
                                                              mmap_mode="r")))
    if untiled is not None:
        dot = np.einsum("ij,ij->i", normals, untiled)
        sign = np.where(dot < 0, -1.0, 1.0)[:, None]
        run["max_diff"] = float(np.abs(normals * sign - untiled).max())
        run["bitwise_pct"] = 100.0 * float(np.mean(np.all(normals == untiled, axis=1)))
        run["sign_agree_pct"] = 100.0 * float(np.mean(dot > 0))
    return normals


# ---------------------------------------------------------------------------------------------
# the report

def _f(v, fmt="{:.2f}", none="-"):
    return none if v is None else fmt.format(v)


def _last_error(tail: list) -> str:
    """The last non-empty stderr line, for the table (the whole tail is in the JSON)."""
    text = next((t for t in reversed(tail) if t.strip()), "")
    return text.replace("|", "/")[:200]


def _net(r: dict):
    """Wall seconds less the fixed cost (the same command on the small cloud), or None."""
    return None if r.get("fixed_s") is None else r["wall_s"] - r["fixed_s"]


def _speedups(runs: list) -> None:
    """Each tiled run's speed-up against workers=1 of its group: wall and net of fixed cost."""
    one = {(r["format"], r["method"], r["orient"]): r for r in runs
           if r["workers"] == 1 and r["rc"] == 0}
    for r in runs:
        base = one.get((r["format"], r["method"], r["orient"]))
        r["speedup"] = r["net_speedup"] = None
        if r["workers"] is None or base is None or r["rc"] != 0:
            continue
        r["speedup"] = base["wall_s"] / r["wall_s"]
        if _net(base) and _net(r) and _net(r) > 0:
            r["net_speedup"] = _net(base) / _net(r)


def table(runs: list) -> str:
    rows = ["| format | method | orient | run | tiles | wall s | fixed s | estimate s | speed-up "
            "| net speed-up | client GiB | worker GiB | sum GiB | RMSE ° | mean ° | max\\|d\\| "
            "| bitwise % | sign agree % | correct % | dims kept |",
            "|" + "---|" * 20]
    for r in runs:
        if r["rc"] != 0:
            rows.append(f"| {r['format']} | {r['method']} | {r['orient']} | {r['run']} | "
                        f"failed (exit {r['rc']}): {_last_error(r['stderr_tail'])} "
                        + "| " * 15 + "|")
            continue
        rows.append(
            f"| {r['format']} | {r['method']} | {r['orient']} | {r['run']} | "
            f"{_f(r['tiles'], '{}')} | {r['wall_s']:.1f} | {_f(r.get('fixed_s'), '{:.1f}')} | "
            f"{_f(r['estimate_s'], '{:.1f}')} | {_f(r.get('speedup'))} | "
            f"{_f(r.get('net_speedup'))} | {r['client_peak_bytes'] / GIB:.2f} | "
            f"{_f(r['worker_peak_bytes'] / GIB if r['worker_peak_bytes'] else None)} | "
            f"{r['sum_peak_bytes'] / GIB:.2f} | {r['rmse_deg']:.3f} | {r['mean_deg']:.3f} | "
            f"{_f(r.get('max_diff'), '{:.1e}')} | {_f(r.get('bitwise_pct'), '{:.2f}')} | "
            f"{_f(r.get('sign_agree_pct'), '{:.2f}')} | {r['correct_pct']:.2f} | "
            f"{'yes' if r['dims_kept'] else 'NO'} |")
    return "\n".join(rows)


MODEL = ("Model (Amdahl): wall(n, W) = f + n * s + n / (W * r). f: the fixed cost, measured as the "
         "wall time of the same command on a {small:,}-point cloud (start-up, imports, the local "
         "cluster's start and close); s: the serial seconds per point (the client's chunked "
         "read and spill, the regions it reads for each task, the stitch, the chunked write); "
         "r: the points per second of one worker. s and r are the least-squares fit of wall - f "
         "= n * s + (n / r) / W over the tiled runs (workers {workers}) at n = {n:,} (with two "
         "runs: two equations, two unknowns), no other input. Client memory: its peak on the "
         "small cloud plus the measured peak bytes per point times n (an upper bound: the client "
         "holds a chunk, the regions in flight and memory-mapped scratch arrays, whose resident "
         "pages RSS counts). Assumed: s linear in n, r independent of n and W (tiles of the same "
         "size; no network or disk contention), f as measured at the largest W here. On a "
         "machine with as many cores as workers, the client shares them with the workers here.")


def paper(runs: list, n: int, small: int) -> tuple:
    """The Amdahl estimate per (format, method, orient) group: (text, records)."""
    groups = {}
    for r in runs:
        if r["rc"] == 0 and r["workers"] is not None and r.get("fixed_s") is not None:
            groups.setdefault((r["format"], r["method"], r["orient"]), []).append(r)
    if not groups:
        return ("--paper: no estimate (it needs successful tiled runs with their fixed cost: "
                "--fixed-points above 0)"), []
    ws = sorted({r["workers"] for rs in groups.values() for r in rs})
    lines, records = [MODEL.format(small=small, n=n, workers=", ".join(map(str, ws)))], []
    for key, rs in groups.items():
        head = f"\n{key[0]} {key[1]} orient {key[2]}: "
        w = np.array([r["workers"] for r in rs], dtype=np.float64)
        if len(set(w)) < 2:
            lines.append(head + "needs tiled runs at two or more --workers values")
            continue
        y = np.array([_net(r) for r in rs])
        (serial, parallel), *_ = np.linalg.lstsq(np.c_[np.ones(len(w)), 1.0 / w], y, rcond=None)
        top = max(rs, key=lambda r: r["workers"])
        f = top["fixed_s"]
        mem = max(0.0, (top["client_peak_bytes"] - top["fixed_client_peak_bytes"]) / n)
        base = top["fixed_client_peak_bytes"]
        rec = {"format": key[0], "method": key[1], "orient": key[2], "fixed_s": f,
               "serial_s": float(serial), "parallel_s": float(parallel),
               "client_bytes_per_point": mem, "estimates": []}
        measured = ", ".join(f"W={r['workers']}: {r['wall_s']:.1f} s wall, {_net(r):.1f} s net"
                             for r in sorted(rs, key=lambda r: r["workers"]))
        if min(y) < MIN_NET_S:
            lines.append(head + f"{measured}: too short to split into serial and parallel "
                         f"work (every net time must be at least {MIN_NET_S:.0f} s; use more "
                         "--points)")
            records.append(rec)
            continue
        if parallel <= 0 or serial < 0:
            what = ("no parallel part measured" if parallel <= 0
                    else "a negative serial part fitted (timing noise)")
            lines.append(head + f"{what} ({measured}): nothing to extrapolate"
                         + (": adding workers did not shorten the run (is the tile work split "
                            "evenly?)" if parallel <= 0 else ""))
            records.append(rec)
            continue
        s, r_w = float(serial) / n, n / float(parallel)
        rec.update(serial_s_per_point=s, worker_points_per_s=r_w)
        lines.append(head + f"{measured}; fit: serial {serial:.1f} s = {s * 1e6:.3f} µs/point, "
                     f"parallel {parallel:.1f} s on one worker = {r_w:,.0f} points/s per "
                     f"worker; f = {f:.1f} s; client {mem:.0f} bytes/point over "
                     f"{base / GIB:.2f} GiB")
        lines.append("\n| points | client GiB | " + " | ".join(f"W={x} h" for x in PAPER_WORKERS)
                     + " | serial h | speed-up W=128 |")
        lines.append("|---|---|" + "---|" * (len(PAPER_WORKERS) + 2))
        for big in PAPER_POINTS:
            hours = [(f + big * s + big / (x * r_w)) / 3600 for x in PAPER_WORKERS]
            one = (f + big * s + big / r_w) / 3600
            gib = (base + big * mem) / GIB
            rec["estimates"].append({"points": big, "client_gib": gib,
                                     "hours": dict(zip(PAPER_WORKERS, hours)),
                                     "serial_hours": big * s / 3600, "one_worker_hours": one})
            lines.append(f"| {big:,} | {gib:,.0f} | " + " | ".join(f"{h:.2f}" for h in hours)
                         + f" | {big * s / 3600:.2f} | {one / hours[-1]:.1f} |")
        records.append(rec)
    return "\n".join(lines), records


# ---------------------------------------------------------------------------------------------

def tile_balance(path: Path, tile_points: int | None) -> dict | None:
    """The own points per tile that this checkout's ``pcnormal.tiles.make_tiling`` gives the
    cloud (the CLI's tiles; None where that function is not there as today)."""
    try:
        from pcnormal.tiles import DEFAULT_TILE_POINTS, make_tiling

        points = io.read(path).points
        tiling = make_tiling(points, tile_points or DEFAULT_TILE_POINTS)
        own = np.array([len(t.own) for t in tiling.tiles])
    except (ImportError, AttributeError, TypeError):
        return None
    return {"tiles": len(own), "largest_pct": 100.0 * own.max() / own.sum(),
            "smallest_pct": 100.0 * own.min() / own.sum(), "own_points": own.tolist()}


def _remove_generated(gen: dict) -> None:
    """Remove what :func:`generate` wrote in this run (a reused cloud stays)."""
    if not gen["written"]:
        return
    for key in [*gen["written"], "truth", "intensity", "classification"]:
        gen["paths"][key].unlink(missing_ok=True)
    gen["paths"]["truth"].with_name("cloud.json").unlink(missing_ok=True)


def _csv(text: str, cast=str) -> list:
    return [cast(x.strip()) for x in text.split(",") if x.strip()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--out", type=Path, default=None,
                    help="folder for the clouds and outputs [default: a temporary folder]")
    ap.add_argument("--formats", default="las,ply")
    ap.add_argument("--methods", default="pca", help="pca, jet, mambahfit (comma-separated)")
    ap.add_argument("--quality", default="fast", help="--quality for mambahfit [fast]")
    ap.add_argument("--orient", default="mst", help="mst, none (comma-separated) [mst]")
    ap.add_argument("--workers", default="1,2", help="tiled runs (comma-separated) [1,2]")
    ap.add_argument("--tile-points", type=int, default=None,
                    help="--tile-points of the tiled runs [the CLI's default]")
    ap.add_argument("--tile-threads", type=int, default=1,
                    help="--threads of the tiled runs (per worker; 0: the CLI's default) [1]")
    ap.add_argument("--untiled", action=argparse.BooleanOptionalAction, default=True,
                    help="also run untiled (the reference of max|d| and sign agree) [yes]")
    ap.add_argument("--noise", type=float, default=0.005, help="noise sigma, metres [0.005]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--poll", type=float, default=0.15, help="memory poll interval, s [0.15]")
    ap.add_argument("--timeout", type=float, default=None, help="per run, s [none]")
    ap.add_argument("--fixed-points", type=int, default=5000,
                    help="points of the small cloud that measures each command's fixed cost "
                         "(0: not measured, no --paper estimate) [5000]")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--paper", action="store_true", help="print the 100M-1B estimate")
    ap.add_argument("--keep", action="store_true", help="keep the clouds and the outputs")
    args = ap.parse_args(argv)
    formats, methods = _csv(args.formats), _csv(args.methods)
    orients, workers = _csv(args.orient), _csv(args.workers, int)
    for f in formats:
        if f not in ("las", "ply"):
            ap.error(f"--formats: {f!r} is not las or ply")
    for m in methods:
        if m not in ("pca", "jet", "mambahfit"):
            ap.error(f"--methods: {m!r} is not pca, jet or mambahfit")
    for o in orients:
        if o not in ("mst", "none"):
            ap.error(f"--orient: {o!r} is not mst or none")
    if any(w < 1 for w in workers) or args.points < 1:
        ap.error("--workers and --points must be at least 1")

    temp = args.out is None
    folder = Path(tempfile.mkdtemp(prefix="tiles-scale-")) if temp else args.out
    folder.mkdir(parents=True, exist_ok=True)
    import psutil

    print(f"# tiles_scale: {args.points:,} points; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}, "
          f"{psutil.virtual_memory().total / GIB:.0f} GiB; python {platform.python_version()}",
          flush=True)
    gen = generate(folder, args.points, args.seed, args.noise, formats)
    paths = gen["paths"]
    print(f"# cloud: {', '.join(gen['written']) or 'reused'} in {gen['seconds']:.1f} s ("
          + ", ".join(f"{f} {paths[f].stat().st_size / 2 ** 20:.0f} MiB" for f in formats)
          + f") in {folder}", flush=True)

    balance = {}
    if workers:
        for fmt in formats:
            balance[fmt] = b = tile_balance(paths[fmt], args.tile_points)
            print(f"# {fmt} tiling (pcnormal.tiles.make_tiling): " + (
                "not available" if b is None else
                f"{b['tiles']} tiles, own points: largest {b['largest_pct']:.1f} %, smallest "
                f"{b['smallest_pct']:.1f} % (even: {100 / b['tiles']:.1f} %)"), flush=True)
    small = None
    if args.fixed_points > 0:
        small = generate(folder / "small", args.fixed_points, args.seed, args.noise, formats)
    runs, failed, written = [], False, []
    plan = ([None] if args.untiled else []) + workers

    def cli_args(src, out, method, orient, w):
        cli = ["estimate", str(src), "-o", str(out), "--method", method, "--orient", orient,
               "--overwrite"]
        if method == "mambahfit":
            cli += ["--quality", args.quality]
        if w is not None:
            cli += ["--workers", str(w)]
            if args.tile_points is not None:
                cli += ["--tile-points", str(args.tile_points)]
            if args.tile_threads > 0:
                cli += ["--threads", str(args.tile_threads)]
        return cli

    try:
        for fmt, method, orient in itertools.product(formats, methods, orients):
            untiled = None
            for w in plan:
                name = "untiled" if w is None else f"workers={w}"
                out = folder / f"out-{method}-{orient}-{name.replace('=', '')}.{fmt}"
                run = {"format": fmt, "method": method, "orient": orient, "run": name,
                       "workers": w, "fixed_s": None}
                if small is not None:          # the fixed cost, just before, same flags
                    tiny = folder / "small" / out.name
                    written.append(tiny)
                    fixed = run_cli(cli_args(small["paths"][fmt], tiny, method, orient, w),
                                    args.poll, args.timeout)
                    tiny.unlink(missing_ok=True)
                    if fixed["rc"] == 0:
                        run.update(fixed_s=fixed["wall_s"],
                                   fixed_client_peak_bytes=fixed["client_peak_bytes"])
                    run["fixed_run"] = fixed
                cli = cli_args(paths[fmt], out, method, orient, w)
                run["args"] = cli
                run.update(run_cli(cli, args.poll, args.timeout))
                written.append(out)
                if run["rc"] == 0:
                    normals = score(out, fmt, paths, untiled, run)
                    if w is None:
                        untiled = normals
                    del normals
                else:
                    failed = True
                if not args.keep and w is not None:
                    out.unlink(missing_ok=True)
                runs.append(run)
                print(f"# {fmt} {method} {orient} {name}: exit {run['rc']}, "
                      f"{run['wall_s']:.1f} s (fixed {_f(run['fixed_s'], '{:.1f}')} s)",
                      flush=True)
            del untiled
    finally:
        if not args.keep:
            for p in written:
                p.unlink(missing_ok=True)
            if temp:
                shutil.rmtree(folder, ignore_errors=True)
            else:
                _remove_generated(gen)
                if small is not None:
                    _remove_generated(small)
                    shutil.rmtree(folder / "small", ignore_errors=True)

    _speedups(runs)
    print()
    print(table(runs))
    result = {"points": args.points, "machine": {
        "cpu": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
        "memory_gib": psutil.virtual_memory().total / GIB, "python": platform.python_version()},
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "cloud": {"blocks": gen.get("blocks"), "generate_s": gen["seconds"],
                  "written": gen["written"]},
        "tiling": balance, "runs": runs}
    if args.paper:
        text, records = paper(runs, args.points, args.fixed_points)
        print()
        print(text)
        result["paper"] = records
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
