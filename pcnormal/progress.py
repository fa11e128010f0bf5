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
