"""Running a MambaH-Fit model over a whole point cloud, in bounded-memory batches of queries.

:func:`mambahfit_normals` streams over the query points: for each batch it builds the patches
(:mod:`pcnormal.patches`), runs the network in eval mode under ``torch.inference_mode`` (optionally
under bf16 autocast), rotates the predictions back to the world frame and writes them into the
(Q, 3) result. Memory is that of one batch of patches plus the result, whatever the cloud size.
"""

from __future__ import annotations

import functools
from typing import Callable, Optional, Union

import numpy as np
import torch

from .errors import PcnormalError
from .patches import build_index, extract_patches, to_world

__all__ = ["mambahfit_normals", "resolve_device", "resolve_precision", "cpu_has_bf16",
           "DEFAULT_BATCH_SIZE"]

DEFAULT_BATCH_SIZE = 64


@functools.lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """True when the CPU has native bf16 matrix support (AMX-BF16 or AVX512-BF16)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"amx_bf16", "avx512_bf16"})
    except OSError:
        pass
    try:  # non-Linux: torch's dispatch level; AMX implies bf16 tiles
        return "AMX" in str(torch.backends.cpu.get_cpu_capability()).upper()
    except Exception:  # noqa: BLE001
        return False


def resolve_device(device: Union[str, torch.device] = "auto") -> torch.device:
    """"auto" (or None) → CUDA if available, else CPU.

    Raises :class:`~pcnormal.errors.PcnormalError` for "cuda" without CUDA or an unknown name.
    """
    if isinstance(device, torch.device):
        return device
    d = "auto" if device is None else str(device).lower()
    if d == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if d.startswith("cuda") and not torch.cuda.is_available():
        raise PcnormalError("device 'cuda' was requested but this torch build sees no CUDA GPU")
    if d != "cpu" and not d.startswith("cuda"):
        raise PcnormalError(f"device must be 'auto', 'cpu' or 'cuda', got {device!r}")
    return torch.device(d)


def resolve_precision(precision: str, device: torch.device) -> str:
    """"auto" (or None) → "bf16" on a bf16-capable CPU (AMX/AVX512-BF16) or CUDA GPU, else "fp32"."""
    p = "auto" if precision is None else str(precision).lower()
    if p not in ("auto", "fp32", "bf16"):
        raise PcnormalError(f"precision must be 'auto', 'fp32' or 'bf16', got {precision!r}")
    if p != "auto":
        return p
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_bf16() else "fp32"


def mambahfit_normals(points: np.ndarray, model: torch.nn.Module,
                      query_idx: Optional[np.ndarray] = None, index=None,
                      batch_size: int = DEFAULT_BATCH_SIZE,
                      device: Union[str, torch.device] = "auto", precision: str = "auto",
                      progress: Optional[Callable[[int], None]] = None,
                      patch_size: Optional[int] = None, workers: int = -1) -> np.ndarray:
    """Unit, unoriented normals (Q, 3) float64 in the world frame at ``points[query_idx]``.

    Parameters
    ----------
    points : (P, 3) cloud.
    model : a :class:`~pcnormal.models.MambaHFit` (moved to ``device`` and set to eval mode).
    query_idx : indices to estimate at (default: every point).
    index : a :class:`pcnormal.neighbours.KNNIndex` on ``points`` (built if None).
    batch_size : patches per forward pass.
    device : "auto" | "cpu" | "cuda".
    precision : "auto" | "fp32" | "bf16" (autocast; see :func:`resolve_precision`).
    progress : called with the number of queries finished after each batch.
    patch_size : N (default: the model config's ``patch_size``).
    """
    points = np.asarray(points)
    if index is None:
        index = build_index(points)
    n_points = index.n_points if hasattr(index, "n_points") else len(points)
    if query_idx is None:
        query_idx = np.arange(n_points, dtype=np.int64)
    query_idx = np.asarray(query_idx, dtype=np.int64).reshape(-1)
    n = int(patch_size if patch_size is not None else model.cfg.patch_size)
    dev = resolve_device(device)
    prec = resolve_precision(precision, dev)
    batch_size = max(1, int(batch_size))
    model = model.to(dev).eval()

    out = np.empty((query_idx.shape[0], 3), dtype=np.float64)
    with torch.inference_mode(), torch.autocast(device_type=dev.type, dtype=torch.bfloat16,
                                                enabled=(prec == "bf16")):
        for start in range(0, query_idx.shape[0], batch_size):
            stop = min(start + batch_size, query_idx.shape[0])
            patches = extract_patches(points, index, query_idx[start:stop], patch_size=n,
                                      workers=workers)
            pos = torch.from_numpy(patches.pos).to(dev, non_blocking=True)
            pred, _ = model(pos)                                          # (b, 3) in the frame
            pred = pred.float().cpu().numpy().astype(np.float64)
            out[start:stop] = to_world(_fix_degenerate(pred), patches.rot)
            if progress is not None:
                progress(stop - start)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(norm > 0.0, norm, 1.0)


def _fix_degenerate(pred: np.ndarray) -> np.ndarray:
    """Predictions that are non-finite or zero → the frame's z axis (the PCA normal)."""
    norm = np.linalg.norm(pred, axis=1)
    bad = ~np.isfinite(norm) | (norm < 1e-12)
    if bad.any():
        pred = pred.copy()
        pred[bad] = (0.0, 0.0, 1.0)
    return pred
