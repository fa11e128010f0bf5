"""MambaH-Fit: hyper-surface fitting with a state-space model over nearest-first tokens.

The network, in data-flow order (spec ``docs/mambahfit.md``, sections 2-3; letters as there:
B batch, N points per patch, M = N/4 tokens, K = 16 neighbours, C channels):

1. :func:`knn_indices` — a (K+1)-NN graph inside the patch, self first.
2. :class:`Encoder` (space transformation, G): :class:`EncodeNet` (4 dense :class:`EdgeConvBlock`),
   ``conv_1``, three :class:`GlobalShiftLayer` (N → N/2 → N/4 → N/4) whose global feature is either
   HSurf-Net's max fusion or :class:`AHFF` (attention-weighted hierarchical feature fusion), then
   ``conv_2``/``conv_3``: G (B, M, 128).
3. :class:`PositionCode` (code C): relative positions of each token's K nearest points (self
   included), embedded and concatenated with the raw offsets: (B, M, K, 67).
4. :class:`FittingStack` (R, HSurf-Net's DecodeNet): [C : G] through a ResNet of per-edge linear
   layers, max over K: the tokens T (B, M, 128), ordered nearest-first.
5. :class:`PSSM`: pre-LN residual Mamba blocks over the tokens + a final LayerNorm.
6. ``head_feat`` F = Conv1D(128→128), :class:`WeightHead` φ (w = c + sigmoid(·)) and
   :class:`NormalHead` 𝓗 (max over tokens of Conv1D(F ⊙ w), Linear → 3, normalise).

Layout: every feature map is channels-last, (…, C) rows, so each "Conv1D(a→b)" of the spec is a
``Linear`` over the last dim + ``BatchNorm1d`` over C + ReLU (identical parameter counts and maths).
Where the spec concatenates a per-point or per-patch feature with per-edge features before a
linear layer, the linear layer is applied to each part and the results are summed with broadcasting
(:func:`linear_parts`): the same weights and the same result, without materialising the
concatenation.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from .config import MambaHFitConfig, check_patch_size
from .mamba import MambaBlock

__all__ = ["MambaHFit", "mambahfit_loss", "paper_param_count", "param_count", "knn_indices",
           "Encoder", "EncodeNet", "EdgeConvBlock", "GlobalShiftLayer", "AHFF", "PositionCode",
           "FittingStack", "PSSM", "WeightHead", "NormalHead"]


# ------------------------------------------------------------------------------------------------
# Building blocks
# ------------------------------------------------------------------------------------------------
def bn_last(bn: nn.BatchNorm1d, x: torch.Tensor) -> torch.Tensor:
    """BatchNorm over the last dim of (…, C): the spec's BN1d/BN2d over (B, C, L[, K])."""
    return bn(x.reshape(-1, x.shape[-1])).view(x.shape)


def linear_parts(linear: nn.Linear, parts: Sequence[torch.Tensor],
                 bias: bool = True) -> torch.Tensor:
    """``linear(cat(parts, -1))`` for broadcastable parts, without building the concatenation."""
    out = None
    start = 0
    for p in parts:
        c = p.shape[-1]
        y = F.linear(p, linear.weight[:, start:start + c])
        out = y if out is None else out + y
        start += c
    if start != linear.in_features:
        raise ValueError(f"parts have {start} channels, the layer expects {linear.in_features}")
    if bias and linear.bias is not None:
        out = out + linear.bias
    return out


class LinearBN(nn.Module):
    """The spec's "Conv1D(a→b)" / "FC(a→b)": Linear + BatchNorm over C (+ ReLU), channels-last."""

    def __init__(self, c_in: int, c_out: int, relu: bool = True):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out)
        self.bn = nn.BatchNorm1d(c_out)
        self.relu = relu

    def post(self, y: torch.Tensor) -> torch.Tensor:
        y = bn_last(self.bn, y)
        return F.relu(y) if self.relu else y

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.post(self.linear(x))

    def forward_parts(self, parts: Sequence[torch.Tensor]) -> torch.Tensor:
        """The layer on ``cat(parts, -1)`` (parts broadcast against each other)."""
        return self.post(linear_parts(self.linear, parts))


def gather_rows(x_flat: torch.Tensor, idx_flat: torch.Tensor,
                shape: Tuple[int, ...]) -> torch.Tensor:
    """Rows ``x_flat[idx_flat]`` of a (B·N, C) table, viewed as ``shape + (C,)``."""
    return x_flat.index_select(0, idx_flat).view(*shape, x_flat.shape[-1])


@torch.no_grad()
def knn_indices(pos: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, N, k) of each point's k nearest points in its patch, nearest first, self first.

    Squared distances in fp32 (autocast off), with the diagonal forced to -1 so that a point is its
    own first neighbour even among exact duplicates.
    """
    with torch.autocast(device_type=pos.device.type, enabled=False):
        p = pos.float()                                                   # (B, N, 3)
        sq = (p * p).sum(-1)                                              # (B, N)
        d = torch.baddbmm(sq[:, :, None], p, p.transpose(1, 2), alpha=-2.0)
        d += sq[:, None, :]                                               # (B, N, N)
        d.diagonal(dim1=1, dim2=2).fill_(-1.0)
        return d.topk(k, dim=-1, largest=False, sorted=True).indices     # (B, N, k)


def flat_index(idx: torch.Tensor, n: int) -> torch.Tensor:
    """(B, …) indices into per-patch rows → indices into the (B·N) flattened rows."""
    offset = torch.arange(idx.shape[0], device=idx.device) * n           # (B,)
    return (idx + offset.view(-1, *([1] * (idx.dim() - 1)))).reshape(-1)


# ------------------------------------------------------------------------------------------------
# 1. Encoder: EncodeNet
# ------------------------------------------------------------------------------------------------
class EdgeConvBlock(nn.Module):
    """One dense EdgeConv block of EncodeNet (HSurf-Net), over the K neighbours (self excluded).

    trans: Linear(c_in→24)+BN+ReLU → f (B, N, 24). Edge features e_ij: [p_j − p_i, f_j − f_i] (27)
    in the first block, [f_i, f_j, f_j − f_i] (72) in the others. Dense stack, growth 12:
    y1 = ReLU(BN(W1 e)), y2 = ReLU(BN(W2 [y1, f_i])), y3 = W3 [y2, y1, f_i]; out = max over K of
    [y3, y2, y1, f_i] (60 channels). W1 e is a difference/sum of per-point products, so the first
    layer costs per point, not per edge; only 12-channel maps are built per edge.
    """

    def __init__(self, c_in: int, first: bool, conv_channels: int = 24, growth: int = 12):
        super().__init__()
        self.first = first
        c = conv_channels
        self.trans = LinearBN(c_in, c)
        edge_in = 3 + c if first else 3 * c
        self.dense_1 = LinearBN(edge_in, growth)                # BN2d + ReLU
        self.dense_2 = LinearBN(growth + c, growth)             # BN2d + ReLU
        self.dense_3 = nn.Linear(2 * growth + c, growth)        # no BN, no ReLU
        self.out_channels = 3 * growth + c                      # 60

    def forward(self, x: torch.Tensor, pos: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        k = nbr.numel() // (b * n)
        f = self.trans(x)                                                 # (B, N, 24)
        w1 = self.dense_1.linear.weight                                   # (12, edge_in)
        c = f.shape[-1]
        # The per-point products below are differenced across neighbours: keep them in fp32
        # under autocast (bf16 would cancel catastrophically for close points); they are cheap.
        with torch.autocast(device_type=x.device.type, enabled=False):
            f32 = f.float()
            if self.first:
                u = F.linear(torch.cat([pos.float(), f32], -1), w1)       # (B, N, 12)
                u_j = gather_rows(u.reshape(b * n, -1), nbr, (b, n, k))   # (B, N, K, 12)
                e = u_j - u[:, :, None]                                   # (B, N, K, 12)
            else:
                wa, wb, wc = w1[:, :c], w1[:, c:2 * c], w1[:, 2 * c:]
                u = F.linear(f32, wb + wc)                                # (B, N, 12) for f_j
                v = F.linear(f32, wa - wc)                                # (B, N, 12) for f_i
                u_j = gather_rows(u.reshape(b * n, -1), nbr, (b, n, k))   # (B, N, K, 12)
                e = u_j + v[:, :, None]                                   # (B, N, K, 12)
            e = e + self.dense_1.linear.bias
        y1 = self.dense_1.post(e)                                         # (B, N, K, 12)
        f_i = f[:, :, None]                                               # (B, N, 1, 24)
        y2 = self.dense_2.forward_parts([y1, f_i])                        # (B, N, K, 12)
        y3 = linear_parts(self.dense_3, [y2, y1, f_i])                    # (B, N, K, 12)
        return torch.cat([y3.amax(2), y2.amax(2), y1.amax(2), f], -1)     # (B, N, 60)


class EncodeNet(nn.Module):
    """Four dense EdgeConv blocks over all N points (11,964 params): (B, N, 3) → (B, N, 60)."""

    def __init__(self, n_blocks: int = 4, conv_channels: int = 24, growth: int = 12):
        super().__init__()
        blocks = []
        c_in = 3
        for i in range(n_blocks):
            blk = EdgeConvBlock(c_in, first=(i == 0), conv_channels=conv_channels, growth=growth)
            blocks.append(blk)
            c_in = blk.out_channels
        self.blocks = nn.ModuleList(blocks)
        self.out_channels = c_in

    def forward(self, pos: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        x = pos                                                           # (B, N, 3)
        for blk in self.blocks:
            x = blk(x, pos, nbr)                                          # (B, N, 60)
        return x


# ------------------------------------------------------------------------------------------------
# 1. Encoder: global-shift layers (HSurf-Net max fusion, or AHFF)
# ------------------------------------------------------------------------------------------------
class AHFF(nn.Module):
    """Attention pooling of AHFF (sec. 3.1): g = v·aᵀ with a = mean_E softmax_N(q);
    then Ψ's first layer.

    q, v: plain Linear(E→E) (bias, no BN/activation); psi: Linear(E→E)+BN+ReLU. HSurf-Net's fc
    (FC(E→C/2)) is Ψ's second layer and lives in :class:`GlobalShiftLayer`.
    """

    def __init__(self, e: int):
        super().__init__()
        self.q = nn.Linear(e, e)
        self.v = nn.Linear(e, e)
        self.psi = LinearBN(e, e)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        q = self.q(feat)                                                  # (B, N_s, E)
        v = self.v(feat)                                                  # (B, N_s, E)
        a = torch.softmax(q.float(), dim=1).mean(-1)                      # (B, N_s), rows sum to 1
        g = torch.bmm(a[:, None, :].to(v.dtype), v)[:, 0]                 # (B, E)
        return self.psi(g)                                                # (B, E)


class GlobalShiftLayer(nn.Module):
    """One global-shift layer: N_s points with C channels → N_{s+1} = ⌈keep·N_s⌉ points,
    C_out channels.

    F′ = Conv1D(C→E)(F_s), E = 2C; global feature g = FC(E→C/2)(pool(F′)) with pool = max over N_s
    (HSurf-Net, Ours-L) or AHFF's attention pooling + Ψ's first layer, scaled by λ (Ours);
    F_{s+1} = Conv1D(concat[g, g_prev, F_s[:, :N_{s+1}]] → C_out). Returns (F_{s+1}, g).
    """

    def __init__(self, c_in: int, c_out: int, keep: float, prev_dim: int = 0,
                 fusion: str = "max", lambda_init: float = 0.1):
        super().__init__()
        e = 2 * c_in
        self.keep = keep
        self.fusion = fusion
        self.conv_in = LinearBN(c_in, e)
        self.attn = AHFF(e) if fusion == "ahff" else None
        self.fc = LinearBN(e, c_in // 2)
        # λ: one learnable scalar per layer (AHFF only);
        # a bare Parameter, so thop does not count it.
        self.lam = nn.Parameter(torch.tensor(float(lambda_init))) if fusion == "ahff" else None
        self.conv_out = LinearBN(c_in // 2 + prev_dim + c_in, c_out)
        self.out_dim = c_in // 2

    def forward(self, feat: torch.Tensor, g_prev: Optional[torch.Tensor] = None):
        n_next = int(round(feat.shape[1] * self.keep))
        f1 = self.conv_in(feat)                                           # (B, N_s, E)
        if self.attn is None:
            g = f1.amax(1)                                                # (B, E)
        else:
            g = self.attn(f1)                                             # (B, E)
        g = self.fc(g)                                                    # (B, C/2)
        if self.lam is not None:
            g = self.lam * g                                              # G_s = λ·Ψ(g)
        parts = [g[:, None]]                                              # (B, 1, C/2)
        if g_prev is not None:
            parts.append(g_prev[:, None])                                 # (B, 1, 64)
        parts.append(feat[:, :n_next])                                    # (B, N_{s+1}, C)
        return self.conv_out.forward_parts(parts), g                      # (B, N_{s+1}, C_out)


class Encoder(nn.Module):
    """Space transformation: patch (B, N, 3) → G (B, M, 128), M = N/4."""

    def __init__(self, cfg: MambaHFitConfig):
        super().__init__()
        self.encode_net = EncodeNet()
        self.conv_1 = LinearBN(self.encode_net.out_channels, 128)
        kw = dict(fusion=cfg.fusion, lambda_init=cfg.lambda_init)
        self.shift_1 = GlobalShiftLayer(128, 256, keep=0.5, **kw)                  # N → N/2
        self.shift_2 = GlobalShiftLayer(256, 512, keep=0.5, prev_dim=64, **kw)     # N/2 → N/4
        self.shift_3 = GlobalShiftLayer(512, 512, keep=1.0, **kw)                  # N/4 → N/4
        self.conv_2 = LinearBN(512, 256)
        self.conv_3 = LinearBN(256, cfg.d_model)

    def forward(self, pos: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        f = self.encode_net(pos, nbr)                                     # (B, N, 60)
        f = self.conv_1(f)                                                # (B, N, 128)
        f, g1 = self.shift_1(f)                                           # (B, N/2, 256), (B, 64)
        f, _ = self.shift_2(f, g1)                                        # (B, M, 512)
        f, _ = self.shift_3(f)                                            # (B, M, 512)
        f = self.conv_2(f)                                                # (B, M, 256)
        return self.conv_3(f)                                             # G: (B, M, 128)


# ------------------------------------------------------------------------------------------------
# 2. Position code C and fitting stack R
# ------------------------------------------------------------------------------------------------
class PositionCode(nn.Module):
    """Code C: rel = p_j − p_i over each token's K nearest points (self included)
    → [mlp_pos(rel), rel]."""

    def __init__(self, hidden: int = 64):
        super().__init__()
        self.fc_0 = nn.Linear(3, hidden)
        self.fc_1 = nn.Linear(hidden, hidden)
        self.out_channels = hidden + 3                                    # 67

    def forward(self, pos: torch.Tensor, nbr_tok: torch.Tensor, m: int, k: int) -> torch.Tensor:
        b, n, _ = pos.shape
        p_j = gather_rows(pos.reshape(b * n, 3), nbr_tok, (b, m, k))      # (B, M, K, 3)
        rel = p_j - pos[:, :m, None]                                      # (B, M, K, 3)
        emb = self.fc_1(F.relu(self.fc_0(rel)))                           # (B, M, K, 64)
        return torch.cat([emb, rel.to(emb.dtype)], -1)                    # (B, M, K, 67)


class ResnetBlock(nn.Module):
    """out = x + [BN, ReLU, Linear, BN, ReLU, Linear](x) + shortcut([C : G])
    (latent re-injected)."""

    def __init__(self, h: int, c_code: int, c_latent: int):
        super().__init__()
        self.bn_0 = nn.BatchNorm1d(h)
        self.fc_0 = nn.Linear(h, h)
        self.bn_1 = nn.BatchNorm1d(h)
        self.fc_1 = nn.Linear(h, h)
        self.shortcut = nn.Linear(c_code + c_latent, h)

    def forward(self, x: torch.Tensor, code: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
        d = self.fc_0(F.relu(bn_last(self.bn_0, x)))                     # (B, M, K, h)
        d = self.fc_1(F.relu(bn_last(self.bn_1, d)))                     # (B, M, K, h)
        return x + d + linear_parts(self.shortcut, [code, latent])       # (B, M, K, h)


class FittingStack(nn.Module):
    """R (HSurf-Net DecodeNet, 217,728 params): [C : G] (B, M, K, 195) → tokens T (B, M, 128)."""

    def __init__(self, c_code: int = 67, c_latent: int = 128, h: int = 128, n_blocks: int = 3):
        super().__init__()
        self.conv_p = nn.Linear(c_code + c_latent, h)
        self.blocks = nn.ModuleList(ResnetBlock(h, c_code, c_latent) for _ in range(n_blocks))
        self.bn_out = nn.BatchNorm1d(h)          # mlp_out = BN, ReLU, Linear (the paper's 𝒞)
        self.fc_out = nn.Linear(h, h)

    def forward(self, code: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        latent = g[:, :, None]                                            # (B, M, 1, 128)
        x = linear_parts(self.conv_p, [code, latent])                     # (B, M, K, 128)
        for blk in self.blocks:
            x = blk(x, code, latent)                                      # (B, M, K, 128)
        x = self.fc_out(F.relu(bn_last(self.bn_out, x)))                  # (B, M, K, 128)
        return x.amax(2)                                                  # T: (B, M, 128)


# ------------------------------------------------------------------------------------------------
# 3. PSSM
# ------------------------------------------------------------------------------------------------
class PSSM(nn.Module):
    """Point state-space model: n_blocks pre-LN residual Mamba blocks + final LayerNorm
    (B, M, C)."""

    def __init__(self, cfg: MambaHFitConfig):
        super().__init__()
        self.blocks = nn.ModuleList(
            MambaBlock(cfg.d_model, norm_eps=cfg.norm_eps, d_state=cfg.d_state, d_conv=cfg.d_conv,
                       expand=cfg.expand, dt_rank=cfg.dt_rank, dt_min=cfg.dt_min,
                       dt_max=cfg.dt_max, dt_init_floor=cfg.dt_init_floor, scan=cfg.scan)
            for _ in range(cfg.n_blocks))
        self.norm_f = nn.LayerNorm(cfg.d_model, eps=cfg.norm_eps)
        if cfg.rescale_out_proj and cfg.n_blocks > 0:
            # mamba_ssm MixerModel: rescale the residual branches' output by 1/sqrt(n_layer).
            with torch.no_grad():
                for blk in self.blocks:
                    blk.mixer.out_proj.weight /= cfg.n_blocks ** 0.5

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        t = t.float()                                                     # (B, M, C) fp32 stream
        for blk in self.blocks:                                           # scan nearest → farthest
            t = blk(t)                                                    # (B, M, C)
        return F.layer_norm(t, self.norm_f.normalized_shape, self.norm_f.weight,
                            self.norm_f.bias, self.norm_f.eps)            # (B, M, C)


# ------------------------------------------------------------------------------------------------
# 4. Heads
# ------------------------------------------------------------------------------------------------
class WeightHead(nn.Module):
    """φ: per-token weights w = c + sigmoid(Linear(128→1)(F)) ∈ (c, 1 + c)."""

    def __init__(self, c: int = 128, offset: float = 0.01):
        super().__init__()
        self.fc = nn.Linear(c, 1)
        self.offset = offset

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        return self.offset + torch.sigmoid(self.fc(f).float())[..., 0]  # (B, M)


class NormalHead(nn.Module):
    """𝓗: n̂ = normalize(Linear(128→3)(max over M of Conv1D(128→128)(F ⊙ w)))."""

    def __init__(self, c: int = 128):
        super().__init__()
        self.conv = LinearBN(c, c)
        self.fc = nn.Linear(c, 3)

    def forward(self, f: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        h = self.conv(f * w[..., None].to(f.dtype))                      # (B, M, 128)
        n = self.fc(h.amax(1))                                            # (B, 3)
        return F.normalize(n.float(), dim=-1)                             # (B, 3) unit


# ------------------------------------------------------------------------------------------------
# The network
# ------------------------------------------------------------------------------------------------
class MambaHFit(nn.Module):
    """MambaH-Fit (Ours / Ours-L): forward(pos (B, N, 3)) → (normal (B, 3) unit, weights (B, M)).

    ``pos`` is a patch in the PCA frame (:mod:`pcnormal.estimators.patches`): rows nearest-first,
    the query at the origin in row 0, scaled into the unit ball. N may be any multiple of 4 (≥ 20);
    M = N/4. The output normal is in the same PCA frame.
    """

    def __init__(self, cfg: Optional[MambaHFitConfig] = None):
        super().__init__()
        self.cfg = cfg = cfg or MambaHFitConfig()
        self.encoder = Encoder(cfg)
        self.position_code = PositionCode()
        self.fitting = FittingStack(c_code=self.position_code.out_channels, c_latent=cfg.d_model,
                                    h=cfg.d_model)
        self.pssm = PSSM(cfg)
        self.head_feat = LinearBN(cfg.d_model, cfg.d_model)              # F = Conv1D(128→128)
        self.weight_head = WeightHead(cfg.d_model, cfg.weight_offset)    # φ
        self.normal_head = NormalHead(cfg.d_model)                       # 𝓗

    @property
    def variant(self) -> str:
        return self.cfg.variant

    def forward(self, pos: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        b, n, _ = pos.shape
        check_patch_size(n, self.cfg.knn)
        m, k = n // 4, self.cfg.knn
        knn = knn_indices(pos, k + 1)                                     # (B, N, K+1), self first
        nbr = flat_index(knn[:, :, 1:], n)                                # (B·N·K,) self excluded
        nbr_tok = flat_index(knn[:, :m, :k], n)                           # (B·M·K,) self included
        g = self.encoder(pos, nbr)                                        # G: (B, M, 128)
        code = self.position_code(pos, nbr_tok, m, k)                     # C: (B, M, K, 67)
        t = self.fitting(code, g)                                         # T: (B, M, 128)
        t = self.pssm(t)                                                  # (B, M, 128)
        f = self.head_feat(t)                                             # F: (B, M, 128)
        w = self.weight_head(f)                                           # (B, M) ∈ (c, 1+c)
        normal = self.normal_head(f, w)                                   # (B, 3) unit
        return normal, w

    def loss(self, normal, weights, pos, normal_gt):
        return mambahfit_loss(normal, weights, pos, normal_gt, self.cfg.loss_sin,
                              self.cfg.loss_weight, self.cfg.loss_sin2)


# ------------------------------------------------------------------------------------------------
# Loss and parameter counts
# ------------------------------------------------------------------------------------------------
def mambahfit_loss(normal: torch.Tensor, weights: torch.Tensor, pos: torch.Tensor,
                   normal_gt: torch.Tensor, w_sin: float = 0.1,
                   w_weight: float = 1.0,
                   w_sin2: float = 0.0) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """L = 0.1·L_sin + 1.0·L_wt (spec 3.3), in the PCA frame, over the first M points.

    L_sin = mean_B ||n̂ × n||; d_m = p_m·n, δ = max(0.0025, 0.3·mean_m d_m² + 1e-5),
    ŵ_m = exp(−d_m²/δ); L_wt = mean_{B,M} (w_m − ŵ_m)². With ``w_sin2`` > 0 (not the paper's;
    config ``loss_sin2``) the loss adds w_sin2·L_sin², L_sin² = mean_B ||n̂ × n||², the squared
    sine, which puts more weight on large errors (as the benchmark's RMSE does).
    Returns (loss, {"sin": L_sin, "sin2": L_sin², "weight": L_wt}); "sin2" is reported whatever
    its weight (its root is close to the batch's RMSE in radians for small errors).
    """
    normal = normal.float()                                               # (B, 3)
    weights = weights.float()                                             # (B, M)
    n_gt = normal_gt.float()                                              # (B, 3)
    m = weights.shape[1]
    sin = torch.linalg.cross(normal, n_gt, dim=-1).norm(dim=-1)          # (B,)
    l_sin = sin.mean()
    l_sin2 = (sin * sin).mean()
    d = (pos[:, :m].float() * n_gt[:, None]).sum(-1)                      # (B, M)
    d2 = d * d
    delta = torch.clamp(0.3 * d2.mean(1, keepdim=True) + 1e-5, min=0.0025)  # (B, 1)
    w_target = torch.exp(-d2 / delta)                                     # (B, M)
    l_wt = ((weights - w_target) ** 2).mean()
    loss = w_sin * l_sin + w_weight * l_wt
    if w_sin2:
        loss = loss + w_sin2 * l_sin2
    return loss, {"sin": l_sin.detach(), "sin2": l_sin2.detach(), "weight": l_wt.detach()}


def param_count(model: nn.Module) -> int:
    """Every parameter (the true size of the model)."""
    return sum(p.numel() for p in model.parameters())


_THOP_UNCALLED = ("in_proj", "dt_proj")


def paper_param_count(model: nn.Module) -> int:
    """Parameters as the paper counts them with thop 0.1.1 (spec 3.2).

    thop adds up the parameters of the leaf modules that are *called* in forward. mamba_ssm's Mamba
    uses ``in_proj.weight`` and ``dt_proj.weight`` as raw matrices, so those two Linears are never
    called; ``A_log``, ``D`` (mixer) and λ (AHFF) are bare Parameters of non-leaf modules. So: sum
    over leaf modules, skipping each mixer's in_proj and dt_proj.
    """
    from .mamba import MambaMixer

    skip = set()
    for mod in model.modules():
        if isinstance(mod, MambaMixer):
            skip.update(id(getattr(mod, name)) for name in _THOP_UNCALLED)
    total = 0
    for mod in model.modules():
        if id(mod) in skip or any(True for _ in mod.children()):
            continue
        total += sum(p.numel() for p in mod.parameters(recurse=False))
    return total
