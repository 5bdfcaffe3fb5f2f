"""The pieces of the pre-update pass, core/pre_update.py (docs/ALGORITHMS.md §2–§4, §8), against NumPy loops;
the whole pass on a buffer is checked in tests/test_pipeline.py and tests/test_masked_rows.py."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.config import TrainConfig
from gedisc_jax.core.batch_filter import BATCH_FILTERS
from gedisc_jax.core.pre_update import CENTERS, age_weights, explained_variance, filter_batches
from gedisc_jax.core.rollout import Transition
from helpers import close, f32

rng = np.random.default_rng(0)


def test_explained_variance_matches_the_numpy_loop():
    pred, target = f32(rng.normal(size=50)), f32(rng.normal(size=50))
    mask = f32(rng.uniform(size=50) > 0.3)
    rows = [i for i in range(50) if mask[i]]
    mean = lambda x: sum(x[i] for i in rows) / len(rows)
    var = lambda x: sum((x[i] - mean(x)) ** 2 for i in rows) / len(rows)
    close(explained_variance(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask)),
          1.0 - var(target - pred) / var(target), rtol=1e-4)


def _data(T=6, E=3, D=2):
    return Transition(obs=None, action=None, reward=None, next_obs=None, termination=None, truncation=None,
                      behaviour_log_prob=f32(rng.normal(size=(T, E))), behaviour_params=None,
                      behaviour_log_prob_per_dim=f32(rng.normal(size=(T, E, D))))


def test_behaviour_centre_is_log_pi_k_over_mu_on_written_rows():
    data = _data()
    logp, logp_d = f32(rng.normal(size=(6, 3))), f32(rng.normal(size=(6, 3, 2)))
    row_valid = np.array([[False], [False], [True], [True], [True], [True]])
    log_rho, log_rho_d = CENTERS["behaviour"](jnp.asarray(row_valid), jnp.asarray(logp), jnp.asarray(logp_d), data)
    for t in range(6):
        for e in range(3):
            want = logp[t, e] - data.behaviour_log_prob[t, e] if row_valid[t, 0] else 0.0
            close(log_rho[t, e], want)
            for d in range(2):
                want = logp_d[t, e, d] - data.behaviour_log_prob_per_dim[t, e, d] if row_valid[t, 0] else 0.0
                close(log_rho_d[t, e, d], want)
    zero, zero_d = CENTERS["one"](jnp.asarray(row_valid), jnp.asarray(logp), jnp.asarray(logp_d), data)
    assert not np.asarray(zero).any() and not np.asarray(zero_d).any()


@pytest.mark.parametrize("valid", [[False, False, False, True], [False, False, True, True], [True] * 4])
def test_geppo_age_weights(valid):
    pol = [0.1, 0.2, 0.3, 0.4]
    w = np.asarray(age_weights(jnp.asarray(valid), pol))
    n = sum(valid)
    raw = np.array([p if v else 0.0 for p, v in zip(pol, valid)])
    np.testing.assert_allclose(w, raw / raw.sum() * n, rtol=1e-6)
    np.testing.assert_allclose(w.sum(), n, rtol=1e-6)  # average weight 1 over the stored batches


@pytest.mark.parametrize("name", ["joint", "per_dim"])
def test_filter_batches_reads_each_slot_of_the_time_ordered_rows(name):
    """[M·T, E, ...] rows → per-slot mean ρ' (of the joint or the per-dimension ratio) against 1 + ε_b."""
    M, T, E, D = 4, 3, 2, 2
    cfg = TrainConfig(num_batches=M, num_envs=E, batch_size=T * E)
    log_rho, log_rho_d = f32(rng.normal(0, 0.3, (M * T, E))), f32(rng.normal(0, 0.3, (M * T, E, D)))
    slot_valid = np.array([False, True, True, True])

    class Hp:
        eps_b = 0.25

    included, rho_prime = filter_batches(cfg, BATCH_FILTERS[name], jnp.asarray(log_rho), jnp.asarray(log_rho_d),
                                         jnp.asarray(slot_valid), None, Hp)
    x = log_rho_d if name == "per_dim" else log_rho
    for b in range(M):
        rows = x[b * T:(b + 1) * T]
        want = np.mean(np.abs(np.exp(rows.astype(np.float64)) - 1.0) + 1.0)
        close(rho_prime[b], want)
        assert bool(included[b]) == (b == M - 1 or (slot_valid[b] and want <= 1.25))
