"""MambaH-Fit fidelity: the paper's parameter counts, output ranges, the loss, weights files."""

import math
import os

import numpy as np
import pytest
import torch

from pcnormal.errors import WeightsError
from pcnormal.models import (MambaHFitConfig, build_model, load_weights, mambahfit_loss,
                             paper_param_count, param_count, read_weights_metadata, save_weights)
from pcnormal.models.mambahfit import knn_indices

# Spec 3.2: what a mixer has beyond what thop counts (in_proj 65,536 + dt_proj 2,304 + A_log 4,096
# + D 256), and the true size of one block (LayerNorm 256 + mixer 116,480).
UNCOUNTED_PER_BLOCK = 128 * 512 + (8 * 256 + 256) + 256 * 16 + 256
BLOCK_PARAMS = 116_736
THOP_PER_BLOCK = 44_544


def _patch(b, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(b, n, 3, generator=g) * torch.tensor([1.0, 0.7, 0.05])
    pos = pos[torch.arange(b)[:, None], pos.norm(dim=-1).argsort(dim=1)]   # nearest-first
    pos = pos - pos[:, :1]
    return pos / pos.norm(dim=-1).amax(1)[:, None, None]


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    return {"ours-l": build_model("ours-l"), "ours": build_model("ours")}


def test_presets():
    cfg = build_model("ours-l").cfg
    assert (cfg.fusion, cfg.n_blocks, cfg.patch_size, cfg.knn) == ("max", 6, 700, 16)
    assert (cfg.d_model, cfg.d_state, cfg.d_conv, cfg.expand, cfg.dt_rank) == (128, 16, 4, 2, 8)
    assert cfg.d_inner == 256 and cfg.n_tokens == 175
    assert (cfg.weight_offset, cfg.lambda_init) == (0.01, 0.1)
    cfg = MambaHFitConfig()
    assert (cfg.variant, cfg.fusion, cfg.n_blocks) == ("ours", "ahff", 7)
    with pytest.raises(ValueError):
        MambaHFitConfig(patch_size=702)
    with pytest.raises(ValueError):
        build_model("ours-xl")


def test_paper_param_counts(models):
    assert paper_param_count(models["ours-l"]) == 2_423_232
    assert paper_param_count(models["ours"]) == 6_605_504


def test_true_param_counts_are_consistent_with_the_spec(models):
    assert UNCOUNTED_PER_BLOCK + THOP_PER_BLOCK == BLOCK_PARAMS
    # Ours-L: 2,423,232 + 6 uncounted mixer parts = 2,856,384 (≈2.86 M)
    assert param_count(models["ours-l"]) == 2_423_232 + 6 * UNCOUNTED_PER_BLOCK == 2_856_384
    # Ours: 6,605,504 + 7 uncounted mixer parts + the three AHFF λ scalars = 7,110,851 (≈7.11 M)
    assert param_count(models["ours"]) == 6_605_504 + 7 * UNCOUNTED_PER_BLOCK + 3 == 7_110_851
    for name, m in models.items():
        blocks = m.pssm.blocks
        assert all(param_count(b) == BLOCK_PARAMS for b in blocks)
        assert all(paper_param_count(b) == THOP_PER_BLOCK for b in blocks)
        assert param_count(m.pssm) == len(blocks) * BLOCK_PARAMS + 256      # + final LayerNorm


def test_hsurfnet_part_counts(models):
    """Spec section 2's split of HSurf-Net's 2,155,712 parameters (Ours-L's non-PSSM part)."""
    m = models["ours-l"]
    e = m.encoder
    assert param_count(e.encode_net) == 11_964
    assert param_count(e.conv_1) == 8_064
    assert [param_count(s) for s in (e.shift_1, e.shift_2, e.shift_3)] == [100_032, 429_440,
                                                                           1_185_024]
    assert param_count(e.conv_2) + param_count(e.conv_3) == 164_992
    assert param_count(m.position_code) == 4_416
    assert param_count(m.fitting) == 217_728
    head = param_count(m.head_feat) + param_count(m.weight_head) + param_count(m.normal_head)
    assert head == 34_052
    assert paper_param_count(m) - paper_param_count(m.pssm) == 2_155_712
    # AHFF adds 3E² + 5E counted parameters per layer (E = 256, 512, 1024)
    o = models["ours"].encoder
    for s_l, s_o, E in zip((e.shift_1, e.shift_2, e.shift_3), (o.shift_1, o.shift_2, o.shift_3),
                           (256, 512, 1024)):
        assert paper_param_count(s_o) - paper_param_count(s_l) == 3 * E * E + 5 * E


@pytest.mark.parametrize("variant", ["ours-l", "ours"])
@pytest.mark.parametrize("n", [128, 700])
def test_forward_shapes_unit_normal_and_weight_range(models, variant, n):
    m = models[variant].eval()
    pos = _patch(2, n)
    with torch.no_grad():
        normal, w = m(pos)
    assert normal.shape == (2, 3) and w.shape == (2, n // 4)
    assert normal.dtype == torch.float32 and w.dtype == torch.float32
    torch.testing.assert_close(normal.norm(dim=-1), torch.ones(2))
    c = m.cfg.weight_offset
    assert (w > c).all() and (w < 1 + c).all()


def test_weights_saturate_inside_offset_interval():
    m = build_model("ours-l").eval()
    pos = _patch(2, 32)
    with torch.no_grad():
        for bias, inside in ((-30.0, lambda w: w >= 0.01), (30.0, lambda w: w <= 1.01)):
            m.weight_head.fc.bias.fill_(bias)
            _, w = m(pos)
            assert inside(w).all()


def test_knn_indices_self_first_even_with_duplicates():
    pos = _patch(2, 40)
    pos[:, 5] = pos[:, 6]                                   # an exact duplicate pair
    idx = knn_indices(pos, 17)
    assert (idx[:, :, 0] == torch.arange(40)).all()
    d = torch.cdist(pos, pos)
    ref = d.topk(17, dim=-1, largest=False).values
    got = torch.gather(d, 2, idx)
    torch.testing.assert_close(got[:, :, 1:], ref[:, :, 1:], atol=1e-5, rtol=0)


def test_forward_rejects_bad_patch_size(models):
    with pytest.raises(ValueError):
        models["ours-l"](_patch(2, 30))


def test_loss_matches_hand_computation():
    pos = torch.tensor([[[0.0, 0.0, 0.0], [0.5, 0.0, 0.1], [0.0, 0.4, -0.2], [0.3, 0.3, 0.05],
                         [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.6, 0.6, 0.3], [0.1, 0.9, 0.0]]])
    normal_gt = torch.tensor([[0.0, 0.0, 1.0]])
    a = 0.2
    normal = torch.tensor([[math.sin(a), 0.0, math.cos(a)]])
    weights = torch.tensor([[0.9, 0.5]])                    # M = 2: the first two points
    loss, parts = mambahfit_loss(normal, weights, pos, normal_gt)
    # by hand: d = (0, 0.1); mean d² = 0.005; δ = max(0.0025, 0.3·0.005 + 1e-5) = 0.0025
    l_sin = math.sin(a)
    d2 = [0.0, 0.01]
    delta = max(0.0025, 0.3 * sum(d2) / 2 + 1e-5)
    target = [math.exp(-x / delta) for x in d2]
    l_wt = ((0.9 - target[0]) ** 2 + (0.5 - target[1]) ** 2) / 2
    assert parts["sin"].item() == pytest.approx(l_sin, rel=1e-6)
    assert parts["weight"].item() == pytest.approx(l_wt, rel=1e-6)
    assert parts["sin2"].item() == pytest.approx(l_sin ** 2, rel=1e-6)   # reported, weight 0
    assert loss.item() == pytest.approx(0.1 * l_sin + 1.0 * l_wt, rel=1e-6)
    # the optional squared-sine term (loss_sin2; 0 in the paper's loss)
    loss_sq, _ = mambahfit_loss(normal, weights, pos, normal_gt, w_sin2=0.5)
    assert loss_sq.item() == pytest.approx(0.1 * l_sin + 1.0 * l_wt + 0.5 * l_sin ** 2, rel=1e-6)
    # sign invariance of L_sin, and δ above its floor for a rougher patch
    loss2, parts2 = mambahfit_loss(-normal, weights, pos * 4, normal_gt)
    d2 = [0.0, 0.16]
    delta = 0.3 * sum(d2) / 2 + 1e-5
    assert delta > 0.0025
    l_wt = ((0.9 - 1.0) ** 2 + (0.5 - math.exp(-0.16 / delta)) ** 2) / 2
    assert parts2["sin"].item() == pytest.approx(l_sin, rel=1e-6)
    assert parts2["weight"].item() == pytest.approx(l_wt, rel=1e-6)


@pytest.mark.parametrize("variant", ["ours-l", "ours"])
def test_training_step_gradients_reach_every_parameter(variant):
    torch.manual_seed(0)
    m = build_model(variant).train()
    pos = _patch(4, 64)
    n_gt = torch.nn.functional.normalize(torch.randn(4, 3), dim=-1)
    normal, w = m(pos)
    loss, _ = m.loss(normal, w, pos, n_gt)
    loss.backward()
    missing = [n for n, p in m.named_parameters()
               if p.grad is None or not torch.isfinite(p.grad).all()]
    assert missing == []
    zero = [n for n, p in m.named_parameters() if p.grad.abs().sum() == 0]
    assert zero == []


def test_a_few_adam_steps_reduce_the_loss():
    torch.manual_seed(0)
    m = build_model("ours-l", n_blocks=2).train()
    pos = _patch(8, 32, seed=3)
    n_gt = torch.tensor([[0.0, 0.0, 1.0]]).repeat(8, 1)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    losses = []
    for _ in range(8):
        normal, w = m(pos)
        loss, _ = m.loss(normal, w, pos, n_gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]


@pytest.mark.parametrize("variant", ["ours-l", "ours"])
def test_bf16_autocast_forward_and_backward(models, variant):
    m = models[variant].eval()
    pos = _patch(2, 128, seed=1)
    with torch.no_grad():
        n32, w32 = m(pos)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            n16, w16 = m(pos)
    assert n16.dtype == torch.float32 and w16.dtype == torch.float32
    torch.testing.assert_close(n16.norm(dim=-1), torch.ones(2))
    assert (n16 * n32).sum(-1).abs().min() > 0.98
    assert (w16 - w32).abs().max() < 0.05
    m.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        normal, w = m(pos)
        loss, _ = m.loss(normal, w, pos, torch.tensor([[0.0, 0.0, 1.0]] * 2))
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)
    m.zero_grad(set_to_none=True)
    m.eval()


# ------------------------------------------------------------------------------------------------
# weights files
# ------------------------------------------------------------------------------------------------
def test_save_load_roundtrip(tmp_path, models):
    m = models["ours-l"].eval()
    path = save_weights(m, tmp_path / "w.safetensors", metadata={"steps": 123})
    info = read_weights_metadata(path)
    assert info["variant"] == "ours-l" and info["metadata"] == {"steps": 123}
    assert info["config"]["n_blocks"] == 6
    m2 = load_weights(path, variant="ours-l")
    assert not m2.training and m2.cfg == m.cfg and m2.weights_metadata == {"steps": 123}
    pos = _patch(2, 64)
    with torch.no_grad():
        torch.testing.assert_close(m2(pos)[0], m(pos)[0], rtol=0, atol=0)
    m3 = load_weights(str(path))                           # variant read from the file
    assert m3.cfg.variant == "ours-l"
    mask = os.umask(0o022)
    try:
        p2 = save_weights(m, tmp_path / "w2.safetensors")
    finally:
        os.umask(mask)
    assert p2.stat().st_mode & 0o777 == 0o644              # a normal file, not owner-only


def test_fp16_storage_loads_back_as_fp32(tmp_path, models):
    m = models["ours"].eval()
    p32 = save_weights(m, tmp_path / "w32.safetensors")
    p16 = save_weights(m, tmp_path / "w16.safetensors", dtype=torch.float16)
    assert p16.stat().st_size < 0.55 * p32.stat().st_size
    m16 = load_weights(p16, variant="ours")
    assert all(p.dtype == torch.float32 for p in m16.parameters())
    pos = _patch(2, 64)
    with torch.no_grad():
        assert (m16(pos)[0] * m(pos)[0]).sum(-1).min() > 0.999


def test_overrides_survive_roundtrip(tmp_path):
    m = build_model("ours", patch_size=256, n_blocks=2)
    m2 = load_weights(save_weights(m, tmp_path / "small.safetensors"))
    assert (m2.cfg.patch_size, m2.cfg.n_blocks, m2.cfg.fusion) == (256, 2, "ahff")


def _assert_one_line_weights_error(path, match, **kw):
    with pytest.raises(WeightsError) as err:
        load_weights(path, **kw)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg
    assert match in msg, msg
    return msg


def test_wrong_variant_is_a_one_line_error(tmp_path, models):
    path = save_weights(models["ours-l"], tmp_path / "l.safetensors")
    _assert_one_line_weights_error(path, "'ours-l', not 'ours'", variant="ours")


def test_corrupt_truncated_and_foreign_files(tmp_path, models):
    path = save_weights(models["ours-l"], tmp_path / "l.safetensors")
    data = path.read_bytes()
    trunc = tmp_path / "trunc.safetensors"
    trunc.write_bytes(data[: len(data) // 2])
    _assert_one_line_weights_error(trunc, "truncated")
    tiny = tmp_path / "tiny.safetensors"
    tiny.write_bytes(data[:5])
    _assert_one_line_weights_error(tiny, "not a safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 4 + np.random.default_rng(0).bytes(1000))
    _assert_one_line_weights_error(junk, "safetensors")
    text = tmp_path / "model.pt"
    text.write_text("hello world, this is not a weights file at all")
    _assert_one_line_weights_error(text, "not a safetensors")
    from safetensors.torch import save_file
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(foreign))
    _assert_one_line_weights_error(foreign, "not a pcnormal")
    _assert_one_line_weights_error(tmp_path / "missing.safetensors", "not found")


def test_tensor_mismatch_is_a_one_line_error(tmp_path, models):
    from safetensors.torch import load_file, save_file
    path = save_weights(models["ours-l"], tmp_path / "l.safetensors")
    from safetensors import safe_open
    with safe_open(str(path), "pt") as fh:
        meta = fh.metadata()
    state = load_file(str(path))
    state["normal_head.fc.weight"] = torch.zeros(4, 128)
    bad = tmp_path / "shape.safetensors"
    save_file(state, str(bad), metadata=meta)
    _assert_one_line_weights_error(bad, "normal_head.fc.weight")
    del state["normal_head.fc.weight"]
    save_file(state, str(bad), metadata=meta)
    _assert_one_line_weights_error(bad, "missing")


def test_unknown_config_field_says_the_file_is_newer(tmp_path, models):
    """A file whose config has a field this pcnormal lacks (as a newer pcnormal writes) is refused
    with a message that names the field and says to upgrade."""
    import json
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file
    path = save_weights(models["ours-l"], tmp_path / "l.safetensors")
    with safe_open(str(path), "pt") as fh:
        meta = fh.metadata()
    meta["config"] = json.dumps({**json.loads(meta["config"]), "loss_future": 1.0})
    newer = tmp_path / "newer.safetensors"
    save_file(load_file(str(path)), str(newer), metadata=meta)
    msg = _assert_one_line_weights_error(newer, "unknown config fields: loss_future")
    assert "upgrade pcnormal" in msg


def test_reference_scan_gives_the_same_network_output(models):
    m = models["ours"].eval()
    ref = build_model("ours", scan="ref").eval()
    ref.load_state_dict(m.state_dict())
    pos = _patch(2, 64, seed=5)
    with torch.no_grad():
        torch.testing.assert_close(ref(pos), m(pos), rtol=1e-5, atol=1e-5)
