"""``pcnormal estimate``: read a cloud, estimate (and orient) normals, write the result."""
from __future__ import annotations

import time
from pathlib import Path

import click

from .. import io
from ..classical import DEFAULT_PCA_K
from ..errors import InputError
from ..estimate import METHODS, ORIENTATIONS, default_method, estimate
from ..progress import progress_bar, stderr_console
from . import options

FORMATS = ["ply", "xyz", "pcd", "las", "laz"]
# A job this large with the default (learned) method gets a warning on the CPU: the fast path runs
# at roughly 50-140 patches/s on a 2-core AMX machine with bf16 and about 50 in fp32 on a 2-core
# AVX2 machine (README, Speed), i.e. hours per million points.
LARGE_CPU_JOB = 1_000_000
CPU_PATCHES_PER_S = {"bf16": 100, "fp32": 50}


@click.command("estimate")
@click.argument("inputs", metavar="INPUT...", type=str, nargs=-1, required=True)
@click.option("-o", "--output", type=str, default=None,
              help="Output file, or - for stdout [default: INPUT's folder, NAME_normals.EXT]. "
                   "The format follows the extension unless --format is given. With several "
                   "INPUTs, a folder (created if missing) that receives NAME_normals.EXT for each.")
@click.option("--method", type=click.Choice(METHODS), default=None,
              help="Estimator [default: mambahfit with the shipped Ours-L weights; pca while "
                   "none are shipped].")
@click.option("-k", "k", type=click.IntRange(1), default=None,
              help=f"Neighbours for pca/jet [default: {DEFAULT_PCA_K}, chosen on the dev "
                   f"benchmark; about 20 suits clean, sharp-featured data].")
@click.option("--order", type=click.IntRange(1, 4), default=None, help="Jet order [default: 2].")
@click.option("--query-indices", type=click.Path(dir_okay=False), default=None,
              help="File of 0-based point indices, one per line (PCPNet .pidx): estimate and "
                   "write only those points, in the file's order (one INPUT only).")
@click.option("--orient", type=click.Choice(ORIENTATIONS), default="none", show_default=True,
              help="none: signs as the estimator left them (arbitrary); viewpoint: towards "
                   "--viewpoint; up: towards +z (terrain, aerial LiDAR); mst: consistent "
                   "propagation over a neighbour graph, outward on closed surfaces.")
@click.option("--viewpoint", type=str, default=None,
              help="X,Y,Z for --orient viewpoint [default: 0,0,0, the scanner for most scans]; "
                   "with --orient mst, each part's global sign faces it instead of outward "
                   "(one-sided scans).")
@click.option("--input-format", type=click.Choice(FORMATS), default=None,
              help="Format of INPUT (required when INPUT is -).")
@click.option("--format", "output_format", type=click.Choice(FORMATS), default=None,
              help="Output format (required when --output is -) [default: from the extension].")
@click.option("--drop-invalid", is_flag=True,
              help="Skip points with non-finite coordinates instead of failing.")
@click.option("--overwrite", is_flag=True, help="Replace an existing output file.")
@options.network
@options.threads
@options.quiet
@options.user_errors
def estimate_cmd(inputs, output, method, k, order, query_indices, orient, viewpoint,
                 input_format, output_format, drop_invalid, overwrite, model, weights, device,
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
    if len(inputs) > 1 and output is not None:
        try:
            Path(output).mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise InputError(f"{output}: cannot create output folder ({err.strerror})") from None

    defaulted = method is None
    method = method or default_method()
    options.network_heap(method)
    if method == "mambahfit" and k is not None:
        options.warn("-k applies to pca and jet only; MambaH-Fit uses its own patch size", quiet)
    if method != "mambahfit" and views != 1:
        raise click.UsageError("--views applies to --method mambahfit only")
    for inp, out in zip(inputs, outputs):
        _estimate_one(inp, out, method, defaulted, k=k, order=order,
                      query_indices=query_indices, orient=orient, viewpoint=vp,
                      input_format=input_format, output_format=output_format,
                      drop_invalid=drop_invalid, overwrite=overwrite, model=model, weights=weights,
                      device=device, batch_size=batch_size, precision=precision, views=views,
                      threads=threads, quiet=quiet)


def _output_paths(inputs, output, output_format) -> list:
    """One output path (or "-") per input: -o itself for one input, else NAME_normals.EXT beside
    each input or in the folder -o."""
    if len(inputs) == 1:
        inp = inputs[0]
        return [output if output is not None else str(io.default_output_path(inp, output_format))]
    if output is not None and (Path(output).is_file() or (
            not Path(output).exists() and io.format_from_extension(output) is not None)):
        raise InputError(f"{output}: with several INPUTs, -o must be a folder")
    paths = []
    for inp in inputs:
        beside = io.default_output_path(inp, output_format)
        paths.append(str(beside if output is None else Path(output) / beside.name))
    return paths


def _estimate_one(input_path, output, method, defaulted, *, k, order, query_indices, orient,
                  viewpoint, input_format, output_format, drop_invalid, overwrite, model, weights,
                  device, batch_size, precision, views, threads, quiet) -> None:
    cloud = io.read(input_path, input_format, drop_invalid=drop_invalid)
    query = None if query_indices is None else io.read_indices(query_indices, len(cloud))
    n_query = len(cloud) if query is None else len(query)
    if k is not None and k > len(cloud):
        options.warn(f"{input_path}: {len(cloud)} points, fewer than k = {k}; using all of them",
                     quiet)

    if defaulted and method == "mambahfit" and n_query >= LARGE_CPU_JOB:
        from ..inference import resolve_device, resolve_precision

        dev = resolve_device(device)
        if dev.type == "cpu":
            rate = CPU_PATCHES_PER_S[resolve_precision("auto", dev)]
            hours = n_query * views / rate / 3600
            options.warn(f"{input_path}: MambaH-Fit (the default) on {n_query:,} points takes "
                         f"about {hours:.0f} h on this CPU at ~{rate} patches/s; --method pca "
                         f"takes minutes, --query-indices estimates a subset", quiet)

    t0 = time.perf_counter()
    with progress_bar(f"{method} normals", total=n_query, quiet=quiet) as progress:
        normals = estimate(cloud.points, method=method, k=k, order=order, query_indices=query,
                           orient=orient, viewpoint=viewpoint, model=model, weights=weights,
                           device=device, batch_size=batch_size, precision=precision,
                           views=views, threads=threads, progress=progress)
    seconds = time.perf_counter() - t0
    result = cloud if query is None else cloud.take(query)
    io.write(result, normals, output, output_format, overwrite=overwrite)
    if output != "-":
        stderr_console(quiet).print(
            f"wrote {n_query} normals ({method}, orient {orient}) to {output} in {seconds:.1f} s")
