"""scripts/train_on_device.sh end to end on this CPU: prepare a tiny run, run the burst with
DEVICE=cpu into a local $OUT, import it back, and resume it here."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import pcnormal.train as tr

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_train import config, synthetic_set  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "train_on_device.sh"

pytestmark = pytest.mark.skipif(shutil.which("git") is None or not (REPO / ".git").exists(),
                                reason="prepare measures the work tree with git")


def _script(*args, **env):
    full = {**os.environ, "PYTHON": sys.executable, **env}
    return subprocess.run(["bash", str(SCRIPT), *map(str, args)], env=full, capture_output=True,
                          text=True, timeout=600)


def test_prepare_burst_import_resume(tmp_path):
    run = tmp_path / "run"
    tr.train(config(synthetic_set(tmp_path / "data"), run, max_steps=1, epochs=3))
    pack = REPO / "runs" / f"device_pack_test_{os.getpid()}"      # git-ignored, inside the repo
    try:
        res = _script("prepare", run, PACK=pack)
        assert res.returncode == 0, res.stderr
        assert res.stdout.strip().startswith('run(command="bash scripts/train_on_device.sh run 7"')
        assert f'carry=["{pack.relative_to(REPO)}"]' in res.stdout
        out = tmp_path / "out"
        out.mkdir()
        res = _script("run", 2, PACK=pack, OUT=out, DEVICE="cpu", WORKERS="1",
                      BURST_WORK=tmp_path / "burst")
        assert res.returncode == 0, res.stdout + res.stderr
    finally:
        shutil.rmtree(pack, ignore_errors=True)
    burst = json.loads((out / "burst.json").read_text())
    assert burst["stop_reason"] == "done" and burst["incoming"] == "exact"
    assert burst["global_step"] == 3 * (4 * 4 // 8)   # 3 epochs of 4 shapes x 4 centres / 8
    names = sorted(p.name for p in out.iterdir())
    assert len(names) <= 8 and all((out / n).stat().st_size <= 16 << 20 for n in names)
    res = _script("import", out, run)
    assert res.returncode == 0, res.stderr
    assert tr.load_checkpoint(run)["state"]["global_step"] == burst["global_step"]
    assert tr.load_checkpoint(run)["config"]["data"] == [str(tmp_path / "data")]  # paths here
    # The local run has moved on (a later step): an import of the older burst is refused.
    tr.train(tr.resume_config(run, epochs=4))
    res = _script("import", out, run)
    assert res.returncode != 0 and "newer than" in res.stderr


def test_prepare_warns_when_the_pack_cannot_travel(tmp_path):
    run = tmp_path / "run"
    tr.train(config(synthetic_set(tmp_path / "data"), run, max_steps=1))
    res = _script("prepare", run, PACK=tmp_path / "pack")
    assert res.returncode == 0, res.stderr
    assert res.stdout == "" and "outside the repository" in res.stderr


def test_prepare_says_when_the_checkpoint_cannot_travel(tmp_path):
    run = tmp_path / "run"
    tr.train(config(synthetic_set(tmp_path / "data"), run, max_steps=1))
    pack = REPO / "runs" / f"device_pack_test_{os.getpid()}"
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO,
                            capture_output=True, check=True).stdout.split(b"\0")
    tree = sum(os.path.getsize(REPO / f.decode()) for f in listed if f
               and os.path.isfile(REPO / f.decode()))
    try:
        # A limit that the work tree and data nearly fill: no room for the checkpoint.
        res = _script("prepare", run, PACK=pack, TRAVEL_MIB=str(tree / 2**20 + 2))
    finally:
        shutil.rmtree(pack, ignore_errors=True)
    assert res.returncode != 0 and "cannot travel" in res.stderr
    assert "Traceback" not in res.stderr
