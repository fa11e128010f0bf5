"""The fast CPU path of MambaH-Fit: inference and training step (issue 4).

The network and its parameters are those of :class:`pcnormal.models.MambaHFit` (state dicts and
weights files are unchanged); this module only computes the same maths faster:

- :class:`FastMambaHFit` wraps a model and runs a restructured forward (same result as
  ``MambaHFit.forward`` up to rounding): the C++ in-patch kNN and selective scan
  (:mod:`pcnormal.models.kernels`, with pure-torch fallbacks); in the fitting stack all projections
  of the code C are one matmul (with mlp_pos's second layer folded in) and those of G one per-token
  matmul; BatchNorm applied as an affine map that ``torch.compile`` fuses with its neighbours;
  every max over K written as an elementwise tree of maxima.
- :func:`optimize_for_inference` returns an eval-mode copy with every BatchNorm that directly
  follows a Linear folded into it (the model on disk keeps the original format).
- :func:`make_inference_fn` returns ``fn(pos) -> normals`` (where the CPU has AMX / AVX512-BF16:
  bf16 with fp32 islands if a one-time check on the model passes, else bf16 in the PSSM only;
  ``torch.compile`` with weight freezing when it works, micro-batches of a fixed size so that
  activations stay in cache; graceful fallback to eager).
- :func:`make_train_step` returns ``step(pos, normal_gt) -> (loss, parts)``: forward, loss,
  backward and optimizer step, compiled where it works.

The plain reference (``reference_model``) is the model itself run eagerly in fp32 with
``scan="ref"``; ``benchmarks/speed.py`` measures both side by side.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import threading
import time
from typing import Callable, Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from .evaluate import angle_errors
from .models import kernels
from .models.mamba import selective_scan
from .models.mambahfit import MambaHFit, knn_indices, mambahfit_loss
from .parallel import apply_step

__all__ = ["FastMambaHFit", "optimize_for_inference", "make_inference_fn", "make_train_step",
           "reference_model", "resolve_fast_precision", "DEFAULT_MICRO_BATCH"]

log = logging.getLogger(__name__)

# Patches per compiled forward in inference: small enough that the (µB·M·K, 128) activations of
# the fitting stack stay in L2, large enough for efficient matmuls.
DEFAULT_MICRO_BATCH = 8
# Training-mode BatchNorm(+ReLU) through the C++ kernel (inductor's and eager's are 3-10x slower).
_USE_BN_KERNEL = True


# ------------------------------------------------------------------------------------------------
# Small helpers
# ------------------------------------------------------------------------------------------------
def _bn_apply(x: torch.Tensor, bn: nn.BatchNorm1d, relu: bool = False) -> torch.Tensor:
    """BatchNorm over the last dim of x (train: batch statistics and running-stat update),
    followed by a ReLU when ``relu``. In training on the CPU: the fused C++ kernel."""
    if getattr(bn, "_pcn_identity", False):
        return F.relu(x) if relu else x
    c = x.shape[-1]
    if bn.training and x.device.type == "cpu" and _USE_BN_KERNEL \
            and x.dtype in (torch.float32, torch.bfloat16) and kernels.available():
        return kernels.bn_train(x, bn, relu)
    if relu:
        return F.relu(_bn_apply(x, bn))
    if bn.training:
        if bn.num_batches_tracked is not None:
            bn.num_batches_tracked.add_(1)
        y = F.batch_norm(x.reshape(-1, c), bn.running_mean, bn.running_var, bn.weight, bn.bias,
                         True, bn.momentum if bn.momentum is not None else 0.0, bn.eps)
        return y.view(x.shape)
    s = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    t = bn.bias - bn.running_mean * s
    return (x.float() * s + t).to(x.dtype)


def _lin_bn(x: torch.Tensor, layer, relu: Optional[bool] = None) -> torch.Tensor:
    """A :class:`LinearBN` (Linear + BN (+ ReLU)) on x."""
    r = layer.relu if relu is None else relu
    return _bn_apply(F.linear(x, layer.linear.weight, layer.linear.bias), layer.bn, r)


def _max_k(x: torch.Tensor, dim: int = 2) -> torch.Tensor:
    """Max over ``dim``: a tree of elementwise maxima (compiles to one fused loop) in inference;
    ``max(dim).values`` when a gradient is needed (its backward is one scatter through the
    indices, where the tree's backward makes inductor recompute the forward chain per level)."""
    if x.requires_grad and torch.is_grad_enabled():
        return x.max(dim).values
    n = x.shape[dim]
    while n > 1:
        h = n // 2
        a = x.narrow(dim, 0, h)
        b = x.narrow(dim, h, h)
        m = torch.maximum(a, b)
        if n % 2:
            m = torch.cat([m, x.narrow(dim, n - 1, 1)], dim)
            h += 1
        x, n = m, h
    return x.squeeze(dim)


def _causal_conv(mx, x: torch.Tensor) -> torch.Tensor:
    """The mixer's depthwise causal conv over L, channels-last (B, L, D): Σ_j w_j · shift_j(x).

    Written with explicit zero-prefixed shifts (not F.pad + slices): inductor's CPU code for the
    padded form fused with the SiLU that follows runs ~5x slower.
    """
    k = mx.d_conv
    b, length, d = x.shape
    w = mx.conv1d.weight[:, 0, :].t().contiguous()                        # (k, D)
    y = x * w[k - 1]
    for j in range(k - 1):
        s = k - 1 - j                                                     # shift by s steps
        if s >= length:
            continue
        xs = torch.cat([x.new_zeros(b, s, d), x[:, :length - s]], 1)
        y = y + xs * w[j]
    if mx.conv1d.bias is not None:
        y = y + mx.conv1d.bias
    return y


def _gather(table: torch.Tensor, idx_flat: torch.Tensor, shape) -> torch.Tensor:
    return table.reshape(-1, table.shape[-1]).index_select(0, idx_flat).view(
        *shape, table.shape[-1])


# ------------------------------------------------------------------------------------------------
# The restructured forward
# ------------------------------------------------------------------------------------------------
class FastMambaHFit(nn.Module):
    """Fast forward of a :class:`MambaHFit` (``self.net``): ``forward(pos) -> (normal, weights)``.

    Shares ``net``'s parameters and buffers (training through it trains ``net``). ``use_kernels``:
    the C++ kNN and scan when they build (default), else torch ops.
    """

    def __init__(self, net: MambaHFit, use_kernels: Optional[bool] = None,
                 fit_chunk: int = 0):
        super().__init__()
        self.net = net
        self.fit_chunk = fit_chunk
        self._part_fns: Dict[str, Callable] = {}
        self.part_errors: Dict[str, str] = {}
        # per-part precision ("fp32" | "bf16"), None = inherit the caller's autocast state
        self.part_precision: Optional[Dict[str, str]] = None
        # per-op precision (op names: see FAST_OPS), None = inherit the caller's autocast state
        self.op_precision: Optional[Dict[str, str]] = None
        if use_kernels is None:
            use_kernels = kernels.available()
        self.use_kernels = bool(use_kernels) and kernels.available()

    @property
    def cfg(self):
        return self.net.cfg

    # -- per-op precision (:attr:`op_precision`) ----------------------------------------------
    def _op_bf16(self, op: str, device_type: str) -> bool:
        """Whether op runs in bf16: its entry in op_precision, else the caller's autocast state."""
        p = self.op_precision.get(op) if self.op_precision else None
        return torch.is_autocast_enabled(device_type) if p is None else p == "bf16"

    def _dtype(self, op: str, x: torch.Tensor) -> torch.dtype:
        return torch.bfloat16 if self._op_bf16(op, x.device.type) else torch.float32

    def _lin(self, op: str, x, w, b=None):
        """F.linear at op's precision (an fp32 island under bf16 autocast takes fp32 inputs)."""
        if not self.op_precision or op not in self.op_precision:
            return F.linear(x, w, b)
        bf16 = self.op_precision[op] == "bf16"
        with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16, enabled=bf16):
            if bf16:
                return F.linear(x, w, b)
            return F.linear(x.float(), w.float(), None if b is None else b.float())

    def _lbn(self, op: str, x, layer, relu: Optional[bool] = None):
        """A :class:`LinearBN` on x at op's precision."""
        r = layer.relu if relu is None else relu
        return _bn_apply(self._lin(op, x, layer.linear.weight, layer.linear.bias), layer.bn, r)

    # -- pieces ---------------------------------------------------------------------------------
    def _knn(self, pos: torch.Tensor, k: int) -> torch.Tensor:
        if self.use_kernels:
            return kernels.knn(pos, k)
        return knn_indices(pos, k)

    def _edgeconv(self, blk, x, pos, nbr, b, n, k):
        f = self._lbn("enc.trans0" if blk.first else "enc.trans", x, blk.trans)  # (B, N, 24)
        w1 = blk.dense_1.linear.weight
        c = f.shape[-1]
        with torch.autocast(device_type=x.device.type, enabled=False):
            f32 = f.float()
            if blk.first:
                u = F.linear(torch.cat([pos.float(), f32], -1), w1)       # (B, N, 12)
                e = _gather(u, nbr, (b, n, k)) - u[:, :, None]
            else:
                wa, wb, wc = w1[:, :c], w1[:, c:2 * c], w1[:, 2 * c:]
                u = F.linear(f32, wb + wc)
                v = F.linear(f32, wa - wc, blk.dense_1.linear.bias)
                e = _gather(u, nbr, (b, n, k)) + v[:, :, None]
            if blk.first:
                e = e + blk.dense_1.linear.bias
        y1 = _bn_apply(e, blk.dense_1.bn, True).to(self._dtype("enc.edge", e))  # (B, N, K, 12)
        w2 = blk.dense_2.linear.weight                                    # (12, 12 + 24)
        g = y1.shape[-1]
        p2 = self._lin("enc.edge", f, w2[:, g:], blk.dense_2.linear.bias)  # (B, N, 12) per point
        y2 = _bn_apply(self._lin("enc.edge", y1, w2[:, :g]) + p2[:, :, None], blk.dense_2.bn, True)
        w3 = blk.dense_3.weight                                           # (12, 12 + 12 + 24)
        p3 = self._lin("enc.edge", f, w3[:, 2 * g:], blk.dense_3.bias)   # (B, N, 12)
        y3 = self._lin("enc.edge", torch.cat([y2, y1], -1), w3[:, :2 * g]) + p3[:, :, None]
        return torch.cat([_max_k(y3), _max_k(y2), _max_k(y1), f], -1)     # promotes to the widest

    def _shift(self, layer, feat, g_prev=None):
        n_next = int(round(feat.shape[1] * layer.keep))
        f1 = self._lbn("fus.conv_in", feat, layer.conv_in)                # (B, N_s, E)
        if layer.attn is None:
            g = f1.amax(1)                                                # (B, E)
        else:
            at = layer.attn
            q = self._lin("fus.global", f1, at.q.weight, at.q.bias)
            v = self._lin("fus.global", f1, at.v.weight, at.v.bias)
            a = torch.softmax(q.float(), dim=1).mean(-1)                  # (B, N_s)
            g = torch.bmm(a[:, None, :].to(v.dtype), v)[:, 0]             # (B, E)
            g = self._lbn("fus.global", g, at.psi)
        g = self._lbn("fus.global", g, layer.fc)                          # (B, C/2)
        if layer.lam is not None:
            g = layer.lam * g
        w = layer.conv_out.linear.weight
        cg = g.shape[-1]
        per_b = self._lin("fus.global", g, w[:, :cg], layer.conv_out.linear.bias)  # (B, C_out)
        start = cg
        if g_prev is not None:
            cp = g_prev.shape[-1]
            per_b = per_b + self._lin("fus.global", g_prev, w[:, start:start + cp])
            start += cp
        y = self._lin("fus.conv_out", feat[:, :n_next], w[:, start:]) + per_b[:, None]
        return _bn_apply(y, layer.conv_out.bn, True), g

    def _encode_net(self, pos, nbr, b: int, n: int, k: int):
        """EncodeNet (4 dense EdgeConv blocks) + conv_1: (B, N, 3) → (B, N, 128)."""
        enc = self.net.encoder
        x = pos
        for blk in enc.encode_net.blocks:
            x = self._edgeconv(blk, x, pos, nbr, b, n, k)                 # (B, N, 60)
        return self._lbn("enc.conv_1", x, enc.conv_1)                     # (B, N, 128)

    def _fusion(self, f):
        """The three global-shift layers + conv_2/conv_3: (B, N, 128) → G (B, M, 128)."""
        enc = self.net.encoder
        f, g1 = self._shift(enc.shift_1, f)
        f, _ = self._shift(enc.shift_2, f, g1)
        f, _ = self._shift(enc.shift_3, f)
        f = self._lbn("fus.conv_23", f, enc.conv_2)
        return self._lbn("fus.conv_23", f, enc.conv_3)                    # G (B, M, 128)

    def _encoder(self, pos, nbr, b, n, k):
        return self._part("fusion", self._part("encode_net", pos, nbr, b, n, k))

    # -- optional per-part compilation (training) ---------------------------------------------
    PARTS = ("encode_net", "fusion", "fitting", "pssm", "heads")

    def compile_parts(self, names) -> None:
        """Run the named parts (of :attr:`PARTS`) through ``torch.compile`` (each its own graph,
        forward and backward); a part whose compile fails runs eagerly from then on."""
        for name in names:
            if name not in self.PARTS:
                raise ValueError(f"unknown part {name!r}")
            self._part_fns[name] = _compile(getattr(self, "_" + name))

    def _part(self, name, *args):
        prec = self.part_precision.get(name) if self.part_precision else None
        if prec is None:
            return self._part_call(name, *args)
        bf16 = prec == "bf16"
        if not bf16:
            args = tuple(a.float() if torch.is_tensor(a) and a.is_floating_point() else a
                         for a in args)
        with torch.autocast(device_type=args[0].device.type, dtype=torch.bfloat16, enabled=bf16):
            return self._part_call(name, *args)

    def _part_call(self, name, *args):
        fn = self._part_fns.get(name)
        if fn is not None:
            try:
                with _quiet():
                    return fn(*args)
            except Exception as exc:  # noqa: BLE001 - compile failure: eager from now on
                self._part_fns.pop(name, None)
                self.part_errors[name] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
                log.debug("torch.compile of part %s failed: %s", name, self.part_errors[name])
        return getattr(self, "_" + name)(*args)

    def _fitting(self, pos, nbr_tok, g, b, m, k):
        pc = self.net.position_code
        fit = self.net.fitting
        rel = _gather(pos, nbr_tok, (b, m, k)) - pos[:, :m, None]         # (B, M, K, 3) fp32
        h0 = F.relu(self._lin("fit.pos", rel, pc.fc_0.weight, pc.fc_0.bias))  # (B, M, K, 64)
        hid = pc.fc_1.weight.shape[0]
        c_code = hid + 3
        code = torch.cat([h0, rel.to(h0.dtype)], -1)                     # (B, M, K, 67)

        def code_w(cv):
            """cv's weight on code = [fc_1(h0), rel], with fc_1 folded: (W_h·W_1 | W_rel),
            W_h·b_1."""
            wh = cv.weight[:, :hid]
            return torch.cat([wh @ pc.fc_1.weight, cv.weight[:, hid:c_code]], 1), wh @ pc.fc_1.bias

        convs = [fit.conv_p] + [blk.shortcut for blk in fit.blocks]
        with torch.autocast(device_type=pos.device.type, dtype=torch.bfloat16,
                            enabled=self._op_bf16("fit.fold", pos.device.type)):
            cws = [code_w(cv) for cv in convs]                            # folded code weights
        w_lat = torch.cat([cv.weight[:, c_code:] for cv in convs], 0)    # (4h, 128)
        b_lat = torch.cat([cv.bias + cw[1] for cv, cw in zip(convs, cws)], 0)
        lat = self._lin("fit.lat", g, w_lat, b_lat)[:, :, None]           # (B, M, 1, 4h)
        h = fit.conv_p.weight.shape[0]
        x = self._lin("fit.code", code, cws[0][0]) + lat[..., :h]        # (B, M, K, h)
        for i, blk in enumerate(fit.blocks):
            a = _bn_apply(x, blk.bn_0, True)
            d = _bn_apply(self._lin("fit.mlp", a, blk.fc_0.weight, blk.fc_0.bias), blk.bn_1, True)
            sl = slice((i + 1) * h, (i + 2) * h)
            x = x + self._lin("fit.mlp", d, blk.fc_1.weight, blk.fc_1.bias) + \
                self._lin("fit.code", code, cws[i + 1][0]) + lat[..., sl]
        x = _bn_apply(x, fit.bn_out, True)
        x = self._lin("fit.out", x, fit.fc_out.weight, fit.fc_out.bias)
        return _max_k(x)                                                  # T (B, M, h)

    def _mixer(self, mx, x):
        xz = F.linear(x, mx.in_proj.weight, mx.in_proj.bias)              # (B, L, 2D)
        xs, z = xz.chunk(2, dim=-1)
        xs = F.silu(_causal_conv(mx, xs))
        x_dbl = F.linear(xs, mx.x_proj.weight)
        dt, Bm, Cm = torch.split(x_dbl, [mx.dt_rank, mx.d_state, mx.d_state], dim=-1)
        dt = F.linear(dt, mx.dt_proj.weight)
        A = -torch.exp(mx.A_log.float())
        mode = "cpp" if self.use_kernels else mx.scan
        y = selective_scan(xs, dt, A, Bm, Cm, mx.D, delta_bias=mx.dt_proj.bias,
                           delta_softplus=True, mode=mode)
        y = y * F.silu(z.float())
        return F.linear(y.to(xz.dtype), mx.out_proj.weight, mx.out_proj.bias)

    def _pssm(self, t):
        ps = self.net.pssm
        t = t.float()
        for blk in ps.blocks:
            h = F.layer_norm(t, blk.norm.normalized_shape, blk.norm.weight, blk.norm.bias,
                             blk.norm.eps)
            t = t + self._mixer(blk.mixer, h).float()
        return F.layer_norm(t, ps.norm_f.normalized_shape, ps.norm_f.weight, ps.norm_f.bias,
                            ps.norm_f.eps)

    def _heads(self, t):
        net = self.net
        f = self._lbn("head.feat", t, net.head_feat)                      # (B, M, 128)
        wh = net.weight_head
        w = self._lin("head.w", f, wh.fc.weight, wh.fc.bias)
        w = wh.offset + torch.sigmoid(w.float())[..., 0]
        nh = net.normal_head
        hh = self._lbn("head.conv", f * w[..., None].to(f.dtype), nh.conv)
        nrm = self._lin("head.fc", hh.amax(1), nh.fc.weight, nh.fc.bias)
        return F.normalize(nrm.float(), dim=-1), w

    # -- forward --------------------------------------------------------------------------------
    def forward(self, pos: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        b, n, _ = pos.shape
        k = self.cfg.knn
        m = n // 4
        pos = pos.float()
        knn = self._knn(pos, k + 1)                                       # (B, N, K+1)
        off = (torch.arange(b, device=pos.device) * n).view(b, 1, 1)
        nbr = (knn[:, :, 1:] + off).reshape(-1)
        nbr_tok = (knn[:, :m, :k] + off).reshape(-1)
        g = self._encoder(pos, nbr, b, n, k)                              # (B, M, 128)
        c = max(1, int(self.fit_chunk)) if self.fit_chunk else b
        if c >= b:
            t = self._part("fitting", pos, nbr_tok, g, b, m, k)           # (B, M, 128)
        else:  # the fitting stack in chunks of c patches: its activations stay in L2
            tok = knn[:, :m, :k]
            ts = []
            for s0 in range(0, b, c):
                s1 = min(b, s0 + c)
                offc = (torch.arange(s1 - s0, device=pos.device) * n).view(-1, 1, 1)
                ts.append(self._part("fitting", pos[s0:s1], (tok[s0:s1] + offc).reshape(-1),
                                     g[s0:s1], s1 - s0, m, k))
            t = torch.cat(ts, 0)
        t = self._part("pssm", t)
        return self._part("heads", t)

    def loss(self, normal, weights, pos, normal_gt):
        return self.net.loss(normal, weights, pos, normal_gt)


# ------------------------------------------------------------------------------------------------
# Inference preparation
# ------------------------------------------------------------------------------------------------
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
    from .models.mambahfit import LinearBN, ResnetBlock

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


# ------------------------------------------------------------------------------------------------
# Precision and compile helpers
# ------------------------------------------------------------------------------------------------
# "mixed": bf16 autocast only where it keeps the fast path within the accuracy guard (mean angle
# to the fp32 reference ≤ 0.1°, p99 ≤ 1°). Measured on patches of a real cloud with a trained
# Ours-L, bf16 in one part at a time (mean / p99 degrees): EncodeNet 0.43 / 1.69, fusion 0.13 /
# 0.44, fitting stack 0.17 / 0.57, PSSM 0.026 / 0.077, heads 0.10 / 0.25; everything 0.47 / 1.80.
MIXED_PARTS = {"encode_net": "fp32", "fusion": "fp32", "fitting": "fp32", "pssm": "bf16",
               "heads": "fp32"}
# "fast": bf16 autocast everywhere except these fp32 islands (op names as in FastMambaHFit: the
# heads; the fitting stack's input/output layers: the position code's first 3→64 layer on the
# relative offsets, the folded code weights and code projections, the output layer; EncodeNet's
# per-point and per-edge layers). Measured with the trained weights
# (weights/mambahfit-ours-l.safetensors), N = 700, 256 patches of the devbench "fertility" cloud,
# vs the fp32 reference (mean / p99 / max degrees): white noise 5e-2 0.062 / 0.23 / 0.33, clean
# 0.010 mean; 61 patches/s against 41 for "mixed" (1 thread, compiled, micro-batch 8). But bf16
# robustness depends on the weights: a random-init model is ~1.0-1.3° mean off under "fast", so
# "auto" only keeps "fast" after checking it on the model (InferenceFn._check_fast).
FAST_OPS = {op: "fp32" for op in ("head.feat", "head.w", "head.conv", "head.fc",
                                  "fit.pos", "fit.fold", "fit.code", "fit.out",
                                  "enc.trans0", "enc.trans", "enc.edge")}
PRECISIONS = ("auto", "fp32", "mixed", "fast", "bf16")
# "auto"'s check of "fast": the first CHECK_PATCHES patches of the first call, against the fp32
# fast path, must be within CHECK_MEAN_DEG mean and CHECK_MAX_DEG max. Under the guard's mean 0.1°
# with a margin for the sample size: on noisy dev patches with the trained weights, means of 8
# patches ranged 0.042–0.109° (overall 0.062°), so 32 patches (std ≈ 0.01°) pass 0.08° nearly
# always, while a model that is ~1° off under "fast" fails it by a wide margin.
CHECK_PATCHES = 32
CHECK_MEAN_DEG = 0.08
CHECK_MAX_DEG = 1.0


def resolve_fast_precision(precision: Optional[str], device: torch.device,
                           purpose: str = "inference") -> str:
    """"auto" → where the hardware has fast bf16 (AMX / AVX512-BF16 CPU, bf16 GPU): "fast" for
    inference (the candidate: :class:`InferenceFn` checks it on the model and falls back to
    "mixed"), "bf16" for training; else "fp32". Other values are checked and returned."""
    from .errors import PcnormalError
    from .inference import resolve_precision

    p = "auto" if precision is None else str(precision).lower()
    if p not in PRECISIONS:
        raise PcnormalError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if p != "auto":
        return p
    hw = resolve_precision("auto", device)                            # "bf16" | "fp32"
    if hw == "bf16":
        return "fast" if purpose == "inference" else "bf16"
    return "fp32"


def _apply_precision(fast: "FastMambaHFit", precision: str) -> bool:
    """Set ``fast``'s per-part and per-op precision; returns whether the outer autocast is bf16."""
    fast.part_precision = dict(MIXED_PARTS) if precision == "mixed" else None
    fast.op_precision = dict(FAST_OPS) if precision == "fast" else None
    return precision in ("fast", "bf16")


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
    import torch._dynamo

    torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 64)
    return torch.compile(fn, dynamic=False, **kw)


_INFERENCE_COMPILE_OK: Dict[tuple, bool] = {}


class InferenceFn:
    """``fn(pos) -> normals``: the fast inference path built by :func:`make_inference_fn`.

    ``pos`` (B, N, 3) float32 tensor or array of patches in their PCA frames; returns (B, 3)
    float32 unit normals in the same frames. Runs in micro-batches of ``micro_batch`` patches (the
    last one padded, so compiled shapes stay static). Attributes: ``precision`` (the one in use),
    ``precision_check`` ("auto"'s check of "fast", see :func:`make_inference_fn`; None until it
    ran or when there is none), ``compiled`` (True once a compiled graph ran),
    ``compile_seconds``, ``fallback_reason``.
    """

    def __init__(self, model: MambaHFit, precision: str = "auto", compile: bool = True,
                 micro_batch: int = DEFAULT_MICRO_BATCH, fit_chunk: int = 2,
                 use_kernels: Optional[bool] = None):
        dev = next(model.parameters()).device
        self.device = dev
        self.precision = resolve_fast_precision(precision, dev, "inference")
        auto = precision is None or str(precision).lower() == "auto"
        self._check_pending = auto and self.precision == "fast"          # see _check_fast
        self.precision_check: Optional[Dict[str, object]] = None
        self.micro_batch = max(1, int(micro_batch))
        self.net = optimize_for_inference(model, use_kernels=use_kernels)
        self.net.fit_chunk = fit_chunk
        self._bf16 = _apply_precision(self.net, self.precision)
        self.want_compile = bool(compile) and dev.type == "cpu"
        self.compiled = False
        self.compile_seconds = 0.0
        self.fallback_reason: Optional[str] = None
        self._compiled_fn = None
        self._shape_failed: set = set()
        # One call at a time: the function is shared (pcnormal.estimate caches models, and
        # pcnormal.inference one function per model), and auto's check may switch its precision.
        self._lock = threading.Lock()

    def _autocast(self):
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16,
                              enabled=self._bf16)

    def _run(self, x: torch.Tensor) -> torch.Tensor:
        key = tuple(x.shape)
        if self.want_compile and key not in self._shape_failed:
            try:
                if self._compiled_fn is None:
                    self._compiled_fn = _compile(self.net)
                import torch._inductor.config as icfg

                t0 = time.perf_counter()
                first = not _INFERENCE_COMPILE_OK.get((id(self), key), False)
                with _quiet(), icfg.patch(freezing=True):
                    out = self._compiled_fn(x)[0]
                if first:
                    self.compile_seconds += time.perf_counter() - t0
                    _INFERENCE_COMPILE_OK[(id(self), key)] = True
                self.compiled = True
                return out
            except Exception as exc:  # noqa: BLE001 - any compile failure: eager from now on
                self._shape_failed.add(key)
                self.fallback_reason = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
                log.debug("torch.compile failed, running eagerly: %s", self.fallback_reason)
        return self.net(x)[0]

    def __call__(self, pos) -> torch.Tensor:
        if not torch.is_tensor(pos):
            pos = torch.from_numpy(pos)
        pos = pos.to(self.device, torch.float32)
        b = pos.shape[0]
        mb = self.micro_batch
        outs = []
        with self._lock, torch.inference_mode():
            start = 0
            if self._check_pending and b:
                start = min(b, CHECK_PATCHES)
                outs.append(self._check_fast(pos[:start]))
            for s0 in range(start, b, mb):
                outs.append(self._batch(pos[s0:s0 + mb]))
        return torch.cat(outs, 0) if outs else pos.new_zeros(0, 3)

    def _batches(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self._batch(x[s0:s0 + self.micro_batch])
                          for s0 in range(0, x.shape[0], self.micro_batch)], 0)

    def _batch(self, x: torch.Tensor) -> torch.Tensor:
        """One micro-batch (≤ micro_batch patches) at the current precision."""
        nb, mb = x.shape[0], self.micro_batch
        if nb < mb and self.want_compile:
            x = torch.cat([x, x[:1].expand(mb - nb, -1, -1)], 0)           # pad: static shape
        with self._autocast():
            return self._run(x.contiguous())[:nb].float()

    def _check_fast(self, x: torch.Tensor) -> torch.Tensor:
        """"auto"'s one-time check: x (the first ≤ CHECK_PATCHES patches) at "fast" against the
        eager fp32 fast path; "fast" stays if within CHECK_MEAN_DEG / CHECK_MAX_DEG (patches whose
        fp32 normal is not finite are left out), else this function switches to "mixed" for good.
        Returns x's normals."""
        out = self._batches(x)
        net = self.net
        saved = net.op_precision, net.part_precision                     # the objects compiled on
        _apply_precision(net, "fp32")
        try:
            ref = net(x.contiguous())[0].float()                          # eager: no 2nd compile
        finally:
            net.op_precision, net.part_precision = saved
        finite = torch.isfinite(ref).all(-1).cpu().numpy()
        ang = angle_errors(out.cpu().numpy()[finite], ref.cpu().numpy()[finite])
        mean, mx = (float(ang.mean()), float(ang.max())) if ang.size else (float("nan"),) * 2
        ok = mean <= CHECK_MEAN_DEG and mx <= CHECK_MAX_DEG                 # NaN: not ok
        self._check_pending = False
        self.precision_check = {"mean_deg": mean, "max_deg": mx, "patches": int(ang.size),
                                "chosen": "fast" if ok else "mixed"}
        if ok:
            return out
        log.debug("precision auto: fast is %.3f° mean, %.3f° max off fp32: mixed", mean, mx)
        self.precision = "mixed"
        self._bf16 = _apply_precision(self.net, "mixed")
        self._compiled_fn = None                                          # a fresh graph
        for key in [k for k in _INFERENCE_COMPILE_OK if k[0] == id(self)]:
            del _INFERENCE_COMPILE_OK[key]
        return self._batches(x)


def make_inference_fn(model: MambaHFit, precision: str = "auto", compile: bool = True,
                      micro_batch: int = DEFAULT_MICRO_BATCH, **kw) -> InferenceFn:
    """The fast inference function for ``model`` (a copy is prepared; ``model`` is untouched).

    precision (figures: trained Ours-L, N = 700, 1 thread, compiled; see FAST_OPS, MIXED_PARTS):

    - "fp32": the reference maths (within 0.01° of ``reference_model``).
    - "mixed": bf16 only in the PSSM; within the accuracy guard (mean 0.1°, p99 1° from fp32)
      on every model measured, trained and random-init (~0.03° mean), ~41 patches/s.
    - "fast": bf16 autocast except fp32 islands (:data:`FAST_OPS`); ~0.06° mean with the trained
      weights, ~61 patches/s, but ~1° on a random-init model: not checked.
    - "bf16": everything under bf16 autocast: fastest (~88 patches/s), ~0.2° mean (trained), up
      to several degrees on other weights.
    - "auto": on bf16 hardware (AMX / AVX512-BF16 CPU, bf16 GPU) "fast" if it passes a check on
      this model, else "mixed"; elsewhere "fp32". The check runs once, on the first
      CHECK_PATCHES (32) patches the function computes: those at "fast" and at fp32 (eager); a
      mean angle > CHECK_MEAN_DEG (0.08°) or a max > CHECK_MAX_DEG (1°) switches the function to
      "mixed" for good (those patches recomputed; compiled, a second compile). ``fn.precision``
      is then the precision in use and ``fn.precision_check`` = {"mean_deg", "max_deg",
      "patches", "chosen"}.

    compile: try ``torch.compile`` (inductor, weight freezing); any failure falls back to the
    eager fast path silently (``fn.fallback_reason`` says why).
    """
    return InferenceFn(model, precision=precision, compile=compile, micro_batch=micro_batch, **kw)


# ------------------------------------------------------------------------------------------------
# Training step
# ------------------------------------------------------------------------------------------------
LOSS_PARTS = ("sin", "sin2", "weight")   # the loss parts _LossModule returns after the loss


class _LossModule(nn.Module):
    """forward(pos, normal_gt) -> (loss, sin, sin2, weight): the fast forward plus the loss."""

    def __init__(self, fast: FastMambaHFit, bf16: bool):
        super().__init__()
        self.fast = fast
        self.bf16 = bf16

    def forward(self, pos, normal_gt):
        with torch.autocast(device_type=pos.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            normal, w = self.fast(pos)
        cfg = self.fast.net.cfg
        loss, parts = mambahfit_loss(normal.float(), w.float(), pos, normal_gt,
                                     cfg.loss_sin, cfg.loss_weight, cfg.loss_sin2)
        return (loss, *(parts[k] for k in LOSS_PARTS))


# Parts compiled in training. Inductor made EncodeNet 2.4x and the PSSM 1.5x faster from the
# start; the BN-heavy fusion layers and fitting stack were slower compiled until training-mode
# BatchNorm became the C++ op pcnormal::bn_train (opaque to inductor, which now only fuses the
# elementwise work around it). Measured since (Ours-L, bf16, 1 thread, beside a training job):
# compiling all five parts took the median step from 5.84 to 4.71 s and from 6.50 to 5.79 s in two
# interleaved A/B runs at N = 700, batch 64 (1.24x, 1.12x; benchmarks/train_parts_ab.py) and from
# 1.72 to 1.37 s at N = 448, batch 32.
TRAIN_COMPILED_PARTS = ("encode_net", "fusion", "fitting", "pssm", "heads")


class TrainStep:
    """``step(pos, normal_gt) -> (loss, parts)``: one optimiser step (see
    :func:`make_train_step`)."""

    def __init__(self, model: MambaHFit, optimizer: torch.optim.Optimizer,
                 precision: str = "auto", compile: bool = True,
                 use_kernels: Optional[bool] = None,
                 compiled_parts=TRAIN_COMPILED_PARTS):
        self.model = model
        self.optimizer = optimizer
        dev = next(model.parameters()).device
        self.device = dev
        self.precision = resolve_fast_precision(precision, dev, "training")
        self.fast = FastMambaHFit(model, use_kernels=use_kernels)
        self.loss_module = _LossModule(self.fast, _apply_precision(self.fast, self.precision))
        self.want_compile = bool(compile) and dev.type == "cpu"
        if self.want_compile:
            self.fast.compile_parts(compiled_parts)
        self._seen: set = set()
        self.compile_seconds = 0.0
        self.group = None          # a parallel.DataParallel: gradients are summed over its ranks

    @property
    def compiled(self) -> bool:
        """True while at least one part runs compiled."""
        return bool(self.fast._part_fns)

    @property
    def fallback_reason(self) -> Optional[str]:
        errs = self.fast.part_errors
        return "; ".join(f"{k}: {v}" for k, v in errs.items()) if errs else None

    def __call__(self, pos, normal_gt, share: float = 1.0):
        if not torch.is_tensor(pos):
            pos = torch.from_numpy(pos)
        if not torch.is_tensor(normal_gt):
            normal_gt = torch.from_numpy(normal_gt)
        pos = pos.to(self.device, torch.float32)
        gt = normal_gt.to(self.device, torch.float32)
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        key = tuple(pos.shape)
        t0 = time.perf_counter()
        loss, *terms = self.loss_module(pos, gt)
        value, parts = apply_step(loss, terms, self.optimizer, self.group, share)
        if value is None:
            return None, {}
        if self.want_compile and key not in self._seen:
            self._seen.add(key)
            self.compile_seconds += time.perf_counter() - t0
        return value, dict(zip(LOSS_PARTS, parts))


def make_train_step(model: MambaHFit, optimizer: torch.optim.Optimizer, precision: str = "auto",
                    compile: bool = True, **kw) -> TrainStep:
    """A training-step function for ``model`` and ``optimizer``.

    ``step(pos, normal_gt) -> (loss, parts)``: ``pos`` (B, N, 3) patches and ``normal_gt`` (B, 3)
    (tensors or float32 arrays); sets ``model.train()``, zeroes the gradients (set_to_none),
    computes forward (bf16 autocast where ``precision`` resolves to bf16) and the loss, and unless
    the loss is non-finite (then ``(None, {})`` and no update) runs backward and
    ``optimizer.step()``. Returns the loss and ``{"sin": …, "sin2": …, "weight": …}`` (the
    parts of :func:`mambahfit_loss`) as floats. With ``step.group`` set to a
    :class:`pcnormal.parallel.DataParallel`, ``step(pos, normal_gt, share)`` takes this rank's
    shard (``share`` of the batch); the update and the returned losses are then those of the whole
    batch. With ``compile=True`` the forward+loss is compiled with ``torch.compile`` per (B, N)
    (AOTAutograd compiles the backward); a failure falls back to eager silently. Parameter names,
    the state dict and BatchNorm running statistics are those of ``model`` (updated in place).
    """
    return TrainStep(model, optimizer, precision=precision, compile=compile, **kw)
