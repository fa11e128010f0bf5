"""``pcnormal info``: every field against the library call it reports, --json, the timing."""
from __future__ import annotations

import json
import platform

import numpy
import pytest
import scipy
import torch
from click.testing import CliRunner

import pcnormal
from pcnormal.estimators import rates
from pcnormal.cli.main import cli


def run(*args):
    return CliRunner().invoke(cli, ["info", *map(str, args)], catch_exceptions=False)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A fresh rates cache; the C++ kernels loaded first, from the real cache (not rebuilt)."""
    from pcnormal.models import kernels

    kernels.load()
    monkeypatch.setenv("PCNORMAL_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_json_fields_match_the_library(cache):
    from pcnormal.estimate import VARIANTS
    from pcnormal.shipped import default_method, resolve_weights, shipped_weights
    from pcnormal.fastpath import resolve_fast_precision
    from pcnormal.estimators.inference import resolve_device, resolve_precision

    res = run("--json", "--no-bench", "--no-build", "--threads", 3)
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["pcnormal"] == pcnormal.__version__
    assert (info["python"], info["numpy"], info["scipy"], info["torch"]) == (
        platform.python_version(), numpy.__version__, scipy.__version__, torch.__version__)
    assert set(info["extras"]) == {"laspy", "lazrs", "open3d", "matplotlib"}
    import matplotlib
    assert info["extras"]["matplotlib"] == matplotlib.__version__     # the test extra has it
    assert info["cpu"] == {"model": rates.cpu_model(), "arch": platform.machine(),
                           "flags": rates.key_flags()}
    assert set(info["cpu"]["flags"]) <= set(rates.KEY_FLAGS)
    assert info["threads"] == 3
    dev = resolve_device("auto")
    assert info["device"].split(" ")[0] == str(dev)
    assert info["precision_auto"]["model"] == resolve_precision("auto", dev)
    if dev.type == "cpu":
        assert info["precision_auto"]["fast_path"] == resolve_fast_precision("auto", dev)
    assert info["cpp_kernels"] is None                                  # --no-build
    assert info["default_method"] == default_method()
    assert list(info["weights"]) == list(VARIANTS)
    for variant in VARIANTS:
        path = shipped_weights(variant)
        assert info["weights"][variant] == {"path": str(path), "found": path.is_file()}
    if shipped_weights("ours-l").is_file():
        assert info["weights_used"] == str(resolve_weights("ours-l", None))
    assert info["cache_dir"] == str(cache)
    assert info["rates_file"] == str(cache / "rates.json")
    assert info["bench"] is None and info["bench_skipped"] == "--no-bench"
    assert not (cache / "rates.json").exists()                          # nothing timed


def info_device_is_cpu():
    from pcnormal.estimators.inference import resolve_device

    return resolve_device("auto").type == "cpu"


def test_plain_output_is_one_name_value_a_line(cache, tiny_weights):
    res = run("--no-bench", "--weights", tiny_weights)
    assert res.exit_code == 0, res.output
    assert "building them takes 30-60 s the first time" in res.stderr      # said before it
    lines = dict(line.split(": ", 1) for line in res.stdout.splitlines())
    for name in ("pcnormal", "python", "numpy", "scipy", "torch", "laspy", "lazrs", "open3d",
                 "matplotlib", "cpu", "cpu_flags", "threads", "device", "precision_auto",
                 "cpp_kernels", "default_method", "weights_ours-l", "weights_ours",
                 "weights_used", "cache_dir", "rates_file", "bench"):
        assert name in lines, name
    assert lines["pcnormal"] == pcnormal.__version__
    assert lines["weights_used"] == str(tiny_weights)
    assert lines["bench"] == "skipped (--no-bench)"
    if info_device_is_cpu():
        assert lines["whole_cloud_rate"].endswith(
            "patches/s (an estimate: no whole-cloud run measured on this machine yet; the first "
            "one measures it): what a time budget buys patches at")
    from pcnormal.models import kernels
    assert lines["cpp_kernels"] == ("built" if kernels.available() else
                                    f"not built ({kernels.build_error()}); the pure-torch "
                                    "fallback runs")
    assert int(lines["threads"]) >= 1
    res = run("--no-build")
    assert res.exit_code == 0 and "building them" not in res.stderr
    assert "bench: skipped (--no-build)" in res.stdout
    assert "cpp_kernels: not checked (--no-build)" in res.stdout
    res = run("--json", "--no-bench", "--weights", tiny_weights.with_name("missing.safetensors"))
    info = json.loads(res.stdout)
    assert info["weights_used"] is None and "weights file not found" in info["weights_error"]


def test_bench_times_the_network_and_stores_the_rate(cache, tiny_weights, monkeypatch):
    monkeypatch.setattr("pcnormal.cli.info.BENCH_SECONDS", 0.3)
    monkeypatch.setattr(rates, "MIN_SAMPLE_SECONDS", 0.0)
    res = run("--json", "--weights", tiny_weights, "--threads", 1)
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    bench = info["bench"]
    assert info["bench_skipped"] is None and bench["stored"] is True
    assert bench["compiled"] is False and bench["threads"] == 1
    assert bench["patches"] >= 32 and bench["patches"] % 16 == 0      # whole timed batches
    assert bench["patches_per_s"] == pytest.approx(bench["patches"] / bench["seconds"], rel=0.01)
    key = rates.network_key("auto", "auto", 1, None, tiny_weights)
    assert bench["model"] == key.model
    stored = rates.lookup(key)                     # what the next estimate's warning will use
    assert stored.measured and stored.key == key
    assert stored.patches_per_s == pytest.approx(bench["patches_per_s"], rel=0.01)
    if info["device"] == "cpu":
        assert bench["precision"] in ("fp32", "fast", "mixed")
        # whole-cloud runs keep their own rate: until one ran, on bf16 hardware (where "auto"
        # checks per job) the slower of this and the guess, elsewhere this one
        from pcnormal.estimators.inference import cpu_has_bf16

        guess = rates.DEFAULT_CPU_RATE["bf16"] if cpu_has_bf16() else float("inf")
        whole = info["whole_cloud_rate"]
        assert whole["patches_per_s"] == pytest.approx(min(guess, bench["patches_per_s"]),
                                                       rel=0.01)
        assert whole["measured"] == (bench["patches_per_s"] < guess)
