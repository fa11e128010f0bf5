"""``pcnormal compare``: the paired difference of two ``pcnormal benchmark --json`` results."""
from __future__ import annotations

from pathlib import Path

import click

from ..errors import InputError
from ..data.evaluate import format_comparison, load_results, paired_difference
from . import options


def _pick(path: str, results, method):
    """The result of ``path`` to compare: the one named ``method``, or the file's only one."""
    labels = [r.method for r in results]
    if method is None:
        if len(results) > 1:
            raise InputError(f"{path}: holds several results ({', '.join(labels)}); "
                             f"choose one with --method")
        return results[0]
    for r in results:
        if r.method == method:
            return r
    raise InputError(f"{path}: no result {method!r} (it holds {', '.join(labels)})")


@click.command("compare")
@click.argument("base", type=click.Path(dir_okay=False))
@click.argument("other", type=click.Path(dir_okay=False))
@click.option("--method", "methods", multiple=True,
              help="The result to take from each file, by its row label (e.g. pca, "
                   "'mambahfit (4 views)'): once for both files, or twice, BASE's then OTHER's "
                   "[default: each file's only result].")
@click.option("--resamples", type=click.IntRange(100), default=10000, show_default=True,
              help="Bootstrap resamples of the shapes (and, with per-query errors in both files, "
                   "of each cloud's query points).")
@click.option("--level", type=click.FloatRange(0.5, 0.999), default=0.95, show_default=True,
              help="Coverage of the interval.")
@click.option("--seed", type=int, default=0, show_default=True, help="Bootstrap seed.")
@options.user_errors
def compare_cmd(base, other, methods, resamples, level, seed):
    """OTHER − BASE, the per-category RMSE difference of two `pcnormal benchmark --json` files
    (or two results of one file), on the clouds both measured, with a bootstrap interval over
    shapes (and over query points when both files hold per-query errors, `benchmark --errors`):
    a difference whose interval spans 0 is not resolved by these shapes. Files with per-query
    errors measured at different `--max-queries` are compared on the first queries both hold."""
    if len(methods) > 2:
        raise click.UsageError("--method is given once (both files) or twice (BASE, OTHER)")
    picks = (list(methods) * 2)[:2] if methods else [None, None]
    a = _pick(base, load_results(base), picks[0])
    b = _pick(other, load_results(other), picks[1])
    d = paired_difference(a, b, resamples=resamples, level=level, seed=seed)
    click.echo(format_comparison(f"{Path(base).name}: {a.method}",
                                 f"{Path(other).name}: {b.method}", d))
    click.echo("")
    over = ("shapes and the query points of each cloud" if d.over_queries else
            "shapes (with `benchmark --json --errors` files, also over query points)")
    click.echo(f"{d.n_clouds} clouds of {d.n_shapes} shapes in both; interval: percentile "
               f"bootstrap over {over}, {resamples} resamples")
    if d.n_truncated:
        click.echo(f"pcnormal: note: {d.n_truncated} clouds measured at different query counts "
                   f"are compared on the first queries both measured (at least "
                   f"{d.truncated_to}; `benchmark --max-queries K` takes the first K .pidx "
                   f"points)", err=True)
    if d.queries_differ:
        click.echo("pcnormal: note: some clouds were evaluated at different query counts in the "
                   "two files, so their errors are not paired on the same points", err=True)
