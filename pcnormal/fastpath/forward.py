"""The restructured forward of MambaH-Fit (:class:`FastMambaHFit`) and its helpers.

Same maths as ``MambaHFit.forward`` up to rounding: the C++ in-patch kNN and selective scan
(:mod:`pcnormal.models.kernels`, with pure-torch fallbacks); in the fitting stack all projections
of the code C are one matmul (with mlp_pos's second layer folded in) and those of G one per-token
matmul; BatchNorm applied as an affine map that ``torch.compile`` fuses with its neighbours; every
max over K written as an elementwise tree of maxima. Per-part and per-op precision
(:attr:`FastMambaHFit.part_precision`, :attr:`FastMambaHFit.op_precision`; what "mixed" and
"fast" set: :mod:`pcnormal.fastpath.precision`).
"""

from __future__ import annotations

import logging
from typing import Callable, Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..models import kernels
from ..models.mamba import selective_scan
from ..models.mambahfit import MambaHFit, knn_indices
from .compiling import _compile, _quiet

__all__ = ["FastMambaHFit"]

log = logging.getLogger(__name__)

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
