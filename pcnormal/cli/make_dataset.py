"""``pcnormal make-dataset``: sample PCPNet-layout training clouds from triangle meshes."""
from __future__ import annotations

import click

from ..progress import progress_bar, stderr_console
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
@options.quiet
@options.user_errors
def make_dataset_cmd(meshes_dir, out_dir, points, seed, density_variants, stretched_copies,
                     max_stretch, quiet):
    """Sample every mesh in MESHES_DIR (area-uniform, crease-aware normals) into OUT_DIR: clean
    plus white noise at 0.12%, 0.6% and 1.2% of the bounding-box diagonal, with list files."""
    from ..datasets import find_meshes, make_dataset

    n_meshes = len(find_meshes(meshes_dir))
    with progress_bar("sampling meshes", total=n_meshes * (stretched_copies + 1),
                      quiet=quiet) as bar:
        names = make_dataset(meshes_dir, out_dir, points=points, seed=seed,
                             density_variants=density_variants, progress=bar,
                             stretched_copies=stretched_copies, max_stretch=max_stretch)
    stderr_console(quiet).print(f"wrote {len(names)} clouds to {out_dir}")
