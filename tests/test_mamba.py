"""The Mamba mixer: mamba_ssm's parameters and init, and the fast scan against the reference."""

import math

import pytest
import torch
import torch.nn.functional as F

from pcnormal.models.mamba import (MambaBlock, MambaMixer, _SelectiveScanFn, selective_scan,
                                   selective_scan_fast, selective_scan_ref)


def _scan_inputs(b, length, d, n, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(b, length, d, generator=g, dtype=dtype)
    delta = 0.5 * torch.randn(b, length, d, generator=g, dtype=dtype)
    A = -(0.1 + 3.0 * torch.rand(d, n, generator=g, dtype=dtype))
    B = torch.randn(b, length, n, generator=g, dtype=dtype)
    C = torch.randn(b, length, n, generator=g, dtype=dtype)
    D = torch.randn(d, generator=g, dtype=dtype)
    bias = torch.randn(d, generator=g, dtype=dtype)
    return [t.requires_grad_() for t in (u, delta, A, B, C, D, bias)]


@pytest.mark.parametrize("length", [1, 2, 3, 5, 17, 175])
def test_fast_scan_matches_reference_forward_and_gradients(length):
    args = _scan_inputs(2, length, 24, 16)
    y_ref = selective_scan_ref(*args)
    y_fast = selective_scan_fast(*args)
    torch.testing.assert_close(y_fast, y_ref, rtol=1e-5, atol=1e-5)
    w = torch.randn_like(y_ref)
    g_ref = torch.autograd.grad((y_ref * w).sum(), args)
    g_fast = torch.autograd.grad((y_fast * w).sum(), args)
    names = ["u", "delta", "A", "B", "C", "D", "delta_bias"]
    for name, a, b in zip(names, g_fast, g_ref):
        scale = b.abs().max().item() + 1e-6
        assert (a - b).abs().max().item() <= 2e-5 * scale + 1e-5, name


@pytest.mark.parametrize("chunk", [1, 2, 3, 7, 64])
def test_fast_scan_independent_of_chunk(chunk):
    args = _scan_inputs(3, 23, 8, 4, dtype=torch.float64, seed=1)
    y_ref = selective_scan_ref(*args)
    y = selective_scan_fast(*args, chunk=chunk)
    torch.testing.assert_close(y, y_ref, rtol=1e-12, atol=1e-12)
    g_ref = torch.autograd.grad(y_ref.sum(), args)
    g = torch.autograd.grad(y.sum(), args)
    for a, b in zip(g, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("length", [1, 5, 9])
def test_fast_scan_gradcheck(length):
    args = _scan_inputs(2, length, 3, 2, dtype=torch.float64, seed=2)
    assert torch.autograd.gradcheck(lambda *a: _SelectiveScanFn.apply(*a, True, 4), args)


def test_scan_without_D_and_bias():
    u, delta, A, B, C, _, _ = _scan_inputs(2, 6, 5, 3)
    y_ref = selective_scan_ref(u, delta, A, B, C)
    torch.testing.assert_close(selective_scan_fast(u, delta, A, B, C), y_ref)
    torch.testing.assert_close(selective_scan(u, delta, A, B, C, mode="ref"), y_ref)


MAMBA_SSM_SHAPES = {
    "in_proj.weight": (512, 128),
    "conv1d.weight": (256, 1, 4),
    "conv1d.bias": (256,),
    "x_proj.weight": (40, 256),
    "dt_proj.weight": (256, 8),
    "dt_proj.bias": (256,),
    "A_log": (256, 16),
    "D": (256,),
    "out_proj.weight": (128, 256),
}


def test_mixer_has_mamba_ssm_parameter_names_shapes_and_init():
    torch.manual_seed(0)
    mixer = MambaMixer(128, d_state=16, d_conv=4, expand=2, dt_rank=8)
    shapes = {k: tuple(v.shape) for k, v in mixer.state_dict().items()}
    assert shapes == MAMBA_SSM_SHAPES
    assert sum(p.numel() for p in mixer.parameters()) == 116_736 - 256   # block minus its LN
    torch.testing.assert_close(mixer.A_log, torch.log(torch.arange(1.0, 17.0)).repeat(256, 1))
    torch.testing.assert_close(mixer.D.detach(), torch.ones(256))
    dt = F.softplus(mixer.dt_proj.bias.detach())
    assert dt.min() >= 1e-4 * (1 - 1e-5) and dt.max() <= 0.1 * (1 + 1e-5)
    bound = 8 ** -0.5
    assert mixer.dt_proj.weight.abs().max() <= bound


def test_causal_conv_equals_conv1d():
    torch.manual_seed(0)
    mixer = MambaMixer(16, d_state=4, dt_rank=2)
    x = torch.randn(2, 9, 32)
    ref = mixer.conv1d(x.transpose(1, 2))[..., :9].transpose(1, 2)
    torch.testing.assert_close(mixer.causal_conv(x), ref)


def _mamba_simple_reference(mixer: MambaMixer, hidden):
    """mamba_ssm's slow path (Mamba.forward without the fused kernel), in its (B, D, L) layout."""
    length = hidden.shape[1]
    xz = (mixer.in_proj.weight @ hidden.reshape(-1, hidden.shape[-1]).T)
    xz = xz.reshape(-1, hidden.shape[0], length).permute(1, 0, 2)        # (B, 2D, L)
    x, z = xz.chunk(2, dim=1)
    x = F.silu(mixer.conv1d(x)[..., :length])                             # (B, D, L)
    x_dbl = mixer.x_proj(x.transpose(1, 2).reshape(-1, x.shape[1]))
    dt, B, C = torch.split(x_dbl, [mixer.dt_rank, mixer.d_state, mixer.d_state], dim=-1)
    dt = (mixer.dt_proj.weight @ dt.T).reshape(-1, hidden.shape[0], length).permute(1, 0, 2)
    B = B.reshape(hidden.shape[0], length, -1)
    C = C.reshape(hidden.shape[0], length, -1)
    A = -torch.exp(mixer.A_log)
    dt = F.softplus(dt + mixer.dt_proj.bias[None, :, None])               # (B, D, L)
    h = torch.zeros(hidden.shape[0], x.shape[1], mixer.d_state)
    ys = []
    for t in range(length):
        h = (torch.exp(dt[:, :, t, None] * A) * h
             + (dt[:, :, t] * x[:, :, t])[..., None] * B[:, t, None])
        ys.append((h * C[:, t, None]).sum(-1) + mixer.D * x[:, :, t])
    y = torch.stack(ys, dim=-1) * F.silu(z)                               # (B, D, L)
    return mixer.out_proj(y.transpose(1, 2))


@pytest.mark.parametrize("scan", ["fast", "ref"])
def test_mixer_matches_mamba_simple_structure(scan):
    torch.manual_seed(0)
    mixer = MambaMixer(32, d_state=8, d_conv=4, expand=2, dt_rank=2, scan=scan)
    x = torch.randn(3, 11, 32)
    with torch.no_grad():
        torch.testing.assert_close(mixer(x), _mamba_simple_reference(mixer, x),
                                   rtol=1e-5, atol=1e-5)


def test_block_is_pre_ln_residual_and_runs_under_bf16_autocast():
    torch.manual_seed(0)
    blk = MambaBlock(128, d_state=16, d_conv=4, expand=2, dt_rank=8)
    x = torch.randn(2, 175, 128)
    with torch.no_grad():
        y = blk(x)
        torch.testing.assert_close(y, x + blk.mixer(blk.norm(x)))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y16 = blk(x)
    assert y16.dtype == torch.float32 and torch.isfinite(y16).all()
    rel = (y16 - y).norm() / (y - x).norm()
    assert rel < 0.05
    # gradients flow through the fast scan under autocast too
    with torch.autocast("cpu", dtype=torch.bfloat16):
        blk(x).sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in blk.parameters())
    assert math.isfinite(blk.mixer.A_log.grad.abs().sum().item())


def test_state_dict_moves_to_and_from_mambapy():
    """mambapy's MambaBlock has mamba_ssm's parameters: strict loading both ways, same outputs."""
    mambapy = pytest.importorskip("mambapy.mamba")
    torch.manual_seed(0)
    ours = MambaMixer(128, d_state=16, d_conv=4, expand=2, dt_rank=8)
    theirs = mambapy.MambaBlock(mambapy.MambaConfig(d_model=128, n_layers=1, pscan=False))
    theirs.load_state_dict(ours.state_dict(), strict=True)
    x = torch.randn(2, 37, 128)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), theirs(x), rtol=1e-4, atol=1e-5)
    back = MambaMixer(128, d_state=16, d_conv=4, expand=2, dt_rank=8)
    back.load_state_dict(theirs.state_dict(), strict=True)
