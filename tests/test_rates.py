"""The cache folder rule and the measured network rates (pcnormal.runtime.cache,
pcnormal.estimators.rates)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from pcnormal.estimators import rates
from pcnormal.runtime.cache import cache_dir


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("PCNORMAL_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def key(threads=2, compiled=False, machine="cpu x86_64 Test CPU [avx2]", precision="auto",
        job="points"):
    return rates.RateKey(machine, "ours-l N=448 #0123abcd", precision, threads, compiled, job)


def test_cache_dir_rule(tmp_path, monkeypatch):
    monkeypatch.setenv("PCNORMAL_CACHE_DIR", str(tmp_path / "own"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "own"
    monkeypatch.delenv("PCNORMAL_CACHE_DIR")
    assert cache_dir() == tmp_path / "xdg" / "pcnormal"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "pcnormal"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache_dir() == tmp_path / "home" / ".cache" / "pcnormal"
    assert not (tmp_path / "home").exists()                     # the rule creates nothing


def test_prediction_from_a_stored_rate(cache):
    k = key()
    assert rates.record(k, 100, 10.0)
    seconds, rate = rates.predict(k, 1200)
    assert rate.measured and rate.key == k and rate.patches_per_s == pytest.approx(10.0)
    assert seconds == pytest.approx(120.0)
    assert rates.record(k, 100, 5.0)                 # merged: 100/2 + 100 in 10/2 + 5 s
    entry = json.loads((cache / "rates.json").read_text())["rates"][k.text()]
    assert (entry["patches"], entry["seconds"], entry["threads"]) == (150, 10.0, 2)
    assert rates.predict(k, 1500)[0] == pytest.approx(100.0)
    # a compiled job with only an eager rate: that rate (slower) plus the compile time
    seconds, rate = rates.predict(key(compiled=True), 1500)
    assert rate.key == k and seconds == pytest.approx(100.0 + rates.COMPILE_SECONDS)
    # more threads than measured: the most threads below (slower); fewer than measured: none
    assert rates.record(key(threads=1), 100, 20.0)
    assert rates.lookup(key(threads=4)).key == k
    assert rates.lookup(key(threads=2)).key == k
    assert rates.lookup(key(threads=1)).patches_per_s == pytest.approx(5.0)
    assert rates.lookup(key(precision="fp32")) is None
    assert rates.lookup(rates.dataclasses.replace(k, model="ours N=700 #ffffffff")) is None


def test_default_rate_without_a_measurement(cache, monkeypatch):
    monkeypatch.setattr("pcnormal.estimators.inference.cpu_has_bf16", lambda: True)
    seconds, rate = rates.predict(key(), 400)
    assert not rate.measured and rate.key == key()               # the job it is a guess for
    assert rate.patches_per_s == rates.DEFAULT_CPU_RATE["bf16"]
    assert seconds == pytest.approx(400 / rates.DEFAULT_CPU_RATE["bf16"])
    assert rates.predict(key(precision="fp32"), 400)[1].patches_per_s == \
        rates.DEFAULT_CPU_RATE["fp32"]
    monkeypatch.setattr("pcnormal.estimators.inference.cpu_has_bf16", lambda: False)
    assert rates.predict(key(), 400)[1].patches_per_s == rates.DEFAULT_CPU_RATE["fp32"]
    assert rates.predict(key(machine="cuda NVIDIA H100"), 10 ** 6) == (None, None)


@pytest.mark.parametrize("content", [b"{not json", b"\xff\xfe\x00", b"[1, 2]", b"null",
                                     b'{"format": "pcnormal-rates", "rates": []}',
                                     b'{"format": "other", "rates": {}}'])
def test_a_corrupt_cache_file_reads_as_empty_and_is_replaced(cache, content):
    cache.mkdir()
    (cache / "rates.json").write_bytes(content)
    assert rates.load() == {}
    assert rates.predict(key(), 100)[1].measured is False
    assert rates.record(key(), 100, 4.0)
    assert rates.lookup(key()).patches_per_s == pytest.approx(25.0)


def test_malformed_entries_are_skipped(cache):
    cache.mkdir()
    good = {**rates.dataclasses.asdict(key()), "patches": 50, "seconds": 5}
    bad = [{**good, "seconds": 0}, {**good, "patches": "many"}, {"machine": "x"}, 7,
           {**good, "patches": float("nan")}]
    data = {"format": "pcnormal-rates", "version": 2,
            "rates": {key().text(): good, **{f"bad{i}": b for i, b in enumerate(bad)}}}
    (cache / "rates.json").write_text(json.dumps(data))
    assert list(rates.load()) == [key().text()]
    assert rates.lookup(key(threads=8)).patches_per_s == pytest.approx(10.0)


def test_whole_cloud_jobs_keep_their_own_rate(cache, monkeypatch):
    """"auto" precision runs whole-cloud jobs at "mixed" where query runs pass its check at
    "fast": their rates are kept apart, and a whole-cloud job with only query runs measured is
    predicted at the slower of their rate and the default."""
    monkeypatch.setattr("pcnormal.estimators.inference.cpu_has_bf16", lambda: True)
    default = rates.DEFAULT_CPU_RATE["bf16"]
    whole = key(job="whole-cloud")
    assert whole.text() != key().text()
    assert rates.record(key(), 600, 10.0)                              # query runs: 60/s
    assert rates.predict(key(), 600)[0] == pytest.approx(10.0)
    seconds, rate = rates.predict(whole, 600)                          # faster than the guess
    assert not rate.measured and rate.key == whole
    assert seconds == pytest.approx(600 / default)
    assert rates.record(whole, 400, 10.0)                              # a whole-cloud run: 40/s
    seconds, rate = rates.predict(whole, 600)
    assert rate.measured and rate.key == whole and seconds == pytest.approx(15.0)
    assert rates.lookup(key()).patches_per_s == pytest.approx(60.0)     # unchanged
    # a machine slower than the guess: the query runs' rate is the better (longer) estimate
    slow = key(machine="cpu x86_64 Slow CPU [avx2]")
    assert rates.record(slow, 100, 10.0)
    rate = rates.lookup(rates.dataclasses.replace(slow, job="whole-cloud"))
    assert rate.measured and rate.key == slow and rate.patches_per_s == pytest.approx(10.0)
    # where both kinds run the same arithmetic, the query runs' rate as it is
    fixed = key(precision="fp32")
    assert rates.record(fixed, 600, 10.0)
    rate = rates.lookup(rates.dataclasses.replace(fixed, job="whole-cloud"))
    assert rate.measured and rate.key == fixed and rate.patches_per_s == pytest.approx(60.0)
    monkeypatch.setattr("pcnormal.estimators.inference.cpu_has_bf16", lambda: False)
    other = key(machine="cpu x86_64 Other CPU [avx2]")
    assert rates.record(other, 600, 10.0)
    assert rates.lookup(rates.dataclasses.replace(other, job="whole-cloud")).patches_per_s \
        == pytest.approx(60.0)                                   # fp32 "auto": no check
    with pytest.raises(ValueError, match="job must be one of"):
        rates.network_key(job="everything")


def test_entries_of_the_earlier_format_are_dropped(cache):
    """Version 1 kept no kind of job ("auto" rates of both kinds merged): its entries are not
    used, and the next write leaves them out."""
    cache.mkdir()
    old = {k: v for k, v in rates.dataclasses.asdict(key()).items() if k != "job"}
    text = " | ".join(key().text().split(" | ")[:-1])
    (cache / "rates.json").write_text(json.dumps(
        {"format": "pcnormal-rates", "version": 1,
         "rates": {text: {**old, "patches": 50, "seconds": 5}}}))
    assert rates.load() == {} and rates.lookup(key()) is None
    assert rates.record(key(job="whole-cloud"), 100, 4.0)
    stored = json.loads((cache / "rates.json").read_text())
    assert stored["version"] == rates.FORMAT_VERSION == 2
    assert list(stored["rates"]) == [key(job="whole-cloud").text()]


def test_an_unwritable_cache_never_raises(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("PCNORMAL_CACHE_DIR", str(blocker / "cache"))
    assert rates.record(key(), 100, 4.0) is False
    assert rates.load() == {} and rates.predict(key(), 100)[1].measured is False


def test_too_small_a_sample_is_not_recorded(cache):
    assert not rates.record(key(), rates.MIN_SAMPLE_PATCHES - 1, 10.0)
    assert not rates.record(key(), 1000, rates.MIN_SAMPLE_SECONDS / 2)
    assert not (cache / "rates.json").exists()


def test_rate_meter_times_from_the_second_batch(cache, monkeypatch):
    from pcnormal.estimators.inference import COMPILE_MIN_QUERIES

    now = [0.0]
    meter = rates.RateMeter(views=2, clock=lambda: now[0], cpu_clock=lambda: 2 * now[0])
    seen = []

    def inner_phase(name, total):
        seen.append((name, total))
        return lambda n: seen.append(n)

    phase = meter.phase(inner_phase)
    calibrate = phase("calibrate", 192)
    for t in (1.0, 2.0):                       # calibrate is not timed (it loads the model)
        now[0] = t
        calibrate(96)
    net = phase("network", COMPILE_MIN_QUERIES)
    for t, n in ((10.0, 64), (12.0, 64), (13.0, 32)):
        now[0] = t
        net(n)
    refine = phase("refine", 200)
    for t, n in ((20.0, 64), (21.0, 64), (22.0, 64), (22.5, 8)):
        now[0] = t
        refine(n)
    assert seen[:3] == [("calibrate", 192), 96, 96]              # every call passed on
    assert meter.samples() == {True: (2 * 96, 3.0), False: (2 * 136, 2.5)}
    meter.record(key())
    assert rates.lookup(key()).patches_per_s == pytest.approx(272 / 2.5)
    assert rates.lookup(key(compiled=True)).patches_per_s == pytest.approx(64.0)
    plain = rates.RateMeter()
    tick = plain.progress(None, 10)
    tick(10)                                   # one batch: nothing to time
    assert plain.samples() == {}


@pytest.mark.parametrize("cpu_per_second, stored", [(2.0, True), (1.5, True), (1.0, False)])
def test_a_rate_measured_on_a_shared_cpu_is_not_stored(cache, cpu_per_second, stored):
    # two threads asked for: a process that got one core's worth shared the machine
    now = [0.0]
    meter = rates.RateMeter(clock=lambda: now[0], cpu_clock=lambda: cpu_per_second * now[0])
    tick = meter.progress(None, 1000)
    for t in (1.0, 3.0, 5.0, 7.0):
        now[0] = t
        tick(64)
    assert meter.cpu_share() == pytest.approx(cpu_per_second)
    assert meter.loaded(2) is not stored and not meter.loaded(1)
    meter.record(key(threads=2))
    assert (rates.lookup(key(threads=2)) is not None) is stored
    gpu = rates.RateMeter(device_type="cuda", clock=lambda: now[0], cpu_clock=lambda: 0.0)
    tick = gpu.progress(None, 1000)
    for t in (8.0, 9.0, 10.0):
        now[0] = t
        tick(64)
    assert not gpu.loaded(2)                 # a GPU run's host CPU time says nothing


def test_network_key_fingerprints_the_architecture(tmp_path):
    from pcnormal.models import build_model, save_weights

    a = save_weights(build_model("ours-l", patch_size=64, n_blocks=1), tmp_path / "a.safetensors")
    b = save_weights(build_model("ours-l", patch_size=64, n_blocks=1, loss_sin=0.5),
                     tmp_path / "b.safetensors")
    c = save_weights(build_model("ours-l", patch_size=64, n_blocks=2), tmp_path / "c.safetensors")
    ka = rates.network_key("cpu", "auto", 3, None, a, compiled=True)
    assert ka.threads == 3 and ka.compiled and ka.precision == "auto"
    assert ka.model.startswith("ours-l N=64 #") and ka.machine.startswith("cpu ")
    assert rates.network_key("cpu", "auto", 3, None, b, compiled=True) == ka    # loss only
    assert rates.network_key("cpu", "auto", 3, None, c).model != ka.model
    assert rates.network_key("cpu", "auto", 3, None, tmp_path / "none.safetensors") is None
    assert Path(rates.rates_path()).name == "rates.json"


@pytest.fixture()
def inductor(tmp_path, monkeypatch):
    """An inductor cache folder of the test's own (its marks say what compiled there), and no
    graph compiled in this process."""
    from pcnormal.estimators import inference

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    monkeypatch.setattr(inference, "_compiled_here", set())
    return tmp_path / "inductor"


def test_compiling_pays_sooner_once_the_configuration_is_cached(cache, inductor):
    """Cold: COMPILE_MIN_QUERIES and COMPILE_SECONDS; a configuration compiled with this cache
    folder before: the cached threshold and load time; compiled in this process: one
    micro-batch and nothing to add. The rate keys, predictions and the meter follow it."""
    from pcnormal.estimators import inference
    from pcnormal.fastpath import compiling
    from pcnormal.fastpath.runner import DEFAULT_MICRO_BATCH

    k, model = key(), key().model
    cold, cached = inference.COMPILE_MIN_QUERIES, inference.COMPILE_MIN_QUERIES_CACHED
    assert DEFAULT_MICRO_BATCH < cached < cold
    assert inference.compile_min_queries(model, "auto") == cold
    assert not rates.with_compile(k, cold - 1).compiled and rates.with_compile(k, cold).compiled
    assert rates.compile_seconds(rates.with_compile(k, cold)) == rates.COMPILE_SECONDS
    assert rates.with_compile(None, cold) is None
    gpu = key(machine="cuda NVIDIA Test")
    assert not rates.with_compile(gpu, 10 ** 6).compiled             # compiling is CPU-only
    meter = rates.RateMeter(key=k)
    before = meter.progress(None, cached)           # decided when the call starts: cold here

    compiling.mark_configuration_cached(model, "auto")
    assert (inductor / "pcnormal-graphs").is_dir()
    assert inference.compile_min_queries(model, "auto") == cached
    assert inference.compile_min_queries(model, "fp32") == cold      # another precision's graph
    assert inference.compile_min_queries("ours N=700 #ffffffff", "auto") == cold
    assert rates.with_compile(k, cached).compiled and not rates.with_compile(k, cached - 1).compiled
    assert rates.compile_seconds(rates.with_compile(k, cached)) == rates.COMPILE_SECONDS_CACHED
    assert rates.compile_seconds(k) == 0.0
    after = meter.progress(None, cached)
    inference._compiled_here.add((model, "auto"))
    assert inference.compile_min_queries(model, "AUTO") == DEFAULT_MICRO_BATCH
    assert rates.compile_seconds(rates.with_compile(k, DEFAULT_MICRO_BATCH)) == 0.0
    small = meter.progress(None, DEFAULT_MICRO_BATCH)
    for tick in (before, after, small):
        for n in (4, 4, 4):
            tick(n)
    streams = meter._streams
    assert [s["compiled"] for s in streams] == [False, True, True]
    seconds, rate = rates.predict(rates.with_compile(k, cached), 1000)
    assert seconds == pytest.approx(1000 / rate.patches_per_s)           # no compile to add


def test_a_call_compiles_by_the_shared_rule(inductor, tiny_weights, monkeypatch):
    """mambahfit_normals decides compile="auto" by will_compile on the model's fingerprint, the
    one its rate key carries."""
    import numpy as np

    from pcnormal.data.synthetic import sphere
    from pcnormal.estimators import inference
    from pcnormal.fastpath import compiling
    from pcnormal.models import load_weights

    model = load_weights(tiny_weights)
    key = rates.network_key("cpu", "auto", 1, None, tiny_weights)
    assert key.model == inference._fingerprint(model, model.cfg.patch_size)
    asked = []
    real = inference._fast_fn

    def spy(m, prec, do_compile):
        asked.append((prec, do_compile))
        return real(m, prec, False)                     # run eagerly: the decision is tested

    monkeypatch.setattr(inference, "_fast_fn", spy)
    monkeypatch.setattr(inference, "COMPILE_MIN_QUERIES_CACHED", 20)
    points = sphere(200)[0]
    inference.mambahfit_normals(points, model, np.arange(30), precision="fp32", device="cpu")
    compiling.mark_configuration_cached(key.model, "fp32")
    inference.mambahfit_normals(points, model, np.arange(30), precision="fp32", device="cpu")
    inference.mambahfit_normals(points, model, np.arange(19), precision="fp32", device="cpu")
    assert asked == [("fp32", False), ("fp32", True), ("fp32", False)]
    assert (key.model, "fp32") not in inference._compiled_here      # nothing compiled
