"""Accuracy measures: hand-checked angles, RMSE, PGP and the category table."""
import numpy as np
import pytest

from pcnormal.errors import InputError
from pcnormal.data.evaluate import (BenchmarkResult, ShapeResult, angle_errors, base_name,
                                    category_of, first_queries, format_comparison, format_table,
                                    load_results, paired_difference, pgp, rmse)

SUFFIXES = ("", "_noise_white_1.00e-02", "_noise_white_5.00e-02", "_noise_white_1.00e-01",
            "_ddist_minmax_layers", "_ddist_minmax")


def test_angle_errors_unoriented_and_oriented():
    gt = np.array([[0, 0, 1.0], [0, 0, 1.0], [1.0, 0, 0]])
    pred = np.array([[0, 0, -2.0], [0, 1.0, 1.0], [1.0, 0, 0]])
    assert np.allclose(angle_errors(pred, gt), [0.0, 45.0, 0.0])
    assert np.allclose(angle_errors(pred, gt, oriented=True), [180.0, 45.0, 0.0])


def test_rmse_and_pgp():
    err = np.array([3.0, 4.0, 12.0, 40.0])
    assert np.isclose(rmse(err), np.sqrt((9 + 16 + 144 + 1600) / 4))
    p = pgp(err)
    assert p["5"] == 0.5 and p["15"] == 0.75 and p["30"] == 0.75


def test_categories_follow_pcpnet_names():
    assert category_of("bunny") == "None"
    assert category_of("bunny_noise_white_1.00e-02") == "Low"
    assert category_of("bunny_noise_white_5.00e-02") == "Med"
    assert category_of("bunny_noise_white_1.00e-01") == "High"
    assert category_of("bunny_ddist_minmax_layers") == "Stripe"
    assert category_of("bunny_ddist_minmax") == "Grad"


def test_avg_is_mean_of_category_means():
    def shape(name, value):
        return ShapeResult(name, category_of(name), 10, value, value, {}, 0.0)
    res = BenchmarkResult("m", {}, [shape("a", 2.0), shape("b", 4.0),
                                    shape("a_noise_white_1.00e-01", 9.0)])
    means = res.category_means()
    assert means == {"None": 3.0, "High": 9.0, "Avg": 6.0}
    assert "| m | 3.00 | — | — | 9.00 | — | — | 6.00 |" in format_table([res])


def test_base_name_strips_the_category_suffix():
    assert [base_name("bunny" + s) for s in SUFFIXES] == ["bunny"] * 6
    assert base_name("ddist_minmax_thing") == "ddist_minmax_thing"


def result(method, rmse_of, shapes=("a", "b", "c", "d"), queries=10):
    """A result over every category of ``shapes``; ``rmse_of(shape, category index)``."""
    return BenchmarkResult(method, {}, [
        ShapeResult(sh + suf, category_of(sh + suf), queries, rmse_of(sh, j), 0.0, {}, 0.0)
        for sh in shapes for j, suf in enumerate(SUFFIXES)])


def test_paired_difference_of_a_constant_shift_is_exact():
    rng = np.random.default_rng(1)
    base_err = {(sh, j): rng.uniform(2, 20) for sh in "abcd" for j in range(6)}
    base = result("m", lambda sh, j: base_err[sh, j])
    other = result("m2", lambda sh, j: base_err[sh, j] + 0.5)
    d = paired_difference(base, other, resamples=500)
    assert d.n_shapes == 4 and d.n_clouds == 24 and not d.queries_differ
    for key in ("None", "High", "Grad", "Avg"):
        assert d.diff[key] == pytest.approx(0.5)
        assert d.low[key] == pytest.approx(0.5) and d.high[key] == pytest.approx(0.5)
    assert d.other["Avg"] - d.base["Avg"] == pytest.approx(0.5)


def test_paired_difference_interval_spans_the_spread_over_shapes():
    # Shape a gets 1° worse on every cloud, b, c, d level: the difference is 0.25°, and a
    # resample without shape a shows none while one of a alone shows 1°.
    shift = {"a": 1.0, "b": 0.0, "c": 0.0, "d": 0.0}
    base = result("m", lambda sh, j: 5.0 + j)
    other = result("m2", lambda sh, j: 5.0 + j + shift[sh])
    d = paired_difference(base, other, resamples=4000, seed=3)
    assert d.diff["Avg"] == pytest.approx(0.25) and d.diff["Low"] == pytest.approx(0.25)
    assert d.low["Avg"] == pytest.approx(0.0) and 0.5 <= d.high["Avg"] <= 1.0
    wider = paired_difference(base, other, resamples=4000, seed=3, level=0.99)
    assert wider.high["Avg"] >= d.high["Avg"]
    again = paired_difference(base, other, resamples=4000, seed=3)
    assert again.high == d.high and again.low == d.low
    table = format_comparison("A", "B", d)
    assert "| difference | +0.25 | +0.25 |" in table and "| 95 % interval | +0.00 to" in table


def test_paired_difference_uses_only_the_clouds_in_both():
    base = result("m", lambda sh, j: 3.0, shapes=("a", "b", "c"))
    other = result("m2", lambda sh, j: 4.0 if sh == "c" else 2.0, shapes=("b", "c", "e"),
                   queries=20)
    d = paired_difference(base, other, resamples=200)
    assert d.n_shapes == 2 and d.n_clouds == 12 and d.queries_differ
    assert d.diff["Avg"] == pytest.approx(0.0)      # b: -1, c: +1
    assert d.base["None"] == pytest.approx(3.0) and d.other["None"] == pytest.approx(3.0)
    with pytest.raises(InputError, match="no cloud in common"):
        paired_difference(base, result("m3", lambda sh, j: 1.0, shapes=("x",)))


def with_errors(res, errors_of):
    """``res`` with per-query errors ``errors_of(shape, category index)`` and RMSEs to match."""
    for s in res.shapes:
        shape = base_name(s.name)
        e = np.asarray(errors_of(shape, SUFFIXES.index(s.name[len(shape):])))
        s.errors, s.n_queries, s.rmse = e.tolist(), len(e), rmse(e)
    return res


def test_paired_difference_over_queries_resamples_the_same_points_for_both():
    rng = np.random.default_rng(5)
    err = {(sh, j): rng.uniform(1, 10, size=20) for sh in "abcd" for j in range(6)}
    base = with_errors(result("m", lambda sh, j: 0.0), lambda sh, j: err[sh, j])
    same = with_errors(result("m2", lambda sh, j: 0.0), lambda sh, j: err[sh, j])
    d = paired_difference(base, same, resamples=500)
    assert d.over_queries and d.diff["Avg"] == 0.0
    assert d.low["Avg"] == 0.0 and d.high["Avg"] == 0.0      # paired: the same points each time


def test_paired_difference_over_queries_adds_the_spread_of_the_queries():
    # Every cloud of every shape has the same errors and one query 30° worse in the other result:
    # over shapes alone every resample shows the same difference; over queries too, a resample
    # that leaves that query out of a cloud shows none there.
    e = np.linspace(1.0, 10.0, 20)
    worse = e.copy()
    worse[0] += 30.0
    base = with_errors(result("m", lambda sh, j: 0.0), lambda sh, j: e)
    other = with_errors(result("m2", lambda sh, j: 0.0), lambda sh, j: worse)
    delta = rmse(worse) - rmse(e)
    d = paired_difference(base, other, resamples=2000, seed=1)
    assert d.over_queries and d.diff["Avg"] == pytest.approx(delta)
    assert d.low["Avg"] < 0.8 * delta and d.high["Avg"] > 1.2 * delta
    other.shapes[0].errors = None                 # one cloud without errors: shapes only
    shapes_only = paired_difference(base, other, resamples=2000, seed=1)
    assert not shapes_only.over_queries
    assert shapes_only.low["Avg"] == pytest.approx(delta)
    assert shapes_only.high["Avg"] == pytest.approx(delta)


def test_paired_difference_takes_the_first_queries_both_measured():
    # The base measured 20 queries per cloud, the other the first 8 of the same points with
    # every error 1° larger: compared on those 8, each cloud's difference is exact.
    rng = np.random.default_rng(7)
    err = {(sh, j): rng.uniform(1, 10, size=20) for sh in "abcd" for j in range(6)}
    base = with_errors(result("m", lambda sh, j: 0.0), lambda sh, j: err[sh, j])
    short = with_errors(result("m2", lambda sh, j: 0.0), lambda sh, j: err[sh, j][:8] + 1.0)
    d = paired_difference(base, short, resamples=300)
    assert d.n_truncated == 24 and d.truncated_to == 8 and not d.queries_differ
    assert d.over_queries
    expect = np.mean([np.mean([rmse(err[sh, j][:8] + 1.0) - rmse(err[sh, j][:8])
                               for sh in "abcd"]) for j in range(6)])
    assert d.diff["Avg"] == pytest.approx(expect)
    assert d.base["None"] == pytest.approx(np.mean([rmse(err[sh, 0][:8]) for sh in "abcd"]))
    assert base.shapes[0].n_queries == 20            # the inputs are left as they were
    short.shapes[0].errors = None                    # without errors a cloud cannot be cut
    d = paired_difference(base, short, resamples=300)
    assert d.n_truncated == 23 and d.queries_differ and not d.over_queries


def test_first_queries_recomputes_rmse_and_pgp():
    s = ShapeResult("a", "None", 4, rmse(np.array([1.0, 3.0, 20.0, 40.0])), 1.0, {}, 2.0,
                    errors=[1.0, 3.0, 20.0, 40.0])
    first = first_queries(s, 2)
    assert first.n_queries == 2 and first.errors == [1.0, 3.0]
    assert first.rmse == pytest.approx(np.sqrt(5.0)) and first.pgp["5"] == 1.0
    assert np.isnan(first.rmse_oriented) and np.isnan(first.seconds)
    with pytest.raises(ValueError, match="first 5 of 4"):
        first_queries(s, 5)


def test_load_results_round_trips_and_names_a_bad_file(tmp_path):
    res = result("pca", lambda sh, j: 2.0 + j)
    path = tmp_path / "r.json"
    path.write_text("[" + res.to_json() + "]")
    (back,) = load_results(path)
    assert back.method == "pca" and back.category_means() == res.category_means()
    assert '"errors"' not in path.read_text() and back.shapes[0].errors is None
    with_errors(res, lambda sh, j: [1.0, 2.0 + j])
    path.write_text("[" + res.to_json() + "]")
    (back,) = load_results(path)
    assert back.shapes[1].errors == [1.0, 3.0] and back.category_means() == res.category_means()
    for text, problem in (("{not json", "not a `pcnormal benchmark --json` file"),
                          ('{"a": 1}', "not a `pcnormal benchmark --json` file"),
                          ("[]", "holds no benchmark results")):
        path.write_text(text)
        with pytest.raises(InputError, match=problem):
            load_results(path)
    with pytest.raises(InputError, match="nope.json: file not found"):
        load_results(tmp_path / "nope.json")
