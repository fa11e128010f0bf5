"""Optional C++ CPU kernels (selective scan, in-patch kNN) as torch custom ops.

The kernels live in ``_cpu_kernels.cpp`` next to this file and are compiled on first use with
``torch.utils.cpp_extension.load_inline`` (needs a C++ compiler and ninja; the build, ~30-60 s, is
cached in the user cache folder (``torch_extensions/`` under
:func:`pcnormal.runtime.cache.cache_dir`, one folder per Python environment) or under
``$TORCH_EXTENSIONS_DIR`` when set (:func:`build_directory`), in a folder named for this CPU's
instruction set: the build uses ``-march=native``, so a cache shared between machines, a home
directory on a cluster's nodes say, must not hand one CPU's binary to another, where AVX-512 code
would die of an illegal instruction). torch guards a build with a ``lock`` file in that folder and
waits, without a time limit, while it exists; a build that was killed (Ctrl-C during the first
``pcnormal estimate``, a CI job cancelled) leaves it behind, so :func:`load` first removes a lock
that no running process holds open (:func:`clear_stale_lock`). When the build is not possible,
:func:`available` is False, :func:`build_error` says why in one line, and callers fall back to the
pure-torch implementations; the failure is logged once per process as a warning on the
``pcnormal.models.kernels`` logger (one line on stderr where logging is not configured; the CLI
prints it as ``pcnormal: warning: ...`` and not at all with ``--quiet``). Nothing is logged when
``PCNORMAL_NO_CPP_KERNELS`` disables them on purpose.

The source ships as package data (pyproject.toml), and ninja is a dependency of the package:
torch runs the ``ninja`` executable, which ``pip install`` puts in the environment's ``bin/``,
not always on ``PATH`` (``venv/bin/pcnormal`` run without activating the venv), so the build
adds the ``ninja`` package's folder to ``PATH`` when no ``ninja`` is found there.

Registered ops (opaque to ``torch.compile``, with fake-tensor shapes and autograd):

- ``pcnormal::scan(u, dt, A, B, C) -> y``:
  y_t = h_t·C_t with h_t = exp(dt_t A) h_{t-1} + dt_t u_t B_t,
  all fp32, channels-last (u, dt: (B, L, D); A: (D, N); B, C: (B, L, N)). No D·u skip, no softplus:
  those are plain torch ops around it (see :func:`pcnormal.models.mamba.selective_scan_cpp`).
- ``pcnormal::knn(pos, k) -> idx``: (B, N, k) int64, self first then nearest-first (no gradient).
- ``pcnormal::bn_train(x, w, b, eps, relu) -> (y, mean, invstd, var_unbiased)``: training-mode
  BatchNorm over the rows of a channels-last (R, C) fp32/bf16 tensor, optionally fused with ReLU
  (:func:`bn_train`; the caller updates the running statistics).
"""

from __future__ import annotations

import logging
import os
import shutil
import threading
from pathlib import Path
from typing import Optional

import torch

__all__ = ["available", "load", "scan", "knn", "bn_train", "build_error", "clear_stale_lock"]

_SRC = Path(__file__).with_name("_cpu_kernels.cpp")
_lock = threading.Lock()
_ext = None
_tried = False
_error: Optional[str] = None
_ops_registered = False
_log = logging.getLogger(__name__)

_DECLS = r"""
#include <torch/extension.h>
at::Tensor scan_fwd(at::Tensor u, at::Tensor dt, at::Tensor A, at::Tensor Bm, at::Tensor Cm);
std::vector<at::Tensor> scan_bwd(at::Tensor u, at::Tensor dt, at::Tensor A, at::Tensor Bm,
                                 at::Tensor Cm, at::Tensor dy);
at::Tensor knn_patch(at::Tensor pos, int64_t k);
std::vector<at::Tensor> bn_train_fwd(at::Tensor x, at::Tensor w, at::Tensor b, double eps,
                                     bool relu);
std::vector<at::Tensor> bn_train_bwd(at::Tensor dy, at::Tensor x, at::Tensor mean,
                                     at::Tensor invstd, at::Tensor w, at::Tensor b, bool relu);
"""


def _flags():
    import platform

    flags = ["-O3", "-fno-math-errno", "-fno-trapping-math", "-fopenmp"]
    if platform.machine() in ("x86_64", "AMD64"):
        flags += ["-march=native", "-mprefer-vector-width=512"]
    else:
        flags += ["-mcpu=native"]
    return flags


def _cpu_features() -> str:
    """What ``-march=native`` depends on: the architecture and, on Linux, the CPU's flags."""
    import platform

    from ..runtime.threads import cpu_flags

    return f"{platform.machine()}|{' '.join(sorted(cpu_flags())) or platform.processor()}"


def extension_name(features: Optional[str] = None) -> str:
    """The build's name (its cache folder): one per instruction set, see the module docstring."""
    import hashlib

    text = _cpu_features() if features is None else features
    return "pcnormal_cpu_kernels_" + hashlib.sha1(text.encode()).hexdigest()[:10]


def load():
    """The compiled extension module, or None when it cannot be built (reason:
    :func:`build_error`, also logged once as a warning)."""
    global _ext, _tried, _error
    if _tried:
        return _ext
    with _lock:
        if _tried:
            return _ext
        if os.environ.get("PCNORMAL_NO_CPP_KERNELS"):
            _error = "disabled by PCNORMAL_NO_CPP_KERNELS"
        else:
            try:
                _ext = _build()
            except Exception as exc:  # noqa: BLE001 - no compiler, no ninja, build failure
                _ext = None
                _error = _summary(exc)
                _log.warning("the C++ CPU kernels could not be built (%s); MambaH-Fit uses "
                             "the slower pure-torch path", _error)
        _tried = True
        if _ext is not None:
            _register_ops()
        return _ext


def _build():
    import contextlib
    import io

    from torch.utils.cpp_extension import load_inline

    if not _SRC.is_file():
        raise FileNotFoundError(f"{_SRC} is missing (an incomplete install of pcnormal)")
    folder = build_directory(extension_name())
    folder.mkdir(parents=True, exist_ok=True)
    if not os.environ.get("TORCH_EXTENSIONS_DIR"):
        record_environment(folder.parent)
    _clear_stale_build_lock(extension_name())
    src = _SRC.read_text(encoding="utf-8")
    buf = io.StringIO()
    torch_log = logging.getLogger("torch.utils.cpp_extension")  # its compiler warnings: the
    level = torch_log.level                                      # failure is said once, below
    torch_log.setLevel(logging.ERROR)
    try:
        with _ninja_on_path(), contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
            return load_inline(name=extension_name(), cpp_sources=[_DECLS, src],
                               functions=["scan_fwd", "scan_bwd", "knn_patch",
                                          "bn_train_fwd", "bn_train_bwd"],
                               extra_cflags=_flags(), extra_ldflags=["-fopenmp"],
                               build_directory=str(folder), verbose=False)
    finally:
        torch_log.setLevel(level)


class _ninja_on_path:
    """While active: the ``ninja`` package's folder on ``PATH`` if no ``ninja`` is found on it."""

    def __enter__(self):
        self._old = None
        if shutil.which("ninja") is not None:
            return self
        try:
            import ninja  # the PyPI package: its executable lies in the environment's bin/

            folder = getattr(ninja, "BIN_DIR", "")
        except ImportError:
            folder = ""
        if folder and os.path.isfile(os.path.join(folder, "ninja")):
            self._old = os.environ.get("PATH")
            os.environ["PATH"] = folder + os.pathsep + (self._old or "")
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            os.environ["PATH"] = self._old
        return False


def _summary(exc: BaseException, limit: int = 300) -> str:
    """One line for a failed build: the exception's first line and, for a compiler failure
    (torch appends the whole build log), the compiler's first error."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    head = lines[0] if lines else ""
    if head.startswith("Error building extension"):
        head = head.split(":", 1)[0]                  # the log follows "Error building ...: "
        said = [line for line in lines[1:] if " -o " not in line           # not a command
                and not line.startswith(("[", "FAILED", "ninja:"))]
        error = next((line for line in said if "error:" in line), None)
        if error is not None:
            head += ": " + error[error.index("error:"):]
        elif said:
            head += ": " + said[0]
    text = f"{type(exc).__name__}: {head}" if head else type(exc).__name__
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _lock_is_held(path: Path) -> Optional[bool]:
    """Whether some process of this user has ``path`` open (Linux ``/proc``), None where unknown.

    torch's builder creates its lock with ``os.open`` and keeps that descriptor open until the
    build ends, so an open descriptor means a live build.
    """
    proc = Path("/proc")
    if not (proc / "self" / "fd").is_dir():
        return None
    target = os.path.realpath(path)
    for fd_dir in proc.glob("[0-9]*/fd"):
        try:
            links = list(fd_dir.iterdir())
        except OSError:  # another user's process, or one that just ended
            continue
        for link in links:
            try:
                if os.readlink(link) == target:
                    return True
            except OSError:
                continue
    return False


def clear_stale_lock(path: Path, *, max_age_s: float = 3600.0, settle_s: float = 0.2) -> bool:
    """Remove the build lock ``path`` if the build that made it is gone; True when removed.

    A lock is stale when no process holds it open (checked twice, ``settle_s`` apart, so that a
    build which is just releasing it is left alone) or, where open files cannot be listed (other
    systems, or a lock another user made in a shared ``TORCH_EXTENSIONS_DIR``), when it is older
    than ``max_age_s``.
    """
    import time

    try:
        first = os.stat(path)
    except FileNotFoundError:
        return False
    mine = not hasattr(os, "getuid") or first.st_uid == os.getuid()
    held = _lock_is_held(path) if mine else None
    if held is None:
        stale = time.time() - first.st_mtime > max_age_s
    else:
        if held:
            return False
        time.sleep(settle_s)
        try:
            again = os.stat(path)
        except FileNotFoundError:
            return False
        stale = again.st_ino == first.st_ino and not _lock_is_held(path)
    if not stale:
        return False
    try:
        os.remove(path)
    except FileNotFoundError:
        return False
    return True


def build_directory(name: str) -> Path:
    """Where the extension ``name`` is built and cached: ``$TORCH_EXTENSIONS_DIR/name`` when set
    (torch's rule), else ``torch_extensions/pyXY_torchV_ENV/name`` in the user cache folder
    (:func:`pcnormal.runtime.cache.cache_dir`): per Python and torch version, which the binary
    needs, and per environment (ENV: a digest of :func:`_build_paths`). The build's command
    names that environment's torch headers and libraries, so two environments sharing one folder
    (a venv and CI's fresh one, say) made ninja rebuild the kernels, ~40 s with no notice,
    whenever the other one had built there last. The folder's path is resolved, since the
    command names the source by it (a run through a link to the folder rebuilt too); a new
    environment's first build removes those of environments that are gone
    (:func:`record_environment`)."""
    import hashlib
    import sys

    from ..runtime.cache import cache_dir

    if os.environ.get("TORCH_EXTENSIONS_DIR"):
        return Path(os.environ["TORCH_EXTENSIONS_DIR"]).expanduser() / name
    env = hashlib.sha1(_build_paths().encode()).hexdigest()
    tag = f"py{sys.version_info[0]}{sys.version_info[1]}_torch{torch.__version__}_{env[:8]}"
    # resolved: the command names the source by this path, so a link to the folder (the test
    # suite links the user's) would rebuild it as well
    return (cache_dir() / "torch_extensions").resolve() / tag / name


#: The file in each environment's build folder that names its torch folder and headers.
ENVIRONMENT_RECORD = "environment.txt"


def record_environment(env_folder: Path) -> None:
    """Name this environment's paths (:func:`_build_paths`) in its build folder, once; the
    first time, remove the build folders beside it whose environment's torch folder is gone (a
    deleted venv, a CI run's temporary one: about 1 MB each, left behind otherwise). Folders
    without a record (older pcnormal versions build there) and builds in progress stay."""
    record = env_folder / ENVIRONMENT_RECORD
    if record.is_file():
        return
    try:
        record.write_text(_build_paths() + "\n", encoding="utf-8")
    except OSError:
        return
    for other in env_folder.parent.iterdir():
        if other == env_folder or not other.is_dir():
            continue
        try:
            torch_folder = (other / ENVIRONMENT_RECORD).read_text(encoding="utf-8").split("\n")[0]
        except OSError:
            continue
        if not torch_folder or os.path.isdir(torch_folder):
            continue
        if any(not clear_stale_lock(lock) for lock in other.glob("*/lock")):
            continue                        # a build holds it
        shutil.rmtree(other, ignore_errors=True)


def _build_paths() -> str:
    """The folders the build's command names: torch's (as torch finds itself: its headers and
    libraries) and the interpreter's headers."""
    import sysconfig

    return "\n".join([os.path.abspath(os.path.dirname(torch.__file__)),
                      sysconfig.get_paths().get("include", "")])


def _clear_stale_build_lock(name: str) -> None:
    clear_stale_lock(build_directory(name) / "lock")


def available() -> bool:
    """True when the C++ kernels are built (building them now if needed)."""
    return load() is not None


def build_error() -> Optional[str]:
    """Why the kernels are not available, in one line (None when built or not tried yet)."""
    return _error


# ------------------------------------------------------------------------------------------------
# Custom ops
# ------------------------------------------------------------------------------------------------
def _register_ops() -> None:
    global _ops_registered
    if _ops_registered:
        return
    ext = _ext

    @torch.library.custom_op("pcnormal::scan", mutates_args=())
    def _scan(u: torch.Tensor, dt: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
              C: torch.Tensor) -> torch.Tensor:
        return ext.scan_fwd(u.contiguous(), dt.contiguous(), A.contiguous(), B.contiguous(),
                            C.contiguous())

    @_scan.register_fake
    def _(u, dt, A, B, C):
        return torch.empty_like(u)

    @torch.library.custom_op("pcnormal::scan_bwd", mutates_args=())
    def _scan_bwd(u: torch.Tensor, dt: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
                  C: torch.Tensor, dy: torch.Tensor) -> list[torch.Tensor]:
        return list(ext.scan_bwd(u.contiguous(), dt.contiguous(), A.contiguous(),
                                 B.contiguous(), C.contiguous(), dy.contiguous()))

    @_scan_bwd.register_fake
    def _(u, dt, A, B, C, dy):
        return [torch.empty_like(u), torch.empty_like(dt), torch.empty_like(A),
                torch.empty_like(B), torch.empty_like(C)]

    def _setup(ctx, inputs, output):
        ctx.save_for_backward(*inputs)

    def _backward(ctx, dy):
        u, dt, A, B, C = ctx.saved_tensors
        du, ddt, dA, dB, dC = torch.ops.pcnormal.scan_bwd(u, dt, A, B, C, dy)
        return du, ddt, dA, dB, dC

    torch.library.register_autograd("pcnormal::scan", _backward, setup_context=_setup)

    @torch.library.custom_op("pcnormal::knn", mutates_args=())
    def _knn(pos: torch.Tensor, k: int) -> torch.Tensor:
        return ext.knn_patch(pos.detach().float().contiguous(), int(k))

    @_knn.register_fake
    def _(pos, k):
        return pos.new_empty((pos.shape[0], pos.shape[1], k), dtype=torch.long)

    @torch.library.custom_op("pcnormal::bn_train", mutates_args=())
    def _bn(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, eps: float,
            relu: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return tuple(ext.bn_train_fwd(x.contiguous(), w, b, float(eps), bool(relu)))

    @_bn.register_fake
    def _(x, w, b, eps, relu):
        c = x.shape[1]
        f = x.new_empty((c,), dtype=torch.float32)
        return torch.empty_like(x), f, torch.empty_like(f), torch.empty_like(f)

    @torch.library.custom_op("pcnormal::bn_train_bwd", mutates_args=())
    def _bn_bwd(dy: torch.Tensor, x: torch.Tensor, mean: torch.Tensor, invstd: torch.Tensor,
                w: torch.Tensor, b: torch.Tensor, relu: bool) -> list[torch.Tensor]:
        return list(ext.bn_train_bwd(dy.contiguous(), x.contiguous(), mean, invstd, w, b,
                                     bool(relu)))

    @_bn_bwd.register_fake
    def _(dy, x, mean, invstd, w, b, relu):
        return [torch.empty_like(x), torch.empty_like(w), torch.empty_like(b)]

    def _bn_setup(ctx, inputs, output):
        x, w, b, eps, relu = inputs
        ctx.relu = relu
        ctx.save_for_backward(x, w, b, output[1], output[2])

    def _bn_backward(ctx, dy, _dm, _di, _dv):
        x, w, b, mean, invstd = ctx.saved_tensors
        dx, dw, db = torch.ops.pcnormal.bn_train_bwd(dy, x, mean, invstd, w, b, ctx.relu)
        return dx, dw, db, None, None

    torch.library.register_autograd("pcnormal::bn_train", _bn_backward, setup_context=_bn_setup)

    _ops_registered = True


def scan(u: torch.Tensor, dt: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
         C: torch.Tensor) -> torch.Tensor:
    """``pcnormal::scan`` (requires :func:`available`); fp32 inputs."""
    return torch.ops.pcnormal.scan(u, dt, A, B, C)


def knn(pos: torch.Tensor, k: int) -> torch.Tensor:
    """``pcnormal::knn`` (requires :func:`available`)."""
    return torch.ops.pcnormal.knn(pos, k)


def bn_train(x: torch.Tensor, bn: torch.nn.BatchNorm1d, relu: bool) -> torch.Tensor:
    """Training-mode ``relu?(bn(x))`` over the last dim of x (fp32/bf16), running stats updated
    like ``F.batch_norm`` (momentum, unbiased running variance; ``num_batches_tracked`` += 1).
    Requires :func:`available`."""
    c = x.shape[-1]
    x2 = x.reshape(-1, c)
    if not x2.is_contiguous():
        x2 = x2.contiguous()
    y, mean, _invstd, var = torch.ops.pcnormal.bn_train(x2, bn.weight, bn.bias, float(bn.eps),
                                                        bool(relu))
    with torch.no_grad():
        if bn.num_batches_tracked is not None:
            bn.num_batches_tracked.add_(1)
        if bn.track_running_stats and bn.running_mean is not None:
            mom = bn.momentum
            if mom is None:
                mom = 1.0 / float(bn.num_batches_tracked)
            bn.running_mean.mul_(1 - mom).add_(mean, alpha=mom)
            bn.running_var.mul_(1 - mom).add_(var, alpha=mom)
    return y.view(x.shape)
