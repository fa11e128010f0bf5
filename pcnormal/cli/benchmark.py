"""``pcnormal benchmark``: accuracy on a PCPNet-layout folder, in the paper's table layout."""
from __future__ import annotations

from pathlib import Path

import click

from ..data.pcpnet import read_list
from ..errors import InputError
from ..estimate import METHODS, QUALITIES, estimate
from ..data.evaluate import (best_per_shape, format_pgp, format_shapes, format_shares,
                             format_table, run_benchmark)
from ..runtime.progress import progress_bar
from ..estimators.wholecloud import WholeCloudReport
from . import options


@click.command("benchmark")
@click.argument("data_dir", metavar="DIR", type=click.Path(file_okay=False))
@click.option("--list", "list_file", default="testset_all.txt", show_default=True,
              help="List of shape names, relative to DIR (or a path).")
@click.option("--method", "methods", type=click.Choice(METHODS), multiple=True,
              help="Method(s) to evaluate; repeat for a comparison [default: pca and jet].")
@click.option("-k", "ks", type=click.IntRange(1), multiple=True,
              help="Neighbours for pca/jet. Repeat for a row per k and a \"tuned\" row: per "
                   "cloud the best of those k (the strongest classical baseline a user gets by "
                   "trying k).")
@click.option("--max-queries", type=click.IntRange(1), default=None,
              help="Use only the first K .pidx points of each shape [default: all, 5000].")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Also write the full results (per shape, per category, PGP) as JSON.")
@click.option("--errors", "keep_errors", is_flag=True,
              help="With --json, also store every query's error, so that `pcnormal compare` "
                   "can resample the query points too.")
@click.option("--per-shape", is_flag=True, help="Also print per-shape RMSE.")
@click.option("--quality", type=click.Choice(QUALITIES), default="exact", show_default=True,
              help="mambahfit: exact runs the network at each query point; fast and balanced "
                   "score what `pcnormal estimate --quality Q` gives at the query points of the "
                   "whole cloud (computing only what those points depend on, which equals the "
                   "full run there) and report the network's share of each cloud.")
@click.option("--time-budget", type=options.Duration(), default=None,
              help=options.time_budget_help("as `pcnormal estimate`: 3m with balanced, none "
                                            "with fast") + " Per cloud, as estimate spends it.")
@click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None,
              help="mambahfit: keep each cloud's network normals in DIR and reuse them, so that "
                   "later runs with the same model, weights, precision and views (any --quality, "
                   "any --max-queries) run the network only where no earlier run did.")
@options.network
@options.threads
@options.quiet
@options.user_errors
def benchmark_cmd(data_dir, list_file, methods, ks, max_queries, json_path, keep_errors, per_shape,
                  quality, time_budget, cache_dir, model, weights, device, batch_size, precision,
                  views, threads, quiet):
    """Unoriented RMSE (degrees) per shape and per category (None, Low, Med, High, Stripe, Grad,
    or the scan benchmark's CamLow, CamHigh, LiDAR, Merged; Avg) and PGP at 5–30°, on a
    PCPNet-layout DIR (NAME.xyz, NAME.normals, NAME.pidx, lists)."""
    list_path = Path(list_file) if Path(list_file).is_file() else Path(data_dir) / list_file
    if not list_path.is_file():
        raise InputError(f"{list_path}: list file not found")
    if keep_errors and not json_path:
        raise click.UsageError("--errors stores the errors in the --json file; give --json too")
    names = read_list(list_path)
    budget = {}
    if "mambahfit" in (methods or ()) and quality != "exact":
        from ..estimators.wholecloud import DEFAULT_TIME_BUDGET

        seconds = time_budget if time_budget is not None else DEFAULT_TIME_BUDGET[quality]
        rate = None
        if seconds:                     # one rate for every cloud: reproducible given it
            rate = options.budget_rate(seconds, dict(model=model, weights=weights,
                                                     device=device, precision=precision,
                                                     threads=threads, views=views))
            if not quiet:
                click.echo(f"pcnormal: {options.budget_words(seconds, rate, views)} per cloud, "
                           f"where it is more than the {quality} plan", err=True)
        budget = dict(time_budget=seconds or None,
                      network_rate=None if rate is None else rate.patches_per_s)
    elif time_budget is not None:
        options.warn("--time-budget applies to --method mambahfit with --quality balanced or "
                     "fast", quiet)
    results = []
    runs = []   # (method, k, label suffix)
    for method in methods or ("pca", "jet"):
        if method in ("pca", "jet") and len(ks) > 1:
            runs += [(method, k, f" k={k}") for k in ks]
            runs.append((method, None, "tuned"))
        else:
            runs.append((method, ks[0] if len(ks) == 1 else None, ""))
    for method, k, suffix in runs:
        if suffix == "tuned":
            tried = results[-len(ks):]
            results.append(best_per_shape(tried, f"{method} tuned (best of k = "
                                          + ", ".join(str(k) for k in ks) + ")"))
            continue
        opts = {"k": k, "max_queries": max_queries}
        whole = method == "mambahfit" and quality != "exact"
        if method == "mambahfit":
            opts.update(model=model, weights=weights, precision=precision, views=views,
                        quality=quality, **budget)
        options.network_heap(method)
        shares = []

        def estimator(points, query, name, method=method, whole=whole):
            report = WholeCloudReport()
            cache = (Path(cache_dir) / f"{name}.npz"
                     if cache_dir is not None and method == "mambahfit" else None)
            out = estimate(points, method=method, k=k, query_indices=query,
                           model=model, weights=weights,
                           device=device, batch_size=batch_size, precision=precision,
                           threads=threads, views=views if method == "mambahfit" else 1,
                           quality=quality, whole_cloud=whole, report=report,
                           network_cache=cache, **(budget if whole else {}))
            if whole:
                shares.append(report.network_share)
            return out

        with progress_bar(f"{method}{suffix} benchmark", total=len(names), quiet=quiet) as bar:
            label = f"{method} ({views} views)" if method == "mambahfit" and views > 1 else method
            label += suffix
            if whole:
                label += f" {quality}"
            res = run_benchmark(data_dir, names, estimator, method=label, options=opts,
                                max_queries=max_queries, keep_errors=keep_errors, pass_name=True,
                                on_shape=(lambda _s: bar(1)) if bar else None)
        if whole:
            for shape, share in zip(res.shapes, shares):
                shape.network_share = share
        results.append(res)
    click.echo(format_table(results))
    for res in results:
        if any(s.network_share is not None for s in res.shapes):
            click.echo("")
            click.echo(format_shares(res))
        click.echo("")
        click.echo(format_pgp(res))
        if per_shape:
            click.echo("")
            click.echo(format_shapes(res))
    if json_path:
        import json
        payload = [json.loads(r.to_json()) for r in results]
        tmp = Path(json_path).with_suffix(".tmp")
        tmp.write_text(json.dumps(payload, indent=2))
        tmp.replace(json_path)
