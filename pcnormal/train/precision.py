"""The device and autocast precision a training run resolves ``auto`` to (through the one
resolver, :mod:`pcnormal.runtime.device`: bf16 on CUDA devices with bf16 support and on CPUs with
AMX, else fp32)."""
from __future__ import annotations

import contextlib

import torch

from ..runtime.device import cpu_has_amx, resolve_device  # noqa: F401 (re-exported)
from ..runtime.device import resolve_precision as _resolve


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto``: bf16 on CUDA devices with bf16 support and on CPUs with AMX, else fp32."""
    return _resolve(precision, device, fast="training", cpu_bf16="amx")


def _autocast(device: torch.device, precision: str):
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
