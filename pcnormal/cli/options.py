"""Click options shared by several subcommands, and the error boundary of the CLI."""
from __future__ import annotations

import functools
import logging
import sys

import click

from ..errors import PcnormalError
from ..runtime.heap import keep_freed_memory


class _WarningLines(logging.Handler):
    """The library's warnings (logger ``pcnormal``: a C++ kernel build that failed, say) as one
    ``pcnormal: warning:`` line each on stderr."""

    def emit(self, record):
        try:
            click.echo(f"pcnormal: {record.levelname.lower()}: {record.getMessage()}", err=True)
        except Exception:  # noqa: BLE001 - logging's contract: never raise from emit
            self.handleError(record)


_warning_lines = _WarningLines()


def _route_library_warnings(ctx, param, value):
    """--quiet's callback (click runs it for every command that has the option, given or not):
    the library's warnings reach stderr through :class:`_WarningLines`, and none with --quiet."""
    logger = logging.getLogger("pcnormal")
    if _warning_lines not in logger.handlers:
        logger.addHandler(_warning_lines)
    _warning_lines.setLevel(logging.ERROR if value else logging.WARNING)
    return value


quiet = click.option("--quiet", "-q", is_flag=True, callback=_route_library_warnings,
                     help="No progress bars or summaries on stderr.")
threads = click.option("--threads", type=click.IntRange(1), default=None,
                       help="CPU threads for neighbour search and the network [default: the "
                            "network uses the cores other jobs keep free (measured for 0.2 s as it "
                            "starts); 1 on a busy machine].")
device = click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
                      show_default=True, help="Where the network runs.")
precision = click.option(
    "--precision", type=click.Choice(["auto", "fp32", "mixed", "fast", "bf16"]), default="auto",
    show_default=True,
    help="Network arithmetic (CPU fast path). mixed: bf16 only in the state-space blocks (within "
         "0.1 deg of fp32 on every model tried); fast: bf16 but for fp32 islands (about 0.05 deg "
         "with the shipped weights, 1.5x mixed); bf16: bf16 everywhere (fastest, 0.2 deg or "
         "more). auto, on CPUs with fast bf16 (AMX/AVX512-BF16): fast if a check on the first 32 "
         "patches keeps it within 0.08 deg of fp32, else mixed; bf16 on recent GPUs; else fp32.")
model = click.option("--model", type=click.Choice(["ours-l", "ours"]), default=None,
                     help="MambaH-Fit variant [default: ours-l, or the variant stored in "
                          "--weights].")
weights = click.option("--weights", type=click.Path(dir_okay=False), default=None,
                       help="MambaH-Fit weights file (.safetensors) [default: the shipped "
                            "weights].")
batch_size = click.option("--batch-size", type=click.IntRange(1), default=None,
                          help="Patches per network batch [default: chosen for the device].")

views = click.option("--views", type=click.IntRange(1, 4), default=1, show_default=True,
                     help="MambaH-Fit: average over this many flips of each patch's PCA frame "
                          "(x, y, both), at that many times the cost. Pays with weights trained "
                          "with --augment flips, as the shipped Ours-L file is (see its model "
                          "card).")


class Duration(click.ParamType):
    """A duration for ``--time-budget``: seconds, or a number with a unit (90s, 2m, 1h, 1h30m;
    :func:`pcnormal.estimators.rates.parse_seconds`), as seconds; a bad one is click's one-line
    usage error."""

    name = "DURATION"

    def convert(self, value, param, ctx):
        from ..estimators.rates import parse_seconds

        try:
            return parse_seconds(value)
        except PcnormalError as err:
            self.fail(str(err), param, ctx)


def time_budget_help(default: str) -> str:
    """The ``--time-budget`` help text, shared by estimate and benchmark."""
    return ("MambaH-Fit on a whole cloud (--quality balanced or fast): network time you accept, "
            "e.g. 90s, 2m, 1h, or seconds (0: none). Where it buys more patches than the "
            "quality's plan, the network also runs at the next points by score (at every point "
            "where it buys that many: the exact answer). Converted into patches once, before "
            "the run, at the rate measured on this machine (else a conservative guess; "
            "`pcnormal info` measures one); loading and compiling come on top "
            f"[default: {default}].")


def network(fn):
    """All MambaH-Fit options at once: --model, --weights, --device, --batch-size, --precision,
    --views."""
    for opt in (views, precision, batch_size, device, weights, model):
        fn = opt(fn)
    return fn


def network_heap(method: str) -> None:
    """Before MambaH-Fit runs in the CLI's own process: keep the C heap's freed memory for reuse
    (:func:`pcnormal.runtime.heap.keep_freed_memory`), since every batch allocates and frees the
    same large buffers. The library leaves a caller's heap alone; the CLI owns its process. Measured
    in ``benchmarks/infer_heap_ab.py`` (see ``pcnormal.runtime.heap``)."""
    if method == "mambahfit":
        keep_freed_memory()


def warn(message: str, quiet_flag: bool = False) -> None:
    """One line on stderr (never stdout, which may carry data)."""
    if not quiet_flag:
        click.echo(f"pcnormal: warning: {message}", err=True)


def user_errors(fn):
    """Turn a PcnormalError into a one-line message and exit status 1, without a traceback."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except PcnormalError as err:
            click.echo(f"pcnormal: error: {err}", err=True)
            sys.exit(1)
    return wrapper


def parse_vector(value: str, option: str) -> tuple[float, float, float]:
    """Parse "X,Y,Z" into three floats, or raise a usage error naming the option."""
    try:
        parts = [float(v) for v in value.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3:
        raise click.BadParameter(f"expected X,Y,Z, got {value!r}", param_hint=option)
    return parts[0], parts[1], parts[2]


# The time budget and network rates in words, for estimate's and benchmark's stderr lines.


def budget_rate(seconds, network: dict):
    """The rate a time budget of ``seconds`` is converted at (:func:`pcnormal.budget_rate`)."""
    from ..estimate import budget_rate as library_budget_rate

    return library_budget_rate(seconds, network.get("views", 1), network.get("model"),
                               network.get("weights"), network.get("device", "auto"),
                               network.get("precision", "auto"), network.get("threads"))


def rate_source(rate) -> str:
    """Where a :class:`pcnormal.estimators.rates.Rate` comes from, in words."""
    if rate.measured:
        k = rate.key
        return (f"measured on this machine, {k.threads} thread{'s' if k.threads != 1 else ''}"
                f", {'compiled' if k.compiled else 'eager'}")
    if rate.key is not None and rate.key.job == "whole-cloud":
        return ("an estimate: no whole-cloud run measured on this machine yet; the first one "
                "measures it")
    return "an estimate: no rate measured on this machine yet; `pcnormal info` measures one"


def budget_words(seconds, rate, views) -> str:
    """``time budget 3.0 min buys 7,200 patches at 40.0 patches/s (source)``."""
    from ..estimators.wholecloud import budget_patches

    if rate is None:
        return (f"time budget {seconds_words(seconds)} not used: no network rate is known for "
                f"this device yet (`pcnormal info` measures one)")
    per = f" ({views} views each)" if views > 1 else ""
    return (f"time budget {seconds_words(seconds)} buys "
            f"{budget_patches(seconds, rate.patches_per_s, views):,} patches{per} at "
            f"{rate_words(rate.patches_per_s)} patches/s ({rate_source(rate)})")


def seconds_words(seconds: float) -> str:
    """A time budget in words: seconds below 90 s, else as :func:`minutes_words`."""
    return f"{seconds:.0f} s" if seconds < 90 else minutes_words(seconds / 60)


def minutes_words(minutes: float) -> str:
    if minutes < 10:
        return f"{minutes:.1f} min"
    if minutes < 90:
        return f"{minutes:.0f} min"
    return f"{minutes:.0f} min ({minutes / 60:.1f} h)"


def rate_words(patches_per_s: float) -> str:
    return f"{patches_per_s:.1f}" if patches_per_s < 100 else f"{patches_per_s:.0f}"
