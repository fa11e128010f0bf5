"""Progress reporting on stderr.

Library functions take an optional ``progress`` callable, ``progress(n_done_increment: int)``,
and know nothing about terminals. This module turns a rich progress bar into such a callable.
The bar goes to stderr and stays silent when stderr is not a TTY or when ``quiet`` is set, so
stdout remains clean for pipelines.
"""
from __future__ import annotations

import contextlib
import sys
from typing import Callable, Iterator, Optional

from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)

ProgressFn = Callable[[int], None]


def stderr_console(quiet: bool = False) -> Console:
    """A rich console on stderr; quiet when asked or when stderr is not a terminal."""
    return Console(stderr=True, quiet=quiet or not sys.stderr.isatty())


@contextlib.contextmanager
def progress_bar(description: str, total: int,
                 quiet: bool = False) -> Iterator[Optional[ProgressFn]]:
    """Yield a ``progress(n)`` callable driving a bar of ``total`` steps, or None when quiet."""
    console = stderr_console(quiet)
    if console.quiet:
        yield None
        return
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=False) as bar:
        task = bar.add_task(description, total=total)
        yield lambda n: bar.advance(task, n)


PhaseFn = Callable[[str, int], Optional[ProgressFn]]


@contextlib.contextmanager
def phase_progress(quiet: bool = False) -> Iterator[PhaseFn]:
    """Yield ``phase(name, total) -> progress`` for work that runs in named phases.

    On a terminal each phase gets its own bar (with its ETA); elsewhere two lines per phase go to
    stderr, each naming its phase: ``pcnormal: NAME: TOTAL`` as it starts and ``pcnormal: NAME:
    done in T s`` when it ends (the next phase starts, or the work is over); nothing with
    ``quiet``.
    """
    import time

    if quiet:
        yield lambda name, total: None
        return
    console = stderr_console(quiet)
    if console.quiet:                        # stderr is not a terminal: lines per phase
        state = {"t": time.perf_counter(), "name": None}

        def end():
            if state["name"] is not None:
                took = time.perf_counter() - state["t"]
                print(f"pcnormal: {state['name']}: done in {took:.1f} s", file=sys.stderr,
                      flush=True)
                state["name"] = None

        def line(name, total):
            end()
            print(f"pcnormal: {name}: {total:,}", file=sys.stderr, flush=True)
            state.update(t=time.perf_counter(), name=name)
            return None

        yield line
        end()                                # not after an error: that phase did not end
        return
    columns = (TextColumn("[bold]{task.description:>10}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=False) as bar:
        def start(name, total):
            task = bar.add_task(name, total=total)
            return lambda n: bar.advance(task, n)

        yield start
