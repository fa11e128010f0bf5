"""The fast CPU path (pcnormal.fastpath, pcnormal.models.kernels) against the plain model."""

import contextlib
import copy
import io
import logging
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pcnormal import fastpath
from pcnormal.data.evaluate import angle_errors
from pcnormal.estimators.inference import cpu_has_bf16
from pcnormal.models import build_model, kernels, load_weights
from pcnormal.models.mamba import selective_scan_cpp, selective_scan_ref
from pcnormal.models.mambahfit import knn_indices
from pcnormal.neighbours import build_tree
from pcnormal.estimators.patches import extract_patches

WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "mambahfit-ours-l.safetensors"
needs_kernels = pytest.mark.skipif(not kernels.available(),
                                   reason=f"C++ kernels unavailable: {kernels.build_error()}")


def _cloud(n=3000, seed=0):
    """An analytic surface: a noisy torus (curvature of both signs), unit-ish scale."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    R, r = 1.0, 0.4
    pts = np.stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u),
                    r * np.sin(v)], 1)
    return pts + rng.normal(scale=0.004, size=pts.shape)


def _patches(n_patch, q=64, seed=0):
    pts = _cloud(seed=seed)
    idx = np.random.default_rng(seed + 1).choice(len(pts), q, replace=False)
    return torch.from_numpy(extract_patches(pts, build_tree(pts), idx, patch_size=n_patch).pos)


def _calibrated(variant, n_patch, seed=0, q=16, **kw):
    """Random init + BN statistics from train-mode forwards on real patches (non-degenerate)."""
    torch.manual_seed(seed)
    m = build_model(variant, patch_size=n_patch, **kw)
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm1d):
            mod.momentum = None
    m.train()
    with torch.no_grad():
        for s in range(2):
            m(_patches(n_patch, q=q, seed=10 + s))
    return m.eval()


def _angles(a, b):
    return angle_errors(a.detach().numpy(), b.detach().numpy())


# ------------------------------------------------------------------------------------------------
# kernels
# ------------------------------------------------------------------------------------------------
def test_kernel_build_is_named_for_the_instruction_set():
    """-march=native binaries must not be shared between CPUs through one cache folder."""
    here = kernels.extension_name()
    assert here == kernels.extension_name() and here.startswith("pcnormal_cpu_kernels_")
    avx2 = kernels.extension_name("x86_64|avx avx2 fma sse4_2")
    avx512 = kernels.extension_name("x86_64|avx avx2 avx512f fma sse4_2")
    assert avx2 != avx512
    assert kernels.extension_name("x86_64|avx avx2 avx512f fma sse4_2") == avx512


def test_a_lock_left_by_a_killed_build_is_removed(tmp_path):
    """torch waits forever on a build lock; one that no process holds open is stale."""
    lock = tmp_path / "lock"
    assert kernels.clear_stale_lock(lock) is False  # nothing to remove
    lock.touch()
    assert kernels.clear_stale_lock(lock, settle_s=0.0) is True
    assert not lock.exists()


def test_a_lock_held_by_a_live_build_is_kept(tmp_path):
    lock = tmp_path / "lock"
    fd = os.open(lock, os.O_CREAT | os.O_EXCL)  # what torch's FileBaton does while building
    try:
        if not Path("/proc/self/fd").is_dir():
            pytest.skip("open files cannot be listed here")
        assert kernels.clear_stale_lock(lock, settle_s=0.0) is False
        assert lock.exists()
    finally:
        os.close(fd)
    assert kernels.clear_stale_lock(lock, settle_s=0.0) is True


def test_another_users_lock_is_judged_by_its_age(tmp_path):
    """Their open files cannot be seen, so only an old lock of theirs counts as stale."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip("needs root to give the lock to another user")
    lock = tmp_path / "lock"
    lock.touch()
    os.chown(lock, os.getuid() + 4321, -1)
    assert kernels.clear_stale_lock(lock, settle_s=0.0) is False and lock.exists()
    assert kernels.clear_stale_lock(lock, max_age_s=0.0, settle_s=0.0) is True


def test_the_stale_lock_check_looks_where_torch_builds(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    name = kernels.extension_name()
    (tmp_path / name).mkdir()
    (tmp_path / name / "lock").touch()
    kernels._clear_stale_build_lock(name)
    assert not (tmp_path / name / "lock").exists()


@needs_kernels
def test_cpp_knn_matches_torch_knn_and_puts_self_first():
    pos = _patches(128, q=4)
    pos[:, 7] = pos[:, 9]                                  # a duplicate pair
    a = kernels.knn(pos, 17)
    b = knn_indices(pos, 17)
    assert (a[:, :, 0] == torch.arange(128)).all()
    d = torch.cdist(pos.double(), pos.double())
    da = torch.gather(d, 2, a)[:, :, 1:]
    db = torch.gather(d, 2, b)[:, :, 1:]
    torch.testing.assert_close(da, db, atol=1e-6, rtol=0)
    assert (da[:, :, 1:] >= da[:, :, :-1]).all()           # nearest first


@needs_kernels
@pytest.mark.parametrize("length", [1, 7, 64])
def test_cpp_scan_matches_reference_forward_and_gradients(length):
    torch.manual_seed(length)
    b, d, n = 3, 32, 16
    u = torch.randn(b, length, d, requires_grad=True)
    delta = (0.5 * torch.randn(b, length, d)).requires_grad_()
    A = (-torch.exp(torch.randn(d, n))).requires_grad_()
    Bm = torch.randn(b, length, n, requires_grad=True)
    Cm = torch.randn(b, length, n, requires_grad=True)
    D = torch.randn(d, requires_grad=True)
    bias = torch.randn(d, requires_grad=True)
    args = (u, delta, A, Bm, Cm, D, bias)
    y0 = selective_scan_ref(*args, delta_softplus=True)
    y1 = selective_scan_cpp(*args, delta_softplus=True)
    torch.testing.assert_close(y1, y0, rtol=1e-5, atol=1e-5)
    g = torch.randn_like(y0)
    g0 = torch.autograd.grad(y0, args, g)
    g1 = torch.autograd.grad(y1, args, g)
    for a, r in zip(g1, g0):
        torch.testing.assert_close(a, r, rtol=1e-4, atol=1e-4 * float(r.abs().max()))


@needs_kernels
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("relu", [False, True])
@pytest.mark.parametrize("shape", [(301, 12), (64, 128)])
def test_bn_train_kernel_matches_batch_norm(dtype, relu, shape):
    torch.manual_seed(0)
    x = (3 * torch.randn(*shape) + 1).to(dtype).requires_grad_()
    bn0 = torch.nn.BatchNorm1d(shape[1])
    with torch.no_grad():
        bn0.weight.uniform_(0.5, 1.5)
        bn0.bias.uniform_(-0.5, 0.5)
    bn1 = copy.deepcopy(bn0)
    y0 = bn0(x.float())
    y0 = F.relu(y0) if relu else y0
    y1 = kernels.bn_train(x, bn1, relu)
    assert y1.dtype == dtype
    tol = dict(rtol=2e-2, atol=2e-2) if dtype == torch.bfloat16 else dict(rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(y1.float(), y0, **tol)
    g = torch.randn_like(y0)
    g0 = torch.autograd.grad(y0, (x, bn0.weight, bn0.bias), g)
    g1 = torch.autograd.grad(y1, (x, bn1.weight, bn1.bias), g.to(dtype))
    for a, r in zip(g1, g0):
        scale = float(r.abs().max())
        torch.testing.assert_close(a.float(), r.float(), rtol=0,
                                   atol=(2e-2 if dtype == torch.bfloat16 else 1e-4) * scale)
    torch.testing.assert_close(bn1.running_mean, bn0.running_mean, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(bn1.running_var, bn0.running_var, rtol=1e-4, atol=1e-5)
    assert int(bn1.num_batches_tracked) == int(bn0.num_batches_tracked) == 1


# ------------------------------------------------------------------------------------------------
# the restructured forward
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["ours-l", "ours"])
@pytest.mark.parametrize("use_kernels", [True, False])
def test_fast_forward_equals_model_in_eval_fp32(variant, use_kernels):
    if use_kernels and not kernels.available():
        pytest.skip("C++ kernels unavailable")
    m = _calibrated(variant, 128, n_blocks=2)
    pos = _patches(128, q=6, seed=4)
    with torch.no_grad():
        n0, w0 = m(pos)
        n1, w1 = fastpath.FastMambaHFit(m, use_kernels=use_kernels)(pos)
        fused = fastpath.optimize_for_inference(m, use_kernels=use_kernels)
        fused.fit_chunk = 4                                 # chunked fitting stack: 4 + 2
        n2, w2 = fused(pos)
    for n, w in ((n1, w1), (n2, w2)):
        torch.testing.assert_close(n, n0, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(w, w0, rtol=1e-4, atol=1e-4)


def test_optimize_for_inference_leaves_the_model_and_its_state_dict_alone():
    m = _calibrated("ours-l", 64, n_blocks=1)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    fused = fastpath.optimize_for_inference(m)
    after = m.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert fused.net is not m and not fused.training
    # the parameter names of the folded copy are the model's (nothing added or renamed)
    names = {k for k in fused.net.state_dict()}
    assert names == set(before)


@pytest.mark.parametrize("variant", ["ours-l", "ours"])
def test_fast_training_forward_loss_and_gradients_match_the_model(variant):
    m0 = _calibrated(variant, 64, n_blocks=2).train()
    pos = _patches(64, q=8, seed=5)
    gt = F.normalize(torch.randn(8, 3, generator=torch.Generator().manual_seed(1)), dim=-1)
    ma, mb = copy.deepcopy(m0), copy.deepcopy(m0)
    na, wa = ma(pos)
    la, _ = ma.loss(na, wa, pos, gt)
    la.backward()
    nb, wb = fastpath.FastMambaHFit(mb)(pos)
    lb, _ = mb.loss(nb, wb, pos, gt)
    lb.backward()
    assert abs(la.item() - lb.item()) < 1e-4 * abs(la.item())
    ga = torch.cat([p.grad.flatten() for p in ma.parameters()])
    gb = torch.cat([p.grad.flatten() for p in mb.parameters()])
    assert F.cosine_similarity(ga, gb, dim=0) > 0.999
    sa, sb = ma.state_dict(), mb.state_dict()            # running stats updated the same way
    for k in sa:
        torch.testing.assert_close(sb[k].float(), sa[k].float(), rtol=1e-3, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# accuracy guard
# ------------------------------------------------------------------------------------------------
def _within_guard(ang):
    return ang.mean() <= 0.1 and np.percentile(ang, 99) <= 1.0


def test_accuracy_guard_default_fast_path_vs_fp32_reference():
    """Fast path (precision="auto") within mean 0.1°, p99 1° of the plain fp32 reference (eager,
    sequential scan) on patches of an analytic cloud. This random-init model fails "auto"'s check
    of "fast" (bf16 is ~1° off on it): on bf16 CPUs the function falls back to "mixed"."""
    m = _calibrated("ours-l", 700, q=12)
    pos = _patches(700, q=24, seed=2)
    ref = fastpath.reference_model(m)
    with torch.no_grad():
        nref = ref(pos)[0]
    fn = fastpath.make_inference_fn(m, precision="auto", compile=False)
    ang = _angles(fn(pos), nref)
    assert _within_guard(ang), (ang.mean(), ang.max())
    if cpu_has_bf16():
        chk = fn.precision_check
        assert fn.precision == "mixed" and chk["chosen"] == "mixed", chk
        assert chk["mean_deg"] > fastpath.CHECK_MEAN_DEG
        assert chk["patches"] == min(len(pos), fastpath.CHECK_PATCHES)
        fn(pos[:3])
        assert fn.precision_check is chk and fn.precision == "mixed"    # checked once
    else:
        assert fn.precision == "fp32" and fn.precision_check is None
    fn32 = fastpath.make_inference_fn(m, precision="fp32", compile=False)
    ang32 = _angles(fn32(pos), nref)
    assert ang32.max() < 0.01
    fm = fastpath.make_inference_fn(m, precision="mixed", compile=False)
    fm(pos[:2])
    assert fm.precision == "mixed" and fm.precision_check is None       # never checked


@pytest.mark.parametrize("weights", [WEIGHTS, WEIGHTS.with_name("mambahfit-ours.safetensors")],
                         ids=["ours-l", "ours"])
def test_fast_precision_with_trained_weights_and_auto_keeps_it(weights):
    """With the shipped trained weights "fast" is within the guard and "auto" keeps it."""
    if not weights.exists():
        pytest.skip(f"{weights.name} is not shipped")
    m = load_weights(weights)
    pos = _patches(m.cfg.patch_size, q=16, seed=2)                      # the N it is used at
    with torch.no_grad():
        nref = fastpath.reference_model(m)(pos)[0]
    fast = fastpath.make_inference_fn(m, precision="fast", compile=False)
    ang = _angles(fast(pos), nref)
    assert _within_guard(ang), (ang.mean(), ang.max())
    assert fast.precision == "fast" and fast.precision_check is None    # explicit: unchecked
    auto = fastpath.make_inference_fn(m, precision="auto", compile=False)
    ang_auto = _angles(auto(pos), nref)
    assert _within_guard(ang_auto)
    if cpu_has_bf16():
        chk = auto.precision_check
        assert auto.precision == "fast" and chk["chosen"] == "fast", chk
        assert chk["mean_deg"] <= fastpath.CHECK_MEAN_DEG and chk["max_deg"] <= 1.0
        np.testing.assert_allclose(ang_auto, ang, atol=1e-4)            # the same computation
    fn32 = fastpath.make_inference_fn(m, precision="fp32", compile=False)
    assert _angles(fn32(pos), nref).max() < 0.01


@pytest.mark.skipif(not cpu_has_bf16(), reason="auto checks 'fast' only on bf16 hardware")
@pytest.mark.parametrize("trained", [False, True], ids=["fails", "passes"])
def test_auto_compiles_only_the_precision_its_check_chose(monkeypatch, trained):
    """"auto"'s check runs eagerly, so that a graph is compiled once, for the precision chosen
    (the random-init model fails the check, the shipped weights pass it). ``_compile`` is
    replaced by one that counts and returns the eager module: no minute-long compile here."""
    from pcnormal.fastpath import runner

    if trained and not WEIGHTS.exists():
        pytest.skip(f"{WEIGHTS.name} is not shipped")
    compiled = []
    monkeypatch.setattr(runner, "_compile", lambda net: compiled.append(
        (net.op_precision, net.part_precision)) or net)
    m = load_weights(WEIGHTS) if trained else _calibrated("ours-l", 700, q=12)
    pos = _patches(m.cfg.patch_size, q=fastpath.CHECK_PATCHES + 8, seed=2)
    fn = fastpath.make_inference_fn(m, precision="auto", compile=True)
    out = fn(pos)
    chosen = "fast" if trained else "mixed"
    assert fn.precision == chosen and fn.precision_check["chosen"] == chosen
    assert fn.compiled and len(compiled) == 1                  # one graph, after the check
    want = (fastpath.FAST_OPS, None) if trained else (None, fastpath.MIXED_PARTS)
    assert compiled[0] == want
    eager = fastpath.make_inference_fn(m, precision=chosen, compile=False)
    torch.testing.assert_close(out, eager(pos), rtol=0, atol=1e-5)


def test_inference_fn_shared_across_threads_gives_the_serial_results():
    """Two threads calling one function at once (pcnormal.estimate shares its cached model's
    function) get what serial calls get, though the first call runs "auto"'s check and may switch
    the shared function's precision while the other waits."""
    import threading

    m = _calibrated("ours-l", 128, q=12)
    pos = _patches(128, q=fastpath.CHECK_PATCHES + 8, seed=4)
    serial = fastpath.make_inference_fn(m, precision="auto", compile=False)
    want = [serial(pos), serial(pos)]
    torch.testing.assert_close(want[0], want[1], rtol=0, atol=0)
    shared = fastpath.make_inference_fn(m, precision="auto", compile=False)
    checks = []
    check = shared._check_fast
    shared._check_fast = lambda x: checks.append(1) or check(x)
    got = [None, None]
    start = threading.Barrier(2)

    def call(i):
        start.wait()
        got[i] = shared(pos)

    threads = [threading.Thread(target=call, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert shared.precision == serial.precision
    if cpu_has_bf16():                                   # the check runs once, undisturbed
        assert len(checks) == 1 and shared.precision_check == serial.precision_check
    for out in got:
        torch.testing.assert_close(out, want[0], rtol=0, atol=0)


def test_precision_resolution():
    cpu = torch.device("cpu")
    from pcnormal.estimators.inference import cpu_has_bf16

    hw = cpu_has_bf16()
    assert fastpath.resolve_fast_precision("auto", cpu) == ("fast" if hw else "fp32")  # checked
    assert fastpath.resolve_fast_precision("auto", cpu, "training") == ("bf16" if hw else "fp32")
    assert fastpath.resolve_fast_precision("bf16", cpu) == "bf16"
    assert fastpath.resolve_fast_precision("fast", cpu) == "fast"
    from pcnormal.errors import PcnormalError

    with pytest.raises(PcnormalError):
        fastpath.resolve_fast_precision("fp8", cpu)


# ------------------------------------------------------------------------------------------------
# inference function and training step
# ------------------------------------------------------------------------------------------------
def test_inference_fn_pads_partial_micro_batches_and_falls_back_silently(monkeypatch):
    m = _calibrated("ours-l", 64, n_blocks=1)
    pos = _patches(64, q=11, seed=3)
    with torch.no_grad():
        ref = m(pos)[0]

    def broken(fn, **kw):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(fastpath.runner, "_compile", broken)     # where InferenceFn looks it up
    out_buf, err_buf = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out_buf), contextlib.redirect_stderr(err_buf):
        fn = fastpath.make_inference_fn(m, precision="fp32", compile=True, micro_batch=4)
        out = fn(pos)
    assert out_buf.getvalue() == ""
    assert out.shape == (11, 3) and not fn.compiled and "no compiler" in fn.fallback_reason
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)


@pytest.mark.skipif(os.environ.get("PCNORMAL_SKIP_COMPILE_TESTS") == "1", reason="disabled")
def test_inference_fn_compiles_a_small_model():
    m = _calibrated("ours-l", 32, n_blocks=1)
    pos = _patches(32, q=5, seed=6)
    with torch.no_grad():
        ref = m(pos)[0]
    fn = fastpath.make_inference_fn(m, precision="fp32", compile=True, micro_batch=4)
    out = fn(pos)
    assert out.shape == (5, 3)
    if fn.compiled:                                        # a machine without a compiler: eager
        assert fn.fallback_reason is None
    torch.testing.assert_close(out, ref, rtol=1e-3, atol=1e-3)


def test_train_step_reduces_the_loss_and_skips_non_finite_batches():
    torch.manual_seed(0)
    m = build_model("ours-l", patch_size=32, n_blocks=1)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    step = fastpath.make_train_step(m, opt, precision="fp32", compile=False)
    pos = _patches(32, q=8, seed=3)
    gt = torch.tensor([[0.0, 0.0, 1.0]]).repeat(8, 1)
    losses = []
    for _ in range(8):
        loss, parts = step(pos.numpy(), gt.numpy())
        losses.append(loss)
        assert (set(parts) == {"sin", "sin2", "weight"}
                and all(isinstance(v, float) for v in parts.values()))
    assert m.training and losses[-1] < 0.7 * losses[0]
    before = {k: v.clone() for k, v in m.state_dict().items()}
    bad = pos.clone()
    bad[0, 3, 0] = float("nan")
    assert step(bad, gt) == (None, {})
    assert all(torch.equal(before[k], v) for k, v in m.state_dict().items()
               if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))


# ------------------------------------------------------------------------------------------------
# compiled artefacts: the cache folder and the notice before a cold compile
# ------------------------------------------------------------------------------------------------
def test_compiles_and_kernel_builds_are_cached_in_the_user_cache_folder(tmp_path, monkeypatch):
    from pcnormal.fastpath import compiling

    monkeypatch.setenv("PCNORMAL_CACHE_DIR", str(tmp_path / "pc"))
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.delenv("TORCH_EXTENSIONS_DIR", raising=False)
    assert compiling.use_cache_folder() == tmp_path / "pc" / "inductor"
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "pc" / "inductor")
    build = kernels.build_directory("pcnormal_cpu_kernels_x")
    assert build.parent.parent == (tmp_path / "pc" / "torch_extensions").resolve()
    assert build.name == "pcnormal_cpu_kernels_x" and torch.__version__ in build.parent.name
    # one build folder per environment: another torch folder's build command differs, and ninja
    # rebuilt whenever two environments took turns in one folder
    assert kernels.build_directory("pcnormal_cpu_kernels_x") == build
    monkeypatch.setattr(torch, "__file__", str(tmp_path / "other-venv" / "torch" / "__init__.py"))
    other = kernels.build_directory("pcnormal_cpu_kernels_x")
    assert other != build and other.parent.parent == build.parent.parent
    # and the same folder through a link to the cache (the suite links the user's): the build's
    # command names the source by its path, and another path rebuilt the kernels
    (tmp_path / "link").symlink_to(tmp_path / "pc", target_is_directory=True)
    monkeypatch.setenv("PCNORMAL_CACHE_DIR", str(tmp_path / "link"))
    assert kernels.build_directory("pcnormal_cpu_kernels_x") == other
    monkeypatch.setenv("PCNORMAL_CACHE_DIR", str(tmp_path / "pc"))
    # torch's default, set by torch._dynamo's import: ours instead, unless the user had set it
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())
    monkeypatch.setattr(compiling, "_USER_INDUCTOR_DIR", None)
    assert compiling.use_cache_folder() == tmp_path / "pc" / "inductor"
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())
    monkeypatch.setattr(compiling, "_USER_INDUCTOR_DIR", default_cache_dir())
    assert compiling.use_cache_folder() == Path(default_cache_dir())
    # folders the user chose are kept
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "ext"))
    assert compiling.use_cache_folder() == tmp_path / "mine"
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "mine")
    assert kernels.build_directory("k") == tmp_path / "ext" / "k"


def test_a_new_environment_removes_the_builds_of_environments_that_are_gone(tmp_path):
    root = tmp_path / "torch_extensions"
    gone, alive, legacy, busy = (root / n for n in ("py311_a", "py311_b", "py311", "py311_c"))
    for folder, torch_folder in ((gone, tmp_path / "deleted-venv"), (alive, tmp_path),
                                 (busy, tmp_path / "deleted-too"), (legacy, None)):
        (folder / "pcnormal_cpu_kernels_x").mkdir(parents=True)
        (folder / "pcnormal_cpu_kernels_x" / "x.so").write_bytes(b"\0" * 64)
        if torch_folder is not None:
            (folder / kernels.ENVIRONMENT_RECORD).write_text(f"{torch_folder}\n/usr/include\n")
    with open(busy / "pcnormal_cpu_kernels_x" / "lock", "w"):     # a build holds it open
        mine = root / "py311_new"
        (mine / "pcnormal_cpu_kernels_x").mkdir(parents=True)
        kernels.record_environment(mine)
        assert sorted(p.name for p in root.iterdir()) == ["py311", "py311_b", "py311_c",
                                                          "py311_new"]
    record = (mine / kernels.ENVIRONMENT_RECORD).read_text().splitlines()
    assert record[0] == os.path.abspath(os.path.dirname(torch.__file__))
    kernels.record_environment(mine)             # recorded already: nothing else is looked at
    assert (busy / "pcnormal_cpu_kernels_x" / "x.so").exists()
    (mine / kernels.ENVIRONMENT_RECORD).unlink()
    kernels.record_environment(mine)             # the lock is no longer held: now it goes
    assert sorted(p.name for p in root.iterdir()) == ["py311", "py311_b", "py311_new"]


def _compile_notices(caplog):
    from pcnormal.fastpath import compiling

    return [r for r in caplog.records if r.name == compiling.__name__
            and r.getMessage() == compiling.NETWORK_NOTICE]


def test_a_cold_compile_is_announced_once_and_a_warm_one_not(tmp_path, monkeypatch, caplog):
    """The notice comes before the first compile of a graph the inductor folder has not seen, at
    WARNING on a ``pcnormal.`` logger (the CLI prints those unless --quiet); once compiled, the
    same model, precision and shape are marked there and a new process says nothing."""
    from pcnormal.fastpath import compiling

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    compiled = []
    monkeypatch.setattr(fastpath.runner, "_compile", lambda fn, **kw: compiled.append(1) or fn)
    monkeypatch.setattr(compiling, "_said", set())
    m = _calibrated("ours-l", 32, n_blocks=1)
    pos = _patches(32, q=5, seed=6)
    caplog.set_level(logging.WARNING, logger="pcnormal")
    fn = fastpath.make_inference_fn(m, precision="fp32", compile=True, micro_batch=4)
    out = fn(pos)
    assert fn.compiled and compiled and out.shape == (5, 3)
    notes = _compile_notices(caplog)
    assert len(notes) == 1 and notes[0].levelno == logging.WARNING
    assert notes[0].name.startswith("pcnormal.")
    marks = list((tmp_path / "inductor" / compiling._MARKS).iterdir())
    assert len(marks) == 1                                  # one graph: (4, 32, 3), fp32
    fn(pos)
    assert len(_compile_notices(caplog)) == 1
    # "a new process" (nothing said yet) with the same model: the graph is marked, so no notice
    monkeypatch.setattr(compiling, "_said", set())
    fastpath.make_inference_fn(m, precision="fp32", compile=True, micro_batch=4)(pos)
    assert len(_compile_notices(caplog)) == 1
    # other weights of the same configuration: the same graph (weights are its inputs), quiet
    monkeypatch.setattr(compiling, "_said", set())
    m2 = copy.deepcopy(m)
    with torch.no_grad():
        next(m2.parameters()).add_(0.01)
    fastpath.make_inference_fn(m2, precision="fp32", compile=True, micro_batch=4)(pos)
    assert len(_compile_notices(caplog)) == 1
    # another precision or shape: another graph, announced (in a new process: once per process)
    monkeypatch.setattr(compiling, "_said", set())
    fastpath.make_inference_fn(m2, precision="fp32", compile=True, micro_batch=3)(pos)
    assert len(_compile_notices(caplog)) == 2
    assert len(list((tmp_path / "inductor" / compiling._MARKS).iterdir())) == 2
    # eager (compile=False): nothing to announce
    monkeypatch.setattr(compiling, "_said", set())
    fastpath.make_inference_fn(m, precision="fp32", compile=False, micro_batch=5)(pos)
    assert len(_compile_notices(caplog)) == 2


def test_the_notice_reaches_stderr_through_the_cli_and_not_with_quiet():
    """The CLI's --quiet (pcnormal.cli.options.quiet) routes the ``pcnormal`` logger's warnings:
    one line on stderr, none with -q."""
    import click
    from click.testing import CliRunner

    from pcnormal.cli import options
    from pcnormal.fastpath import compiling

    @click.command()
    @options.quiet
    def cmd(quiet):
        compiling._said.discard(compiling.NETWORK_NOTICE)
        compiling.notice(compiling.NETWORK_NOTICE)

    loud = CliRunner().invoke(cmd, [])
    assert loud.exit_code == 0
    lines = [x for x in loud.stderr.splitlines() if "compiling the MambaH-Fit network" in x]
    assert len(lines) == 1 and lines[0].startswith("pcnormal: ")
    quiet = CliRunner().invoke(cmd, ["-q"])
    assert quiet.exit_code == 0 and "compiling" not in quiet.stderr + quiet.stdout


def test_a_kernel_build_is_foreseen_from_its_folder(tmp_path, monkeypatch):
    from pcnormal.fastpath import compiling

    monkeypatch.setattr(kernels, "_tried", False)
    monkeypatch.delenv("PCNORMAL_NO_CPP_KERNELS", raising=False)
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    assert compiling.kernels_will_build()                   # no build in the folder
    name = kernels.extension_name()
    (tmp_path / name).mkdir()
    (tmp_path / name / f"{name}.so").touch()
    assert not compiling.kernels_will_build()               # built before
    (tmp_path / name / f"{name}.so").unlink()
    monkeypatch.setattr(kernels, "_tried", True)
    assert not compiling.kernels_will_build()               # this process tried already
