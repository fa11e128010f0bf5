"""benchmarks/speed.py runs end to end (tiny N, eager) and reports what the README quotes."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SPEED = Path(__file__).resolve().parents[1] / "benchmarks" / "speed.py"


@pytest.fixture(scope="module")
def speed():
    spec = importlib.util.spec_from_file_location("speed_benchmark", SPEED)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_speed_benchmark_quick_run(speed, tmp_path):
    r = speed.run_speed_benchmark(variants=["ours-l"], n=32, quick=True, compile=False,
                                  threads=1, cloud=str(tmp_path / "no-such-cloud.xyz"))
    res = r["variants"]["ours-l"]
    impls = {(x["impl"], x["precision"]) for x in res["inference"]}
    assert ("reference", "fp32") in impls and any(i == "fast-eager" for i, _ in impls)
    assert all(x["patches_per_s"] > 0 and x["cpu_s"] > 0 for x in res["inference"] + res["train"])
    assert {x["impl"] for x in res["train"]} >= {"reference"} and len(res["train"]) >= 2
    for prec, a in res["accuracy_by_precision"].items():
        assert 0 <= a["mean_deg"] <= a["max_deg"], prec
    assert set(res["breakdown_reference_s"]) >= {"knn", "encoder", "fusion", "decoder", "pssm",
                                                 "head"}
    text = speed.format_report(r)
    assert "== ours-l" in text and "x ref (wall)" in text and "breakdown reference fp32" in text


def test_speed_benchmark_quick_times_what_auto_can_pick(speed, tmp_path):
    r = speed.run_speed_benchmark(variants=["ours-l"], n=32, quick=True, compile=False,
                                  threads=1, cloud=str(tmp_path / "no-such-cloud.xyz"))
    timed = {x["precision"] for x in r["variants"]["ours-l"]["inference"]
             if x["impl"] != "reference"}
    expected = {"mixed", "fast", "bf16"} if r["machine"]["bf16_hardware"] else {"fp32"}
    assert timed == expected


def test_speed_benchmark_explicit_precisions(speed, tmp_path):
    r = speed.run_speed_benchmark(variants=["ours-l"], n=32, quick=True, compile=False,
                                  threads=1, cloud=str(tmp_path / "no-such-cloud.xyz"),
                                  precisions=["fp32", "mixed"])
    res = r["variants"]["ours-l"]
    assert {x["precision"] for x in res["inference"] if x["impl"] != "reference"} == {"fp32",
                                                                                      "mixed"}
    assert set(res["accuracy_by_precision"]) == {"fp32", "mixed"}
    with pytest.raises(ValueError, match="unknown precision"):
        speed.run_speed_benchmark(variants=["ours-l"], n=32, quick=True, compile=False,
                                  precisions=["fp16"])
