"""Statistics over seeds for comparison tables (host side, NumPy + scipy.stats.t).

    final_return(eval_returns)          # [seeds]: mean of the last FINAL_EVALS (5) evaluations of each seed
    last_eval_return(eval_returns)      # [seeds]: the last evaluation of each seed
    mean_return(eval_returns)           # [seeds]: mean of every evaluation of each seed
    bootstrap_ci(values)                # 95% percentile-bootstrap CI of the mean over seeds
    welch_t_test(a, b)                  # (t, dof, two-sided p), unequal variances
"""
from __future__ import annotations

import math

import numpy as np

# The final return of a seed, in every table, summary and figure: the mean of its last FINAL_EVALS evaluations.
FINAL_EVALS = 5
FINAL_RETURN_TEXT = f"mean of the last {FINAL_EVALS} evaluations of each seed"


def _per_seed(eval_returns) -> np.ndarray:
    """[..., seeds, evaluations] (a sweep's [points, seeds, n] too) as float64."""
    r = np.asarray(eval_returns, dtype=np.float64)
    if r.ndim < 2 or r.shape[-1] == 0:
        raise ValueError(f"eval_returns must be [seeds, evaluations] with at least one evaluation, got {r.shape}")
    return r


def final_return(eval_returns, last: int = FINAL_EVALS) -> np.ndarray:
    """Per seed, the mean of the last ``last`` evaluations (all of them if there are fewer)."""
    if last <= 0:
        raise ValueError(f"last={last} must be positive")
    return _per_seed(eval_returns)[..., -last:].mean(axis=-1)


def last_eval_return(eval_returns) -> np.ndarray:
    """Per seed, the last evaluation's return."""
    return _per_seed(eval_returns)[..., -1]


def mean_return(eval_returns) -> np.ndarray:
    """Per seed, the mean over the whole training of the evaluation return (step 0 included)."""
    return _per_seed(eval_returns).mean(axis=-1)


def bootstrap_ci(values, n_boot: int = 10000, ci: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of the mean of ``values`` (one value per seed).

    Draws ``n_boot`` resamples of the seeds with replacement and returns the (1 − ci)/2 and
    (1 + ci)/2 quantiles of their means. Deterministic for a given ``seed``."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if not 0 < ci < 1:
        raise ValueError(f"ci={ci} must be in (0, 1)")
    if n_boot <= 0:
        raise ValueError(f"n_boot={n_boot} must be positive")
    if v.size == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, size=(n_boot, v.size))].mean(axis=1)
    low, high = np.quantile(means, [(1 - ci) / 2, (1 + ci) / 2])
    return float(low), float(high)


def welch_t_test(a, b) -> tuple[float, float, float]:
    """Welch's unequal-variance t-test of mean(a) − mean(b): (t, Welch–Satterthwaite dof, two-sided p).

    t = (ā − b̄) / √(s_a²/n_a + s_b²/n_b) with sample variances (ddof 1);
    dof = (s_a²/n_a + s_b²/n_b)² / ((s_a²/n_a)²/(n_a − 1) + (s_b²/n_b)²/(n_b − 1)).
    NaN where undefined (fewer than 2 values in a group, or both groups without variance)."""
    from scipy.stats import t as student_t

    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    if a.size < 2 or b.size < 2:
        return math.nan, math.nan, math.nan
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se2 = va + vb
    if se2 == 0:
        return math.nan, math.nan, math.nan
    t = (a.mean() - b.mean()) / math.sqrt(se2)
    dof = se2 ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    p = 2 * student_t.sf(abs(t), dof)
    return float(t), float(dof), float(min(p, 1.0))
