"""`pcnormal make-dataset` and `pcnormal train` through click's CliRunner: the user's path from
meshes to a trained weights file that `pcnormal estimate` loads, resume, data parallelism,
errors."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from pcnormal.cli.main import cli
from pcnormal.io import read

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_datasets import CUBE_QUADS, CUBE_V, icosphere, write_ply  # noqa: E402

# A small, fast run: the real Ours-L network at N = 32 on the eager fast path, fp32, one thread.
SMALL = ["--patch-size", "32", "--batch-size", "8", "--patches-per-shape", "2",
         "--train-step", "fast", "--precision", "fp32", "--threads", "1", "--quiet"]


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli-train")
    meshes = root / "meshes"
    meshes.mkdir()
    write_ply(meshes / "cube.ply", CUBE_V, CUBE_QUADS)
    v, f = icosphere(2)
    write_ply(meshes / "ball.ply", v, f)
    res = run("make-dataset", meshes, root / "set", "--points", 800, "--seed", 3, "--quiet")
    assert res.exit_code == 0, res.output
    assert res.stdout == ""
    return root / "set"


def _log(run_dir):
    return [json.loads(x) for x in (run_dir / "log.jsonl").read_text().splitlines()]


def test_make_dataset_train_resume_estimate(dataset, tmp_path):
    names = (dataset / "trainingset_whitenoise.txt").read_text().split()
    assert len(names) == 8 and {"cube", "ball"} <= set(names)
    out = tmp_path / "run"
    res = run("train", "--data", dataset, "--list", "trainingset_whitenoise.txt", "--out", out,
              "--epochs", 1, *SMALL)
    assert res.exit_code == 0, res.output
    assert res.stdout == ""                               # stdout stays clean for pipelines
    log = _log(out)
    assert log[0]["kind"] == "start" and log[0]["steps_per_epoch"] == 2
    assert [r["kind"] for r in log].count("epoch") == 1 and log[-1]["reason"] == "done"

    res = run("train", "--resume", out, "--epochs", 2, "--quiet")
    assert res.exit_code == 0, res.output
    log = _log(out)
    resume = [r for r in log if r["kind"] == "resume"]
    assert len(resume) == 1 and resume[0]["changed"]["epochs"] == [1, 2]
    assert [r["step"] for r in log if r["kind"] == "train"] == [2, 4]  # one record per epoch here

    # Fine-tuning: a new run that starts from the first run's weights file.
    ft = tmp_path / "ft"
    res = run("train", "--data", dataset, "--list", "trainingset_no_noise.txt", "--out", ft,
              "--init", out / "model.safetensors", "--epochs", 1, *SMALL)
    assert res.exit_code == 0, res.output
    start = _log(ft)[0]
    assert start["init_from"]["file"] == "model.safetensors"
    assert start["init_from"]["training"]["steps"] == 4

    # The run's weights are what `estimate --weights` takes, at the N it trained at.
    cloud = dataset / "ball.xyz"
    res = run("estimate", cloud, "--weights", out / "model.safetensors", "-o", tmp_path / "n.xyz",
              "--threads", 1, "--precision", "fp32", "--quiet")
    assert res.exit_code == 0, res.output
    n = read(tmp_path / "n.xyz").normals
    assert n.shape == (800, 3) and np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)


@pytest.mark.skipif(not torch.distributed.is_gloo_available(), reason="no gloo")
def test_train_with_two_processes(dataset, tmp_path):
    out = tmp_path / "run"
    res = run("train", "--data", dataset, "--list", "trainingset_no_noise.txt", "--out", out,
              "--epochs", 1, "--processes", 2, *SMALL)
    assert res.exit_code == 0, res.output
    log = _log(out)
    assert log[0]["processes"] == 2 and log[-1]["kind"] == "stop"
    assert [r["kind"] for r in log].count("start") == 1     # only rank 0 writes


@pytest.mark.parametrize("args, message", [
    (["--data", "{tmp}/nowhere", "--list", "x.txt"], "nowhere"),
    (["--data", "{set}", "--list", "missing.txt"], "missing.txt"),
    (["--data", "{set}", "--list", "trainingset_no_noise.txt", "--processes", "9"],
     "at least --processes"),
    (["--resume", "{tmp}/no-run"], "no training checkpoint"),
    (["--data", "{set}", "--list", "trainingset_no_noise.txt", "--init", "{tmp}/w.safetensors"],
     "--init weights file not found"),
])
def test_train_errors_are_one_line(dataset, tmp_path, args, message):
    args = [a.format(tmp=tmp_path, set=dataset) for a in args]
    res = run("train", *args, "--out", tmp_path / "run", *SMALL)
    assert res.exit_code == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pcnormal: error:") and message in lines[0]
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_stretched_copies_from_make_dataset_and_train(dataset, tmp_path):
    meshes = dataset.parent / "meshes"
    res = run("make-dataset", meshes, tmp_path / "set", "--points", 800, "--seed", 3,
              "--stretched-copies", 1, "--max-stretch", 1.8, "--quiet")
    assert res.exit_code == 0, res.output
    names = (tmp_path / "set" / "trainingset_no_noise.txt").read_text().split()
    assert names == ["ball", "ball_stretch1", "cube", "cube_stretch1"]
    # The unstretched clouds are those of the fixture's run (same seed, same meshes).
    assert (tmp_path / "set" / "cube.xyz").read_bytes() == (dataset / "cube.xyz").read_bytes()
    assert ((tmp_path / "set" / "cube_stretch1.xyz").read_bytes()
            != (dataset / "cube.xyz").read_bytes())

    out = tmp_path / "run"
    res = run("train", "--meshes", meshes, "--stretched-copies", 1, "--max-stretch", 1.8,
              "--density-variants", "--out", out, "--epochs", 1, *SMALL)
    assert res.exit_code == 0, res.output
    assert _log(out)[0]["n_shapes"] == 2 * 2 * 6            # meshes x (itself + copy) x clouds
    from pcnormal.models import read_weights_metadata
    sampling = read_weights_metadata(
        out / "model.safetensors")["metadata"]["training"]["mesh_sampling"]
    assert sampling["stretched_copies"] == 1 and sampling["max_stretch"] == 1.8
    assert sampling["density_variants"] is True

    res = run("make-dataset", meshes, tmp_path / "bad", "--max-stretch", 0.5, "--quiet")
    assert res.exit_code == 2 and "0.5" in res.stderr


def test_mesh_seed_and_redraw_draw_new_clouds_of_the_same_meshes(dataset, tmp_path, monkeypatch):
    """--mesh-seed is make-dataset's --seed: the run trains on those clouds, and says so;
    --mesh-redraw K draws new ones every K epochs."""
    from pcnormal.models import read_weights_metadata
    from pcnormal.train import data as train_data    # the module that samples the meshes

    drawn = {}
    real = train_data.sample_mesh_shapes

    def sample(*args, **kwargs):
        shapes = real(*args, **kwargs)
        drawn[kwargs["seed"]] = {s.name: s.points for s in shapes}
        return shapes

    monkeypatch.setattr(train_data, "sample_mesh_shapes", sample)
    meshes = dataset.parent / "meshes"
    for seed, args in ((0, []), (7, ["--mesh-seed", 7])):
        res = run("train", "--meshes", meshes, "--out", tmp_path / f"run{seed}", "--epochs", 1,
                  *args, *SMALL)
        assert res.exit_code == 0, res.output
        meta = read_weights_metadata(tmp_path / f"run{seed}" / "model.safetensors")
        assert meta["metadata"]["training"]["mesh_sampling"]["seed"] == seed
    assert drawn[0].keys() == drawn[7].keys()
    assert all(not np.allclose(drawn[0][n], drawn[7][n]) for n in drawn[0])
    again = {s.name: s.points for s in real(meshes, points=100_000, seed=7)}
    assert all(np.array_equal(again[n], drawn[7][n]) for n in again)
    # --mesh-redraw 1: epoch 1 trains on a new draw, with a seed of its own, and the log says so.
    res = run("train", "--meshes", meshes, "--out", tmp_path / "redraw", "--epochs", 2,
              "--mesh-seed", 7, "--mesh-redraw", 1, *SMALL)
    assert res.exit_code == 0, res.output
    draws = [r for r in _log(tmp_path / "redraw") if r["kind"] in ("start", "redraw")]
    assert [(r["kind"], r["epoch"]) for r in draws] == [("start", 0), ("redraw", 1)]
    new = draws[1]["mesh_seed"]
    assert draws[0]["mesh_seed"] == 7 and new not in (0, 7) and new in drawn
    assert all(not np.allclose(drawn[7][n], drawn[new][n]) for n in drawn[7])


def test_training_set_too_big_for_memory_is_refused_before_sampling(dataset, tmp_path, monkeypatch):
    import pcnormal.train as tr
    from pcnormal.train import data as train_data    # where check_memory and sampling look

    monkeypatch.setattr(train_data, "available_memory", lambda: 50 << 20)      # 50 MiB
    sampled = []
    monkeypatch.setattr(train_data, "sample_mesh_shapes", lambda *a, **k: sampled.append(1) or [])
    res = run("train", "--meshes", dataset.parent / "meshes", "--stretched-copies", 3,
              "--out", tmp_path / "run", *SMALL)
    assert res.exit_code == 1 and not sampled
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "2 meshes x 16 clouds" in lines[0]
    assert "GiB of memory" in lines[0] and "0.0 GiB is available" in lines[0]
    with pytest.raises(tr.InputError):
        tr.check_memory(10**9, "x", available=10**9)
    tr.check_memory(10**6, "x", available=10**9)                         # fits: no error
