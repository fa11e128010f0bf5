"""Packaging: what a wheel ships, where the installed package finds its weights, and what it says
when it cannot use them or cannot build its C++ kernels.

The wheel and sdist tests build from a copy of the source tree (seconds). The end-to-end test
installs that wheel into a fresh virtual environment outside the source tree and runs
``pcnormal estimate`` there (a minute or two): it runs where ``PCNORMAL_TEST_WHEEL=1`` is set, as
``.ci/run`` does.
"""
from __future__ import annotations

import importlib
import logging
import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner

from pcnormal.cli import options
from pcnormal.cli.main import cli
from pcnormal.models import kernels
from pcnormal.data.synthetic import sphere

est = importlib.import_module("pcnormal.estimate")   # the module, not the function
shipped = importlib.import_module("pcnormal.shipped")

REPO = Path(__file__).resolve().parents[1]
WEIGHTS = sorted((REPO / "weights").glob("*.safetensors"))
CARDS = sorted((REPO / "weights").glob("*.md"))
# What a build reads: no VCS folder, build leftovers, caches or local runs (a clean checkout has
# none of them).
_NOT_SOURCE_TOP = {".git", "build", "dist", "runs", "data", "venv", ".venv"}
_NOT_SOURCE = shutil.ignore_patterns("*.egg-info", "__pycache__", ".pytest_cache", "*.pyc")


def _source_copy(dest: Path) -> Path:
    def ignore(folder, names):
        top = _NOT_SOURCE_TOP if Path(folder) == REPO else set()
        return top.union(_NOT_SOURCE(folder, names))

    shutil.copytree(REPO, dest, ignore=ignore)
    return dest


def _package_data_files() -> list[str]:
    """Every file under pcnormal/ that is not Python or a cache: each must ship."""
    out = []
    for path in sorted((REPO / "pcnormal").rglob("*")):
        rel = path.relative_to(REPO)
        if path.is_file() and path.suffix not in (".py", ".pyc") and "__pycache__" not in \
                rel.parts:
            out.append(rel.as_posix())
    return out


def _packages() -> list[str]:
    """Every folder under pcnormal/ with Python files in it, as a path in a wheel."""
    return sorted({p.parent.relative_to(REPO).as_posix()
                   for p in (REPO / "pcnormal").rglob("*.py") if "__pycache__" not in p.parts})


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the source tree, as `pip install .` builds it."""
    root = tmp_path_factory.mktemp("wheel")
    src = _source_copy(root / "src")
    out = root / "dist"
    run = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out),
                          str(src)], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    (path,) = out.glob("pcnormal-*.whl")
    return path


@pytest.mark.skipif(not WEIGHTS, reason="no weights in the repository")
def test_wheel_ships_the_weights_the_kernel_source_and_every_package(wheel):
    with zipfile.ZipFile(wheel) as zf:
        sizes = {i.filename: i.file_size for i in zf.infolist()}
        meta = next(zf.read(n).decode() for n in sizes if n.endswith(".dist-info/METADATA"))
    for path in WEIGHTS + CARDS:                   # byte for byte the repository's files
        assert sizes.get(f"pcnormal/weights/{path.name}") == path.stat().st_size, path.name
    assert not [n for n in sizes if n.endswith(".png")]               # the curves stay behind
    assert "pcnormal/models/_cpu_kernels.cpp" in sizes
    missing = [f for f in _package_data_files() if f not in sizes]
    assert not missing, f"not in the wheel (add to package-data in pyproject.toml): {missing}"
    missing = [p for p in _packages() if f"{p}/__init__.py" not in sizes
               and not any(n.startswith(p + "/") and n.endswith(".py") for n in sizes)]
    assert not missing, f"packages missing from the wheel (setup.py): {missing}"
    assert not [n for n in sizes if n.startswith(("weights/", "tests/"))]   # no top-level extras
    requires = [line.split(":", 1)[1].strip() for line in meta.splitlines()
                if line.startswith("Requires-Dist:") and "extra ==" not in line]
    assert any(r.startswith("ninja") for r in requires), requires


@pytest.mark.skipif(not WEIGHTS, reason="no weights in the repository")
def test_sdist_ships_the_weights_and_the_kernel_source(tmp_path):
    src = _source_copy(tmp_path / "src")
    run = subprocess.run([sys.executable, "-c", "import sys; from setuptools import build_meta; "
                          "print(build_meta.build_sdist(sys.argv[1]))", str(tmp_path / "dist")],
                         cwd=src, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    name = run.stdout.strip().splitlines()[-1]
    with tarfile.open(tmp_path / "dist" / name) as tf:
        names = {m.name.split("/", 1)[1] for m in tf.getmembers() if "/" in m.name}
    for path in WEIGHTS + CARDS:
        assert f"weights/{path.name}" in names
    assert {"setup.py", "pyproject.toml", "pcnormal/models/_cpu_kernels.cpp"} <= names


# ------------------------------------------------------------------------------------------------
# Where the weights are found
# ------------------------------------------------------------------------------------------------
@pytest.mark.skipif(not WEIGHTS, reason="no weights in the repository")
def test_weights_lookup_order_and_override(tmp_path, monkeypatch):
    monkeypatch.delenv("PCNORMAL_WEIGHTS_DIR", raising=False)
    # A source checkout: no pcnormal/weights/, so the repository's weights/.
    assert shipped.shipped_weights("ours-l") == REPO / "weights" / "mambahfit-ours-l.safetensors"
    assert shipped.default_method() == "mambahfit" and shipped.fallback_notice() is None
    # An installed package's own folder comes first.
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "mambahfit-ours-l.safetensors").symlink_to(REPO / "weights" /
                                                      "mambahfit-ours-l.safetensors")
    monkeypatch.setattr(shipped, "_PACKAGE_WEIGHTS", pkg)
    assert shipped.weights_dir_candidates()[0] == pkg
    assert shipped.shipped_weights("ours-l") == pkg / "mambahfit-ours-l.safetensors"
    assert shipped.resolve_weights("ours-l", None) == pkg / "mambahfit-ours-l.safetensors"
    assert shipped.weights_dir() == pkg
    if (REPO / "weights" / "mambahfit-ours.safetensors").is_file():   # per file: ours from repo
        assert shipped.shipped_weights("ours") == REPO / "weights" / "mambahfit-ours.safetensors"
    # PCNORMAL_WEIGHTS_DIR overrides both, read on each call.
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.setenv("PCNORMAL_WEIGHTS_DIR", str(empty))
    assert shipped.weights_dir_candidates() == [empty]
    assert shipped.shipped_weights("ours-l") == empty / "mambahfit-ours-l.safetensors"
    assert shipped.default_method() == "pca"
    assert shipped.default_method(model="ours-l") == "mambahfit"       # asked for: no fallback
    assert shipped.default_method(weights="x.safetensors") == "mambahfit"
    notice = shipped.fallback_notice()
    assert notice is not None and str(empty) in notice and "pca" in notice
    with pytest.raises(shipped.WeightsError, match="not found .*PCNORMAL_WEIGHTS_DIR"):
        shipped.resolve_weights("ours-l", None)


def test_library_fallback_is_logged_once(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("PCNORMAL_WEIGHTS_DIR", str(tmp_path))
    monkeypatch.setattr(est, "_fallback_said", False)
    points, normals = sphere(2000, seed=3)
    with caplog.at_level(logging.WARNING, logger="pcnormal"):
        first = est.estimate(points)
        second = est.estimate(points)
    said = [r for r in caplog.records if r.name == "pcnormal.estimate"]
    assert len(said) == 1 and "so the method is pca" in said[0].getMessage()
    assert np.array_equal(first, est.estimate(points, method="pca")) and np.array_equal(first,
                                                                                        second)
    cos = np.abs(np.einsum("ij,ij->i", first, normals))
    assert np.median(np.degrees(np.arccos(np.clip(cos, 0, 1)))) < 2.0


def test_cli_says_the_fallback_even_with_quiet(tmp_path, monkeypatch):
    monkeypatch.setenv("PCNORMAL_WEIGHTS_DIR", str(tmp_path / "nothing-here"))
    monkeypatch.setattr("pcnormal.cli.options.keep_freed_memory", lambda: True)
    points, _ = sphere(300, seed=2)
    cloud = tmp_path / "ball.xyz"
    np.savetxt(cloud, points, fmt="%.9f")
    for extra, summary in (([], True), (["--quiet"], False)):
        out = tmp_path / f"out{len(extra)}.xyz"
        res = CliRunner().invoke(cli, ["estimate", str(cloud), "-o", str(out), *extra],
                                 catch_exceptions=False)
        assert res.exit_code == 0, res.output
        lines = res.stderr.splitlines()
        said = [line for line in lines if "default model's weights" in line]
        assert len(said) == 1 and said[0].startswith("pcnormal: warning:"), lines
        assert "nothing-here" in said[0] and "pca" in said[0]
        assert any("(pca," in line for line in lines) == summary
        assert out.is_file()


# ------------------------------------------------------------------------------------------------
# A failed kernel build
# ------------------------------------------------------------------------------------------------
_BUILD_LOG = ("Error building extension 'pcnormal_cpu_kernels_0123456789': [1/2] c++ -MMD -MF "
              "main.o.d -O3 -c /tmp/x/main.cpp -o main.o \nFAILED: main.o \nc++ -MMD -MF main.o.d "
              "-O3 -c /tmp/x/main.cpp -o main.o \nIn file included from /tmp/x/main.cpp:3:\n"
              "/tmp/x/main.cpp:12:5: error: 'foo' was not declared in this scope\n"
              "ninja: build stopped: subcommand failed.\n")


@pytest.fixture
def failed_build(monkeypatch):
    """kernels.load() as on a machine whose build fails (the real state is restored after)."""
    monkeypatch.delenv("PCNORMAL_NO_CPP_KERNELS", raising=False)
    for name, value in (("_tried", False), ("_ext", None), ("_error", None)):
        monkeypatch.setattr(kernels, name, value)
    calls = []

    def build():
        calls.append(1)
        raise RuntimeError(_BUILD_LOG)

    monkeypatch.setattr(kernels, "_build", build)
    return calls


def test_failed_kernel_build_is_one_line_said_once(failed_build, caplog):
    with caplog.at_level(logging.WARNING, logger="pcnormal"):
        assert kernels.load() is None and not kernels.available() and kernels.load() is None
    assert failed_build == [1]                                       # tried once
    error = kernels.build_error()
    assert error == ("RuntimeError: Error building extension 'pcnormal_cpu_kernels_0123456789': "
                     "error: 'foo' was not declared in this scope")
    said = [r.getMessage() for r in caplog.records if r.name == "pcnormal.models.kernels"]
    assert said == [f"the C++ CPU kernels could not be built ({error}); MambaH-Fit uses the "
                    f"slower pure-torch path"]


def test_kernels_disabled_on_purpose_say_nothing(failed_build, monkeypatch, caplog):
    monkeypatch.setenv("PCNORMAL_NO_CPP_KERNELS", "1")
    with caplog.at_level(logging.WARNING, logger="pcnormal"):
        assert kernels.load() is None
    assert failed_build == [] and kernels.build_error() == "disabled by PCNORMAL_NO_CPP_KERNELS"
    assert not [r for r in caplog.records if r.name.startswith("pcnormal")]


def test_cli_prints_library_warnings_but_not_with_quiet(failed_build):
    @click.command()
    @options.quiet
    def probe(quiet):
        kernels.load()
        click.echo("done")

    loud = CliRunner().invoke(probe, [], catch_exceptions=False)
    lines = loud.stderr.splitlines()
    assert lines == [f"pcnormal: warning: the C++ CPU kernels could not be built "
                     f"({kernels.build_error()}); MambaH-Fit uses the slower pure-torch path"]
    assert loud.stdout == "done\n"                                  # never on stdout
    kernels._tried = False                                          # a fresh process, quiet
    quiet = CliRunner().invoke(probe, ["--quiet"], catch_exceptions=False)
    assert quiet.stderr == "" and quiet.stdout == "done\n" and failed_build == [1, 1]


def test_build_error_summaries():
    assert kernels._summary(RuntimeError("Ninja is required to load C++ extensions (pip install "
                                         "ninja to get it)")) == (
        "RuntimeError: Ninja is required to load C++ extensions (pip install ninja to get it)")
    log = ("Error building extension 'x': [1/2] c++ -c a.cpp -o a.o \nFAILED: [code=127] a.o \n"
           "c++ -c a.cpp -o a.o \n/bin/sh: 1: c++: not found\n"
           "ninja: build stopped: subcommand failed.\n")
    assert kernels._summary(RuntimeError(log)) == (
        "RuntimeError: Error building extension 'x': /bin/sh: 1: c++: not found")
    long = kernels._summary(OSError("x" * 1000))
    assert len(long) == 300 and long.endswith("...") and "\n" not in long


def test_build_finds_the_ninja_package_off_path(monkeypatch):
    ninja = pytest.importorskip("ninja")
    if not os.path.isfile(os.path.join(ninja.BIN_DIR, "ninja")):
        pytest.skip("the ninja package has no executable here")
    monkeypatch.setenv("PATH", "/nonexistent")
    with kernels._ninja_on_path():
        assert shutil.which("ninja") == os.path.join(ninja.BIN_DIR, "ninja")
    assert os.environ["PATH"] == "/nonexistent"
    monkeypatch.setenv("PATH", ninja.BIN_DIR)
    with kernels._ninja_on_path():                  # already on PATH: left alone
        assert os.environ["PATH"] == ninja.BIN_DIR


# ------------------------------------------------------------------------------------------------
# End to end: the wheel in a fresh environment, outside the source tree (slow; CI runs it)
# ------------------------------------------------------------------------------------------------
_CHECK = r"""
import json, sys
import numpy as np
import pcnormal
from pcnormal import io
from pcnormal.shipped import default_method, shipped_weights
from pcnormal.models import kernels

out = io.read(sys.argv[1])
truth = np.load(sys.argv[2])
cos = np.abs(np.einsum("ij,ij->i", out.normals, truth))
print(json.dumps({"package": pcnormal.__file__, "weights": str(shipped_weights("ours-l")),
                  "default": default_method(), "kernels": kernels.available(),
                  "kernel_error": kernels.build_error(),
                  "median_deg": float(np.median(np.degrees(np.arccos(np.clip(cos, 0, 1)))))}))
"""


@pytest.mark.skipif(os.environ.get("PCNORMAL_TEST_WHEEL") != "1",
                    reason="slow (a fresh venv and a network run): set PCNORMAL_TEST_WHEEL=1, "
                           "as .ci/run does")
@pytest.mark.skipif(not WEIGHTS, reason="no weights in the repository")
def test_wheel_in_a_fresh_venv_runs_the_default_model(wheel, tmp_path):
    import json

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)   # no system packages
    py, exe = venv / "bin" / "python", venv / "bin" / "pcnormal"
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PCNORMAL_WEIGHTS_DIR", "PCNORMAL_NO_CPP_KERNELS",
                        "VIRTUAL_ENV", "PYTHONHOME")}
    # Not activated: no venv's bin/ on PATH (the kernels find the ninja package anyway). The
    # kernels build in a folder of their own (a shared cache would be rebuilt for each torch
    # location in turn), as a first install would.
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", os.defpath).split(os.pathsep)
                                  if p and not Path(p, "activate").exists())
    env["TORCH_EXTENSIONS_DIR"] = str(tmp_path / "torch_extensions")

    def run(*cmd, cwd):
        res = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True,
                             text=True, timeout=900)
        assert res.returncode == 0, f"{cmd}\n{res.stdout}\n{res.stderr}"
        return res

    work = tmp_path / "work"                        # outside the source tree
    work.mkdir()
    run(py, "-m", "pip", "install", "-q", "torch==2.13.0", cwd=work)
    run(py, "-m", "pip", "install", "-q", wheel, cwd=work)
    # A sphere dense enough for the network's 700-point patches, estimated at 100 of its points
    # (100 patches: seconds).
    run(py, "-c", "import numpy as np; from pcnormal import io; "
                  "from pcnormal.data import synthetic; "
                  "p, n = synthetic.sphere(3000, seed=5); "
                  "q = np.random.default_rng(0).choice(len(p), 100, replace=False); "
                  "np.savetxt('q.pidx', q, fmt='%d'); np.save('truth.npy', n[q]); "
                  "io.write(io.PointCloud(p), None, 'ball.ply')", cwd=work)
    res = run(exe, "estimate", "ball.ply", "--query-indices", "q.pidx", cwd=work)
    lines = res.stderr.splitlines()
    assert any(line.startswith("wrote 100 normals (mambahfit at the query points")
               for line in lines), res.stderr
    assert not [line for line in lines if "default model's weights" in line], res.stderr
    got = json.loads(run(py, "-c", _CHECK, "ball_normals.ply", "truth.npy",
                         cwd=work).stdout.splitlines()[-1])
    site = venv.resolve()
    assert Path(got["package"]).resolve().is_relative_to(site), got      # not the source tree
    assert Path(got["weights"]).resolve().is_relative_to(site), got
    assert got["default"] == "mambahfit"
    assert got["median_deg"] < 1.5, got                # measured: 0.49 deg
    if shutil.which("c++", path=env["PATH"]) or shutil.which("g++", path=env["PATH"]):
        assert got["kernels"], got                  # the shipped .cpp built (or was cached)
        assert not [line for line in lines if "could not be built" in line], res.stderr
    else:
        assert any("C++ CPU kernels could not be built" in line for line in lines), res.stderr
