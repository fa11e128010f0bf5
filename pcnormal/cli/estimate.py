"""``pcnormal estimate``: read a cloud, estimate (and orient) normals, write the result."""
from __future__ import annotations

import os
import time
from pathlib import Path

import click

from .. import io
from ..estimators.classical import DEFAULT_PCA_K
from ..errors import InputError
from ..estimate import METHODS, ORIENTATIONS, QUALITIES, estimate
from ..runtime.progress import phase_progress, progress_bar
from ..shipped import default_method, fallback_notice
from ..estimators.wholecloud import DEFAULT_TIME_BUDGET
from . import options
from .inputs import EmptyPixels, mesh_message, no_surface_message

FORMATS = ["ply", "xyz", "pcd", "las", "laz"]
# A MambaH-Fit job whose network part is predicted to take longer than this gets a warning: the
# prediction uses the rate measured on this machine (pcnormal.estimators.rates), else a conservative
# default.
LONG_JOB_SECONDS = 60.0


@click.command("estimate")
@click.argument("inputs", metavar="INPUT...", type=str, nargs=-1, required=True)
@click.option("-o", "--output", type=str, default=None,
              help="Output file, or - for stdout [default: INPUT's folder, NAME_normals.EXT]. "
                   "The format follows the extension unless --format is given. An existing "
                   "folder receives NAME_normals.EXT for each INPUT (needed with several).")
@click.option("--method", type=click.Choice(METHODS), default=None,
              help="Estimator [default: mambahfit with the shipped Ours-L weights, or with "
                   "--model/--weights; pca, with a warning, where those weights are not found].")
@click.option("-k", "k", type=click.IntRange(1), default=None,
              help=f"Neighbours for pca/jet [default: {DEFAULT_PCA_K}, chosen on the dev "
                   f"benchmark; about 20 suits clean, sharp-featured data].")
@click.option("--order", type=click.IntRange(1, 4), default=None, help="Jet order [default: 2].")
@click.option("--query-indices", type=click.Path(dir_okay=False), default=None,
              help="File of 0-based point indices, one per line (PCPNet .pidx): estimate and "
                   "write only those points, in the file's order (one INPUT only).")
@click.option("--orient", type=click.Choice(ORIENTATIONS), default="none", show_default=True,
              help="none: signs as the estimator left them (arbitrary); viewpoint: towards "
                   "--viewpoint, per point; up: towards +z (terrain, aerial LiDAR); mst: "
                   "consistent propagation over a neighbour graph, then per connected part: "
                   "closed ones outward, open ones (single-view scans) towards the sensor "
                   "(--viewpoint, else the file's, else the origin of a cloud in its sensor's "
                   "frame), terrain up; outward: the same propagation, every part outward.")
@click.option("--viewpoint", type=str, default=None,
              help="X,Y,Z for --orient viewpoint [default: 0,0,0, the scanner for most scans]; "
                   "with --orient mst, the sensor that open parts face (closed parts stay "
                   "outward unless they enclose it).")
@click.option("--input-format", type=click.Choice(FORMATS), default=None,
              help="Format of INPUT (required when INPUT is -).")
@click.option("--format", "output_format", type=click.Choice(FORMATS), default=None,
              help="Output format (required when --output is -) [default: from the extension].")
@click.option("--drop-invalid", is_flag=True,
              help="Skip points with non-finite coordinates instead of failing. An organised "
                   "PCD frame's empty pixels (NaN points) need no flag: a PCD output keeps the "
                   "frame with NaN normals there, other formats leave them out.")
@click.option("--overwrite", is_flag=True, help="Replace an existing output file.")
@click.option("--quality", type=click.Choice(QUALITIES), default=None,
              help="MambaH-Fit on a whole cloud: balanced runs the network at the points where "
                   "it changes the answer (creases, fine detail; about 15 % of a 100k-point "
                   "scan, fewer on denser ones) and carries its accuracy to the rest, plus what "
                   "--time-budget buys (3 min: every point of a small cloud); fast at about 2 % "
                   "and no budget unless --time-budget is given; exact at every point (hours per "
                   "million points on a CPU). With --query-indices the network runs at exactly "
                   "those points.")
@click.option("--time-budget", type=options.Duration(), default=None,
              help=options.time_budget_help("3m with balanced, none with fast"))
@click.option("--workers", type=click.IntRange(1), default=1, show_default=True,
              help="Estimate in spatial tiles with halos on a local Dask cluster of this many "
                   "processes (needs the dask extra); 1: in this process.")
@click.option("--scheduler", type=str, default=None,
              help="ADDRESS of an existing Dask scheduler that estimates the tiles.")
@click.option("--tile-points", type=click.IntRange(1), default=None,
              help="Estimate in tiles of about this many points (with --workers/--scheduler: "
                   "default 1,000,000); pca, jet and --quality exact equal the untiled run.")
@click.option("--one-cloud", is_flag=True,
              help="With tiles: the INPUTs are pieces of ONE cloud (LiDAR tiles of one "
                   "survey): halos and orientation cross files; each INPUT still gets its own "
                   "output. Without it each INPUT is a cloud of its own.")
@click.option("--work-dir", type=click.Path(file_okay=False), default=None,
              help="With tiles: where the scratch files go (the cloud's cells, normals; about "
                   "65 bytes a point, removed at the end; created if missing) [default: the "
                   "output's folder].")
@options.network
@options.threads
@options.quiet
@options.user_errors
def estimate_cmd(inputs, output, method, k, order, query_indices, orient, viewpoint,
                 input_format, output_format, drop_invalid, overwrite, quality, time_budget,
                 workers, scheduler, tile_points, one_cloud, work_dir, model, weights, device,
                 batch_size, precision, views, threads, quiet):
    """Estimate normals for the point cloud INPUT (PLY, XYZ/TXT, PCD, LAS/LAZ, or - for stdin).

    Several INPUTs are done one after the other in one process (the network is loaded, and on
    the CPU compiled, once); every output is checked before the first is computed.
    """
    if "-" in inputs and input_format is None:
        raise click.UsageError("reading from stdin (-) needs --input-format")
    if output == "-" and output_format is None:
        raise click.UsageError("writing to stdout (-o -) needs --format")
    if len(inputs) > 1:
        if "-" in inputs:
            raise click.UsageError("stdin (-) can only be the single INPUT")
        if output == "-":
            raise click.UsageError("several INPUTs cannot all be written to stdout; give -o DIR")
        if query_indices is not None:
            raise click.UsageError("--query-indices applies to a single INPUT")
        if len(set(Path(x).resolve() for x in inputs)) < len(inputs):
            raise click.UsageError("an INPUT is given twice")
    vp = None if viewpoint is None else options.parse_vector(viewpoint, "--viewpoint")
    if vp is not None and orient not in ("viewpoint", "mst"):
        options.warn("--viewpoint has no effect unless --orient is viewpoint or mst", quiet)
    outputs = _output_paths(inputs, output, output_format)
    for inp, out in zip(inputs, outputs):
        io.check_not_same(inp, out)
        if out != "-" and Path(out).exists() and not overwrite:
            raise InputError(f"{out}: already exists (use --overwrite to replace it)")
    if len(set(outputs)) < len(outputs):
        raise InputError(f"{output}: two INPUTs would write the same output file (same name)")
    _check_output_folders(inputs, output, outputs)

    if method is None:
        method = default_method(model, weights)
        notice = fallback_notice() if method == "pca" else None
        if notice is not None:          # said even with --quiet: the answer is not the default's
            click.echo(f"pcnormal: warning: {notice}", err=True)
    options.network_heap(method)
    if method == "mambahfit" and k is not None:
        options.warn("-k applies to pca and jet only; MambaH-Fit uses its own patch size", quiet)
    if method != "mambahfit" and views != 1:
        raise click.UsageError("--views applies to --method mambahfit only")
    if quality is not None and method != "mambahfit":
        options.warn("--quality applies to --method mambahfit only", quiet)
    elif quality is not None and quality != "exact" and query_indices is not None:
        options.warn("--quality applies to whole clouds; with --query-indices the network runs "
                     "at exactly those points", quiet)
    quality = quality or "balanced"
    if time_budget is not None and (method != "mambahfit" or quality == "exact"
                                    or query_indices is not None):
        options.warn("--time-budget applies to --method mambahfit on whole clouds with "
                     "--quality balanced or fast", quiet)
    if time_budget is None and method == "mambahfit" and quality in DEFAULT_TIME_BUDGET:
        time_budget = DEFAULT_TIME_BUDGET[quality]
    tiled = None
    if workers > 1 or scheduler is not None or tile_points is not None or one_cloud:
        if query_indices is not None:
            raise click.UsageError("--query-indices cannot be combined with tiles "
                                   "(--workers, --scheduler, --tile-points, --one-cloud)")
        from ..tiles import DEFAULT_TILE_POINTS
        tiled = dict(workers=workers, scheduler=scheduler,
                     tile_points=tile_points or DEFAULT_TILE_POINTS)
    elif work_dir is not None:
        options.warn("--work-dir applies to tiles (--workers, --scheduler, --tile-points)", quiet)
    network = dict(model=model, weights=weights, device=device, batch_size=batch_size,
                   precision=precision, views=views, threads=threads, quality=quality,
                   time_budget=time_budget)
    if tiled is not None and "-" not in inputs and "-" not in outputs:
        groups = [(list(inputs), outputs)] if one_cloud else \
            [([i], [o]) for i, o in zip(inputs, outputs)]
        for group_in, group_out in groups:
            _estimate_files(group_in, group_out, method, k=k, order=order, orient=orient,
                            viewpoint=vp, input_format=input_format,
                            output_format=output_format, drop_invalid=drop_invalid,
                            overwrite=overwrite, work_dir=work_dir, tiled=tiled, quiet=quiet,
                            **network)
        return
    for inp, out in zip(inputs, outputs):
        _estimate_one(inp, out, method, k=k, order=order, tiled=tiled,
                      query_indices=query_indices, orient=orient, viewpoint=vp,
                      input_format=input_format, output_format=output_format,
                      drop_invalid=drop_invalid, overwrite=overwrite, quality=quality,
                      model=model, weights=weights, device=device, batch_size=batch_size,
                      precision=precision, views=views, threads=threads, quiet=quiet,
                      time_budget=time_budget)


def _check_output_folders(inputs, output, outputs) -> None:
    """One rule for every kind of run (one INPUT or several, untiled or tiled): every output's
    folder must exist; a missing one is a one-line error before any work, and nothing is
    created."""
    if len(inputs) > 1 and output is not None and not Path(output).is_dir():
        raise InputError(f"{output}: output folder does not exist")
    for out in outputs:
        if out != "-" and not Path(out).parent.is_dir():
            raise InputError(f"{out}: folder {str(Path(out).parent)!r} does not exist")


def _output_paths(inputs, output, output_format) -> list:
    """One output path (or "-") per input: -o itself for one input, else NAME_normals.EXT beside
    each input or in the folder -o."""
    if len(inputs) == 1:
        inp = inputs[0]
        if output is None:
            return [str(io.default_output_path(inp, output_format))]
        if output != "-" and (Path(output).is_dir() or output.endswith(("/", os.sep))):
            if not Path(output).is_dir():
                raise InputError(f"{output}: output folder does not exist")
            if inp == "-":
                raise InputError(f"{output}: a folder; reading standard input needs an output "
                                 f"file name")
            return [str(Path(output) / io.default_output_path(inp, output_format).name)]
        return [output]
    if output is not None and (Path(output).is_file() or (
            not Path(output).exists() and io.format_from_extension(output) is not None)):
        raise InputError(f"{output}: with several INPUTs, -o must be a folder")
    paths = []
    for inp in inputs:
        beside = io.default_output_path(inp, output_format)
        paths.append(str(beside if output is None else Path(output) / beside.name))
    return paths


def _tile_lines(phase):
    """``tile_done(what, n_done, n_tiles)`` for :func:`pcnormal.estimate_tiled`: one bar per
    phase on a terminal, else one line per tile done."""
    bars = {}

    def line(what, done, total):
        if what not in bars:
            bars[what] = phase(f"tiles: {what}", total)
        if done == 0:
            return
        if bars[what] is not None:
            bars[what](1)
        elif what != "write":
            click.echo(f"pcnormal: {what}: tile {done}/{total} done", err=True)
    return line


def _tiles_how(method: str, n_tiles: int, quality: str) -> str:
    """How a tiled run estimated, for the final ``wrote ...`` line."""
    how = f"{method} in {n_tiles} tiles"
    return how + f" ({quality})" if method == "mambahfit" else how


def _estimate_files(inputs, outputs, method, *, k, order, orient, viewpoint, input_format,
                    output_format, drop_invalid, overwrite, work_dir, tiled, quiet,
                    **network) -> None:
    """Tiles on files: read and written in chunks (:func:`pcnormal.tiles.estimate_files`)."""
    from ..orientation.parts import PartReport
    from ..tiles import estimate_files

    network = dict(network)
    if method == "mambahfit" and network["quality"] != "exact" and network["time_budget"]:
        rate = options.budget_rate(network["time_budget"], network)
        network["network_rate"] = None if rate is None else rate.patches_per_s
        if not quiet:
            words = options.budget_words(network['time_budget'], rate, network['views'])
            click.echo(f"pcnormal: {words}"
                       f" for the whole job, split over the tiles by their points, where it is "
                       f"more than the {network['quality']} plan", err=True)
    t0 = time.perf_counter()
    parts = PartReport()
    stats = {}
    with phase_progress(quiet=quiet) as phase:
        n = estimate_files(inputs, outputs, method=method, k=k, order=order,
                           input_format=input_format, output_format=output_format,
                           drop_invalid=drop_invalid, overwrite=overwrite, work_dir=work_dir,
                           orient=orient, viewpoint=viewpoint, orient_report=parts,
                           tile_done=None if quiet else _tile_lines(phase),
                           read_progress=lambda rows: phase("tiles: read", rows),
                           stats=stats, **tiled, **network)
    seconds = time.perf_counter() - t0
    if quiet:
        return
    how = _tiles_how(method, stats["tiles"], network["quality"])
    if parts.rules:
        click.echo(f"pcnormal: orient {orient}: {parts.summary()}", err=True)
    where = outputs[0] if len(outputs) == 1 else f"{len(outputs)} files"
    click.echo(f"wrote {n} normals ({how}, orient {orient}) to {where} in {seconds:.1f} s",
               err=True)


def _estimate_one(input_path, output, method, *, k, order, query_indices, orient,
                  viewpoint, input_format, output_format, drop_invalid, overwrite, quality, model,
                  weights, device, batch_size, precision, views, threads, quiet,
                  tiled=None, time_budget=None) -> None:
    from ..orientation.parts import PartReport
    from ..estimators.wholecloud import (WholeCloudReport, budget_patches, largest_call,
                                         plan_patches, settings_for)

    cloud = io.read(input_path, input_format, drop_invalid=drop_invalid, keep_frame=True)
    query = None if query_indices is None else io.read_indices(query_indices, len(cloud))
    frame = EmptyPixels.of(cloud, query, input_path, output, output_format, quiet)
    if frame is not None:
        cloud, query = frame.points, frame.query
        if query is not None and len(query) == 0:
            raise InputError(f"{query_indices}: every index is an empty pixel of {input_path}")
    n_query = len(cloud) if query is None else len(query)
    degenerate = no_surface_message(input_path, cloud.points)
    if degenerate is not None:
        options.warn(degenerate, quiet)
    if k is not None and k > len(cloud):
        options.warn(f"{input_path}: {len(cloud)} points, fewer than k = {k}; using all of them",
                     quiet)

    whole = method == "mambahfit" and query is None and quality != "exact"
    n_patches = n_query
    n_call = n_query                        # the largest network call: it decides compiling
    rate_per_s = None
    by_budget = False
    if whole:
        # the plan, and what the time budget buys at the rate used (once, up front)
        plan = plan_patches(settings_for(quality), n_query)
        job = dict(model=model, weights=weights, device=device, precision=precision,
                   threads=threads, views=views)
        rate = options.budget_rate(time_budget, job) if time_budget else None
        rate_per_s = None if rate is None else rate.patches_per_s
        bought = budget_patches(time_budget, rate_per_s, views)
        n_patches = min(n_query, max(plan, bought))
        n_call = largest_call(settings_for(quality), n_query, bought)
        by_budget = bought > plan
        if not quiet:
            click.echo("pcnormal: " + plan_message(input_path, quality, n_query, plan, bought,
                                                   time_budget, rate, views), err=True)
    key = None
    if method == "mambahfit":
        from ..estimators.rates import network_key, with_compile

        key = with_compile(network_key(device, precision, threads, model, weights,
                                       job="whole-cloud" if whole else "points"), n_call)
        if not by_budget:                   # the budget's time is in the plan line
            _warn_if_long(input_path, key, n_patches, n_query, views, whole, quality, query,
                          quiet)
    budget = dict(time_budget=time_budget, network_rate=rate_per_s) if whole else {}
    meter = _rate_meter(key, views) if tiled is None else None

    t0 = time.perf_counter()
    report = WholeCloudReport()
    parts = PartReport()
    tile_stats = {}
    if tiled is not None:
        from ..tiles import estimate_tiled

        with phase_progress(quiet=quiet) as phase:
            normals = estimate_tiled(cloud.points, method=method, k=k, order=order,
                                     orient=orient, viewpoint=viewpoint, meta=cloud.meta,
                                     orient_report=parts, model=model, weights=weights,
                                     device=device, batch_size=batch_size, precision=precision,
                                     views=views, threads=threads, quality=quality,
                                     tile_done=None if quiet else _tile_lines(phase),
                                     stats=tile_stats, **budget, **tiled)
    elif whole:
        with phase_progress(quiet=quiet) as phase:
            normals = estimate(cloud.points, method=method, orient=orient, viewpoint=viewpoint,
                               model=model, weights=weights, device=device,
                               meta=cloud.meta, orient_report=parts,
                               batch_size=batch_size, precision=precision, views=views,
                               threads=threads, quality=quality, report=report,
                               phase=phase if meter is None else meter.phase(phase),
                               **budget)
    else:
        with progress_bar(f"{method} normals", total=n_query, quiet=quiet) as progress:
            normals = estimate(cloud.points, method=method, k=k, order=order,
                               query_indices=query, orient=orient, viewpoint=viewpoint,
                               model=model, weights=weights, device=device,
                               meta=cloud.meta, orient_report=parts,
                               batch_size=batch_size, precision=precision, views=views,
                               threads=threads, quality=quality,
                               progress=progress if meter is None
                               else meter.progress(progress, n_query))
    seconds = time.perf_counter() - t0
    if meter is not None:
        meter.record(key)                   # this machine's rate, for the next prediction
    polygons = io.ply_faces(cloud) if query is None and tiled is None else None
    if polygons is not None and not quiet:
        click.echo("pcnormal: " + mesh_message(input_path, cloud.points, polygons, normals),
                   err=True)
    result = cloud if query is None else cloud.take(query)
    if frame is not None:
        result, normals = frame.written(normals)
    io.write(result, normals, output, output_format, overwrite=overwrite)
    if output != "-" and not quiet:
        how = method
        if tiled is not None:
            how = _tiles_how(method, tile_stats["tiles"], quality)
        elif whole:
            pct = 100 * report.network_share
            shown = f"{pct:.1f}" if pct >= 1 else f"{pct:.2g}"     # two figures below 1 %
            how += f" {quality}: network at {report.n_network:,} points = {shown} %"
        elif method == "mambahfit":
            how += " at every point" if query is None else " at the query points"
        if parts.rules:
            click.echo(f"pcnormal: orient {orient}: {parts.summary()}", err=True)
        click.echo(f"wrote {n_query} normals ({how}, orient {orient}) to {output} in "
                   f"{seconds:.1f} s", err=True)


def plan_message(input_path, quality, n_points, plan, bought, seconds, rate, views) -> str:
    """The plan line of a whole-cloud run: how many points get the network, and why (the
    quality's plan of ``plan`` patches, or the ``bought`` patches of a time budget of
    ``seconds`` at ``rate``, where more)."""
    n = min(n_points, max(plan, bought))
    if n >= n_points:
        where = "every point: the --quality exact answer"
    else:
        pct = 100 * n / max(1, n_points)
        where = f"{pct:.1f} %" if pct >= 1 else f"{pct:.2g} %"
    # the plan's shares are caps (the refinement runs only where neighbours disagree), so its
    # count is an upper bound; what a budget buys beyond the plan is spent whole
    near = "up to" if plan >= bought and n < n_points else "about"
    head = (f"{input_path}: MambaH-Fit {quality}: the network at {near} {n:,} of {n_points:,} "
            f"points ({where})")
    if not seconds:
        return f"{head}: the {quality} plan (no time budget)"
    words = options.budget_words(seconds, rate, views)
    if bought > plan:
        return f"{head}: the {words}, more than the {quality} plan's {plan:,}"
    if rate is None:
        return f"{head}: the {quality} plan; {words}"
    return f"{head}: the {quality} plan; the {words}, fewer"


def _rate_meter(key, views):
    """A :class:`pcnormal.estimators.rates.RateMeter` for a MambaH-Fit run with a rate key, else
    None."""
    if key is None:
        return None
    from ..estimators.rates import RateMeter

    return RateMeter(views=views, device_type=key.machine.split(" ", 1)[0], key=key)


def _warn_if_long(input_path, key, n_patches, n_query, views, whole, quality, query, quiet):
    """One line on stderr when the network part is predicted to take over
    :data:`LONG_JOB_SECONDS` (see :func:`long_job_message`)."""
    if key is None or quiet:
        return
    from ..estimators.rates import predict

    seconds, rate = predict(key, n_patches * views)
    message = long_job_message(input_path, seconds, rate, n_patches, n_query, views, whole,
                               quality, query is not None)
    if message is not None:
        options.warn(message, quiet)


def long_job_message(input_path, seconds, rate, n_patches, n_query, views, whole, quality,
                     has_query) -> "str | None":
    """The warning for a predicted ``seconds`` of network time at ``rate``
    (:class:`pcnormal.estimators.rates.Rate`), or None at or below :data:`LONG_JOB_SECONDS`."""
    if seconds is None or rate is None or not seconds > LONG_JOB_SECONDS:
        return None
    # whole-cloud: the plan's count, an upper bound (see plan_message)
    what = (f"up to {n_patches:,} network patches for {n_query:,} points (--quality {quality})"
            if whole else f"{n_patches:,} network patches")
    if views > 1:
        what += f" x {views} views"
    source = options.rate_source(rate)
    hint = ("; --quality fast takes a fraction of that" if whole and quality != "fast"
            else "; --quality balanced runs the network where it matters"
            if not whole and not has_query else "")
    return (f"{input_path}: MambaH-Fit: {what} take {'up to' if whole else 'about'} "
            f"{options.minutes_words(seconds / 60)} at "
            f"{options.rate_words(rate.patches_per_s)} patches/s ({source}){hint}")
