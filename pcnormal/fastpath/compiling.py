"""torch.compile for the fast path: quiet compiles, their on-disk cache, and a one-line notice
before a compile (or a C++ kernel build) that no cache will spare.

Cache: inductor's compiled graphs and the C++ kernels' build go to the user cache folder
(:func:`pcnormal.runtime.cache.cache_dir`: ``$PCNORMAL_CACHE_DIR``, else
``$XDG_CACHE_HOME/pcnormal``, else ``~/.cache/pcnormal``), in ``inductor/`` and
``torch_extensions/``, so that a second run on this machine skips most of the work, also after a
reboot (torch's own default for inductor is a folder in /tmp). A ``TORCHINDUCTOR_CACHE_DIR`` (or
``TORCH_EXTENSIONS_DIR``) the user set is left alone. The inductor folder is set through
``TORCHINDUCTOR_CACHE_DIR`` in this process, before the first compile (inductor reads nothing else),
so later compiles in the same process use it too.

Notice: :data:`NETWORK_NOTICE` ("compiling the MambaH-Fit network for this CPU (first run here,
~1 min; cached for next time)") goes to the ``pcnormal.fastpath.compiling`` logger at WARNING, once
per process, only when the graph is not marked as compiled in the inductor folder now in use
(:func:`graph_key`: torch, Python, pcnormal's sources, the CPU, the model's configuration,
precision and shapes); likewise :data:`KERNELS_NOTICE` before the C++ kernels build
when their folder holds no build. The CLI prints the ``pcnormal`` logger's warnings as one
``pcnormal: warning: ...`` line each on stderr, and none with ``--quiet``
(:mod:`pcnormal.cli.options`); a library caller without logging set up gets the message alone on
stderr (Python's last-resort handler).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import sys
from pathlib import Path

import torch

from ..runtime.cache import cache_dir
from ..models import kernels

__all__ = ["use_cache_folder", "inductor_cache_dir", "graph_key", "graph_cached",
           "mark_graph_cached", "configuration_cached", "mark_configuration_cached",
           "kernels_will_build", "notice", "NETWORK_NOTICE",
           "KERNELS_NOTICE"]

log = logging.getLogger(__name__)

NETWORK_NOTICE = ("compiling the MambaH-Fit network for this CPU (first run here, ~1 min; cached "
                  "for next time)")
KERNELS_NOTICE = ("building pcnormal's C++ kernels for this CPU (first run here, ~1 min; cached "
                  "for next time)")
# in the inductor folder: one empty file per graph compiled there, and per model configuration
_MARKS = "pcnormal-graphs"
_said: set = set()
# TORCHINDUCTOR_CACHE_DIR as this module found it, if torch._dynamo had not set it yet
_USER_INDUCTOR_DIR = (None if "torch._dynamo" in sys.modules
                      else os.environ.get("TORCHINDUCTOR_CACHE_DIR"))


@contextlib.contextmanager
def _quiet():
    """Silence torch.compile's warnings/log lines (stdout stays clean)."""
    names = ["torch._dynamo", "torch._inductor", "torch.fx", "torch._functorch"]
    old = {n: logging.getLogger(n).level for n in names}
    import warnings

    try:
        for n in names:
            logging.getLogger(n).setLevel(logging.ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for n, lv in old.items():
            logging.getLogger(n).setLevel(lv)


def _compile(fn, **kw):
    use_cache_folder()                  # before torch._dynamo's import, which sets torch's default
    import torch._dynamo

    torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 64)
    return torch.compile(fn, dynamic=False, **kw)


# ------------------------------------------------------------------------------------------------
# The cache folder
# ------------------------------------------------------------------------------------------------
def use_cache_folder() -> Path:
    """Point inductor at ``cache_dir()/inductor`` unless the user chose a folder; returns the
    folder in use.

    ``TORCHINDUCTOR_CACHE_DIR`` counts as the user's when it was set before torch._dynamo was
    imported (its import sets torch's default, a folder in /tmp), or when it is not that default.
    Inductor reads the variable at each compile, so setting it before the first one suffices.
    """
    now = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if not now or (now != _USER_INDUCTOR_DIR and _is_torch_default(now)):
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(cache_dir() / "inductor")
    return inductor_cache_dir()


def _is_torch_default(folder: str) -> bool:
    try:
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir

        return os.path.abspath(folder) == os.path.abspath(default_cache_dir())
    except Exception:  # noqa: BLE001 - private torch API: take the folder as the user's
        return False


def inductor_cache_dir() -> Path:
    """The folder inductor caches in (after :func:`use_cache_folder`)."""
    own = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    return Path(own).expanduser() if own else cache_dir() / "inductor"


# ------------------------------------------------------------------------------------------------
# Will this compile? (a graph marked in the inductor folder compiled there before)
# ------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def _sources_digest() -> str:
    """The fast path's and the network's sources: what the traced graph is made of (read once
    per process: the compile rule asks for it at every network call)."""
    h = hashlib.sha1()
    here = Path(__file__).resolve().parent
    for path in sorted(list(here.glob("*.py")) + list((here.parent / "models").glob("*.py"))):
        try:
            h.update(path.name.encode() + b"\0" + path.read_bytes())
        except OSError:
            pass
    return h.hexdigest()


def graph_key(fast, shape, bf16: bool) -> str:
    """What a compiled graph of the :class:`~pcnormal.fastpath.FastMambaHFit` ``fast`` for input
    ``shape`` depends on, as one hex digest. Not the weights: they are the graph's inputs (not
    frozen into it), and inductor's cache serves a graph compiled for other weights of the same
    configuration (shipped Ours-L scaled by 1.01: a cache hit, 11.6 s)."""
    from dataclasses import asdict

    parts = [torch.__version__, "%d.%d" % sys.version_info[:2], _sources_digest(),
             kernels._cpu_features(), repr(asdict(fast.cfg)), repr(tuple(shape)), repr(bf16),
             repr(fast.use_kernels), repr(fast.fit_chunk), repr(fast.part_precision),
             repr(fast.op_precision)]
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()


def graph_cached(key: str) -> bool:
    """Whether the graph ``key`` was compiled with the inductor folder now in use."""
    return (inductor_cache_dir() / _MARKS / key).is_file()


def mark_graph_cached(key: str) -> None:
    """Record that the graph ``key`` compiled (and inductor cached it); never fails."""
    try:
        folder = inductor_cache_dir() / _MARKS
        folder.mkdir(parents=True, exist_ok=True)
        (folder / key).touch()
    except OSError:
        pass


def _configuration_key(model: str, precision: str) -> str:
    """A model configuration's (:func:`pcnormal.models.config.model_fingerprint`) graphs at a
    requested precision on this torch, Python, CPU and pcnormal sources: coarser than
    :func:`graph_key` (no shapes, nor the fast path's settings), for deciding before a run
    whether compiling will be cheap."""
    parts = ["configuration", torch.__version__, "%d.%d" % sys.version_info[:2],
             _sources_digest(), kernels._cpu_features(), str(model), str(precision).lower()]
    return "cfg-" + hashlib.sha1("\n".join(parts).encode()).hexdigest()


def configuration_cached(model: str, precision: str) -> bool:
    """Whether a graph of the model configuration ``model`` at the requested ``precision``
    compiled with the inductor folder now in use (:func:`mark_configuration_cached`)."""
    try:
        return (inductor_cache_dir() / _MARKS / _configuration_key(model, precision)).is_file()
    except Exception:  # noqa: BLE001 - unknown: take the cache as cold
        return False


def mark_configuration_cached(model: str, precision: str) -> None:
    """Record that a graph of ``model`` at ``precision`` compiled here; never fails (as
    :func:`mark_graph_cached`)."""
    mark_graph_cached(_configuration_key(model, precision))


def kernels_will_build() -> bool:
    """Whether loading the C++ kernels in this process would build them (no build of this CPU's
    in their folder; not tried yet; not disabled)."""
    if kernels._tried or os.environ.get("PCNORMAL_NO_CPP_KERNELS"):
        return False
    name = kernels.extension_name()
    try:
        folder = kernels.build_directory(name)
        return not any(folder.glob(name + "*.so")) and not any(folder.glob(name + "*.pyd"))
    except Exception:  # noqa: BLE001 - unknown folder: say nothing
        return False


def notice(message: str) -> None:
    """``message`` once per process, at WARNING on this module's logger (see the module
    docstring for where it shows and how ``--quiet`` hides it)."""
    if message in _said:
        return
    _said.add(message)
    log.warning(message)
