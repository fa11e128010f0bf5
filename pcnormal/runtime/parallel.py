"""Data-parallel training on one machine: P forked processes, one shard of every batch each.

Why processes and not threads: on the CPU, intra-op threads wait for each other at every operator
of this network (dozens per layer), so a second thread buys little for a training step; two
single-threaded processes, each on half the batch, come close to twice one (``README``, speed).

:func:`fork_group` forks ``P - 1`` copies of the calling process *after* the training data is
loaded, so every rank shares it copy-on-write instead of loading it again. Each rank builds the
same model from the same seed (or checkpoint), builds its own shard ``gids[rank::P]`` of every
batch, and before each optimiser step the ranks

1. agree on the loss (a weighted sum of the shards' losses; if any shard's loss is non-finite,
   every rank skips the step), then
2. sum their gradients, each scaled by its share of the batch, in one flat all-reduce,

so every rank applies the same update as one process with the whole batch would — with one
difference, as in PyTorch's DistributedDataParallel: BatchNorm normalises with each shard's own
statistics (here a shard is ``B/P`` patches of N points, tens of thousands of samples per
channel). Rank 0 alone writes logs, checkpoints and weights; its BatchNorm running statistics
are the ones saved.

The ranks talk through ``torch.distributed``'s gloo backend over the loopback interface, with a
rendezvous file in a private temporary folder. Each rank runs one torch thread: a forked child
that starts a multi-threaded OpenMP region after its parent has had one hangs (GNU libgomp's
thread pool does not survive a fork), and one thread per process is the point here anyway.
"""

from __future__ import annotations

import datetime
import os
import shutil
import signal
import sys
import tempfile
import time
import traceback
import warnings
from typing import Callable, List, Optional, Sequence

import torch

__all__ = ["DataParallel", "fork_group", "apply_step"]

#: Longest a rank waits for the others at one collective (rank 0 validates and checkpoints while
#: the others wait at the next step).
TIMEOUT = datetime.timedelta(hours=3)
#: seconds rank 0 waits, when joining the group fails, for another rank's own failure to show
FAILED_RANK_GRACE = 5.0


class DataParallel:
    """This process's place in a data-parallel group (see the module docstring)."""

    def __init__(self, rank: int, world: int, children: Sequence[int] = (), tmpdir: str = ""):
        self.rank = int(rank)
        self.world = int(world)
        self.children = list(children)     # rank 0: the pids of ranks 1..P-1
        self._tmpdir = tmpdir

    # -- collectives -----------------------------------------------------------------------------
    def agree_stop(self, code: int) -> int:
        """The largest of every rank's stop code (0: go on), so all ranks stop at the same step."""
        t = torch.tensor([int(code)], dtype=torch.int64)
        torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
        return int(t.item())

    def agree_loss(self, values: Sequence[torch.Tensor], share: float) -> Optional[List[float]]:
        """``sum over ranks of share_r * value_r`` for each value, or None if any rank's values
        are not all finite."""
        v = torch.stack([torch.as_tensor(x, dtype=torch.float64).detach().reshape(())
                         for x in values])
        finite = bool(torch.isfinite(v).all())
        t = torch.cat([torch.where(torch.isfinite(v), v, torch.zeros_like(v)) * share,
                       torch.tensor([0.0 if finite else 1.0], dtype=torch.float64)])
        torch.distributed.all_reduce(t)
        if t[-1].item() > 0:
            return None
        return [float(x) for x in t[:-1]]

    def sum_grads(self, params: Sequence[torch.nn.Parameter]) -> None:
        """Replace every parameter's gradient by the sum over ranks (one flat all-reduce)."""
        params = [p for p in params if p.requires_grad]
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1).float() for g in grads])
        torch.distributed.all_reduce(flat)
        offset = 0
        for p, g in zip(params, grads):
            n = g.numel()
            p.grad = flat[offset:offset + n].view_as(p).to(p.dtype)
            offset += n

    # -- life cycle ----------------------------------------------------------------------------
    def abort(self) -> None:
        """Rank 0 after a failure: end the other ranks at once (they may wait at a collective)."""
        for pid in self.children:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        for pid in self.children:
            try:
                os.waitpid(pid, 0)
            except OSError:
                pass
        self.children = []
        try:
            self.close()
        except Exception:   # noqa: BLE001 - the original failure is what the caller reports
            pass

    def failures(self, within: float) -> list:
        """The other ranks that end with an error within ``within`` seconds ("pid (exit code)"),
        collected; the ones still running are left to :meth:`abort` or :meth:`close`."""
        failed, deadline = [], time.monotonic() + within
        running = list(self.children)
        while running and time.monotonic() < deadline:
            for pid in list(running):
                done, status = os.waitpid(pid, os.WNOHANG)
                if done:
                    running.remove(pid)
                    code = os.waitstatus_to_exitcode(status)
                    if code != 0:
                        failed.append(f"{pid} (exit {code})")
            time.sleep(0.05)
        self.children = running
        return failed

    def close(self, timeout: Optional[float] = None) -> None:
        """Leave the group; rank 0 then waits for the other ranks (at most ``timeout`` seconds,
        then they are killed) and raises if one failed."""
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
        failed = []
        deadline = None if timeout is None else time.monotonic() + timeout
        for pid in self.children:
            while True:
                done, status = os.waitpid(pid, 0 if deadline is None else os.WNOHANG)
                if done:
                    code = os.waitstatus_to_exitcode(status)
                    break
                if time.monotonic() > deadline:
                    os.kill(pid, signal.SIGKILL)
                    os.waitpid(pid, 0)
                    code = "killed after the timeout"
                    break
                time.sleep(0.05)
            if code != 0:
                failed.append(f"{pid} (exit {code})")
        self.children = []
        if self._tmpdir:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = ""
        if failed:
            raise RuntimeError(f"data-parallel training process(es) failed: {', '.join(failed)}")


def _reset_after_fork() -> None:
    """Forget thread and process pools that the parent created and the child did not inherit.

    torch.compile's inductor hands kernel compilation to a thread pool (and a process pool) that
    it creates once per process. A fork keeps the pool objects but not their threads, so a child
    that compiles after its parent has compiled waits for ever on work no thread picks up. Its own
    fork hook resets the process pool only (torch 2.13); the thread pool is reset here.
    """
    mod = sys.modules.get("torch._inductor.async_compile")
    if mod is None:
        return
    for name in ("pool", "process_pool"):
        fn = getattr(getattr(mod, "AsyncCompile", None), name, None)
        if hasattr(fn, "cache_clear"):
            fn.cache_clear()
    if hasattr(mod, "after_fork"):
        mod.after_fork()


def fork_group(world: int, child_main: Callable[["DataParallel"], None]) -> DataParallel:
    """Fork ``world - 1`` ranks and join all ``world`` processes in a gloo group.

    In each child, ``child_main(group)`` runs and the process then ends with ``os._exit`` (status 0,
    or 1 after printing the exception), never returning into the caller. In the calling process
    (rank 0) the group is returned. The caller must not have started threads that the children
    would need (fork keeps only the calling thread).
    """
    world = int(world)
    if world < 2:
        raise ValueError("a data-parallel group needs at least two processes")
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")   # one machine: loopback only
    tmpdir = tempfile.mkdtemp(prefix="pcnormal-dp-")
    init = "file://" + os.path.join(tmpdir, "rendezvous")
    sys.stdout.flush()
    sys.stderr.flush()
    children = []
    for rank in range(1, world):
        with warnings.catch_warnings():
            # Python >= 3.12 warns when a process with threads forks (a progress display may
            # run one); the children use none of the parent's threads or their locks.
            warnings.filterwarnings("ignore", message=".*fork.*", category=DeprecationWarning)
            pid = os.fork()
        if pid == 0:                                   # a child rank
            code = 0
            try:
                _reset_after_fork()
                torch.distributed.init_process_group("gloo", init_method=init, rank=rank,
                                                     world_size=world, timeout=TIMEOUT)
                child_main(DataParallel(rank, world))
            except BaseException:                      # noqa: BLE001 - report, then exit
                code = 1
                traceback.print_exc()
            finally:
                try:
                    if torch.distributed.is_initialized():
                        torch.distributed.destroy_process_group()
                finally:
                    sys.stdout.flush()
                    sys.stderr.flush()
                    os._exit(code)
        children.append(pid)
    group = DataParallel(0, world, children, tmpdir)
    try:
        torch.distributed.init_process_group("gloo", init_method=init, rank=0, world_size=world,
                                             timeout=TIMEOUT)
    except BaseException as exc:
        # a rank that fails at once can close its end before rank 0 has connected: then its
        # failure is the news (as close() reports it), not the connection it broke
        failed = group.failures(within=FAILED_RANK_GRACE)
        group.abort()
        if failed:
            raise RuntimeError("data-parallel training process(es) failed: "
                               f"{', '.join(failed)}") from exc
        raise
    return group


def apply_step(loss: torch.Tensor, parts: Sequence[torch.Tensor], optimizer: torch.optim.Optimizer,
               group: Optional[DataParallel] = None, share: float = 1.0):
    """Backward and optimiser step for a loss already computed on this rank's shard.

    Returns ``(loss, parts)`` as floats — over the whole batch when ``group`` is given — or
    ``(None, None)`` when the loss is not finite (on any rank), in which case nothing is updated.
    ``share`` is this rank's fraction of the batch (its gradient is scaled by it before the sum).
    """
    if group is None:
        if not torch.isfinite(loss):
            return None, None
        loss.backward()
        optimizer.step()
        return float(loss.detach()), [float(p.detach()) if torch.is_tensor(p) else float(p)
                                      for p in parts]
    agreed = group.agree_loss([loss, *parts], share)
    if agreed is None:
        return None, None
    (loss * share).backward()
    params = [p for g in optimizer.param_groups for p in g["params"]]
    group.sum_grads(params)
    optimizer.step()
    return agreed[0], agreed[1:]
