"""``pcnormal train``: train MambaH-Fit weights (a thin layer over :mod:`pcnormal.train`)."""
from __future__ import annotations

import contextlib

import click
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from ..runtime.progress import stderr_console
from . import options


@contextlib.contextmanager
def _display(quiet: bool):
    """A rich display for the trainer's records: a bar per epoch, a line per epoch/checkpoint."""
    console = stderr_console(quiet)
    if console.quiet:
        yield None
        return
    columns = (TextColumn("[bold]epoch {task.fields[epoch]}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("loss {task.fields[loss]:.4f} · N={task.fields[n]}"),
               TimeRemainingColumn())
    with Progress(*columns, console=console) as bar:
        task = bar.add_task("train", total=None, epoch=0, loss=float("nan"), n=0)

        def show(rec: dict) -> None:
            kind = rec.get("kind")
            if kind == "step":
                bar.update(task, completed=rec["step_in_epoch"], total=rec["steps_per_epoch"],
                           epoch=rec["epoch"], loss=rec["loss"], n=rec["patch_size"])
            elif kind == "epoch":
                val = rec.get("val_rmse")
                bar.console.print(f"epoch {rec['epoch']}: mean loss {rec['loss_mean']:.4f}"
                                  + (f", validation RMSE {val:.2f}°" if val is not None else ""))
            elif kind == "redraw":
                bar.console.print(f"epoch {rec['epoch']}: new draw of the mesh clouds "
                                  f"(seed {rec.get('mesh_seed')})")
            elif kind in ("checkpoint", "stop") and rec.get("reason") != "redraw":
                bar.console.print(f"{kind}: step {rec.get('step')} "
                                  f"({rec.get('reason', '')})".rstrip(" ()"))
        yield show


@click.command("train")
@click.option("--data", multiple=True, type=click.Path(file_okay=False),
              help="PCPNet-layout training folder (repeatable; one --list each).")
@click.option("--list", "lists", multiple=True, help="List of shape names for each --data.")
@click.option("--meshes", multiple=True, type=click.Path(file_okay=False),
              help="Mesh folder sampled in memory as `pcnormal make-dataset` would (repeatable).")
@click.option("--density-variants", "mesh_density_variants", is_flag=True, default=None,
              help="With --meshes: also the gradient and striped varying-density copies.")
@click.option("--stretched-copies", "mesh_stretched_copies", type=click.IntRange(0), default=None,
              help="With --meshes: K more shapes per mesh, each randomly stretched "
                   "(see make-dataset) [default: 0].")
@click.option("--max-stretch", "mesh_max_stretch", type=click.FloatRange(1.0), default=None,
              help="Largest stretch factor along an axis [default: 1.5].")
@click.option("--mesh-seed", "mesh_seed", type=int, default=None,
              help="With --meshes: make-dataset's --seed, so a run can draw new samples, noise "
                   "and stretches of the same meshes [default: 0].")
@click.option("--mesh-redraw", "mesh_redraw", type=click.IntRange(0), default=None,
              help="With --meshes: draw the clouds anew every K epochs (new samples, noise and "
                   "stretches; the seeds are in the log), so K-epoch stretches of a long run "
                   "see different clouds of the same meshes [default: 0, one draw].")
@click.option("--model", type=click.Choice(["ours-l", "ours"]), default=None,
              help="Variant [default: ours-l].")
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Run folder for checkpoints, logs and weights [default: runs/train].")
@click.option("--resume", type=click.Path(file_okay=False), default=None,
              help="Continue the run in this folder exactly where it stopped.")
@click.option("--init", "init_weights", type=click.Path(dir_okay=False), default=None,
              help="Start a new run from this weights file (fine-tuning; e.g. the shipped "
                   "weights on your own data). The optimiser starts fresh.")
@click.option("--epochs", type=click.IntRange(1), default=None, help="[default: 900]")
@click.option("--patches-per-shape", type=click.IntRange(1), default=None, help="[default: 1000]")
@click.option("--batch-size", type=click.IntRange(1), default=None, help="[default: 100]")
@click.option("--lr", type=float, default=None, help="Adam learning rate [default: 5e-4].")
@click.option("--milestones", type=str, default=None,
              help="Epochs where lr is multiplied by 0.2, e.g. 200,400,600,800 [default].")
@click.option("--patch-size", type=click.IntRange(4), default=None, help="N [default: 700].")
@click.option("--patch-schedule", type=str, default=None,
              help='Progressive patch size "epoch:N,...", e.g. "0:256,30:448,60:700".')
@click.option("--max-minutes", type=float, default=None,
              help="Stop cleanly, with a checkpoint, after this many minutes.")
@click.option("--device", type=str, default=None, help="auto, cpu or cuda[:i] [default: auto].")
@click.option("--precision", type=click.Choice(["auto", "fp32", "bf16"]), default=None,
              help="[default: auto = bf16 autocast where the hardware has it]")
@click.option("--train-step", type=click.Choice(["auto", "reference", "fast", "compiled"]),
              default=None,
              help="[default: auto = compiled fast path on the CPU (about 2x; ~1 min to compile "
                   "per patch size), the reference model on CUDA]")
@click.option("--val", "val_data", type=click.Path(file_okay=False), default=None,
              help="PCPNet-layout validation folder (never the dev benchmark's test shapes "
                   "if you report dev numbers).")
@click.option("--val-list", type=str, default=None, help="List file for --val.")
@click.option("--val-queries", type=click.IntRange(1), default=None,
              help="First K .pidx points per validation shape [default: 500].")
@click.option("--seed", type=int, default=None, help="[default: 2022]")
@click.option("--augment", type=click.Choice(["none", "flips"]), default=None,
              help="flips: flip each training patch's PCA-frame x and y axes at random, which "
                   "`estimate --views 4` averages over [default: none, the paper's recipe].")
@click.option("--loss-sin2", type=click.FloatRange(0), default=None,
              help="Weight of an extra loss term, the mean squared sine of the normal error "
                   "(the squared error that RMSE averages), beside the paper's 0.1 x mean "
                   "sine [default: 0, the paper's loss].")
@click.option("--processes", type=click.IntRange(1), default=None,
              help="Data-parallel training processes on this CPU, each on a share of every batch "
                   "(gradients summed; BatchNorm uses each share's statistics), one thread "
                   "each; faster than threads on a CPU [default: 1].")
@options.threads
@options.quiet
@options.user_errors
def train_cmd(quiet, threads, **kwargs):
    """Train MambaH-Fit. Defaults reproduce the paper's recipe (batch 100, Adam 5e-4, 900 epochs,
    lr x0.2 at 200/400/600/800, N = 700); Ctrl-C stops with a checkpoint; --resume continues."""
    from ..train import train_from_args

    kwargs["num_threads"] = threads
    with _display(quiet) as show:
        result = train_from_args(kwargs, progress=show)
    stderr_console(quiet).print(
        f"stopped ({result.stop_reason}) at epoch {result.epoch}, step {result.global_step}, "
        f"{result.patches_seen} patches seen; run folder {result.run_dir}")
