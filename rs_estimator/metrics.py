"""Cost indices: measured estimation cost (2.7), expected estimator cost (2.5), output error.

Records are indexed k = 0..T; like the paper's sums, the costs average over k = 1..T, so the
step-0 estimate (dominated by the prior) does not count.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from rs_estimator.model import ModelSet
from rs_estimator.plant import simulate


def _rows(a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a.reshape(-1, 1) if a.ndim == 1 else a


def measured_cost(x, x_hat, start: int = 1) -> float:
    """W^m(φ) = 1/T Σ_k=1..T (x_k - x̂_k)'(x_k - x̂_k)  (2.7)."""
    x, x_hat = _rows(x), _rows(x_hat)
    if x.shape != x_hat.shape:
        raise ValueError(f'x has shape {x.shape}, x_hat has shape {x_hat.shape}')
    e = x[start:] - x_hat[start:]
    return float(np.mean(np.sum(e * e, axis=1)))


def output_error(y, x_hat, C, start: int = 1) -> float:
    """Filtered output error 1/T Σ_k=1..T |y_k - C̄ x̂_k|² (Example 2)."""
    y, x_hat = _rows(y), _rows(x_hat)
    e = y[start:] - x_hat[start:] @ np.asarray(C, dtype=float).reshape(y.shape[1], -1).T
    return float(np.mean(np.sum(e * e, axis=1)))


@dataclass(frozen=True)
class ExpectedCost:
    """W(φ) = E_𝒜[W̄(φ)] (2.5) by Monte Carlo, with the per-model means it is built from."""

    mean: float
    std_error: float
    per_model_mean: np.ndarray
    per_model_std: np.ndarray
    n_seeds: int


def expected_cost(make_filter: Callable[[], object], model_set: ModelSet, T: int,
                  seeds: Sequence[int], x0=None) -> ExpectedCost:
    """Estimate W(φ) (2.5): for each true model α of 𝒜 and each seed, simulate T+1 steps, run
    a fresh filter φ from ``make_filter()`` (its assumed model is fixed) and take W^m (2.7);
    W is the P_𝒜-weighted mean. The standard error combines the per-model spreads."""
    seeds = list(seeds)
    costs = np.empty((len(model_set), len(seeds)))
    for i, (_, model, _) in enumerate(model_set):
        for j, seed in enumerate(seeds):
            sim = simulate(model, T + 1, seed=seed, x0=x0)
            costs[i, j] = measured_cost(sim.x, make_filter().filter(sim.y))
    p = model_set.probabilities
    means = costs.mean(axis=1)
    stds = costs.std(axis=1, ddof=1) if len(seeds) > 1 else np.zeros(len(model_set))
    se = float(np.sqrt(np.sum((p * stds) ** 2) / max(1, len(seeds))))
    return ExpectedCost(mean=float(p @ means), std_error=se, per_model_mean=means,
                        per_model_std=stds, n_seeds=len(seeds))
