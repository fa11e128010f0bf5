"""The device and autocast precision a training run resolves ``auto`` to."""
from __future__ import annotations

import contextlib

import torch

from ..errors import InputError
from ..threads import cpu_flags


def cpu_has_amx() -> bool:
    """Whether this CPU has AMX bf16 tiles (Linux /proc/cpuinfo); False when unknown."""
    return "amx_bf16" in cpu_flags()


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available (use --device cpu)")
    return dev


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto``: bf16 on CUDA devices with bf16 support and on CPUs with AMX, else fp32."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_amx() else "fp32"


def _autocast(device: torch.device, precision: str):
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
