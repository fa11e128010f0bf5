"""Accuracy measures: hand-checked angles, RMSE, PGP and the category table."""
import numpy as np

from pcnormal.evaluate import (BenchmarkResult, ShapeResult, angle_errors, category_of,
                               format_table, pgp, rmse)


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
