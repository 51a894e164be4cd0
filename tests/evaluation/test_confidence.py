"""Sparsification curves against analytic cases: the oracle, no information, the inverse."""

import numpy as np
import pytest

from aacvp_cli.evaluation.confidence import sparsification


def test_a_perfect_ranking_is_the_oracle_and_an_inverted_one_is_worse_than_random():
    error = np.random.default_rng(0).exponential(size=10_000)
    best = sparsification(error, -error)
    assert np.allclose(best.curve, best.oracle) and best.gain == pytest.approx(1.0)
    assert best.curve[-1] == pytest.approx(error.mean())
    worst = sparsification(error, error)
    assert worst.gain < 0 and worst.auc > worst.random_auc


def test_an_uninformative_confidence_gains_nothing():
    rng = np.random.default_rng(1)
    error = rng.exponential(size=200_000)
    result = sparsification(error, rng.random(error.size))
    assert abs(result.gain) < 0.02
    assert result.random_auc == pytest.approx(error.mean())


def test_known_curve_on_four_pixels():
    result = sparsification(np.array([4.0, 1.0, 2.0, 3.0]), np.array([0.1, 0.9, 0.2, 0.8]),
                            steps=4)
    assert np.allclose(result.curve, [1.0, 2.0, 2.0, 2.5])
    assert np.allclose(result.oracle, [1.0, 1.5, 2.0, 2.5])
