"""Building MambaH-Fit models and saving/loading their weights (safetensors).

A pcnormal weights file is a safetensors file whose header metadata holds

- ``format``: ``"pcnormal-mambahfit"`` (what makes it a pcnormal weights file),
- ``format_version``: ``"1"``,
- ``variant``: ``"ours"`` or ``"ours-l"``,
- ``config``: the :class:`~pcnormal.models.config.MambaHFitConfig` fields as JSON,
- ``metadata``: optional free-form JSON (training steps, data, seed, …).

Tensors may be stored in fp16 to halve the file (``save_weights(..., dtype=torch.float16)``);
:func:`load_weights` always returns an fp32 model. Nothing is unpickled: safetensors cannot run
code.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, Optional, Union

import torch

from ..errors import WeightsError
from ..io import _umask
from .config import VARIANTS, MambaHFitConfig, UnknownConfigFields, preset
from .mambahfit import MambaHFit

__all__ = ["build_model", "save_weights", "load_weights", "read_weights_metadata", "FORMAT"]

FORMAT = "pcnormal-mambahfit"
FORMAT_VERSION = "1"
PathLike = Union[str, os.PathLike]


def build_model(variant: str = "ours-l", **overrides: Any) -> MambaHFit:
    """A freshly initialised MambaH-Fit: ``"ours"`` (AHFF, 7 blocks) or ``"ours-l"`` (max, 6
    blocks).

    Keyword overrides replace config fields, e.g. ``build_model("ours-l", patch_size=256)``.
    """
    return MambaHFit(preset(variant, **overrides))


def save_weights(model: MambaHFit, path: PathLike, metadata: Optional[Dict[str, Any]] = None,
                 dtype: Optional[torch.dtype] = None, patch_size: Optional[int] = None) -> Path:
    """Write ``model``'s state dict and config to a safetensors file (atomically); returns the path.

    ``patch_size`` records the N that inference with this file should use (default: the model's
    own ``cfg.patch_size``); a run trained on a progressive schedule stores the N it last trained
    at.

    ``dtype=torch.float16`` stores the floating-point tensors in half precision (integer buffers
    such as BatchNorm's ``num_batches_tracked`` stay as they are).
    """
    from safetensors.torch import save_file

    path = Path(path)
    cfg = model.cfg
    tensors = {}
    for name, t in model.state_dict().items():
        t = t.detach().to("cpu")
        if dtype is not None and t.is_floating_point():
            t = t.to(dtype)
        tensors[name] = t.contiguous()
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "variant": cfg.variant,
        "config": json.dumps({**cfg.to_dict(), **({} if patch_size is None else
                                                  {"patch_size": int(patch_size)})},
                             sort_keys=True),
        "metadata": json.dumps(metadata if metadata is not None else {}, sort_keys=True,
                               default=str),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        save_file(tensors, str(tmp), metadata=meta)
        os.chmod(tmp, 0o666 & ~_umask())     # safetensors creates it owner-only (0600)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def read_weights_metadata(path: PathLike) -> Dict[str, Any]:
    """The header of a pcnormal weights file: ``{"variant", "config", "metadata"}`` (parsed JSON).

    Raises :class:`WeightsError` (one line, naming the file) when the file is missing, corrupt or
    not a pcnormal weights file.
    """
    path = Path(path)
    raw = _read_header(path)
    if raw.get("format") != FORMAT:
        raise WeightsError(f"{path}: not a pcnormal MambaH-Fit weights file "
                           f"(no 'format: {FORMAT}' in its safetensors metadata)")
    try:
        cfg = json.loads(raw["config"])
        meta = json.loads(raw.get("metadata") or "{}")
    except (KeyError, ValueError) as err:
        raise WeightsError(f"{path}: corrupt pcnormal weights metadata ({err})") from None
    return {"variant": raw.get("variant", cfg.get("variant")), "config": cfg, "metadata": meta}


def load_weights(path: PathLike, variant: Optional[str] = None,
                 device: Union[str, torch.device] = "cpu") -> MambaHFit:
    """Rebuild the model a weights file describes and load its weights (fp32, eval mode).

    ``variant`` ("ours" | "ours-l"), when given, must match the file's. Every problem (missing,
    truncated or corrupt file, not a pcnormal file, wrong variant, tensors that do not fit the
    config) raises :class:`WeightsError` with a one-line message naming the file.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    info = read_weights_metadata(path)
    file_variant = info["variant"]
    if variant is not None:
        want = str(variant).lower().replace("_", "-")
        if want not in VARIANTS:
            raise WeightsError(f"unknown model variant {variant!r}; choose one of "
                               f"{', '.join(VARIANTS)}")
        if want != file_variant:
            raise WeightsError(f"{path}: weights are for model {file_variant!r}, not {want!r}")
    try:
        cfg = MambaHFitConfig.from_dict(info["config"])
    except UnknownConfigFields as err:
        from .._version import __version__
        raise WeightsError(f"{path}: {err}; the file is probably from a newer pcnormal (this is "
                           f"{__version__}): upgrade pcnormal to read it") from None
    except (TypeError, ValueError) as err:
        raise WeightsError(f"{path}: unusable model config in weights file ({err})") from None
    try:
        state = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise WeightsError(f"{path}: corrupt weights file ({_one_line(err)})") from None
    model = MambaHFit(cfg)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing tensor(s), e.g. {missing[0]}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected tensor(s), e.g. {unexpected[0]}")
        raise WeightsError(f"{path}: weights do not match the {file_variant!r} model: "
                           + "; ".join(parts))
    for name, ref in expected.items():
        t = state[name]
        if tuple(t.shape) != tuple(ref.shape):
            raise WeightsError(f"{path}: tensor {name} has shape {tuple(t.shape)}, the "
                               f"{file_variant!r} model expects {tuple(ref.shape)}")
        if ref.is_floating_point():
            if not t.is_floating_point():
                raise WeightsError(f"{path}: tensor {name} is {t.dtype}, expected floating point")
            t = t.float()
            if not torch.isfinite(t).all():
                raise WeightsError(f"{path}: tensor {name} holds non-finite values")
        else:
            t = t.to(ref.dtype)
        state[name] = t
    model.load_state_dict(state, strict=True)
    model.weights_metadata = info["metadata"]
    return model.to(device).eval()


# ------------------------------------------------------------------------------------------------
def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _read_header(path: Path) -> Dict[str, str]:
    """The safetensors header's ``__metadata__``; WeightsError on anything unreadable."""
    if not path.exists():
        raise WeightsError(f"{path}: weights file not found")
    if not path.is_file():
        raise WeightsError(f"{path}: not a file")
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(8)
            if len(head) < 8:
                raise WeightsError(f"{path}: not a safetensors weights file (only {size} bytes)")
            n = int.from_bytes(head, "little")
            if n <= 0 or n > min(100 << 20, size - 8):
                raise WeightsError(f"{path}: not a safetensors weights file (bad header length)")
            header = json.loads(fh.read(n).decode("utf-8"))
    except WeightsError:
        raise
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise WeightsError(f"{path}: not a safetensors weights file ({_one_line(err)})") from None
    if not isinstance(header, dict):
        raise WeightsError(f"{path}: not a safetensors weights file (header is not a mapping)")
    meta = header.get("__metadata__") or {}
    if not isinstance(meta, dict):
        raise WeightsError(f"{path}: corrupt safetensors metadata")
    # A truncated file: the data section must reach the furthest tensor's end offset.
    end = 0
    for key, val in header.items():
        if key == "__metadata__":
            continue
        try:
            end = max(end, int(val["data_offsets"][1]))
        except (TypeError, KeyError, IndexError, ValueError):
            raise WeightsError(f"{path}: corrupt safetensors header (tensor {key})") from None
    if 8 + n + end > size:
        raise WeightsError(f"{path}: truncated weights file ({size} bytes, expected "
                           f"{8 + n + end})")
    return meta
