"""The Mamba mixer (selective state-space model) of the PSSM, with CPU-friendly selective scans.

How the pieces nest (spec sections 3.2 and 4):

- ``PSSM`` (in ``mambahfit.py``) = ``MambaBlock`` × n_blocks, then a final LayerNorm;
- ``MambaBlock`` = pre-LN residual: ``T ← T + MambaMixer(LayerNorm(T))``;
- ``MambaMixer`` = mamba_ssm's ``Mamba`` (``mamba_simple.py``): in_proj → depthwise causal conv →
  SiLU → x_proj → Δ, B, C → selective scan → gate with SiLU(z) → out_proj.

Parameter names and shapes are exactly mamba_ssm's (``in_proj``, ``conv1d``, ``x_proj``,
``dt_proj``, ``A_log``, ``D``, ``out_proj``), so a mixer's state dict loads into ``mamba_ssm.Mamba``
(and mambapy's ``MambaBlock``) in strict mode and back.

The tensors are channels-last: (B, L, D) rather than mamba_ssm's (B, D, L). Three scans compute
``h_t = exp(Δ_t A) ⊙ h_{t−1} + Δ_t B_t x_t``, ``y_t = h_t · C_t + D ⊙ x_t``:

- :func:`selective_scan_ref`: a plain loop over L with autograd; obviously correct, the reference;
- :func:`selective_scan_fast`: the CPU path. A custom autograd function that walks L in chunks of
  ``chunk`` steps: per chunk it materialises the (B, T, D, N) decays and inputs, runs the recurrence
  with one fused multiply-add per step, and contracts with C. It stores only the state at each chunk
  start; the backward pass recomputes a chunk's states from there and runs the reverse recurrence
  (the adjoint scan) the same way. Memory is O(B·L·D + B·T·D·N) instead of O(B·L·D·N), and nothing
  is padded to a power of two;
- :func:`selective_scan_cpp`: the C++ CPU kernel of :mod:`.kernels` (``pcnormal::scan``, built on
  first use; vectorised over 16 channels, states in registers, the backward recomputes each
  16-channel block's states and runs the adjoint recurrence): ~15x faster than the chunked scan.
  ``mode="auto"`` uses it on the CPU whenever it builds, else the chunked scan;
- mamba_ssm's fused CUDA kernel ``selective_scan_fn`` when it is importable and the tensors are on
  CUDA.

The scans always run in fp32 (under autocast their inputs are cast up): the exponentials and the
long recurrence are where bf16 would lose precision.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["MambaMixer", "MambaBlock", "selective_scan_ref", "selective_scan_fast",
           "selective_scan_cpp", "selective_scan", "HAVE_MAMBA_SSM", "DEFAULT_CHUNK"]

try:  # the fused CUDA kernel, optional
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _cuda_selective_scan_fn

    HAVE_MAMBA_SSM = True
except Exception:  # noqa: BLE001 - any import failure (missing package, CUDA build mismatch)
    _cuda_selective_scan_fn = None
    HAVE_MAMBA_SSM = False

# Chunk length T of the fast scan. Measured on this CPU (B=64, L=175, D=256, N=16, fp32, CPU time
# at 1 thread, forward / forward+backward): T=4 186/639 ms, T=8 193/703 ms, T=16 253/930 ms,
# T=32 326/1184 ms; the plain loop with autograd (selective_scan_ref) 422/2677 ms. At 2 threads
# T=8 was best (92/314 ms). Short chunks keep the (B, T, D, N) work tensors in cache.
DEFAULT_CHUNK = 8


def _work_dtype(dtype: torch.dtype) -> torch.dtype:
    """The scans compute in fp32, or in fp64 when given fp64 (for gradient checks)."""
    return torch.float64 if dtype == torch.float64 else torch.float32


# ------------------------------------------------------------------------------------------------
# Reference scan
# ------------------------------------------------------------------------------------------------
def selective_scan_ref(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
                       C: torch.Tensor, D: Optional[torch.Tensor] = None,
                       delta_bias: Optional[torch.Tensor] = None,
                       delta_softplus: bool = True) -> torch.Tensor:
    """The selective scan as a plain sequential loop over L (differentiable by autograd).

    u, delta: (B, L, D); A: (D, N); B, C: (B, L, N); D, delta_bias: (D,). Returns y (B, L, D).
    """
    dtype = u.dtype
    wd = _work_dtype(dtype)
    u, delta, A, B, C = (t.to(wd) for t in (u, delta, A, B, C))
    if delta_bias is not None:
        delta = delta + delta_bias.to(wd)
    if delta_softplus:
        delta = F.softplus(delta)
    bsz, length, d_inner = u.shape
    h = u.new_zeros(bsz, d_inner, A.shape[1])                           # (B, D, N)
    ys = []
    for t in range(length):
        dA = torch.exp(delta[:, t, :, None] * A)                        # (B, D, N)
        dBu = (delta[:, t] * u[:, t])[:, :, None] * B[:, t, None, :]    # (B, D, N)
        h = dA * h + dBu                                                # (B, D, N)
        ys.append((h * C[:, t, None, :]).sum(-1))                       # (B, D)
    y = torch.stack(ys, dim=1)                                          # (B, L, D)
    if D is not None:
        y = y + u * D.to(wd)
    return y.to(dtype)


# ------------------------------------------------------------------------------------------------
# Fast chunked scan (CPU)
# ------------------------------------------------------------------------------------------------
def _chunk_inputs(dt: torch.Tensor, dtu: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
                  c0: int, c1: int):
    """Decays exp(Δ A) and inputs Δ B x of steps c0..c1-1: two (B, T, D, N) tensors."""
    dA = torch.exp(dt[:, c0:c1, :, None] * A)                           # (B, T, D, N)
    dBu = dtu[:, c0:c1, :, None] * B[:, c0:c1, None, :]                 # (B, T, D, N)
    return dA, dBu


def _chunk_states(dA: torch.Tensor, dBu: torch.Tensor, h0: torch.Tensor) -> torch.Tensor:
    """States h_t = dA_t h_{t-1} + dBu_t of one chunk, from h0 (B, D, N): (B, T, D, N)."""
    hs = torch.empty_like(dBu)
    h = h0
    for t in range(dBu.shape[1]):
        h = torch.addcmul(dBu[:, t], dA[:, t], h, out=hs[:, t])
    return hs


class _SelectiveScanFn(torch.autograd.Function):
    """Chunked selective scan with recomputation in backward (see the module docstring)."""

    @staticmethod
    def forward(ctx, u, delta, A, B, C, D, delta_bias, delta_softplus, chunk):
        z = delta if delta_bias is None else delta + delta_bias
        dt = F.softplus(z) if delta_softplus else z                     # (B, L, D)
        dtu = dt * u                                                    # (B, L, D)
        bsz, length, d_inner = u.shape
        h = u.new_zeros(bsz, d_inner, A.shape[1])                       # (B, D, N)
        y = torch.empty_like(u)                                         # (B, L, D)
        starts = []
        for c0 in range(0, length, chunk):
            c1 = min(c0 + chunk, length)
            starts.append(h)
            dA, dBu = _chunk_inputs(dt, dtu, A, B, c0, c1)
            hs = _chunk_states(dA, dBu, h)                              # (B, T, D, N)
            torch.matmul(hs, C[:, c0:c1, :, None], out=y[:, c0:c1, :, None])
            h = hs[:, -1].clone()
        if D is not None:
            y.addcmul_(u, D)
        ctx.delta_softplus = delta_softplus
        ctx.chunk = chunk
        ctx.has_D = D is not None
        ctx.has_bias = delta_bias is not None
        ctx.save_for_backward(u, delta, A, B, C, D, delta_bias, torch.stack(starts, 1))
        return y

    @staticmethod
    def backward(ctx, dy):
        u, delta, A, B, C, D, delta_bias, starts = ctx.saved_tensors
        chunk = ctx.chunk
        dy = dy.contiguous()
        z = delta if delta_bias is None else delta + delta_bias
        dt = F.softplus(z) if ctx.delta_softplus else z                 # (B, L, D)
        dtu = dt * u                                                    # (B, L, D)
        bsz, length, d_inner = u.shape
        d_dtu = torch.empty_like(u)                                     # dL/d(Δ x)   (B, L, D)
        d_dt = torch.empty_like(u)                                      # dL/dΔ via A (B, L, D)
        dB = torch.empty_like(B)                                        # (B, L, N)
        dC = torch.empty_like(C)                                        # (B, L, N)
        dA_param = torch.zeros_like(A)                                  # (D, N)
        g_next = None                                                   # dA_{t+1} ⊙ g_{t+1}
        n_chunks = starts.shape[1]
        for ci in range(n_chunks - 1, -1, -1):
            c0 = ci * chunk
            c1 = min(c0 + chunk, length)
            h0 = starts[:, ci]                                          # (B, D, N)
            dA, dBu = _chunk_inputs(dt, dtu, A, B, c0, c1)
            hs = _chunk_states(dA, dBu, h0)                             # (B, T, D, N)
            dyc = dy[:, c0:c1]                                          # (B, T, D)
            # dC_t = Σ_d h_t dy_t
            torch.matmul(dyc[:, :, None, :], hs, out=dC[:, c0:c1, None, :])
            # adjoint scan: g_t = dy_t C_t + dA_{t+1} g_{t+1}
            gs = dyc[:, :, :, None] * C[:, c0:c1, None, :]              # (B, T, D, N)
            if g_next is not None:
                gs[:, -1] += g_next
            for t in range(c1 - c0 - 2, -1, -1):
                gs[:, t].addcmul_(dA[:, t + 1], gs[:, t + 1])
            g_next = dA[:, 0] * gs[:, 0]
            # through dBu = Δx ⊗ B
            torch.matmul(gs, B[:, c0:c1, :, None], out=d_dtu[:, c0:c1, :, None])
            torch.matmul(dtu[:, c0:c1, None, :], gs, out=dB[:, c0:c1, None, :])
            # through dA = exp(Δ A): dL/d(ΔA) = g_t ⊙ h_{t-1} ⊙ dA_t
            hprev = torch.cat([h0[:, None], hs[:, :-1]], dim=1)          # (B, T, D, N)
            x = gs.mul_(hprev).mul_(dA)                                 # (B, T, D, N)
            dA_param += torch.einsum("btdn,btd->dn", x, dt[:, c0:c1])
            torch.sum(x.mul_(A), dim=-1, out=d_dt[:, c0:c1])            # Σ_n ∂/∂(ΔA)·A
        d_dt.addcmul_(d_dtu, u)
        du = d_dtu.mul_(dt)
        if ctx.has_D:
            du.addcmul_(dy, D)
            dD = (dy * u).sum((0, 1))
        else:
            dD = None
        d_delta = d_dt.mul_(torch.sigmoid(z)) if ctx.delta_softplus else d_dt
        d_bias = d_delta.sum((0, 1)) if ctx.has_bias else None
        return du, d_delta, dA_param, dB, dC, dD, d_bias, None, None


def selective_scan_fast(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
                        C: torch.Tensor, D: Optional[torch.Tensor] = None,
                        delta_bias: Optional[torch.Tensor] = None, delta_softplus: bool = True,
                        chunk: int = DEFAULT_CHUNK) -> torch.Tensor:
    """Chunked selective scan, fp32, same arguments and result as :func:`selective_scan_ref`."""
    dtype = u.dtype
    dev = u.device.type
    with torch.autocast(device_type=dev, enabled=False):
        wd = _work_dtype(dtype)
        args = [t.to(wd).contiguous() if t is not None else None
                for t in (u, delta, A, B, C, D, delta_bias)]
        y = _SelectiveScanFn.apply(*args, delta_softplus, int(chunk))
    return y.to(dtype)


def selective_scan_cpp(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
                       C: torch.Tensor, D: Optional[torch.Tensor] = None,
                       delta_bias: Optional[torch.Tensor] = None,
                       delta_softplus: bool = True) -> torch.Tensor:
    """The C++ CPU scan (:mod:`.kernels`, ``pcnormal::scan``), fp32; same result as the others.

    Softplus, the bias and the D·u skip are plain torch ops around the kernel (so autograd and
    ``torch.compile`` handle them); the kernel does the recurrence and its adjoint. Requires
    :func:`pcnormal.models.kernels.available`.
    """
    from . import kernels

    dtype = u.dtype
    with torch.autocast(device_type=u.device.type, enabled=False):
        wd = _work_dtype(dtype)
        if wd != torch.float32:        # fp64 (gradient checks): the chunked scan
            return selective_scan_fast(u, delta, A, B, C, D, delta_bias, delta_softplus)
        u32 = u.float()
        z = delta.float() if delta_bias is None else delta.float() + delta_bias.float()
        dt = F.softplus(z) if delta_softplus else z
        y = kernels.scan(u32, dt, A.float(), B.float(), C.float())
        if D is not None:
            y = torch.addcmul(y, u32, D.float())
    return y.to(dtype)


def _cpp_ok(u: torch.Tensor) -> bool:
    if u.device.type != "cpu" or u.shape[-1] % 16 != 0:
        return False
    from . import kernels

    return kernels.available()


def selective_scan(u, delta, A, B, C, D=None, delta_bias=None, delta_softplus=True,
                   mode: str = "auto") -> torch.Tensor:
    """Dispatch: mamba_ssm's CUDA kernel when available on CUDA; on the CPU the C++ kernel
    (:func:`selective_scan_cpp`) when it builds, else the chunked scan.

    ``mode`` = "auto" | "cpp" | "fast" | "ref". Shapes as in :func:`selective_scan_ref`
    (channels-last). "cpp" falls back to "fast" where the kernel is unavailable.
    """
    if mode == "ref":
        return selective_scan_ref(u, delta, A, B, C, D, delta_bias, delta_softplus)
    if mode in ("auto", "cpp") and _cpp_ok(u):
        return selective_scan_cpp(u, delta, A, B, C, D, delta_bias, delta_softplus)
    if mode == "auto" and HAVE_MAMBA_SSM and u.is_cuda:
        # mamba_ssm wants (B, D, L) for u/delta and (B, N, L) for B/C.
        y = _cuda_selective_scan_fn(
            u.transpose(1, 2).contiguous(), delta.transpose(1, 2).contiguous(), A.float(),
            B.transpose(1, 2).contiguous(), C.transpose(1, 2).contiguous(),
            None if D is None else D.float(), z=None,
            delta_bias=None if delta_bias is None else delta_bias.float(),
            delta_softplus=delta_softplus)
        return y.transpose(1, 2)
    return selective_scan_fast(u, delta, A, B, C, D, delta_bias, delta_softplus)


# ------------------------------------------------------------------------------------------------
# Mixer and block
# ------------------------------------------------------------------------------------------------
class MambaMixer(nn.Module):
    """mamba_ssm's ``Mamba`` mixer (same parameters, same init), channels-last:
    (B, L, C) → (B, L, C).

    Spec section 4: d_model = 128, d_state = 16, d_conv = 4, expand = 2 (d_inner = 256),
    dt_rank = 8, bias = False, conv_bias = True.
    """

    def __init__(self, d_model: int = 128, d_state: int = 16, d_conv: int = 4, expand: int = 2,
                 dt_rank: int = 8, dt_min: float = 1e-3, dt_max: float = 0.1,
                 dt_init_floor: float = 1e-4, dt_scale: float = 1.0, bias: bool = False,
                 conv_bias: bool = True, scan: str = "auto"):
        super().__init__()
        self.d_model = d_model
        self.d_state = d_state
        self.d_conv = d_conv
        self.d_inner = expand * d_model
        self.dt_rank = dt_rank
        self.scan = scan
        d_inner = self.d_inner

        self.in_proj = nn.Linear(d_model, 2 * d_inner, bias=bias)
        self.conv1d = nn.Conv1d(d_inner, d_inner, kernel_size=d_conv, groups=d_inner,
                                padding=d_conv - 1, bias=conv_bias)
        self.x_proj = nn.Linear(d_inner, dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(dt_rank, d_inner, bias=True)

        # Δ's projection: weight ~ U(±dt_rank^-½·dt_scale); bias = softplus⁻¹(dt) with dt
        # log-uniform in [dt_min, dt_max], floored at dt_init_floor.
        std = dt_rank ** -0.5 * dt_scale
        nn.init.uniform_(self.dt_proj.weight, -std, std)
        dt = torch.exp(torch.rand(d_inner) * (math.log(dt_max) - math.log(dt_min))
                       + math.log(dt_min)).clamp(min=dt_init_floor)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        self.dt_proj.bias._no_reinit = True

        # S4D-real initialisation: A = -(1..N) in every row; D = 1.
        A = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(d_inner, 1)  # (D, N)
        self.A_log = nn.Parameter(torch.log(A))
        self.A_log._no_weight_decay = True
        self.D = nn.Parameter(torch.ones(d_inner))
        self.D._no_weight_decay = True

        self.out_proj = nn.Linear(d_inner, d_model, bias=bias)

    def causal_conv(self, x: torch.Tensor) -> torch.Tensor:
        """Depthwise causal conv over L in channels-last layout: (B, L, D) → (B, L, D).

        Equal to ``conv1d(x.transpose(1, 2))[..., :L].transpose(1, 2)``, as a sum of d_conv shifted
        multiply-adds, so no transpose is needed.
        """
        k = self.d_conv
        length = x.shape[1]
        w = self.conv1d.weight[:, 0, :]                                   # (D, k)
        xp = F.pad(x, (0, 0, k - 1, 0))                                   # (B, L + k - 1, D)
        y = xp[:, k - 1:] * w[:, k - 1]                                   # (B, L, D)
        for j in range(k - 1):
            y = y + xp[:, j:j + length] * w[:, j]
        if self.conv1d.bias is not None:
            y = y + self.conv1d.bias
        return y

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xz = self.in_proj(x)                                              # (B, L, 2·D)
        xs, z = xz.chunk(2, dim=-1)                                       # (B, L, D) each
        xs = F.silu(self.causal_conv(xs))                                 # (B, L, D)
        x_dbl = self.x_proj(xs)                                           # (B, L, R + 2·Ns)
        dt, Bm, Cm = torch.split(x_dbl, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        dt = F.linear(dt, self.dt_proj.weight)                           # (B, L, D), bias in scan
        A = -torch.exp(self.A_log.float())                                # (D, Ns)
        y = selective_scan(xs, dt, A, Bm, Cm, self.D, delta_bias=self.dt_proj.bias,
                           delta_softplus=True, mode=self.scan)           # (B, L, D) fp32
        y = y * F.silu(z.float())                                         # (B, L, D)
        return self.out_proj(y)                                           # (B, L, C)


class MambaBlock(nn.Module):
    """Pre-LN residual Mamba block: T ← T + Mixer(LayerNorm(T)); the residual stream stays fp32."""

    def __init__(self, d_model: int = 128, norm_eps: float = 1e-5, **mixer_kw):
        super().__init__()
        self.norm = nn.LayerNorm(d_model, eps=norm_eps)
        self.mixer = MambaMixer(d_model, **mixer_kw)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        h = F.layer_norm(t.float(), self.norm.normalized_shape, self.norm.weight,
                         self.norm.bias, self.norm.eps)                   # (B, M, C) fp32
        return t.float() + self.mixer(h).float()                          # (B, M, C) fp32
