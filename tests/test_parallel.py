"""Data-parallel training (pcnormal.runtime.parallel, ``TrainConfig.processes``): forked ranks over
gloo.

The maths is checked on a model without BatchNorm, where P processes on shards must give exactly
the update of one process on the whole batch; the training loop is checked end to end on the
tiny synthetic set of test_train (one log, one checkpoint, exact resume, clear errors).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from pcnormal import train as tr
from pcnormal.errors import InputError
from pcnormal.runtime.parallel import apply_step, fork_group

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_train import (assert_same_params, config, cube_meshes, redraw_config,  # noqa: E402
                        synthetic_set)

pytestmark = pytest.mark.skipif(not torch.distributed.is_available()
                                or not torch.distributed.is_gloo_available(),
                                reason="torch.distributed with gloo is not available")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return synthetic_set(tmp_path_factory.mktemp("synthetic-dp"))


def _toy(seed=0):
    torch.manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    return model, torch.optim.Adam(model.parameters(), lr=1e-2)


def _batch(bad_row=None):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(7, 4, generator=g, dtype=torch.float32)   # 7 rows: shards of 4 and 3
    y = torch.randn(7, 1, generator=g, dtype=torch.float32)
    if bad_row is not None:
        x[bad_row] = float("nan")
    return x, y


def _steps(model, opt, x, y, sel, group, steps=3):
    out = []
    for _ in range(steps):
        opt.zero_grad(set_to_none=True)
        xs, ys = x[sel], y[sel]
        loss = ((model(xs) - ys) ** 2).mean()
        sq = (model(xs) ** 2).mean()
        out.append(apply_step(loss, [sq], opt, group, share=len(xs) / len(x)))
    return out


@pytest.mark.parametrize("bad_row", [None, 1])
def test_shards_give_the_whole_batch_update(tmp_path, bad_row):
    """Two ranks on shards of 4 and 3 rows apply the same Adam updates as one process on all 7,
    and report the whole batch's losses; a NaN in one shard makes every rank skip the step."""
    x, y = _batch(bad_row)
    single, opt = _toy()
    expected = _steps(single, opt, x, y, slice(None), None)

    def rank_body(group):
        model, opt = _toy()
        got = _steps(model, opt, x, y, slice(group.rank, None, group.world), group)
        torch.save({"params": model.state_dict(), "got": got}, tmp_path / f"rank{group.rank}.pt")

    group = fork_group(2, rank_body)
    try:
        rank_body(group)
    except BaseException:
        group.abort()
        raise
    group.close()
    for rank in (0, 1):
        res = torch.load(tmp_path / f"rank{rank}.pt", weights_only=False)
        for (lv, pv), (le, pe) in zip(res["got"], expected):
            if le is None:
                assert lv is None and pv is None
            else:
                assert lv == pytest.approx(le, rel=1e-6) and pv[0] == pytest.approx(pe[0], rel=1e-6)
        for k, v in single.state_dict().items():
            torch.testing.assert_close(res["params"][k], v, rtol=1e-5, atol=1e-7, msg=k)
    if bad_row is not None:
        torch.testing.assert_close(res["params"]["0.weight"], _toy()[0].state_dict()["0.weight"])


def test_a_failing_rank_is_reported(tmp_path):
    def rank_body(group):
        if group.rank == 1:
            raise ValueError("boom")

    group = fork_group(2, rank_body)
    with pytest.raises(RuntimeError, match="failed"):
        group.close()


def test_ranks_get_working_compile_pools_after_the_parent_used_them(tmp_path):
    """A fork keeps inductor's kernel-compile thread pool object but not its threads: a rank that
    compiles after its parent has compiled would wait for ever (seen with benchmarks/
    train_scaling.py). fork_group gives the ranks fresh pools."""
    from torch._inductor.async_compile import AsyncCompile, get_compile_threads

    if get_compile_threads() < 2:
        pytest.skip("inductor compiles in the calling thread here (compile_threads < 2)")
    assert AsyncCompile.pool().submit(lambda: 41 + 1).result(timeout=60) == 42   # threads exist

    def rank_body(group):
        if group.rank == 1:
            value = AsyncCompile.pool().submit(lambda: 6 * 7).result(timeout=30)
            (tmp_path / "value").write_text(str(value))

    group = fork_group(2, rank_body)
    rank_body(group)
    group.close(timeout=120)
    assert (tmp_path / "value").read_text() == "42"


def test_two_process_run_writes_one_log_and_resumes_exactly(data_dir, tmp_path):
    kw = dict(processes=2, patches_per_shape=4, patch_schedule="0:24,1:32", train_step="fast")
    full = tr.train(config(data_dir, tmp_path / "full", max_steps=3, **kw))
    assert full.stop_reason == "max_steps" and full.global_step == 3 and full.patches_seen == 24
    part = tr.train(config(data_dir, tmp_path / "part", max_steps=2, **kw))
    more = tr.train(tr.resume_config(tmp_path / "part", max_steps=1))
    assert more.global_step == 3
    assert_same_params(tmp_path / "full", tmp_path / "part")
    log = [json.loads(x) for x in (tmp_path / "full" / "log.jsonl").read_text().splitlines()]
    kinds = [r["kind"] for r in log]
    assert kinds.count("start") == 1 and kinds.count("stop") == 1
    assert log[0]["processes"] == 2
    assert [r["step"] for r in log if r["kind"] == "train"] == [1, 2, 3]
    assert all(r["loss"] > 0 for r in log if r["kind"] == "train")
    assert part.global_step == 2
    state = tr.load_checkpoint(tmp_path / "full")["state"]   # two processes: twice the wall time
    assert state["compute_seconds"]["cpu"] == pytest.approx(2 * state["train_seconds"], rel=1e-9)


def test_two_process_run_forks_its_ranks_anew_for_each_draw_of_the_meshes(tmp_path):
    meshes = cube_meshes(tmp_path / "meshes")
    full = tr.train(redraw_config(meshes, tmp_path / "full", processes=2, max_steps=3))
    assert (full.stop_reason, full.global_step, full.epoch) == ("max_steps", 3, 1)
    part = tr.train(redraw_config(meshes, tmp_path / "part", processes=2, max_steps=2))
    assert (part.stop_reason, part.epoch, part.step_in_epoch) == ("max_steps", 1, 0)
    tr.train(tr.resume_config(tmp_path / "part", max_steps=1))
    assert_same_params(tmp_path / "full", tmp_path / "part")
    log = [json.loads(x) for x in (tmp_path / "full" / "log.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in log if r["kind"] in ("start", "redraw", "stop")] == [
        "start", "stop", "redraw", "stop"]
    assert [r["step"] for r in log if r["kind"] == "train"] == [1, 2, 3]


@pytest.mark.parametrize("change, message", [
    (dict(processes=3, batch_size=2), "at least --processes"),
    (dict(processes=2, device="cuda"), "trains on the CPU"),
    (dict(processes=0), "processes must be an integer"),
    (dict(processes=2, num_threads=2), "one thread per process"),
])
def test_bad_process_settings(data_dir, tmp_path, change, message):
    with pytest.raises(InputError, match=message):
        tr.train(config(data_dir, tmp_path / "run", max_steps=1, **change))
