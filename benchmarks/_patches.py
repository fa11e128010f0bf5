"""Synthetic MambaH-Fit input patches for the benchmarks
(shared by speed.py and train_parts_ab.py)."""
import torch


def synthetic_patches(b: int, n: int, seed: int = 0) -> torch.Tensor:
    """Curved, noisy surface patches in a PCA-like frame, nearest-first, query at the origin."""
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(b, 4 * n, 2, generator=g) * 2 - 1
    k = (torch.rand(b, 1, 2, generator=g) - 0.5) * 2
    z = 0.5 * (k[..., :1] * uv[..., :1] ** 2 + k[..., 1:] * uv[..., 1:] ** 2)
    p = torch.cat([uv, z], -1) + 0.01 * torch.randn(b, 4 * n, 3, generator=g)
    p = p - p[:, :1]
    d = p.norm(dim=-1)
    idx = d.argsort(1)[:, :n]
    p = torch.gather(p, 1, idx[..., None].expand(-1, -1, 3))
    return (p / p.norm(dim=-1).amax(1)[:, None, None]).contiguous()
