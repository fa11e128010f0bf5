"""Accuracy measures and the PCPNet-layout benchmark (spec section 1, "Evaluation").

Conventions:
- Angles are in **degrees**. The default error is **unoriented**: ang = degrees(arccos(|n̂·n|)),
  after normalising both vectors, so a flipped normal counts as correct.
- Per shape: RMSE = sqrt(mean ang²) over the evaluated points, PGP(α) = fraction with ang < α.
- Categories follow PCPNet's file names: clean ("None"), white noise at 0.12% / 0.6% / 1.2% of
  the bounding-box diagonal ("Low"/"Med"/"High"), striped and gradient density ("Stripe"/"Grad").
  The table's "Avg" is the mean of the six category means, as in the paper.
- The scan benchmark (:mod:`pcnormal.data.scan_data`) adds its own categories, by the same rule
  (name suffixes): "CamLow", "CamHigh", "LiDAR", "Merged"; a table shows the categories its
  results hold ("Avg" over those).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

CATEGORIES = ("None", "Low", "Med", "High", "Stripe", "Grad")
SCAN_CATEGORIES = ("CamLow", "CamHigh", "LiDAR", "Merged")
_ALL_CATEGORIES = CATEGORIES + SCAN_CATEGORIES
PGP_ANGLES = (5, 10, 15, 20, 25, 30)

# PCPNet name suffix -> category. Order matters: "_ddist_minmax_layers" before "_ddist_minmax".
_SUFFIXES = (("_noise_white_1.00e-02", "Low"), ("_noise_white_5.00e-02", "Med"),
             ("_noise_white_1.00e-01", "High"), ("_ddist_minmax_layers", "Stripe"),
             ("_ddist_minmax", "Grad"), ("_scan_cam_low", "CamLow"),
             ("_scan_cam_high", "CamHigh"), ("_scan_lidar", "LiDAR"), ("_scan_merged", "Merged"))


def angle_errors(pred: np.ndarray, gt: np.ndarray, oriented: bool = False) -> np.ndarray:
    """Per-point angle in degrees between (Q,3) predicted and (Q,3) true normals.

    Unoriented by default (|cos|); ``oriented=True`` keeps the sign. Zero vectors give 90°.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    pn = np.linalg.norm(pred, axis=1)
    gn = np.linalg.norm(gt, axis=1)
    cos = np.einsum("qd,qd->q", pred, gt) / np.maximum(pn * gn, 1e-300)
    if not oriented:
        cos = np.abs(cos)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def rmse(errors_deg: np.ndarray) -> float:
    """Root mean square of angle errors (degrees)."""
    return float(np.sqrt(np.mean(np.square(errors_deg))))


def pgp(errors_deg: np.ndarray, angles: Sequence[float] = PGP_ANGLES) -> dict[str, float]:
    """Percentage of good points: fraction of errors below each angle (degrees), as 0..1."""
    return {str(a): float(np.mean(errors_deg < a)) for a in angles}


def category_of(name: str) -> str:
    """The paper's table column for a PCPNet-layout shape name."""
    for suffix, cat in _SUFFIXES:
        if name.endswith(suffix):
            return cat
    return "None"


def base_name(name: str) -> str:
    """The shape a PCPNet-layout cloud was made from: its name without the category suffix."""
    for suffix, _ in _SUFFIXES:
        if name.endswith(suffix):
            return name[:-len(suffix)]
    return name


@dataclass
class ShapeResult:
    name: str
    category: str
    n_queries: int
    rmse: float
    rmse_oriented: float
    pgp: dict
    seconds: float
    errors: Optional[list] = None   # per-query unoriented errors (degrees), in query order
    # whole-cloud runs (benchmark --quality fast|balanced): the network's share of the cloud
    network_share: Optional[float] = None


@dataclass
class BenchmarkResult:
    method: str
    options: dict
    shapes: list = field(default_factory=list)

    def category_means(self) -> dict[str, float]:
        """Mean per-shape RMSE in each category present, plus "Avg" over those categories."""
        out: dict[str, float] = {}
        for cat in _ALL_CATEGORIES:
            vals = [s.rmse for s in self.shapes if s.category == cat]
            if vals:
                out[cat] = float(np.mean(vals))
        if out:
            out["Avg"] = float(np.mean(list(out.values())))
        return out

    def category_shares(self) -> dict[str, float]:
        """Mean network share (whole-cloud runs) per category and "Avg"; empty otherwise."""
        out: dict[str, float] = {}
        for cat in _ALL_CATEGORIES:
            vals = [s.network_share for s in self.shapes
                    if s.category == cat and s.network_share is not None]
            if vals:
                out[cat] = float(np.mean(vals))
        if out:
            out["Avg"] = float(np.mean(list(out.values())))
        return out

    def category_pgp(self) -> dict[str, dict[str, float]]:
        """Mean per-shape PGP in each category, and "Avg" (mean of the category means)."""
        out: dict[str, dict[str, float]] = {}
        for cat in _ALL_CATEGORIES:
            rows = [s.pgp for s in self.shapes if s.category == cat]
            if rows:
                out[cat] = {a: float(np.mean([r[a] for r in rows])) for a in rows[0]}
        if out:
            keys = next(iter(out.values())).keys()
            out["Avg"] = {a: float(np.mean([out[c][a] for c in out])) for a in keys}
        return out

    def to_json(self) -> str:
        shapes = [{k: v for k, v in asdict(s).items()
                   if k not in ("errors", "network_share") or v is not None}
                  for s in self.shapes]
        return json.dumps({"method": self.method, "options": self.options,
                           "table": self.category_means(), "pgp": self.category_pgp(),
                           "shapes": shapes}, indent=2)


def load_results(path: str | Path) -> list[BenchmarkResult]:
    """The results a ``pcnormal benchmark --json`` file holds, one per method."""
    from ..errors import InputError

    try:
        payload = json.loads(Path(path).read_text())
        results = [BenchmarkResult(r["method"], dict(r.get("options") or {}),
                                   [ShapeResult(**s) for s in r["shapes"]]) for r in payload]
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"{path}: not a `pcnormal benchmark --json` file "
                         f"({type(err).__name__}: {err})") from None
    if not results:
        raise InputError(f"{path}: holds no benchmark results")
    return results


@dataclass
class PairedDifference:
    """``other − base`` of the category means (and Avg) over the clouds both results measured,
    with a percentile-bootstrap interval over shapes (:func:`paired_difference`)."""
    base: dict[str, float]      # category means of the base result on the paired clouds
    other: dict[str, float]
    diff: dict[str, float]
    low: dict[str, float]
    high: dict[str, float]
    level: float
    n_shapes: int
    n_clouds: int
    queries_differ: bool        # some paired cloud was evaluated at other query counts
    over_queries: bool = False  # the interval also resampled the query points of each cloud
    # Paired clouds measured at different query counts, both with per-query errors, compared on
    # their common first queries (:func:`first_queries`), and the fewest queries any kept.
    n_truncated: int = 0
    truncated_to: Optional[int] = None


def paired_difference(base: BenchmarkResult, other: BenchmarkResult, resamples: int = 10000,
                      level: float = 0.95, seed: int = 0) -> PairedDifference:
    """How much ``other`` differs from ``base`` per category, and how far that is resolved.

    Clouds are paired by name; only those in both results count, so ``diff`` is exactly the
    difference of the two tables restricted to them. The interval resamples *shapes* (a cloud's
    :func:`base_name`) with replacement, each with all its clouds: the clean, noisy and density
    variants of one shape share its geometry, and their errors move together, so resampling
    clouds alone would understate the spread. It answers "how much would the difference move on
    another set of shapes like these". When both results hold every paired cloud's per-query
    errors (``benchmark --json --errors``) for the same number of queries, each resampled shape
    also resamples the query points of its clouds, the same points for both results, so the
    interval includes the spread from the choice of queries as well (``over_queries``). A paired
    cloud measured at different query counts in the two results, both with per-query errors, is
    compared on the first queries both measured (:func:`first_queries`; ``n_truncated``).
    Deterministic for a given ``seed``.
    """
    from ..errors import InputError

    a = {s.name: s for s in base.shapes}
    b = {s.name: s for s in other.shapes}
    names = [n for n in a if n in b]
    if not names:
        raise InputError(f"the results {base.method!r} and {other.method!r} have no cloud "
                         f"in common")
    truncated = []
    for n in names:
        if (a[n].n_queries != b[n].n_queries and a[n].errors is not None
                and b[n].errors is not None):
            k = min(a[n].n_queries, b[n].n_queries)
            a[n], b[n] = first_queries(a[n], k), first_queries(b[n], k)
            truncated.append(k)
    shapes = sorted({base_name(n) for n in names})
    cats = [c for c in _ALL_CATEGORIES if any(a[n].category == c for n in names)]
    row = {s: i for i, s in enumerate(shapes)}
    col = {c: j for j, c in enumerate(cats)}
    d = np.full((len(shapes), len(cats)), np.nan)
    for n in names:
        d[row[base_name(n)], col[a[n].category]] = b[n].rmse - a[n].rmse
    over_queries = all(a[n].errors is not None and b[n].errors is not None
                       and len(a[n].errors) == len(b[n].errors) > 0 for n in names)
    squares = [[] for _ in shapes]   # per shape: (category column, base and other errors²)
    if over_queries:
        for n in names:
            squares[row[base_name(n)]].append((col[a[n].category],
                                               np.square(np.asarray(a[n].errors)),
                                               np.square(np.asarray(b[n].errors))))

    rng = np.random.default_rng(seed)
    draws = []
    for start in range(0, resamples, 1000):   # bounded memory on large benchmarks
        idx = rng.integers(0, len(shapes), size=(min(1000, resamples - start), len(shapes)))
        if over_queries:
            sample = np.full((*idx.shape, len(cats)), np.nan)
            for s, clouds in enumerate(squares):
                rows, slots = np.nonzero(idx == s)            # every time shape s was drawn
                for j, sa, sb in clouds:
                    sample[rows, slots, j] = _query_resampled_difference(sa, sb, len(rows), rng)
        else:
            sample = d[idx]                                   # (R, shapes, categories)
        count = np.sum(~np.isnan(sample), axis=1)
        means = np.where(count > 0, np.nansum(sample, axis=1) / np.maximum(count, 1), np.nan)
        draws.append(means)
    draws = np.concatenate(draws)                             # (resamples, categories)
    # A resample without any shape of a category leaves it out of that resample's Avg.
    with np.errstate(invalid="ignore"):
        avg = np.nansum(draws, axis=1) / np.sum(~np.isnan(draws), axis=1)
    tails = [50.0 * (1.0 - level), 50.0 * (1.0 + level)]
    lo, hi = np.nanpercentile(np.column_stack([draws, avg]), tails, axis=0)
    keys = [*cats, "Avg"]

    def table(result, by_name):
        return BenchmarkResult(result.method, result.options,
                               [by_name[n] for n in names]).category_means()

    # The difference of the two tables on the paired clouds is the mean paired difference.
    base_table, other_table = table(base, a), table(other, b)
    return PairedDifference(
        base=base_table, other=other_table,
        diff={k: other_table[k] - base_table[k] for k in keys},
        low=dict(zip(keys, lo.tolist())), high=dict(zip(keys, hi.tolist())), level=level,
        n_shapes=len(shapes), n_clouds=len(names),
        queries_differ=any(a[n].n_queries != b[n].n_queries for n in names),
        over_queries=over_queries, n_truncated=len(truncated),
        truncated_to=min(truncated) if truncated else None)


def best_per_shape(results: Sequence[BenchmarkResult], method: str) -> BenchmarkResult:
    """Per cloud, the shape result with the lowest RMSE among ``results`` (say one per k): the
    "tuned" baseline a user gets by trying each setting on a cloud and keeping the best. The
    clouds are those of the first result; ``options["chosen"]`` says which result won each."""
    if not results:
        raise ValueError("best_per_shape needs at least one result")
    by_name = [{s.name: s for s in r.shapes} for r in results]
    out = BenchmarkResult(method=method, options={"of": [r.method for r in results],
                                                  "chosen": {}})
    for shape in results[0].shapes:
        pick = min(range(len(results)), key=lambda i: by_name[i][shape.name].rmse)
        out.shapes.append(by_name[pick][shape.name])
        out.options["chosen"][shape.name] = results[pick].method
    return out


def first_queries(shape: ShapeResult, k: int) -> ShapeResult:
    """``shape`` as if it had been evaluated at only its first ``k`` queries, from its per-query
    errors: ``benchmark --max-queries k`` takes the first ``k`` ``.pidx`` points, so this pairs a
    long run with a short one on the same points. The oriented RMSE and the time, which the
    errors do not give, become NaN."""
    if shape.errors is None:
        raise ValueError(f"{shape.name}: no per-query errors to take the first {k} of")
    if not 1 <= k <= shape.n_queries:
        raise ValueError(f"{shape.name}: cannot take the first {k} of {shape.n_queries} queries")
    kept = list(shape.errors[:k])
    err = np.asarray(kept, dtype=np.float64)
    return ShapeResult(name=shape.name, category=shape.category, n_queries=k, rmse=rmse(err),
                       rmse_oriented=float("nan"), pgp=pgp(err), seconds=float("nan"),
                       errors=kept)


def _query_resampled_difference(base_sq: np.ndarray, other_sq: np.ndarray, n: int,
                                rng: np.random.Generator) -> np.ndarray:
    """``n`` bootstrap replicates of RMSE(other) − RMSE(base) of one cloud from its squared
    per-query errors, each on one draw of its query points with replacement, the same points
    for both."""
    pick = rng.integers(0, len(base_sq), size=(n, len(base_sq)))
    return np.sqrt(np.mean(other_sq[pick], axis=1)) - np.sqrt(np.mean(base_sq[pick], axis=1))


def run_benchmark(data_dir: str | Path, names: Sequence[str],
                  estimator: Callable[[np.ndarray, np.ndarray], np.ndarray],
                  method: str = "", options: Optional[dict] = None,
                  max_queries: Optional[int] = None,
                  on_shape: Optional[Callable[[ShapeResult], None]] = None,
                  keep_errors: bool = False, pass_name: bool = False) -> BenchmarkResult:
    """Evaluate ``estimator(points, query_idx) -> (Q,3) normals`` on PCPNet-layout shapes.

    Each shape is evaluated at its ``.pidx`` points (the first ``max_queries`` of them if given).
    ``on_shape`` is called after each shape, e.g. to advance a progress bar. ``keep_errors``
    keeps each query's unoriented error (degrees, to 1e-4) in :attr:`ShapeResult.errors`.
    ``pass_name`` calls ``estimator(points, query_idx, name)`` instead, with the shape's name.
    """
    from .pcpnet import load_shape
    from ..errors import InputError

    result = BenchmarkResult(method=method, options=dict(options or {}))
    for name in names:
        shape = load_shape(data_dir, name)
        if shape.pidx is None:
            raise InputError(f"{Path(data_dir) / (name + '.pidx')}: missing query index file")
        query = shape.pidx if max_queries is None else shape.pidx[:max_queries]
        t0 = time.perf_counter()
        args = (shape.points, query, name) if pass_name else (shape.points, query)
        pred = estimator(*args)
        seconds = time.perf_counter() - t0
        err = angle_errors(pred, shape.normals[query])
        err_or = angle_errors(pred, shape.normals[query], oriented=True)
        res = ShapeResult(name=name, category=category_of(name), n_queries=int(len(query)),
                          rmse=rmse(err), rmse_oriented=rmse(err_or), pgp=pgp(err),
                          seconds=seconds,
                          errors=np.round(err, 4).tolist() if keep_errors else None)
        result.shapes.append(res)
        if on_shape is not None:
            on_shape(res)
    return result


def table_categories(results: Sequence[BenchmarkResult]) -> tuple:
    """The columns of a table of ``results``: the paper's six, unless the results hold scan
    categories (then the categories they hold, in order)."""
    held = {s.category for r in results for s in r.shapes}
    if held <= set(CATEGORIES):
        return CATEGORIES
    return tuple(c for c in _ALL_CATEGORIES if c in held)


def format_table(results: Sequence[BenchmarkResult]) -> str:
    """The paper's RMSE table (markdown): one row per method, None..Grad (or the scan
    categories) and Avg in degrees."""
    cats = table_categories(results)
    head = "| method | " + " | ".join(cats) + " | Avg |"
    rule = "|---" * (len(cats) + 2) + "|"
    rows = [head, rule]
    for r in results:
        means = r.category_means()
        cells = [f"{means[c]:.2f}" if c in means else "—" for c in (*cats, "Avg")]
        rows.append(f"| {r.method} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def format_comparison(base_label: str, other_label: str, d: PairedDifference) -> str:
    """Markdown: both tables on the paired clouds, their difference and its interval."""
    keys = [c for c in (*_ALL_CATEGORIES, "Avg") if c in d.diff]
    head = "| | " + " | ".join(keys) + " |"
    rows = [head, "|---" * (len(keys) + 1) + "|"]
    rows.append(f"| {base_label} | " + " | ".join(f"{d.base[c]:.2f}" for c in keys) + " |")
    rows.append(f"| {other_label} | " + " | ".join(f"{d.other[c]:.2f}" for c in keys) + " |")

    def signed(x):
        return f"{round(x, 2) + 0.0:+.2f}"   # no "-0.00"

    rows.append("| difference | " + " | ".join(signed(d.diff[c]) for c in keys) + " |")
    rows.append(f"| {100 * d.level:g} % interval | "
                + " | ".join(f"{signed(d.low[c])} to {signed(d.high[c])}" for c in keys) + " |")
    return "\n".join(rows)


def format_shares(result: BenchmarkResult) -> str:
    """A markdown row of the network's share of each cloud (%), per category."""
    shares = result.category_shares()
    cols = [c for c in (*_ALL_CATEGORIES, "Avg") if c in shares]
    head = f"| {result.method} network share | " + " | ".join(cols) + " |"
    rule = "|---|" + "---|" * len(cols)
    row = "| % of the points | " + " | ".join(f"{100 * shares[c]:.1f}" for c in cols) + " |"
    return "\n".join([head, rule, row])


def format_pgp(result: BenchmarkResult) -> str:
    """PGP table (markdown, percent) for one method: rows = categories, columns = α."""
    table = result.category_pgp()
    if not table:
        return ""
    angles = list(next(iter(table.values())).keys())
    rows = [f"| {result.method} PGP | " + " | ".join(f"{a}°" for a in angles) + " |",
            "|---" * (len(angles) + 1) + "|"]
    for cat, vals in table.items():
        rows.append(f"| {cat} | " + " | ".join(f"{100 * vals[a]:.1f}" for a in angles) + " |")
    return "\n".join(rows)


def format_shapes(result: BenchmarkResult) -> str:
    """Per-shape RMSE (markdown)."""
    rows = ["| shape | category | queries | RMSE (°) | oriented RMSE (°) | s |",
            "|---|---|---|---|---|---|"]
    for s in result.shapes:
        rows.append(f"| {s.name} | {s.category} | {s.n_queries} | {s.rmse:.2f} | "
                    f"{s.rmse_oriented:.2f} | {s.seconds:.1f} |")
    return "\n".join(rows)
