"""The pure helpers of core/train.py that every trainer (``Trainer``, ``acer.AcerTrainer``) shares: the training
return of metrics.csv and the non-finite check, against plain loops."""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.core.rollout import RolloutStats
from gedisc_jax.core.train import all_finite, latest_train_return
from helpers import close


@pytest.mark.parametrize("returns", [[], [12.0], [3.0, -5.0, 40.0]])
def test_latest_train_return_is_the_mean_of_the_episodes_finished_or_the_previous(returns):
    stats = RolloutStats(finished_return_sum=jnp.float32(sum(returns)), finished_episodes=jnp.int32(len(returns)),
                         finished_return=None, finished=None)
    want = sum(returns) / len(returns) if returns else 7.5
    close(latest_train_return(stats, jnp.float32(7.5)), want)


@pytest.mark.parametrize("bad", [None, math.nan, math.inf, -math.inf])
def test_all_finite_over_every_leaf(bad):
    params = {"a": np.ones((2, 3), np.float32), "b": [np.zeros(4, np.float32)]}
    if bad is not None:
        params["b"][0][2] = bad
    loss = np.float32(0.5)
    want = all(math.isfinite(x) for x in [*params["a"].ravel(), *params["b"][0], loss])
    assert bool(all_finite(params, [jnp.asarray(loss)])) == want
    assert not bool(all_finite(params, [jnp.float32(math.nan)]))
