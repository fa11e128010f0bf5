"""``pcnormal info``: what this installation and machine are, and how fast the network runs here.

Everything is read through the library's own functions (versions, the CPU's flags, the threads and
precision ``pcnormal estimate`` would use, the C++ kernels, the weights it would load), so the
report says what a run would do. Unless ``--no-bench``, it also times the default model on a
synthetic cloud through the same inference path as ``pcnormal estimate`` (eager: compiling would
take half a minute) and stores the rate in the cache (:mod:`pcnormal.estimators.rates`), where the
time warning of ``pcnormal estimate`` finds it for runs at query points and at every point; a
whole-cloud run measures its own (``whole_cloud_rate``: its network runs at the cloud's sharpest
points, which can turn "auto" precision to its slower arithmetic, :mod:`pcnormal.estimators.rates`).
"""
from __future__ import annotations

import dataclasses
import json
import platform
from importlib import metadata

import click

from . import options

#: optional packages pcnormal uses when installed: name -> its distributions
EXTRAS = {"laspy": ("laspy",), "lazrs": ("lazrs",), "open3d": ("open3d", "open3d-cpu"),
          "matplotlib": ("matplotlib",)}
#: the bench's synthetic cloud, and the seconds its timed call aims at
BENCH_POINTS = 20_000
BENCH_SECONDS = 3.0
BENCH_BATCH = 16


@click.command("info")
@click.option("--json", "as_json", is_flag=True,
              help="One JSON object instead of name: value lines.")
@click.option("--no-bench", is_flag=True, help="Skip timing the network (a few seconds).")
@click.option("--no-build", is_flag=True,
              help="Do not build the C++ kernels (30-60 s the first time); skips the timing too, "
                   "which would build them.")
@options.model
@options.weights
@options.threads
@options.user_errors
def info_cmd(as_json, no_bench, no_build, model, weights, threads):
    """Versions, CPU, threads, precision, C++ kernels, weights and the measured network speed."""
    skip = "--no-bench" if no_bench else "--no-build" if no_build else None
    report = collect(skip_bench=skip, build=not no_build, model=model, weights=weights,
                     threads=threads)
    if as_json:
        click.echo(json.dumps(report, indent=1))
    else:
        for name, value in flatten(report):
            click.echo(f"{name}: {value}")


def _version(*dists: str):
    """The installed version of the first of ``dists`` that is installed, else None."""
    for dist in dists:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return None


def collect(skip_bench=None, build: bool = True, model=None, weights=None,
            threads=None) -> dict:
    """The report as a dict (what ``--json`` prints). ``skip_bench``: why not to time the
    network (None: time it)."""
    import numpy
    import scipy
    import torch

    from .._version import __version__
    from ..runtime.cache import cache_dir
    from ..estimate import VARIANTS
    from ..shipped import default_method, resolve_weights, shipped_weights
    from ..errors import PcnormalError
    from ..fastpath import resolve_fast_precision
    from ..estimators.inference import resolve_device, resolve_precision
    from ..estimators.rates import cpu_model, key_flags, rates_path
    from ..runtime.threads import network_threads

    out = {"pcnormal": __version__, "python": platform.python_version(),
           "numpy": numpy.__version__, "scipy": scipy.__version__, "torch": torch.__version__}
    out["extras"] = {name: _version(*dists) for name, dists in EXTRAS.items()}
    out["cpu"] = {"model": cpu_model(), "arch": platform.machine(), "flags": key_flags()}
    out["threads"] = int(threads) if threads is not None else network_threads()
    dev = resolve_device("auto")
    out["device"] = str(dev) + (f" ({torch.cuda.get_device_name(dev)})"
                                if dev.type == "cuda" else "")
    out["precision_auto"] = {"model": resolve_precision("auto", dev),
                             "fast_path": (resolve_fast_precision("auto", dev)
                                           if dev.type == "cpu" else None)}
    if build:
        from ..models import kernels

        click.echo("pcnormal: loading the C++ kernels (building them takes 30-60 s the first "
                   "time; --no-build skips this)", err=True)
        built = kernels.available()
        out["cpp_kernels"] = {"built": built, "error": None if built else kernels.build_error()}
    else:
        out["cpp_kernels"] = None
    out["default_method"] = default_method()
    found = {}
    for variant in VARIANTS:
        path = shipped_weights(variant)
        found[variant] = {"path": str(path), "found": path.is_file()}
    out["weights"] = found
    try:
        out["weights_used"] = str(resolve_weights(model or "ours-l", weights))
    except PcnormalError as err:
        out["weights_used"] = None
        out["weights_error"] = str(err)
    out["cache_dir"] = str(cache_dir())
    out["rates_file"] = str(rates_path())
    out["bench"] = None
    out["bench_skipped"] = skip_bench or (None if out["weights_used"] is not None
                                          else "no weights")
    if out["bench_skipped"] is None:
        out["bench"] = measure(model=model, weights=weights, threads=out["threads"])
    out["whole_cloud_rate"] = _whole_cloud_rate(model, weights, out["threads"])
    return out


def _whole_cloud_rate(model, weights, threads):
    """The rate the default time budget of a whole-cloud run converts at here
    (:func:`pcnormal.estimate.budget_rate`): {"patches_per_s", "source"}, or None."""
    from ..estimate import budget_rate
    from ..estimators.wholecloud import DEFAULT_TIME_BUDGET

    rate = budget_rate(DEFAULT_TIME_BUDGET["balanced"], 1, model, weights, threads=threads)
    if rate is None:
        return None
    return {"patches_per_s": round(rate.patches_per_s, 2), "measured": rate.measured,
            "source": options.rate_source(rate)}


def measure(model=None, weights=None, threads=None, seconds: float = None,
            device: str = "auto") -> dict:
    """Patches/s of MambaH-Fit on a synthetic torus through :func:`pcnormal.estimate` (one
    query per patch, eager: fewer queries a call than
    :func:`~pcnormal.estimators.inference.compile_min_queries` asks of a cached graph), stored
    in the cache (:mod:`pcnormal.estimators.rates`).

    A warm-up call loads the model and the kernels and runs the precision check; then timed
    calls in batches of :data:`BENCH_BATCH` run until their measured batches (all but each
    call's first, as :class:`pcnormal.estimators.rates.RateMeter` counts) add up to ``seconds``.
    """
    import numpy as np

    from ..errors import PcnormalError
    from ..estimate import estimate
    from ..estimators.inference import resolve_device
    from ..neighbours import build_tree
    from ..estimators.rates import RateMeter, network_key, record
    from ..data.synthetic import torus
    from ..runtime.threads import network_threads

    seconds = BENCH_SECONDS if seconds is None else float(seconds)
    t = int(threads) if threads is not None else network_threads()
    points, _ = torus(BENCH_POINTS, seed=0)
    index = build_tree(points)
    order = np.random.default_rng(0).permutation(len(points))
    kw = dict(method="mambahfit", quality="exact", model=model, weights=weights, device=device,
              threads=t, index=index, batch_size=BENCH_BATCH)
    estimate(points, query_indices=order[:BENCH_BATCH], **kw)          # load, build, check
    dev = resolve_device(device)
    key = network_key(device, "auto", t, model, weights, device_obj=dev)
    meter = RateMeter(views=1, device_type=dev.type, key=key)
    start, n_batches = BENCH_BATCH, 3
    for _ in range(4):
        queries = order[start:start + BENCH_BATCH * n_batches]
        start += len(queries)
        estimate(points, query_indices=queries, progress=meter.progress(None, len(queries)),
                 **kw)
        done = meter.samples()
        if not done:
            raise PcnormalError("the timed network calls reported no batches")
        patches, secs = map(sum, zip(*done.values()))
        if secs >= seconds or start >= len(order):
            break
        more = (seconds - secs) * patches / secs                  # patches still to time
        n_batches = int(min(64, max(2, round(more / BENCH_BATCH) + 1)))
    compiled = True in done         # only where this process compiled the network already
    key = key and dataclasses.replace(key, compiled=compiled)
    stored = key is not None and record(key, patches, secs)
    return {"patches_per_s": round(patches / secs, 2), "patches": int(patches),
            "seconds": round(secs, 3), "compiled": compiled, "threads": t,
            "precision": _fast_precision(model, weights, dev), "model": key and key.model,
            "stored": stored}


def _fast_precision(model, weights, dev):
    """The precision the fast path chose for the timed model ("auto" resolves per model)."""
    from ..estimators.inference import resolve_precision

    if dev.type != "cpu":
        return resolve_precision("auto", dev)
    try:
        from ..estimate import _load_cached
        from ..shipped import resolve_weights
        from ..estimators.inference import _fast_fn

        net = _load_cached(resolve_weights(model or "ours-l", weights), model)
        return _fast_fn(net, "auto", False).precision
    except (ImportError, AttributeError):
        return None


def flatten(report: dict):
    """(name, value) lines for the plain output."""
    from ..estimators.rates import KEY_FLAGS

    for name in ("pcnormal", "python", "numpy", "scipy", "torch"):
        yield name, report[name]
    for dist, version in report["extras"].items():
        yield dist, version or "not installed"
    cpu = report["cpu"]
    yield "cpu", f"{cpu['model']} ({cpu['arch']})"
    yield "cpu_flags", " ".join(cpu["flags"]) or "none of " + " ".join(KEY_FLAGS)
    yield "threads", report["threads"]
    yield "device", report["device"]
    prec = report["precision_auto"]
    fast = prec["fast_path"]
    if fast == "fast":
        fast += ", if a check on the model's first patches keeps it close to fp32, else mixed"
    yield "precision_auto", prec["model"] + (f" (fast path: {fast})" if fast else "")
    k = report["cpp_kernels"]
    yield "cpp_kernels", ("not checked (--no-build)" if k is None else "built" if k["built"]
                          else f"not built ({k['error']}); the pure-torch fallback runs")
    yield "default_method", report["default_method"]
    for variant, w in report["weights"].items():
        yield f"weights_{variant}", w["path"] + ("" if w["found"] else " (not found)")
    yield "weights_used", report["weights_used"] or report.get("weights_error")
    yield "cache_dir", report["cache_dir"]
    yield "rates_file", report["rates_file"]
    b = report["bench"]
    if b is None:
        yield "bench", f"skipped ({report['bench_skipped']})"
    else:
        yield "bench", (f"{b['patches_per_s']} patches/s ({b['model']}, "
                        f"{'compiled' if b['compiled'] else 'eager'}, precision {b['precision']}, "
                        f"{b['threads']} thread{'s' if b['threads'] != 1 else ''}, "
                        f"{b['patches']} patches in {b['seconds']} s"
                        f"{', stored' if b['stored'] else ''})")
    w = report.get("whole_cloud_rate")
    yield "whole_cloud_rate", ("not known (no weights, or a GPU not measured yet)" if w is None else
                               f"{options.rate_words(w['patches_per_s'])} patches/s "
                               f"({w['source']}): what a time budget buys patches at")
