"""``pcnormal make-dataset``: sample PCPNet-layout training clouds, or a test set, from triangle
meshes."""
from __future__ import annotations

import click

from ..runtime.progress import progress_bar, stderr_console
from . import options


@click.command("make-dataset")
@click.argument("meshes_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--points", type=click.IntRange(1), default=100_000, show_default=True,
              help="Points sampled per cloud.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--density-variants", is_flag=True,
              help="Also write the gradient and striped varying-density copies.")
@click.option("--stretched-copies", type=click.IntRange(0), default=0, show_default=True,
              help="K more shapes per mesh: the mesh under a random anisotropic stretch (up to "
                   "--max-stretch along each of three random axes), sampled the same way.")
@click.option("--max-stretch", type=click.FloatRange(1.0), default=1.5, show_default=True,
              help="Largest stretch factor along an axis.")
@click.option("--benchmark", is_flag=True,
              help="Write a test set instead: the six clouds per mesh (clean, three noise "
                   "levels, both density copies) with the PCPNet testset_*.txt lists, for "
                   "`pcnormal benchmark OUT_DIR`. The same meshes, --analytic, --points and "
                   "--seed give the same files (the README's dev benchmark is --analytic "
                   "--seed 1 on the dev meshes).")
@click.option("--scans", is_flag=True,
              help="Simulated scans instead of uniform samples (docs/scans.md): training clouds "
                   "from drawn sensors and noise (--scans-per-mesh per mesh), or with "
                   "--benchmark the scan benchmark: per mesh a depth camera at low and high "
                   "noise, a spinning LiDAR and three merged camera views, with exact normals "
                   "and testset_scan_*.txt lists.")
@click.option("--scans-per-mesh", type=click.IntRange(1), default=4, show_default=True,
              help="With --scans (training): scans per mesh, each its own sensor and noise.")
@click.option("--analytic", is_flag=True,
              help="With --benchmark: add four analytic shapes with exact normals (cylinder, "
                   "wavy sheet, sphere, torus).")
@options.quiet
@options.user_errors
def make_dataset_cmd(meshes_dir, out_dir, points, seed, density_variants, stretched_copies,
                     max_stretch, benchmark, scans, scans_per_mesh, analytic, quiet):
    """Sample every mesh in MESHES_DIR (area-uniform, crease-aware normals) into OUT_DIR: clean
    plus white noise at 0.12%, 0.6% and 1.2% of the bounding-box diagonal, with list files.

    With --benchmark, a PCPNet-layout test set instead: per mesh (and with --analytic per
    analytic shape) the clean and noisy clouds of --points points, the gradient and striped
    density copies (subsets of the clean cloud, about 50-65% of it), each with a 5000-point
    .pidx, and testset_all.txt plus one testset_*.txt per category.
    """
    from ..data.benchmark import ANALYTIC_SHAPES, make_benchmark
    from ..data.meshes import find_meshes, make_dataset

    if analytic and not benchmark:
        raise click.UsageError("--analytic applies to --benchmark only")
    if benchmark and stretched_copies:
        raise click.UsageError("--stretched-copies applies to training sets, not --benchmark")
    if scans and (analytic or points != 100_000 or density_variants or stretched_copies):
        raise click.UsageError("--scans takes none of --analytic, --points, --density-variants, "
                               "--stretched-copies (the sensors decide the points)")
    n_meshes = len(find_meshes(meshes_dir))
    if scans:
        from ..data.scan_data import make_scan_benchmark, make_scan_dataset

        with progress_bar("scanning meshes", total=n_meshes, quiet=quiet) as bar:
            if benchmark:
                names = make_scan_benchmark(out_dir, meshes_dir, seed=seed, progress=bar)
            else:
                names = make_scan_dataset(meshes_dir, out_dir, scans_per_mesh, seed=seed,
                                          progress=bar)
        stderr_console(quiet).print(f"wrote {len(names)} scans ({n_meshes} meshes) to {out_dir}")
        return
    if benchmark:
        total = n_meshes + (len(ANALYTIC_SHAPES) if analytic else 0)
        with progress_bar("sampling shapes", total=total, quiet=quiet) as bar:
            names = make_benchmark(out_dir, meshes_dir, analytic=analytic, points=points,
                                   seed=seed, progress=bar)
        stderr_console(quiet).print(f"wrote {len(names)} clouds ({total} shapes) to {out_dir}")
        return
    with progress_bar("sampling meshes", total=n_meshes * (stretched_copies + 1),
                      quiet=quiet) as bar:
        names = make_dataset(meshes_dir, out_dir, points=points, seed=seed,
                             density_variants=density_variants, progress=bar,
                             stretched_copies=stretched_copies, max_stretch=max_stretch)
    stderr_console(quiet).print(f"wrote {len(names)} clouds to {out_dir}")
