"""Configuration of the MambaH-Fit network (``docs/mambahfit.md`` in ``shared/``).

One dataclass, :class:`MambaHFitConfig`, whose fields carry the paper's symbols in comments, and
two presets:

- ``ours``   : AHFF fusion in the three global-shift layers + 7 Mamba blocks (6.61 M thop params),
- ``ours-l`` : HSurf-Net max fusion + 6 Mamba blocks (2.42 M thop params).

The network itself is independent of the patch size N (every layer is a per-point linear map, a
kNN edge convolution, an attention/max over points or a scan over tokens); ``patch_size`` is the
N used to build patches for inference and training. N must be divisible by 4, because the three
global-shift layers go N -> N/2 -> N/4 -> N/4 and the M = N/4 nearest points become the tokens.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Dict, Union

__all__ = ["MambaHFitConfig", "PRESETS", "VARIANTS", "UnknownConfigFields", "preset",
           "model_fingerprint"]

VARIANTS = ("ours", "ours-l")
FUSIONS = ("ahff", "max")


@dataclass
class MambaHFitConfig:
    """Hyper-parameters of MambaH-Fit; the defaults are the paper's "Ours"."""

    variant: str = "ours"           # preset name this config came from ("ours" | "ours-l")
    # --- patches -------------------------------------------------------------------------------
    patch_size: int = 700           # N: points per patch (nearest neighbours of the query)
    knn: int = 16                   # K: neighbours per point in EncodeNet, code C and fitting R
    # --- encoder (HSurf-Net EncodeNet + global-shift layers) -----------------------------------
    # "ahff" (Ours, sec. 3.1) | "max" (HSurf-Net; Ours-L, "w/o Attn")
    fusion: str = "ahff"
    lambda_init: float = 0.1        # λ: initial value of AHFF's learnable scale G_s = λ·Ψ(g)
    # --- PSSM (sec. 3.2) -------------------------------------------------------------------------
    d_model: int = 128              # C of the tokens T (B, M, C), Mamba's D
    n_blocks: int = 7               # pre-LN residual Mamba blocks (7 for Ours, 6 for Ours-L)
    d_state: int = 16               # Mamba's state size (N in the Mamba paper; not the patch N)
    d_conv: int = 4                 # kernel of the depthwise causal conv
    expand: int = 2                 # E: d_inner = E·d_model
    dt_rank: Union[int, str] = "auto"   # rank of Δ's projection; "auto" = ceil(d_model / 16) = 8
    dt_min: float = 1e-3            # Δ initialisation: log-uniform in [dt_min, dt_max] ...
    dt_max: float = 0.1
    dt_init_floor: float = 1e-4     # ... floored at dt_init_floor
    rescale_out_proj: bool = True   # MixerModel's init: out_proj.weight /= sqrt(n_blocks)
    norm_eps: float = 1e-5          # LayerNorm eps (blocks and final norm)
    scan: str = "auto"              # selective scan: "auto" | "cpp" | "fast" | "ref" (mamba.py)
    # --- heads (sec. 2, output head) -------------------------------------------------------------
    weight_offset: float = 0.01     # c: w_i = c + sigmoid(φ(F)), so w_i ∈ (c, 1 + c)
    # --- loss (sec. 3.3) -------------------------------------------------------------------------
    loss_sin: float = 0.1           # weight of L_sin = mean ||n̂ × n||
    loss_weight: float = 1.0        # weight of L_wt = mean (w_m − ŵ_m)²
    # weight of L_sin² = mean ||n̂ × n||²: ours, not the paper's (0 in its recipe); the squared
    # error the RMSE metric averages, which weights large errors more than L_sin does
    loss_sin2: float = 0.0

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if self.scan not in ("auto", "cpp", "fast", "ref"):
            raise ValueError(f"scan must be 'auto', 'cpp', 'fast' or 'ref', got {self.scan!r}")
        check_patch_size(self.patch_size, self.knn)
        if self.n_blocks < 0:
            raise ValueError("n_blocks must be >= 0")
        if self.dt_rank == "auto":
            self.dt_rank = math.ceil(self.d_model / 16)
        self.dt_rank = int(self.dt_rank)
        self.d_inner = self.expand * self.d_model   # ED = 256: inner width of the mixer
        self.n_tokens = self.patch_size // 4        # M = N/4 = 175 tokens for N = 700

    # ------------------------------------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        """The constructor fields (derived sizes excluded), JSON-serialisable."""
        d = asdict(self)
        return {f.name: d[f.name] for f in fields(self)}

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "MambaHFitConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise UnknownConfigFields(f"unknown config fields: {', '.join(unknown)}")
        return cls(**d)


class UnknownConfigFields(ValueError):
    """A config names fields this pcnormal does not have (e.g. one written by a newer pcnormal)."""


def check_patch_size(n: int, knn: int = 16) -> None:
    """Raise ValueError unless N is a usable patch size (divisible by 4, > K + 1 points)."""
    if int(n) != n or n % 4 != 0 or n < max(8, knn + 1):
        raise ValueError(
            f"patch size N must be a multiple of 4 and at least max(8, K + 1) = {max(8, knn + 1)}, "
            f"got {n}")


PRESETS: Dict[str, Dict[str, Any]] = {
    # Ours: AHFF in all three global-shift layers, 7 Mamba blocks (6,605,504 thop params).
    "ours": dict(variant="ours", fusion="ahff", n_blocks=7),
    # Ours-L: HSurf-Net max fusion ("w/o Attn"), 6 Mamba blocks (2,423,232 thop params).
    "ours-l": dict(variant="ours-l", fusion="max", n_blocks=6),
}


def preset(variant: str, **overrides: Any) -> MambaHFitConfig:
    """The config of a preset (``"ours"`` or ``"ours-l"``) with field overrides."""
    key = str(variant).lower().replace("_", "-")
    if key not in PRESETS:
        raise ValueError(f"unknown model variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    kw = dict(PRESETS[key])
    kw.update(overrides)
    return MambaHFitConfig(**kw)


#: The config fields that decide the network's cost (the loss and initialisation fields do not).
ARCH_FIELDS = ("variant", "patch_size", "knn", "fusion", "d_model", "n_blocks", "d_state",
               "d_conv", "expand", "dt_rank")


def model_fingerprint(config: Dict[str, Any]) -> str:
    """``VARIANT N=PATCH_SIZE #HASH`` for a config (a weights file's, or
    :meth:`MambaHFitConfig.to_dict`): models of the same architecture (a user's own training of
    Ours-L, say) share it, and with it their measured rates and compiled graphs (see
    :mod:`pcnormal.estimators.rates`, :func:`pcnormal.estimators.inference.compile_min_queries`).
    """
    arch = {f: config.get(f) for f in ARCH_FIELDS}
    digest = hashlib.sha1(json.dumps(arch, sort_keys=True, default=str).encode()).hexdigest()
    return f"{config.get('variant')} N={config.get('patch_size')} #{digest[:8]}"
