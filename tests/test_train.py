"""The training loop (pcnormal.train): loss goes down, exact resume, clean stops, clear errors.

Everything runs on a tiny synthetic PCPNet-layout set (planes and spheres with exact normals),
with the real network at small N, fp32 and one thread so that runs are bit-reproducible.
"""
from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest
import torch

from pcnormal import train as tr
from pcnormal.data.pcpnet import load_dataset
from pcnormal.errors import InputError
from pcnormal.lab import transfer
from pcnormal.train import loop as train_loop

N = 32   # patch size for the tests (multiple of 4, > K + 1)


def _write(folder, name, p, n, pidx=None):
    np.savetxt(folder / f"{name}.xyz", p, fmt="%.6f")
    np.savetxt(folder / f"{name}.normals", n, fmt="%.6f")
    if pidx is not None:
        np.savetxt(folder / f"{name}.pidx", pidx, fmt="%d")


def synthetic_set(folder, points=600, seed=0):
    """Two tilted planes and two spheres, exact normals; list file ``train.txt``."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i in range(2):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        uv = rng.random((points, 2)) - 0.5
        p = uv @ q[:, :2].T
        n = np.repeat(q[:, 2][None], points, axis=0)
        _write(folder, f"plane{i}", p, n, pidx=np.arange(0, points, 7))
        names.append(f"plane{i}")
        s = rng.normal(size=(points, 3))
        s /= np.linalg.norm(s, axis=1, keepdims=True)
        _write(folder, f"sphere{i}", s * (0.3 + 0.2 * i), s, pidx=np.arange(0, points, 7))
        names.append(f"sphere{i}")
    (folder / "train.txt").write_text("".join(f"{x}\n" for x in names))
    return folder


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return synthetic_set(tmp_path_factory.mktemp("synthetic"))


def config(data_dir, out, **kw):
    base = dict(data=[str(data_dir)], lists=["train.txt"], out=str(out), model="ours-l",
                model_overrides={"n_blocks": 1}, patch_size=N, batch_size=8, patches_per_shape=4,
                epochs=50, lr=1e-3, precision="fp32", device="cpu", num_threads=1, log_every=1,
                seed=5, train_step="fast")
    base.update(kw)
    return tr.TrainConfig(**base)


def params(run_dir):
    return tr.load_checkpoint(run_dir)["model"]


def assert_same_params(run_a, run_b):
    """The two runs' latest checkpoints hold the same weights (to float rounding); returns
    run_a's."""
    a, b = params(run_a), params(run_b)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-6, atol=1e-7, msg=k)
    return a


def test_recipe_defaults():
    c = tr.TrainConfig()
    assert (c.batch_size, c.lr, c.weight_decay, c.epochs, c.patch_size, c.seed) == \
        (100, 5e-4, 0.0, 900, 700, 2022)
    assert c.milestones == [200, 400, 600, 800] and c.gamma == 0.2 and c.patches_per_shape == 1000
    lrs = [tr.lr_at(c, e) for e in (0, 199, 200, 400, 600, 799, 800, 899)]
    assert lrs == pytest.approx([5e-4, 5e-4, 1e-4, 2e-5, 4e-6, 4e-6, 1e-6, 1e-6])  # floor at 800
    assert tr.patch_size_at(c, 0) == 700


def test_patch_schedule():
    c = tr.TrainConfig(patch_schedule="0:256, 30:448,60:700")
    assert c.schedule() == [(0, 256), (30, 448), (60, 700)]
    assert [tr.patch_size_at(c, e) for e in (0, 29, 30, 59, 60, 500)] == [256, 256, 448, 448,
                                                                          700, 700]
    for bad, msg in (("5:256", "must start at epoch 0"), ("0:250", "multiple of 4"),
                     ("0-256", "EPOCH:N"), ("0:256,0:448", "twice")):
        with pytest.raises(InputError, match=msg):
            tr.parse_patch_schedule(bad)


def test_epoch_centres_union_without_replacement(data_dir):
    ts = tr.TrainingSet(load_dataset(data_dir, "train.txt"), min_points=N)
    c = ts.epoch_centres(3, seed=1, per_shape=50)
    assert len(c) == 200 == len(np.unique(c)) and c.max() < ts.total
    np.testing.assert_array_equal(c, ts.epoch_centres(3, seed=1, per_shape=50))
    assert not np.array_equal(c, ts.epoch_centres(4, seed=1, per_shape=50))
    pos, nrm = ts.build_batch(c[:8], N)
    assert pos.shape == (8, N, 3) and pos.dtype == np.float32 and nrm.shape == (8, 3)
    np.testing.assert_allclose(pos[:, 0], 0.0, atol=1e-7)                  # query at the origin
    np.testing.assert_allclose(np.linalg.norm(pos, axis=2).max(1), 1.0, atol=1e-5)


def test_process_loader_matches_thread_loader(data_dir):
    ts = tr.TrainingSet(load_dataset(data_dir, "train.txt"), min_points=N)
    cfg = tr.TrainConfig(batch_size=8, patches_per_shape=8, epochs=2, patch_size=N, seed=3)
    out = []
    for workers in (0, 2):
        loader = tr.BatchLoader(ts, tr._tasks(ts, cfg, 4, 0, 1), workers=workers, depth=2)
        try:
            out.append([(t.epoch, t.step, pos) for t, pos, _, _, _ in loader])
        finally:
            loader.close()
    assert [(e, s) for e, s, _ in out[0]] == [(0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (1, 2),
                                              (1, 3)]
    for (_, _, a), (_, _, b) in zip(*out):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("step", ["fast", "reference"])
def test_training_lowers_the_loss(data_dir, tmp_path, step):
    seen = []
    res = tr.train(config(data_dir, tmp_path / "run", max_steps=24, lr=2e-3, patches_per_shape=16,
                          val_data=str(data_dir), val_list="train.txt", val_queries=8,
                          train_step=step),
                   progress=seen.append)
    assert res.stop_reason == "max_steps" and res.global_step == 24
    losses = [r["loss"] for r in seen if r["kind"] == "train"]
    assert len(losses) == 24
    assert np.mean(losses[-6:]) < 0.8 * np.mean(losses[:6])
    epochs = [r for r in seen if r["kind"] == "epoch"]
    assert epochs and all(0 <= r["val_rmse"] <= 90 for r in epochs)
    assert set(epochs[0]["val_per_shape"]) == {"plane0", "sphere0", "plane1", "sphere1"}
    run = tmp_path / "run"
    for name in ("checkpoint.pt", "model.safetensors", "config.json", "log.jsonl"):
        assert (run / name).is_file()
    rec = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    train_recs = [r for r in rec if r["kind"] == "train"]
    assert {"step", "epoch", "loss", "loss_sin", "loss_sin2", "loss_weight", "lr", "patches_per_s",
            "patch_size"} <= set(train_recs[0])
    assert rec[0]["kind"] == "start" and rec[-1]["kind"] == "stop"
    from pcnormal.models import load_weights, read_weights_metadata
    model = load_weights(run / "model.safetensors")
    assert model.cfg.n_blocks == 1
    meta = read_weights_metadata(run / "model.safetensors")["metadata"]["training"]
    assert meta["steps"] == 24 and meta["patches_seen"] == 24 * 8


def test_flip_augmentation_flips_frames_deterministically(data_dir, tmp_path):
    from pcnormal.estimators.patches import FRAME_FLIPS, flip_frames

    cfg = config(data_dir, tmp_path / "run", augment="flips")
    ts = tr.TrainingSet(load_dataset(data_dir, "train.txt"), min_points=N)
    signs = tr._flip_signs(cfg, 3, 1, 64)
    assert signs.shape == (64, 3) and (signs[:, 2] == 1).all()
    np.testing.assert_array_equal(signs, tr._flip_signs(cfg, 3, 1, 64))     # pure function
    assert not np.array_equal(signs, tr._flip_signs(cfg, 3, 2, 64))
    assert len(np.unique(signs, axis=0)) == len(FRAME_FLIPS)               # all four are drawn
    assert tr._flip_signs(config(data_dir, tmp_path / "r2"), 3, 1, 64) is None
    gids = ts.epoch_centres(0, 5, 4)[:8]
    pos, nrm = ts.build_batch(gids, N)
    fpos, fnrm = ts.build_batch(gids, N, signs[:8])
    want_pos, want_nrm = flip_frames(pos, signs[:8], nrm)
    np.testing.assert_array_equal(fpos, want_pos)
    np.testing.assert_array_equal(fnrm, want_nrm)
    assert (fpos[signs[:8, 0] < 0, :, 0] == -pos[signs[:8, 0] < 0, :, 0]).all()


def test_resume_continues_exactly_with_flip_augmentation(data_dir, tmp_path):
    kw = dict(patches_per_shape=4, augment="flips")
    tr.train(config(data_dir, tmp_path / "full", max_steps=3, **kw))
    tr.train(config(data_dir, tmp_path / "part", max_steps=2, **kw))
    tr.train(tr.resume_config(tmp_path / "part", max_steps=1))
    a = assert_same_params(tmp_path / "full", tmp_path / "part")
    # and the flips change what is trained on
    tr.train(config(data_dir, tmp_path / "plain", max_steps=3, patches_per_shape=4))
    c = params(tmp_path / "plain")
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point())


@pytest.mark.parametrize("step", ["fast", "reference"])
def test_resume_continues_exactly(data_dir, tmp_path, step):
    # 2 steps per epoch and a patch-size change at epoch 1, so the 3 steps cross both.
    kw = dict(patches_per_shape=4, patch_schedule="0:24,1:32", train_step=step)
    full = tr.train(config(data_dir, tmp_path / "full", max_steps=3, **kw))
    assert (full.epoch, full.step_in_epoch) == (1, 1)
    part = tr.train(config(data_dir, tmp_path / "part", max_steps=2, **kw))
    assert (part.epoch, part.step_in_epoch) == (1, 0)
    more = tr.train(tr.resume_config(tmp_path / "part", max_steps=1))
    assert more.global_step == 3 and (more.epoch, more.step_in_epoch) == (1, 1)
    assert_same_params(tmp_path / "full", tmp_path / "part")
    oa = tr.load_checkpoint(tmp_path / "full")["optimizer"]["state"]
    ob = tr.load_checkpoint(tmp_path / "part")["optimizer"]["state"]
    for k in oa:
        torch.testing.assert_close(oa[k]["exp_avg_sq"], ob[k]["exp_avg_sq"], rtol=1e-6, atol=1e-12)
    log = [json.loads(x) for x in (tmp_path / "part" / "log.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in log].count("resume") == 1
    assert [r["step"] for r in log if r["kind"] == "train"] == [1, 2, 3]
    # The exported weights are used at the N the run last trained at (32 from epoch 1 on).
    from pcnormal.models import load_weights
    assert load_weights(tmp_path / "full" / "model.safetensors").cfg.patch_size == 32


def test_train_step_kinds_agree(data_dir, tmp_path):
    """The fast and compiled steps compute the reference step's loss. (Gradients are compared in
    test_fastpath; after an update the runs drift apart at rounding level, amplified by Adam's
    first steps, which move every parameter by about lr whatever the gradient's size: parameters
    whose true gradient is zero move by +-lr on the sign of rounding noise. So the second loss is
    compared loosely with the reference (1.2 % apart on an AVX2 CPU) and closely between the two
    fast-path kinds, which share their kernels; a third step drifted 5.2 % there.)"""
    runs = {}
    for step in ("reference", "fast", "compiled"):
        seen = []
        tr.train(config(data_dir, tmp_path / step, max_steps=2, train_step=step),
                 progress=seen.append)
        runs[step] = [r["loss"] for r in seen if r["kind"] == "train"]
        start = json.loads((tmp_path / step / "log.jsonl").read_text().splitlines()[0])
        assert start["train_step"] == step
        assert len(runs[step]) == 2
    for step in ("fast", "compiled"):
        assert runs[step][0] == pytest.approx(runs["reference"][0], rel=1e-5), step
        assert runs[step][1] == pytest.approx(runs["reference"][1], rel=0.05), step
    assert runs["compiled"][1] == pytest.approx(runs["fast"][1], rel=1e-3)


def test_train_from_args_resume_overrides(data_dir, tmp_path):
    run = tmp_path / "run"
    tr.train(config(data_dir, run, max_steps=1))
    res = tr.train_from_args({"resume": str(run), "max-steps": 2, "epochs": None, "list": []})
    assert res.global_step == 3
    assert tr.load_checkpoint(run)["config"]["max_steps"] == 2
    with pytest.raises(InputError, match="already holds a training run"):
        tr.train(config(data_dir, run, max_steps=1))
    with pytest.raises(InputError, match="no training checkpoint"):
        tr.train_from_args({"resume": str(tmp_path / "nothing")})


def test_max_minutes_stops_with_a_checkpoint(data_dir, tmp_path):
    res = tr.train(config(data_dir, tmp_path / "run", max_minutes=1e-4))
    assert res.stop_reason == "max_minutes" and res.global_step == 1
    ckpt = tr.load_checkpoint(tmp_path / "run")
    assert ckpt["state"]["global_step"] == 1


def test_sigint_stops_cleanly(data_dir, tmp_path):
    def progress(rec):
        if rec["kind"] == "step" and rec["step"] == 2:
            os.kill(os.getpid(), signal.SIGINT)

    before = signal.getsignal(signal.SIGINT)
    res = tr.train(config(data_dir, tmp_path / "run"), progress=progress)
    assert res.stop_reason == "signal" and res.global_step == 2
    assert tr.load_checkpoint(tmp_path / "run")["state"]["global_step"] == 2
    assert signal.getsignal(signal.SIGINT) is before


def test_checkpoint_is_weights_only_loadable(data_dir, tmp_path):
    tr.train(config(data_dir, tmp_path / "run", max_steps=1))
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert {"model", "optimizer", "scheduler", "state", "rng", "config"} <= set(ckpt)
    assert ckpt["scheduler"]["floor"] == 1e-6


def test_transfer_roundtrip(data_dir, tmp_path):
    run = tmp_path / "run"
    tr.train(config(data_dir, run, max_steps=1))
    size = (run / "checkpoint.pt").stat().st_size
    out = tmp_path / "out"
    names = transfer.export_for_transfer(run, out, part_bytes=size // 3, total_bytes=10 * size)
    parts = [n for n in names if n.startswith("checkpoint.pt.part-")]
    assert len(parts) >= 3 and all((out / n).stat().st_size <= size // 3 for n in names)
    assert "model-fp16.safetensors" in names
    back = tmp_path / "back"
    transfer.import_transfer(out, back)
    a, b = params(run), params(back)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    # Too little room for the full checkpoint: Adam's moments travel in bf16, and still resume.
    small = tmp_path / "small"
    transfer.export_for_transfer(run, small, part_bytes=size, total_bytes=int(0.8 * size))
    transfer.import_transfer(small, tmp_path / "back2")
    assert tr.load_checkpoint(tmp_path / "back2")["compacted"] is True
    res = tr.train(tr.resume_config(tmp_path / "back2", max_steps=1))
    assert res.global_step == 2


def _parts(folder):
    parts = sorted(folder.glob("checkpoint.pt.part-*"))
    return b"".join(p.read_bytes() for p in parts)


def test_transfer_compresses_then_drops_momentum_when_short_of_room(data_dir, tmp_path,
                                                                    monkeypatch):
    monkeypatch.setattr(transfer, "_XZ_PRESET", 0)          # the same forms, faster
    run = tmp_path / "run"
    tr.train(config(data_dir, run, max_steps=2))
    small = sum((run / n).stat().st_size for n in ("log.jsonl", "config.json"))
    sizes, forms = [], []
    room = (run / "checkpoint.pt").stat().st_size + small - 1     # the full one does not fit
    for i in range(3):
        out = tmp_path / f"out{i}"
        transfer.export_for_transfer(run, out, part_bytes=room, total_bytes=room)
        blob = _parts(out)
        sizes.append(len(blob))
        back = tmp_path / f"back{i}"
        transfer.import_transfer(out, back)
        ckpt = tr.load_checkpoint(back)
        forms.append((transfer.incoming_form(ckpt), blob.startswith(b"\xfd7zXZ\x00")))
        room = len(blob) + small - 1                            # next time this one does not fit
    assert forms == [("bf16-moments", False), ("bf16-moments", True),
                     ("bf16-moments, momentum dropped", True)]
    assert sizes[0] > sizes[1] > sizes[2]
    here, there = tr.load_checkpoint(run)["optimizer"]["state"], ckpt["optimizer"]["state"]
    for k, st in here.items():
        assert not there[k]["exp_avg"].any()
        torch.testing.assert_close(there[k]["exp_avg_sq"].float(),
                                   st["exp_avg_sq"].bfloat16().float(), rtol=0, atol=0)
    res = tr.train(tr.resume_config(tmp_path / "back2", max_steps=1))
    assert res.global_step == 3 and np.isfinite(res.last_loss)


@pytest.mark.parametrize("change, message", [
    (dict(data=["/nonexistent/folder"]), "dataset folder not found"),
    (dict(lists=["missing.txt"]), "list file not found"),
    (dict(lists=[]), "one --list per --data"),
    (dict(data=[], lists=[]), "no training data"),
    (dict(patch_size=30), "multiple of 4"),
    (dict(precision="fp8"), "--precision"),
    (dict(train_step="turbo"), "--train-step"),
    (dict(augment="rotations"), "--augment"),
    (dict(val_data="/x"), "--val and --val-list together"),
])
def test_bad_configs_give_clear_errors(data_dir, tmp_path, change, message):
    with pytest.raises(InputError, match=message):
        tr.train(config(data_dir, tmp_path / "run", **change))


def test_listed_shape_without_normals(tmp_path):
    folder = synthetic_set(tmp_path / "d", points=100)
    (folder / "plane1.normals").unlink()
    with pytest.raises(InputError, match="plane1.normals: missing"):
        tr.train(config(folder, tmp_path / "run"))


def test_too_small_shape(tmp_path):
    folder = synthetic_set(tmp_path / "d", points=20)
    with pytest.raises(InputError, match="fewer than the patch size"):
        tr.train(config(folder, tmp_path / "run"))


def test_curve_png_when_matplotlib_is_installed(data_dir, tmp_path):
    pytest.importorskip("matplotlib")
    tr.train(config(data_dir, tmp_path / "run", max_steps=2))
    assert (tmp_path / "run" / "curve.png").stat().st_size > 1000


@pytest.mark.parametrize("with_val", [False, True])
def test_curve_png_with_epoch_means_and_validation(tmp_path, with_val):
    pytest.importorskip("matplotlib")
    from pcnormal.runtime.runlog import CURVE, plot_curve

    rows = [{"kind": "train", "step": i + 1, "epoch": i // 60, "patches_seen": 64 * (i + 1),
             "loss": 0.04 - 1e-4 * i, "lr": 5e-4 if i < 60 else 1e-4} for i in range(120)]
    for e in range(2):
        rows.append({"kind": "epoch", "epoch": e, "step": 60 * (e + 1),
                     "patches_seen": 64 * 60 * (e + 1), "loss_mean": 0.037 - 0.004 * e,
                     **({"val_rmse": 9.0 - e} if with_val else {})})
    (tmp_path / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert plot_curve(tmp_path)
    assert (tmp_path / CURVE).stat().st_size > 1000
    assert not list(tmp_path.glob(".*tmp*"))


def cube_meshes(folder):
    """A mesh folder holding one unit cube (quads), ``folder/cube.ply``."""
    from plyfile import PlyData, PlyElement

    folder.mkdir(parents=True, exist_ok=True)
    v = np.array([(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)],
                 dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    f = np.empty(6, dtype=[("vertex_indices", "O")])
    f["vertex_indices"] = [np.array(q, np.int32) for q in
                           ([0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4],
                            [1, 5, 7, 3])]
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(
        str(folder / "cube.ply"))
    return folder


def test_train_on_a_mesh_folder_and_cli_style_args(tmp_path):
    meshes = cube_meshes(tmp_path / "meshes")
    res = tr.train_from_args({
        "meshes": (str(meshes),), "mesh-points": 300, "data": (), "list": (),
        "out": str(tmp_path / "r"),
        "model": "ours-l", "model-overrides": {"n_blocks": 1}, "patch-size": N, "batch-size": 8,
        "milestones": "1,2", "max-steps": 2, "num-threads": 1, "precision": "fp32", "epochs": None,
        "train-step": "fast"})
    assert res.global_step == 2
    cfg = tr.load_checkpoint(tmp_path / "r")["config"]
    assert cfg["milestones"] == [1, 2] and cfg["epochs"] == 900
    log = [json.loads(x) for x in (tmp_path / "r" / "log.jsonl").read_text().splitlines()]
    assert log[0]["n_shapes"] == 4   # clean + three noise levels


def test_mesh_seed_at_and_draw_end():
    c = tr.TrainConfig(meshes=["m"], mesh_seed=7, mesh_redraw=3, epochs=10)
    assert [tr.mesh_seed_at(c, e) for e in range(3)] == [7, 7, 7]   # draw 0: the seed itself
    seeds = [tr.mesh_seed_at(c, e) for e in (3, 6, 9)]
    assert len(set(seeds + [7])) == 4 and all(0 <= x < 2 ** 31 for x in seeds)
    assert tr.mesh_seed_at(c, 4) == seeds[0]
    assert seeds == [tr.mesh_seed_at(tr.TrainConfig(meshes=["m"], mesh_seed=7, mesh_redraw=3),
                                     e) for e in (3, 6, 9)]   # a pure function of (seed, draw)
    assert tr.mesh_seed_at(tr.TrainConfig(meshes=["m"], mesh_seed=8, mesh_redraw=3), 3) \
        not in seeds
    assert [tr.draw_end(c, e) for e in (0, 2, 3, 8, 9)] == [3, 3, 6, 9, 10]
    once = tr.TrainConfig(meshes=["m"], mesh_seed=7, epochs=10)
    assert tr.mesh_seed_at(once, 9) == 7 and tr.draw_end(once, 4) == 10
    with pytest.raises(InputError, match="mesh-redraw"):
        tr.TrainConfig(data=["d"], lists=["l"], mesh_redraw=-1).validate()


def redraw_config(meshes, out, **kw):
    """Cube clouds of 300 points, 4 centres per cloud, 2 steps per epoch, a new draw each epoch."""
    base = dict(data=[], lists=[], meshes=[str(meshes)], mesh_points=300, mesh_seed=3,
                mesh_redraw=1, patches_per_shape=4, epochs=3, milestones=[])
    base.update(kw)
    return config(None, out, **base)


def test_mesh_redraw_trains_on_new_clouds_and_resumes_exactly(tmp_path):
    meshes = cube_meshes(tmp_path / "meshes")
    c = redraw_config(meshes, tmp_path / "x")
    first, second = tr.load_training_shapes(c, 0), tr.load_training_shapes(c, 1)
    assert [s.name for s in first] == [s.name for s in second]
    assert not np.array_equal(first[0].points, second[0].points)
    one_draw = redraw_config(meshes, "y", mesh_redraw=0)   # epoch 2 on draw 0's clouds
    np.testing.assert_array_equal(first[0].points, tr.load_training_shapes(one_draw, 2)[0].points)

    full = tr.train(redraw_config(meshes, tmp_path / "full", max_steps=5))
    assert (full.stop_reason, full.global_step, full.epoch) == ("max_steps", 5, 2)
    log = [json.loads(x) for x in (tmp_path / "full" / "log.jsonl").read_text().splitlines()]
    draws = [r for r in log if r["kind"] in ("start", "redraw")]
    assert [(r["kind"], r["epoch"], r["step"]) for r in draws] == [
        ("start", 0, 0), ("redraw", 1, 2), ("redraw", 2, 4)]
    assert [r["mesh_seed"] for r in draws] == [tr.mesh_seed_at(c, e) for e in range(3)]
    assert [r["step"] for r in log if r["kind"] == "train"] == [1, 2, 3, 4, 5]
    meta = tr.load_checkpoint(tmp_path / "full")["config"]
    assert meta["mesh_redraw"] == 1

    # Stopped in the second draw and resumed: the very steps of the uninterrupted run.
    part = tr.train(redraw_config(meshes, tmp_path / "part", max_steps=3))
    assert (part.epoch, part.step_in_epoch) == (1, 1)
    more = tr.train(tr.resume_config(tmp_path / "part", max_steps=2))
    assert more.global_step == 5
    a = assert_same_params(tmp_path / "full", tmp_path / "part")
    # One draw for the whole run trains on other clouds from epoch 1 on.
    tr.train(redraw_config(meshes, tmp_path / "once", max_steps=5, mesh_redraw=0))
    once = params(tmp_path / "once")
    assert any(not torch.equal(a[k], once[k]) for k in a if a[k].is_floating_point())
    from pcnormal.models import load_weights
    sampling = load_weights(tmp_path / "full" / "model.safetensors") \
        .weights_metadata["training"]["mesh_sampling"]
    assert sampling["redraw_every"] == 1 and sampling["last_seed"] == tr.mesh_seed_at(c, 2)


def test_max_minutes_counts_the_next_draws_data_build(tmp_path, monkeypatch):
    """At the end of a draw the next step comes only after the next draw's data build: a budget
    that cannot hold that build stops the run there, before building it."""
    meshes = cube_meshes(tmp_path / "meshes")
    offset = [0.0]   # the trainer's clock runs 600 s ahead on each data build
    monotonic, load = time.monotonic, tr.load_training_shapes

    class Clock:
        def __getattr__(self, name):
            return getattr(time, name)

        @staticmethod
        def monotonic():
            return monotonic() + offset[0]

    def slow_load(config, epoch):
        offset[0] += 600.0
        return load(config, epoch)

    monkeypatch.setattr(train_loop, "time", Clock())     # the module that runs the loop
    monkeypatch.setattr(train_loop, "load_training_shapes", slow_load)
    # 15 minutes: the first build and draw 0's two steps fit, a second build does not.
    short = tr.train(redraw_config(meshes, tmp_path / "short", epochs=2, max_minutes=15))
    assert (short.stop_reason, short.global_step, short.epoch) == ("max_minutes", 2, 1)
    assert offset[0] == 600.0
    log = [json.loads(x) for x in (tmp_path / "short" / "log.jsonl").read_text().splitlines()]
    assert not [r for r in log if r["kind"] == "redraw"]
    # 25 minutes hold both builds: the run goes on into draw 1 and finishes.
    offset[0] = 0.0
    full = tr.train(redraw_config(meshes, tmp_path / "full", epochs=2, max_minutes=25))
    assert (full.stop_reason, full.global_step, offset[0]) == ("done", 4, 1200.0)


def test_invocation_limits_are_not_inherited_on_resume(data_dir, tmp_path):
    run = tmp_path / "run"
    tr.train(config(data_dir, run, max_steps=1, epochs=1, patches_per_shape=8))
    cfg = tr.resume_config(run)
    assert cfg.max_steps is None and cfg.max_minutes is None and cfg.epochs == 1
    res = tr.train(cfg)   # runs to the end of the (single) epoch
    assert res.stop_reason == "done" and res.global_step == 4


def test_default_threads_leave_busy_cores_alone(data_dir, tmp_path, monkeypatch):
    """Without num_threads, training takes the cores the load average shows free (as the
    --threads help says), and gives torch its thread count back afterwards."""
    before = torch.get_num_threads()
    monkeypatch.setattr(os, "getloadavg", lambda: (os.cpu_count() + 3.0, 0.0, 0.0))
    seen = []
    tr.train(config(data_dir, tmp_path / "run", num_threads=None, max_steps=1),
             progress=lambda rec: seen.append(rec))
    start = [r for r in seen if r["kind"] == "start"]
    assert start and start[0]["threads"] == 1
    assert torch.get_num_threads() == before


def test_init_starts_a_new_run_from_a_weights_file(data_dir, tmp_path):
    from pcnormal.models import read_weights_metadata

    first = tmp_path / "first"
    tr.train(config(data_dir, first, max_steps=3))
    weights = first / tr.WEIGHTS
    # lr so small that one Adam step cannot move a parameter visibly: the run starts at the file.
    second = tmp_path / "second"
    res = tr.train(config(data_dir, second, init_weights=str(weights), lr=1e-12, max_steps=1))
    assert res.global_step == 1
    a, b = params(first), params(second)
    moved = [k for k in a if a[k].is_floating_point() and "running" not in k
             and not torch.allclose(a[k], b[k], atol=1e-6)]
    assert moved == []
    meta = read_weights_metadata(second / tr.WEIGHTS)["metadata"]["training"]
    assert meta["init_from"]["file"] == tr.WEIGHTS
    assert meta["init_from"]["training"]["steps"] == 3
    assert meta["steps"] == 1
    # Without --init the same run starts elsewhere (the seeded random initialisation).
    third = tmp_path / "third"
    tr.train(config(data_dir, third, seed=6, lr=1e-12, max_steps=1))
    c = params(third)
    assert any(not torch.allclose(a[k], c[k], atol=1e-6) for k in a if a[k].is_floating_point())
    # Resuming the second run keeps its provenance and ignores the file.
    weights.unlink()
    tr.train(tr.resume_config(second, max_steps=1))
    meta = read_weights_metadata(second / tr.WEIGHTS)["metadata"]["training"]
    assert meta["init_from"]["training"]["steps"] == 3 and meta["steps"] == 2


@pytest.mark.parametrize("change, message", [
    (dict(init_weights="/nonexistent/w.safetensors"), "--init weights file not found"),
    (dict(model="ours"), "weights are for model 'ours-l', not 'ours'"),
    (dict(model_overrides={"n_blocks": 2}), "do not fit"),
])
def test_bad_init_weights(data_dir, tmp_path, change, message):
    run = tmp_path / "src"
    tr.train(config(data_dir, run, max_steps=1))
    kw = dict(init_weights=str(run / tr.WEIGHTS), max_steps=1)
    kw.update(change)
    with pytest.raises(InputError, match=message):
        tr.train(config(data_dir, tmp_path / "run", **kw))
    assert not (tmp_path / "run").exists()                  # no half-made run folder


def test_init_and_resume_are_exclusive(tmp_path):
    with pytest.raises(InputError, match="give one of them"):
        tr.train_from_args({"resume": str(tmp_path),
                            "init_weights": str(tmp_path / "w.safetensors")})


@pytest.mark.parametrize("step", ["fast", "reference"])
def test_loss_sin2_adds_the_squared_sine_and_is_kept_on_resume(data_dir, tmp_path, step):
    """--loss-sin2 W adds W·mean sin² to the first step's loss (same weights, same batch), lands
    in the model config of the checkpoint and the weights, and survives a resume."""
    first = {}
    for w in (None, 0.5):
        seen = []
        res = tr.train_from_args({
            "data": (str(data_dir),), "list": ("train.txt",), "out": str(tmp_path / f"r{w}"),
            "model": "ours-l", "model-overrides": {"n_blocks": 1}, "patch-size": N,
            "batch-size": 8, "patches-per-shape": 4, "max-steps": 1, "num-threads": 1,
            "precision": "fp32", "seed": 5, "train-step": step, "loss-sin2": w},
            progress=seen.append)
        assert res.global_step == 1
        first[w] = next(r for r in seen if r["kind"] == "train")
    a, b = first[None], first[0.5]
    assert b["loss_sin"] == pytest.approx(a["loss_sin"], rel=1e-5)
    assert b["loss_weight"] == pytest.approx(a["loss_weight"], rel=1e-5)
    extra = (b["loss"] - a["loss"]) / 0.5                   # mean sin² of the batch
    s = a["loss_sin"]                                       # mean sin
    assert s * s * (1 - 1e-4) <= extra <= s * (1 + 1e-4)    # Jensen below; sin² <= sin above
    # the logged part is that mean sin², with or without its weight in the loss
    assert a["loss_sin2"] == pytest.approx(b["loss_sin2"], rel=1e-5)
    assert b["loss_sin2"] == pytest.approx(extra, rel=1e-3)
    run = tmp_path / "r0.5"
    assert tr.load_checkpoint(run)["config"]["model_overrides"] == {"n_blocks": 1, "loss_sin2": 0.5}
    from pcnormal.models import load_weights
    assert load_weights(run / "model.safetensors").cfg.loss_sin2 == 0.5
    assert tr.resume_config(run).model_overrides == {"n_blocks": 1, "loss_sin2": 0.5}
    assert tr.resume_config(run, model_overrides={"loss_sin2": 0.25}).model_overrides == {
        "n_blocks": 1, "loss_sin2": 0.25}
