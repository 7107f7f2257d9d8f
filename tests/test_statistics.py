"""The bootstrap interval against a hand-rolled percentile bootstrap and its coverage; the Pareto front."""

import numpy as np
import pytest

from agents.statistics import bootstrap_ci, pareto_front


def test_bootstrap_matches_a_hand_percentile_bootstrap():
    """The same percentile bootstrap by hand (numpy resampling, other draws): equal within Monte Carlo error."""
    rng = np.random.default_rng(1)
    values = rng.normal(10.0, 2.0, size=12)
    resamples = values[rng.integers(0, values.size, size=(200_000, values.size))].mean(axis=1)
    by_hand = np.percentile(resamples, [2.5, 97.5])
    low, high = bootstrap_ci(values, n_resamples=50_000)
    # The quantiles' Monte Carlo error is about 0.01 here; the interval is about 2.1 wide.
    np.testing.assert_allclose([low, high], by_hand, atol=0.03)
    assert low < values.mean() < high


def test_bootstrap_covers_a_known_mean_about_95_percent_of_the_time():
    """300 samples of 40 from an exponential of mean 1: the percentile interval covers 1 in about 93 % (n = 40)."""
    rng = np.random.default_rng(2)
    covered = [lo <= 1.0 <= hi for lo, hi in
               (bootstrap_ci(rng.exponential(1.0, size=40), n_resamples=2000, seed=k) for k in range(300))]
    assert 0.88 <= np.mean(covered) <= 0.98


def test_bootstrap_edge_cases():
    assert bootstrap_ci([3.0, 3.0, 3.0]) == [3.0, 3.0]  # every seed alike: the point (BCa would be undefined)
    assert np.isnan(bootstrap_ci([1.0])).all()
    assert bootstrap_ci([1.0, 2.0, 5.0]) == bootstrap_ci([1.0, 2.0, 5.0])  # seeded: a report is reproducible
    with pytest.raises(ValueError, match="confidence must be in"):
        bootstrap_ci([1.0, 2.0], confidence=95)
    with pytest.raises(ValueError, match="values must be finite"):
        bootstrap_ci([1.0, np.inf])


def test_pareto_front_keeps_only_the_undominated():
    costs = [0.0, 0.0, 10.0, 5.0, 100.0]
    returns = [-40.0, -30.0, -20.0, -35.0, -25.0]
    assert pareto_front(costs, returns) == [1, 2]  # 0 and 3 are beaten by 1, 4 by 2
    with pytest.raises(ValueError, match="1-d of the same length"):
        pareto_front([0.0], [1.0, 2.0])
