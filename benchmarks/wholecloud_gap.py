"""Where the whole-cloud default loses to the network at every point, query point by query point.

    python benchmarks/wholecloud_gap.py DIR [--list testset_all.txt] [--max-queries 50]
        [--quality balanced] [--time-budget SECONDS --rate PATCHES_PER_S] [--cache DIR]
        [--json OUT] [--face-planes]

DIR is a PCPNet-layout benchmark (``pcnormal make-dataset --benchmark``). For each cloud the
default runs at its first ``--max-queries`` ``.pidx`` points (``whole_cloud_normals(targets=...)``,
whose answer there equals the full run's) beside the network at the same points; network
normals are cached per cloud under ``--cache`` (the file ``pcnormal benchmark --cache`` keeps, so
the two share it). Without ``--time-budget`` the plan alone decides (``--time-budget 0`` of the
CLI), so that a result does not depend on the rate this machine has stored.

Each query point the transfer answers (not a network point) is put in one class, by the
candidates the transfer chose from (its own k*-scale normal, and the network normals and the
k*-scale normals of its 16 nearest neighbours) against the exact normal:

- ``noise-limited``: k* >= 160, the answer is the own wide normal plus the network's correction;
- ``sharp, chose wrongly``: a candidate was within 5 deg of the network's error, and the answer
  more than 5 deg worse than that candidate;
- ``sharp, no candidate``: no candidate within 5 deg of the network's error;
- ``sharp, fine``: the rest.

Prints the benchmark's Avg (mean over categories of the per-shape RMSE) for the network and the
default, the share of the pooled squared-error gap (sum of default^2 - network^2 over all query
points) per class, per number of network points among the 16 neighbours and per shape, and two
oracle bounds: the Avg when each transferred point takes, of its candidates, the one nearest
the truth (own and network normals only; and all candidates). An oracle near the network's
Avg says the candidates hold the answer and the choice loses it; far from it, that the network
is missing around those points. Not a speed benchmark.
"""
from __future__ import annotations

import argparse
import dataclasses
import collections
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from pcnormal import io  # noqa: E402
from pcnormal.data.evaluate import (BenchmarkResult, ShapeResult, angle_errors,  # noqa: E402
                                    base_name, category_of, format_table, rmse,
                                    table_categories)
from pcnormal.estimators import wholecloud as wc  # noqa: E402
from pcnormal.estimators.wholecloud import pipeline  # noqa: E402
from pcnormal.neighbours import build_tree  # noqa: E402
from wholecloud_sample import CachedNetwork  # noqa: E402

NEAR_DEG = 5.0      # "a candidate as good as the network": within this of its error


class TransferSpy:
    """Wraps the pipeline's ``transfer`` for one run and keeps, per transferred row, the candidates
    it chose from and what it chose (the lab's view of the transfer; the pipeline is unchanged)."""

    def __init__(self):
        self.rows, self.chosen, self.own, self.netc, self.nks, self.noisy = ([] for _ in range(6))

    def __enter__(self):
        self._orig = pipeline.transfer

        def spy(index, rows, own, have, netn, nks_of, kt, ki, sigma, workers, **kw):
            out = self._orig(index, rows, own, have, netn, nks_of, kt, ki, sigma, workers, **kw)
            _, nb = index.query(rows, kt, workers=workers)
            self.rows.append(np.asarray(rows).copy())
            self.chosen.append(out.copy())
            self.own.append(own.copy())
            self.netc.append(np.where(have[nb][:, :, None], netn[nb], np.nan))
            self.nks.append(nks_of(nb))
            self.noisy.append(np.full(len(rows), ki >= wc.NOISE_LIMITED_K))
            return out

        pipeline.transfer = spy
        return self

    def __exit__(self, *exc):
        pipeline.transfer = self._orig

    def arrays(self) -> dict:
        if not self.rows:
            return {}
        return {k: np.concatenate(getattr(self, k))
                for k in ("rows", "chosen", "own", "netc", "nks", "noisy")}


def measure(directory: Path, name: str, n_queries: int, settings: wc.Settings, cache: Path,
            threads: int) -> dict:
    points = io.read(directory / f"{name}.xyz").points
    exact = np.loadtxt(directory / f"{name}.normals")
    queries = np.loadtxt(directory / f"{name}.pidx", dtype=np.int64).reshape(-1)[:n_queries]
    index = build_tree(points)
    net = CachedNetwork(points, index, cache / f"{name}.npz", threads)
    rep = wc.WholeCloudReport()
    with TransferSpy() as spy:
        out = wc.whole_cloud_normals(points, net, settings, index=index, targets=queries,
                                     workers=threads, report=rep)
    e_net = angle_errors(net(queries), exact[queries])
    e_def = angle_errors(out, exact[queries])
    rec = spy.arrays()
    cls = np.array(["network point"] * len(queries), dtype=object)
    n_net = np.full(len(queries), -1)
    oracle_net, oracle_all = e_def.copy(), e_def.copy()
    if rec:
        at = {int(r): i for i, r in enumerate(rec["rows"])}
        for j, q in enumerate(queries):
            i = at.get(int(q))
            if i is None:
                continue
            truth = exact[q]
            own = angle_errors(rec["own"][i:i + 1], truth[None])[0]
            have = ~np.isnan(rec["netc"][i, :, 0])
            netc = angle_errors(rec["netc"][i, have], np.broadcast_to(truth, (have.sum(), 3)))
            nks = angle_errors(rec["nks"][i], np.broadcast_to(truth, rec["nks"][i].shape))
            n_net[j] = int(have.sum())
            oracle_net[j] = min(own, netc.min(initial=np.inf))
            oracle_all[j] = min(oracle_net[j], nks.min())
            best = oracle_all[j]
            if rec["noisy"][i]:
                cls[j] = "noise-limited"
            elif best > e_net[j] + NEAR_DEG:
                cls[j] = "sharp, no candidate"
            elif e_def[j] > best + NEAR_DEG:
                cls[j] = "sharp, chose wrongly"
            else:
                cls[j] = "sharp, fine"
    return {"name": name, "category": category_of(name), "shape": base_name(name),
            "k_star": rep.k_star, "network_share": rep.network_share,
            "face_planes": rep.face_planes,
            "network": e_net.tolist(), "default": e_def.tolist(), "class": cls.tolist(),
            "network_neighbours": n_net.tolist(), "oracle_network": oracle_net.tolist(),
            "oracle_all": oracle_all.tolist()}


def as_result(results: list, key: str, method: str) -> BenchmarkResult:
    """The per-query errors under ``key`` as a :class:`BenchmarkResult` (its category means are
    the benchmark's table)."""
    return BenchmarkResult(method, {}, [
        ShapeResult(r["name"], r["category"], len(r[key]), rmse(np.asarray(r[key])), np.nan,
                    {}, 0.0) for r in results])


def report(results: list) -> str:
    net = as_result(results, "network", "network, every point")
    default = as_result(results, "default", "default")
    lines = [format_table([net, default])]
    m_net, m_def = net.category_means(), default.category_means()
    gaps = [f"{m_def[c] - m_net[c]:+.2f}" if c in m_net else "—"
            for c in (*table_categories([net]), "Avg")]
    lines.append("| default - network | " + " | ".join(gaps) + " |")
    for key, label in (("oracle_network", "oracle: best of own and network normals"),
                       ("oracle_all", "oracle: best of every candidate")):
        lines.append(f"{label}: Avg {as_result(results, key, key).category_means()['Avg']:.2f}")
    gap = collections.defaultdict(float)
    count = collections.Counter()
    by_nn = collections.defaultdict(float)
    by_shape = collections.defaultdict(float)
    for r in results:
        d = np.square(r["default"]) - np.square(r["network"])
        for c, nn, x in zip(r["class"], r["network_neighbours"], d):
            gap[c] += x
            count[c] += 1
            if nn >= 0:
                by_nn[min(nn, 3)] += x
            by_shape[r["shape"]] += x
    total = sum(gap.values()) or 1.0
    lines.append(f"pooled squared-error gap by class ({sum(count.values())} query points):")
    for c in sorted(gap, key=lambda c: -gap[c]):
        lines.append(f"  {c:22s} {count[c]:6d} points  {gap[c] / total:+.2f}")
    lines.append("by network points among the 16 neighbours (transferred points): "
                 + ", ".join(f"{'3+' if k == 3 else k}: {v / total:+.2f}"
                             for k, v in sorted(by_nn.items())))
    top = sorted(by_shape.items(), key=lambda kv: -kv[1])[:8]
    lines.append("by shape (largest): " + ", ".join(f"{k} {v / total:+.2f}" for k, v in top))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--list", default="testset_all.txt")
    ap.add_argument("--max-queries", type=int, default=50)
    ap.add_argument("--quality", default="balanced", choices=list(wc.QUALITIES))
    ap.add_argument("--time-budget", type=float, default=None, help="seconds of network time")
    ap.add_argument("--rate", type=float, default=None, help="patches/s for --time-budget")
    ap.add_argument("--cache", type=Path, default=Path(".wholecloud_cache"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="per-query records, one per line")
    ap.add_argument("--face-planes", action="store_true",
                    help="with the experimental face planes (estimate(..., face_planes=True))")
    a = ap.parse_args()
    if (a.time_budget is None) != (a.rate is None):
        ap.error("--time-budget and --rate go together")
    settings = wc.with_budget(wc.settings_for(a.quality), a.time_budget, a.rate)
    if a.face_planes:
        settings = dataclasses.replace(settings, face_planes=True)
    names = (a.dir / a.list).read_text().split()
    results = []
    out = a.json.open("w") if a.json else None
    for name in names:
        r = measure(a.dir, name, a.max_queries, settings, a.cache, a.threads)
        results.append(r)
        print(f"{name}: k* {r['k_star']}, network {np.sqrt(np.mean(np.square(r['network']))):.2f}"
              f", default {np.sqrt(np.mean(np.square(r['default']))):.2f}", file=sys.stderr,
              flush=True)
        if out:
            out.write(json.dumps(r) + "\n")
            out.flush()
    print(report(results))


if __name__ == "__main__":
    main()
