"""The example scripts run and do what their docstrings say."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(*args):
    res = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    return res.stdout


def test_api_example():
    out = _run("examples/api.py")
    for method in ("pca", "jet"):
        m = re.search(rf"{method}: RMSE ([\d.]+) deg, ([\d.]+)% pointing outward", out)
        assert m and float(m.group(1)) < 5.0 and float(m.group(2)) == 100.0


def test_poisson_example_needs_oriented_normals(tmp_path):
    pytest.importorskip("open3d")
    pat = r"watertight (\w+), volume ([\d.na]+) \(exact ([\d.]+)\)"
    good = re.search(pat, _run("examples/poisson.py", "--out", str(tmp_path / "a.ply")))
    assert good and good.group(1) == "True"
    assert abs(float(good.group(2)) / float(good.group(3)) - 1) < 0.02
    bad = re.search(pat, _run("examples/poisson.py", "--orient", "none",
                              "--out", str(tmp_path / "b.ply")))
    assert bad and bad.group(1) == "False"          # unoriented normals: a broken surface


def test_poisson_example_reconstructs_from_a_file_of_normals(tmp_path):
    pytest.importorskip("open3d")
    normals = tmp_path / "torus_normals.ply"
    subprocess.run([sys.executable, "-m", "pcnormal", "estimate", "examples/torus.ply",
                    "--method", "pca", "-k", "20", "--orient", "mst", "-o", str(normals),
                    "--quiet"], cwd=REPO, check=True)
    out = _run("examples/poisson.py", "--normals", str(normals), "--out", str(tmp_path / "m.ply"))
    m = re.search(r"watertight (\w+), volume ([\d.na]+) \(exact ([\d.]+)\)", out)
    assert m and m.group(1) == "True" and abs(float(m.group(2)) / float(m.group(3)) - 1) < 0.02
