"""Where tile tasks run: in this process, on a local Dask cluster, or on an existing one.

:class:`Engine` is a context manager; :meth:`Engine.map` sends tasks as it is iterated and
yields results as they finish, with at most ``in_flight`` tasks (and so their regions) out at
once, so that the client holds only what is in flight.
"""
from __future__ import annotations

from typing import Callable, Iterable, Iterator, Optional

import numpy as np

from ..errors import PcnormalError

#: how long a client waits for an existing scheduler before it says it cannot reach it
CONNECT_TIMEOUT = "10s"


def missing_dask() -> None:
    """One line naming the missing package when dask/distributed is not installed."""
    try:
        import dask  # noqa: F401
        import distributed  # noqa: F401
    except ImportError as exc:
        name = getattr(exc, "name", None) or "dask"
        raise PcnormalError(f"tiles on workers need the package {name!r}, which is not "
                            f"installed; pip install 'pcnormal[dask]'") from None


class Engine:
    """``workers=1`` and no ``scheduler``: tasks run here, one after another. ``workers=N > 1``:
    a ``distributed.LocalCluster`` of N processes with one thread each (started and closed with
    the engine). ``scheduler``: a client of the cluster at that address."""

    def __init__(self, workers: int = 1, scheduler: Optional[str] = None):
        self.workers, self.scheduler = int(workers), scheduler
        self.client = self.cluster = None
        if self.distributed:
            missing_dask()

    @property
    def distributed(self) -> bool:
        return self.workers > 1 or self.scheduler is not None

    def __enter__(self) -> "Engine":
        if not self.distributed:
            return self
        import logging

        from distributed import Client, LocalCluster

        logging.getLogger("distributed").setLevel(logging.ERROR)
        if self.scheduler is None:
            self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                        processes=True, dashboard_address=None)
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(self.scheduler, timeout=CONNECT_TIMEOUT)
            except (OSError, TimeoutError) as exc:
                raise PcnormalError(f"cannot reach the Dask scheduler at {self.scheduler}: "
                                    f"{exc}") from None
        return self

    def __exit__(self, *exc) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None

    @property
    def n_workers(self) -> int:
        if self.client is None:
            return 1
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def map(self, fn: Callable, jobs: Iterable, in_flight: Optional[int] = None) -> Iterator:
        """``jobs``: (key, args) pairs, made lazily; yields (key, fn(*args)) as tasks finish."""
        if self.client is None:
            for key, args in jobs:
                yield key, fn(*args)
            return
        from distributed import as_completed

        limit = in_flight or 2 * self.n_workers
        jobs = iter(jobs)
        running = as_completed()
        keys = {}

        def send() -> bool:
            try:
                key, args = next(jobs)
            except StopIteration:
                return False
            # arrays go to a worker as data; the rest travels with the task
            sent = [self.client.scatter(a) if isinstance(a, np.ndarray) and a.nbytes > 1 << 16
                    else a for a in args]
            fut = self.client.submit(fn, *sent, pure=False)
            keys[fut.key] = (key, [a for a in sent if a is not None and hasattr(a, "release")])
            running.add(fut)
            return True

        for _ in range(limit):
            if not send():
                break
        for fut in running:
            key, data = keys.pop(fut.key)
            result = fut.result()
            fut.release()
            for d in data:
                d.release()
            send()
            yield key, result
