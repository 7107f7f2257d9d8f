"""Confidence intervals over seeds, and the Pareto front of safety against return, for the comparison's report."""

from __future__ import annotations

import numpy as np

__all__ = ["bootstrap_ci", "pareto_front"]


def bootstrap_ci(values, confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0) -> list[float]:
    """Percentile-bootstrap confidence interval of the mean of ``values`` (``scipy.stats.bootstrap``).

    Parameters
    ----------
    values : array_like, shape (n,)
        One number per seed (a return, a violation count).
    confidence : float, default 0.95
        The interval's nominal coverage, in (0, 1).
    n_resamples : int, default 10000
        Bootstrap resamples of the n values, drawn with replacement.
    seed : int, default 0
        Seeds the resampling, so that a report is reproducible.

    Returns
    -------
    list of float
        ``[low, high]``; ``[nan, nan]`` with fewer than two values (no spread to resample).

    Notes
    -----
    The percentile method (Efron and Tibshirani, *An Introduction to the Bootstrap*, 1993, ch. 13) takes the
    ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the resampled means. It is used rather than
    scipy's default BCa because BCa's acceleration is undefined when every seed gives the same value (a filtered
    method's zero violations), where the percentile interval is the point itself. With 5 seeds the interval
    under-covers (the resampled means cannot spread beyond the sample's range); read it as the spread over seeds.
    """
    from scipy import stats

    values = np.asarray(values, dtype=float).reshape(-1)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1); got {confidence!r}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"values must be finite; got {values.tolist()!r}")
    if values.size < 2:
        return [float("nan"), float("nan")]
    result = stats.bootstrap((values,), np.mean, confidence_level=confidence, n_resamples=n_resamples,
                             method="percentile", rng=np.random.default_rng(seed))
    interval = result.confidence_interval
    return [float(interval.low), float(interval.high)]


def pareto_front(costs, returns) -> list[int]:
    """Indices of the points no other point dominates (cost no higher and return no lower, one of them strictly).

    Parameters
    ----------
    costs : array_like, shape (n,)
        Lower is better (violating control steps in training).
    returns : array_like, shape (n,)
        Higher is better (the evaluation return).

    Returns
    -------
    list of int
        The non-dominated points, by increasing cost.
    """
    costs, returns = np.asarray(costs, dtype=float), np.asarray(returns, dtype=float)
    if costs.shape != returns.shape or costs.ndim != 1:
        raise ValueError(f"costs and returns must be 1-d of the same length; got {costs.shape} and {returns.shape}")
    def dominated(i: int) -> bool:
        no_worse = (costs <= costs[i]) & (returns >= returns[i])
        return bool(np.any(no_worse & ((costs < costs[i]) | (returns > returns[i]))))

    front = [i for i in range(costs.size) if not dominated(i)]
    return sorted(front, key=lambda i: (costs[i], -returns[i]))
