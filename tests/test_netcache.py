"""Network normals kept per cloud on disk: reuse, invalidation, and the benchmark's --cache."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from pcnormal.cli.main import cli
from pcnormal.estimate import estimate
from pcnormal.estimators.netcache import NetworkCache
from pcnormal.data.synthetic import sphere


class Counting:
    """A stand-in network: each point's normal is its own direction from the centre."""

    def __init__(self, points):
        self.points, self.asked = points, []

    def __call__(self, idx, bar=None):
        idx = np.asarray(idx)
        self.asked.append(idx.copy())
        if bar is not None:
            bar(len(idx))
        p = self.points[idx]
        return p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.fixture
def cloud():
    return sphere(500, seed=3)[0]


def test_a_second_run_computes_only_what_the_first_did_not(tmp_path, cloud):
    net = Counting(cloud)
    first = NetworkCache(tmp_path / "c.npz", cloud, {"w": "a"}).wrap(net)
    a = first(np.array([5, 9, 9, 2]))
    assert np.array_equal(net.asked[0], [2, 5, 9])          # each point once, duplicates too
    # a new cache object (another process) reads the file: only 7 and 11 are new
    done = []
    second = NetworkCache(tmp_path / "c.npz", cloud, {"w": "a"})
    assert second.known == 3
    b = second.wrap(net)(np.array([9, 7, 2, 11]), done.append)
    assert np.array_equal(net.asked[1], [7, 11]) and second.computed == 2
    assert sum(done) == 4                                    # the bar still reaches 4 of 4
    assert np.array_equal(b[0], a[1]) and np.array_equal(b[2], a[3])
    np.testing.assert_allclose(b, net(np.array([9, 7, 2, 11])))
    # every point (idx None): the rest are computed, nothing twice
    all_ = NetworkCache(tmp_path / "c.npz", cloud, {"w": "a"}).wrap(net)(None)
    assert len(net.asked[3]) == len(cloud) - 5 and all_.shape == (len(cloud), 3)


def test_another_network_or_cloud_or_a_corrupt_file_starts_empty(tmp_path, cloud):
    path = tmp_path / "c.npz"
    NetworkCache(path, cloud, {"w": "a"}).wrap(Counting(cloud))(np.arange(10))
    assert NetworkCache(path, cloud, {"w": "a"}).known == 10
    assert NetworkCache(path, cloud, {"w": "b"}).known == 0          # other weights
    moved = cloud.copy()
    moved[0, 0] += 1e-12
    assert NetworkCache(path, moved, {"w": "a"}).known == 0          # other points
    path.write_bytes(b"not an npz")
    broken = NetworkCache(path, cloud, {"w": "a"})
    assert broken.known == 0
    broken.wrap(Counting(cloud))(np.arange(3))                       # replaced, readable again
    assert NetworkCache(path, cloud, {"w": "a"}).known == 3
    assert not list(tmp_path.glob(".*tmp*"))                        # no temporary left behind


def test_estimate_with_a_cache_gives_the_same_normals_and_skips_the_network(
        tmp_path, tiny_weights, monkeypatch):
    import importlib

    est = importlib.import_module("pcnormal.estimate")   # the module, not the function
    points = sphere(1200, seed=4)[0]
    q = np.arange(0, 1200, 37)
    kw = dict(method="mambahfit", weights=tiny_weights, precision="fp32", threads=1)
    plain = estimate(points, query_indices=q, **kw)
    path = tmp_path / "cache" / "ball.npz"
    cached = estimate(points, query_indices=q, network_cache=path, **kw)
    np.testing.assert_allclose(cached, plain, atol=1e-6)
    balanced = estimate(points, query_indices=q, whole_cloud=True, quality="balanced", **kw)

    calls = []
    real = est._mambahfit
    monkeypatch.setattr(est, "_mambahfit", lambda p, idx, *a: calls.append(
        len(p) if idx is None else len(idx)) or real(p, idx, *a))
    again = estimate(points, query_indices=q, network_cache=path, **kw)
    assert calls == [] and np.array_equal(again, cached)
    # the whole-cloud pipeline through the same cache: its answer, the network only at new points
    whole = estimate(points, query_indices=q, whole_cloud=True, quality="balanced",
                     network_cache=path, **kw)
    np.testing.assert_allclose(whole, balanced, atol=1e-6)
    n_first = sum(calls)
    calls.clear()
    estimate(points, query_indices=q, whole_cloud=True, quality="balanced", network_cache=path,
             **kw)
    assert n_first > 0 and calls == []


def test_benchmark_cache_reuses_the_network_across_qualities(tmp_path, tiny_weights):
    root = tmp_path / "data"
    root.mkdir()
    p, n = sphere(1500, seed=6)
    np.savetxt(root / "ball.xyz", p)
    np.savetxt(root / "ball.normals", n)
    np.savetxt(root / "ball.pidx", np.arange(0, 1500, 7), fmt="%d")
    (root / "testset_all.txt").write_text("ball\n")

    def bench(*extra):
        out = tmp_path / f"r{len(list(tmp_path.glob('r*.json')))}.json"
        res = CliRunner().invoke(cli, ["benchmark", str(root), "--method", "mambahfit",
                                       "--weights", str(tiny_weights), "--precision", "fp32",
                                       "--max-queries", "8", "--quiet", "--json", str(out),
                                       *extra], catch_exceptions=False)
        assert res.exit_code == 0, res.output
        return json.loads(out.read_text())[0]["shapes"][0]

    cache = tmp_path / "netcache"
    exact = bench("--cache", str(cache))
    assert (cache / "ball.npz").is_file()
    assert NetworkCache(cache / "ball.npz", p, {}).known == 0        # keyed: not any network's
    bal = bench("--cache", str(cache), "--quality", "balanced")
    bal_plain = bench("--quality", "balanced")
    assert bal["rmse"] == pytest.approx(bal_plain["rmse"], abs=1e-4)
    assert bal["network_share"] == bal_plain["network_share"]
    assert bench("--cache", str(cache))["rmse"] == exact["rmse"]
