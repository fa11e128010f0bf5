"""The ``pcnormal`` command group: wires the subcommands and ``--version``; nothing else."""
from __future__ import annotations

import click

from .._version import __version__
from .benchmark import benchmark_cmd
from .compare import compare_cmd
from .estimate import estimate_cmd
from .info import info_cmd
from .make_dataset import make_dataset_cmd
from .train import train_cmd


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="pcnormal")
def cli():
    """Surface normals for point clouds: MambaH-Fit (learned), PCA and n-jet, with orientation."""


cli.add_command(estimate_cmd)
cli.add_command(benchmark_cmd)
cli.add_command(compare_cmd)
cli.add_command(train_cmd)
cli.add_command(make_dataset_cmd)
cli.add_command(info_cmd)


def main():
    cli(prog_name="pcnormal")
