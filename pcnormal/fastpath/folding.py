"""Inference preparation: BatchNorm folded into the Linear it follows
(:func:`optimize_for_inference`), and the plain fp32 reference (:func:`reference_model`)."""

from __future__ import annotations

import copy
from typing import Optional

import torch
from torch import nn

from ..models.mambahfit import MambaHFit
from .forward import FastMambaHFit

__all__ = ["optimize_for_inference", "reference_model"]


def _fold_bn_into(linear: nn.Linear, bn: nn.BatchNorm1d) -> None:
    """linear ← BN(linear(·)) (eval statistics); bn becomes the identity."""
    with torch.no_grad():
        s = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        t = bn.bias - bn.running_mean * s
        linear.weight.mul_(s[:, None])
        if linear.bias is None:
            linear.bias = nn.Parameter(t.clone())
        else:
            linear.bias.mul_(s).add_(t)
    bn._pcn_identity = True


def optimize_for_inference(model: MambaHFit, use_kernels: Optional[bool] = None) -> FastMambaHFit:
    """An eval-mode :class:`FastMambaHFit` on a copy of ``model`` with BN folded into Linears.

    Every BatchNorm that directly follows a Linear is folded into it: all the spec's Conv1D/FC
    layers (:class:`LinearBN`, including EncodeNet's dense_1, whose Linear is applied per point
    before the neighbour difference: BN is per channel, so folding stays exact) and bn_1 after
    fc_0 in the fitting stack's ResNet blocks. The pre-activation BNs (bn_0, bn_out) stay as affine
    maps, fused with their ReLU. ``model`` itself is unchanged.
    """
    from ..models.mambahfit import LinearBN, ResnetBlock

    net = copy.deepcopy(model).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    for mod in list(net.modules()):
        if isinstance(mod, LinearBN):
            _fold_bn_into(mod.linear, mod.bn)
        elif isinstance(mod, ResnetBlock):
            _fold_bn_into(mod.fc_0, mod.bn_1)
    return FastMambaHFit(net, use_kernels=use_kernels).eval()


def reference_model(model: MambaHFit) -> MambaHFit:
    """The plain reference: an eval-mode fp32 copy of ``model`` with the sequential scan."""
    ref = copy.deepcopy(model).eval()
    for mod in ref.modules():
        if hasattr(mod, "scan") and isinstance(getattr(mod, "scan"), str):
            mod.scan = "ref"
    ref.cfg = copy.deepcopy(ref.cfg)
    ref.cfg.scan = "ref"
    return ref
