"""Where the network runs and in which arithmetic: one resolver for inference, the fast path and
training.

- :func:`resolve_device`: "auto" | "cpu" | "cuda[:i]" (or a ``torch.device``) → ``torch.device``.
- :func:`resolve_precision`: "auto" | "fp32" | "mixed" | "fast" | "bf16" → the precision in use.
  "auto" takes bf16 where the hardware has it natively: a CUDA GPU with bf16, or a CPU with
  AMX-BF16 or AVX512-BF16 (:func:`cpu_has_bf16`). The callers differ on purpose, through two
  keywords (``tests/test_device.py`` pins the whole table):

  ============================  =========================  ===================  ==========
  caller                        keywords                   "auto" on bf16 hw    mixed/fast
  ============================  =========================  ===================  ==========
  plain model (inference.py)    (none)                     bf16                 fp32
  fast-path inference           ``fast="inference"``       fast (then checked)  kept
  fast-path training step       ``fast="training"``        bf16                 kept
  the training loop (train)     ``fast="training",         bf16, on AMX CPUs    kept
                                cpu_bf16="amx"``           only
  ============================  =========================  ===================  ==========

  The plain model has no per-part or per-op precision, so "mixed" and "fast" resolve to "fp32"
  there, the accurate side. The training loop takes bf16 on AMX CPUs only (``cpu_bf16="amx"``,
  read from /proc/cpuinfo alone), as it always has: the shipped weights were trained that way.
"""
from __future__ import annotations

from typing import Optional, Union

import torch

from ..errors import InputError, PcnormalError
from .threads import cpu_flags

__all__ = ["PRECISIONS", "resolve_device", "resolve_precision", "cpu_has_bf16", "cpu_has_amx",
           "cpu_flags"]

PRECISIONS = ("auto", "fp32", "mixed", "fast", "bf16")
#: the CPU flags (/proc/cpuinfo) that mean native bf16 matrix arithmetic
BF16_CPU_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})
_FAST_USES = (None, "inference", "training")
_CPU_RULES = ("any", "amx")


def cpu_has_bf16() -> bool:
    """True when the CPU has native bf16 matrix support (AMX-BF16 or AVX512-BF16); where the
    flags are unknown (not Linux), torch's dispatch level (AMX implies bf16 tiles)."""
    flags = cpu_flags()
    if flags:
        return bool(flags & BF16_CPU_FLAGS)
    try:
        return "AMX" in str(torch.backends.cpu.get_cpu_capability()).upper()
    except Exception:  # noqa: BLE001
        return False


def cpu_has_amx() -> bool:
    """Whether this CPU has AMX bf16 tiles (Linux /proc/cpuinfo); False when unknown."""
    return "amx_bf16" in cpu_flags()


def resolve_device(device: Union[str, torch.device, None] = "auto") -> torch.device:
    """"auto" (or None) → CUDA if available, else CPU; "cpu", "cuda" and "cuda:i" as named; a
    ``torch.device`` is returned as it is.

    Raises :class:`~pcnormal.errors.InputError` (a :class:`~pcnormal.errors.PcnormalError`) for
    CUDA without a CUDA GPU or an unknown name.
    """
    if isinstance(device, torch.device):
        return device
    d = "auto" if device is None else str(device).lower()
    if d == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if d != "cpu" and not d.startswith("cuda"):
        raise InputError(f"device must be 'auto', 'cpu' or 'cuda[:i]', got {device!r}")
    if d.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"device {d!r}: this torch build sees no CUDA GPU (use 'cpu' or 'auto')")
    try:
        return torch.device(d)
    except (RuntimeError, ValueError):
        raise InputError(f"device must be 'auto', 'cpu' or 'cuda[:i]', got {device!r}") from None


def _bf16_hardware(device: torch.device, cpu_bf16: str) -> bool:
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    return cpu_has_amx() if cpu_bf16 == "amx" else cpu_has_bf16()


def resolve_precision(precision: Optional[str], device: torch.device, *,
                      fast: Optional[str] = None, cpu_bf16: str = "any") -> str:
    """The precision to run at; see the table in the module docstring.

    precision: one of :data:`PRECISIONS` (None means "auto"; case-insensitive).
    fast: None for the plain model ("mixed" and "fast" → "fp32"); "inference" or "training" for
        the fast path (:mod:`pcnormal.fastpath`), which keeps them and where "auto" on bf16
        hardware means "fast" (the candidate :class:`~pcnormal.fastpath.InferenceFn` checks on the
        model, falling back to "mixed") or "bf16".
    cpu_bf16: which CPUs count as bf16 hardware: "any" (AMX-BF16 or AVX512-BF16) or "amx".

    Raises :class:`~pcnormal.errors.PcnormalError` for an unknown precision.
    """
    if fast not in _FAST_USES:
        raise ValueError(f"fast must be None, 'inference' or 'training', got {fast!r}")
    if cpu_bf16 not in _CPU_RULES:
        raise ValueError(f"cpu_bf16 must be 'any' or 'amx', got {cpu_bf16!r}")
    p = "auto" if precision is None else str(precision).lower()
    if p not in PRECISIONS:
        raise PcnormalError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if p != "auto":
        return "fp32" if fast is None and p in ("mixed", "fast") else p
    if not _bf16_hardware(device, cpu_bf16):
        return "fp32"
    return "fast" if fast == "inference" else "bf16"
