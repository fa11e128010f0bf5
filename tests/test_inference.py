"""Running MambaH-Fit over whole clouds."""

import numpy as np
import pytest
import torch

import importlib

from pcnormal.errors import PcnormalError
from pcnormal.estimators.inference import (cpu_has_bf16, mambahfit_normals, resolve_device,
                                           resolve_precision)
from pcnormal.models import build_model, load_weights, save_weights
from pcnormal.neighbours import build_tree
from pcnormal.estimators.patches import extract_patches, to_world
from pcnormal.data.synthetic import sphere

est = importlib.import_module("pcnormal.estimate")   # the module (the package exports the function)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model("ours-l", patch_size=64, n_blocks=2).eval()


def test_end_to_end_small_cloud(model, tmp_path):
    pts = sphere(200)[0]
    calls = []
    normals = mambahfit_normals(pts, model, batch_size=64, device="cpu", precision="fp32",
                                progress=calls.append)
    assert normals.shape == (200, 3) and normals.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    assert calls == [64, 64, 64, 8]
    # equal to running the pieces by hand
    p = extract_patches(pts, build_tree(pts), np.arange(200), patch_size=64)
    with torch.no_grad():
        n, _ = model(torch.from_numpy(p.pos))
    ref = to_world(n.numpy(), p.rot)
    np.testing.assert_allclose(normals, ref / np.linalg.norm(ref, axis=1, keepdims=True),
                               atol=1e-5)
    # batching does not change the result (eval mode), nor does a reused index
    again = mambahfit_normals(pts, model, batch_size=100, index=build_tree(pts), device="cpu",
                              precision="fp32")
    np.testing.assert_allclose(again, normals, atol=1e-5)
    # through a weights file
    net = load_weights(save_weights(model, tmp_path / "m.safetensors"), variant="ours-l")
    np.testing.assert_allclose(mambahfit_normals(pts, net, device="cpu", precision="fp32"),
                               normals, atol=1e-6)


def test_query_subset_and_patch_size_override(model):
    pts = sphere(300, seed=1)[0]
    q = np.array([5, 0, 299, 5])
    sub = mambahfit_normals(pts, model, query_idx=q, device="cpu", precision="fp32")
    full = mambahfit_normals(pts, model, device="cpu", precision="fp32")
    np.testing.assert_allclose(sub, full[q], atol=1e-6)
    small = mambahfit_normals(pts, model, query_idx=q, patch_size=32, device="cpu")
    assert small.shape == (4, 3) and np.isfinite(small).all()
    assert mambahfit_normals(pts, model, query_idx=np.array([], dtype=int)).shape == (0, 3)


def test_views_average_flipped_frames(model):
    from pcnormal.estimators.inference import average_views
    from pcnormal.estimators.patches import FRAME_FLIPS, flip_frames

    pts = sphere(300, seed=2)[0]
    q = np.arange(0, 300, 7)
    one = mambahfit_normals(pts, model, query_idx=q, device="cpu", precision="fp32")
    np.testing.assert_allclose(mambahfit_normals(pts, model, query_idx=q, device="cpu",
                                                 precision="fp32", views=1), one, atol=0)
    four = mambahfit_normals(pts, model, query_idx=q, device="cpu", precision="fp32", views=4)
    np.testing.assert_allclose(np.linalg.norm(four, axis=1), 1.0, atol=1e-12)
    # by hand: each view's prediction mapped back to the frame, signed to agree, summed
    p = extract_patches(pts, build_tree(pts), q, patch_size=64)
    preds = []
    for signs in FRAME_FLIPS:
        with torch.no_grad():
            n, _ = model(torch.from_numpy(flip_frames(p.pos, signs)[0]))
        preds.append(n.numpy().astype(np.float64) * signs)
    unit = [x / np.linalg.norm(x, axis=1, keepdims=True) for x in preds]
    ref = sum(u * np.sign(np.sum(u * unit[0], axis=1, keepdims=True)) for u in unit)
    ref = to_world(ref, p.rot)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(four, ref, atol=1e-5)
    assert np.abs(np.sum(four * one, axis=1)).min() < 1 - 1e-6   # the views did change it
    # unoriented: a view whose sign is opposite still adds up
    u = np.array([[0.0, 0.0, 1.0]])
    v = np.array([[0.0, 0.6, -0.8]])
    np.testing.assert_allclose(average_views(np.stack([u, -u, 2 * u])), 3 * u)
    np.testing.assert_allclose(average_views(np.stack([u, v])), u + (-v))
    with pytest.raises(PcnormalError, match="views"):
        mambahfit_normals(pts, model, query_idx=q, views=5)
    with pytest.raises(PcnormalError, match="views"):
        est.estimate(pts, method="pca", views=2)


def test_cloud_smaller_than_patch(model):
    pts = sphere(20, seed=2)[0]
    out = mambahfit_normals(pts, model, device="cpu", precision="fp32")
    assert out.shape == (20, 3) and np.isfinite(out).all()


def test_bf16_and_mixed_close_to_fp32(model):
    pts = sphere(200, seed=3)[0]
    a = mambahfit_normals(pts, model, device="cpu", precision="fp32")
    for prec, limit in (("bf16", 2.0), ("mixed", 0.5)):
        b = mambahfit_normals(pts, model, device="cpu", precision=prec)
        ang = np.degrees(np.arccos(np.clip(np.abs((a * b).sum(1)), 0, 1)))
        assert np.median(ang) < limit, prec


def test_leaves_model_in_eval_mode_and_restores_nothing_else(model):
    model.train()
    mambahfit_normals(sphere(50)[0], model, device="cpu", precision="fp32")
    assert not model.training


def test_device_and_precision_resolution():
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device(None).type in ("cpu", "cuda")
    assert resolve_precision(None, torch.device("cpu")) in ("fp32", "bf16")
    assert resolve_device("auto").type in ("cpu", "cuda")
    if not torch.cuda.is_available():
        with pytest.raises(PcnormalError):
            resolve_device("cuda")
    with pytest.raises(PcnormalError):
        resolve_device("tpu")
    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu) == "fp32"
    assert resolve_precision("bf16", cpu) == "bf16"
    assert resolve_precision("mixed", cpu) == "fp32"   # the plain model has no per-part precision
    assert resolve_precision("auto", cpu) == ("bf16" if cpu_has_bf16() else "fp32")
    with pytest.raises(PcnormalError):
        resolve_precision("fp8", cpu)


def _proc_stat(rows):
    """A /proc/stat text with one ``cpuN`` line per (user, idle) tick pair, and the total line."""
    lines = [f"cpu  {sum(u for u, _ in rows)} 0 0 {sum(i for _, i in rows)} 0 0 0 0 0 0"]
    lines += [f"cpu{c} {u} 0 0 {i} 0 0 0 0 0 0" for c, (u, i) in enumerate(rows)]
    return "\n".join(lines + ["intr 1 2 3", "ctxt 99"]) + "\n"


def test_network_threads_leave_busy_cores_alone(monkeypatch):
    import os

    from pcnormal.runtime import threads

    monkeypatch.setattr(threads, "_allowed_cpus", lambda: [0, 1, 2, 3])
    monkeypatch.setattr(threads, "BUSY_WINDOW", 0.01)
    monkeypatch.setattr(threads, "REUSE_SECONDS", 0.0)        # measure at every call

    def machine(busy_ticks, own_seconds=0.0, load=0.0):
        """Four CPUs, 100 ticks each over the window, ``busy_ticks`` of them busy per CPU; this
        process used ``own_seconds`` of CPU meanwhile; the load average says ``load``."""
        snaps = iter([_proc_stat([(1000, 1000)] * 4),
                      _proc_stat([(1000 + b, 1100 - b) for b in busy_ticks])])
        own = iter([5.0, 5.0 + own_seconds])
        monkeypatch.setattr(threads, "_read_proc_stat", lambda: next(snaps))
        monkeypatch.setattr(threads, "_own_seconds", lambda: next(own))
        monkeypatch.setattr(threads.os, "getloadavg", lambda: (load, load, load))
        return threads.network_threads()

    # the load average still counts a job that has just ended: the CPUs' time now decides
    assert machine([0, 0, 0, 0], load=4.0) == 4
    assert machine([100, 100, 0, 0]) == 2                     # two CPUs busy with another job
    assert machine([100, 100, 100, 100]) == 1                 # all busy: one thread
    assert machine([60, 60, 0, 0]) == 3                       # 1.2 CPUs busy rounds to 1
    # this process's own time (a thread of the caller) is not another job's: two CPUs for the
    # window's 100 ticks
    hz = os.sysconf("SC_CLK_TCK")
    assert machine([100, 100, 0, 0], own_seconds=2 * 100 / hz) == 4
    assert machine([100, 100, 100, 0], own_seconds=100 / hz) == 2


def test_network_threads_fall_back_to_the_load_average(monkeypatch):
    from pcnormal.runtime import threads

    monkeypatch.setattr(threads, "_allowed_cpus", lambda: [0, 1])
    monkeypatch.setattr(threads, "REUSE_SECONDS", 0.0)

    def unreadable():
        raise OSError("no /proc")

    monkeypatch.setattr(threads, "_read_proc_stat", unreadable)
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (0.1, 0.1, 0.1))
    assert threads.network_threads() == 2
    monkeypatch.setattr(threads.os, "getloadavg", lambda: (5.0, 0.0, 0.0))
    assert threads.network_threads() == 1


def test_cpu_ticks_read_a_real_proc_stat():
    from pcnormal.runtime import threads

    try:
        ticks = threads._cpu_ticks(threads._read_proc_stat())
    except OSError:
        pytest.skip("no /proc/stat here")
    assert set(threads._allowed_cpus()) <= set(ticks)
    assert all(0 <= busy <= total for busy, total in ticks.values())
    first = threads.network_threads()
    assert 1 <= first <= len(threads._allowed_cpus())
    assert threads.network_threads() == first                 # reused within REUSE_SECONDS


def test_estimate_restores_torch_threads(model, tmp_path):
    import pcnormal

    path = save_weights(model, tmp_path / "m.safetensors")
    before = torch.get_num_threads()
    pcnormal.estimate(sphere(80)[0], method="mambahfit", weights=str(path), threads=1,
                      precision="fp32")
    assert torch.get_num_threads() == before


def test_estimate_loads_a_weights_file_once_and_again_when_it_changes(model, tmp_path, monkeypatch):
    import os

    import pcnormal.models

    est._load_model.cache_clear()
    loads = []
    real = pcnormal.models.load_weights
    monkeypatch.setattr(pcnormal.models, "load_weights",
                        lambda *a, **kw: loads.append(a[0]) or real(*a, **kw))
    path = save_weights(model, tmp_path / "m.safetensors")
    pts = sphere(120, seed=4)[0]
    kw = dict(method="mambahfit", weights=path, device="cpu", precision="fp32")
    first = est.estimate(pts, **kw)
    second = est.estimate(pts, **kw)
    assert len(loads) == 1                              # the second call reused the model
    np.testing.assert_array_equal(first, second)
    # a file replaced on disk (new contents, new mtime) is loaded anew
    other = build_model("ours-l", patch_size=64, n_blocks=2).eval()
    save_weights(other, path)
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    third = est.estimate(pts, **kw)
    assert len(loads) == 2 and not np.allclose(third, first)
    est._load_model.cache_clear()
