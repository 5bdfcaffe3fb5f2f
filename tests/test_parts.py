"""The pluggable parts of core/parts.py (docs/ALGORITHMS.md §5, §7): the α_IS rules, the lr schedule and the
minibatch samplers, against exact values and NumPy."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.config import Hyperparams
from gedisc_jax.core.parts import adapt_alpha, learning_rate, sample_shuffled, sample_with_replacement
from helpers import close


@pytest.mark.parametrize("alpha,j,jt,expected", [
    (1.0, 1.6e-3, 1e-3, 2.0),          # above 1.5·J_t → ×2
    (1.0, 1.4e-3, 1e-3, 1.0),          # inside the band
    (1.0, 1.0e-3, 1e-3, 1.0),
    (1.0, 6.0e-4, 1e-3, 0.5),          # below J_t/1.5 = 6.67e-4 → ÷2
    (1.0, 7.0e-4, 1e-3, 1.0),          # above J_t/1.5 → unchanged
    (0.25, 1.5, 1.0, 0.25),            # exactly 1.5·J_t: strict > → unchanged
    (64.0, 1.0, 1e-3, 64.0),           # clipped at 64
    (48.0, 1.0, 1e-3, 64.0),           # 96 → 64
    (2.0 ** -10, 0.0, 1e-3, 2.0 ** -10),   # clipped at 2^-10
    (100.0, 1e-3, 1e-3, 64.0),         # the clip applies even without a change
])
def test_adapt_alpha_code_rule(alpha, j, jt, expected):
    out = adapt_alpha(jnp.float32(alpha), jnp.float32(j), jnp.float32(jt), "code")
    close(out, expected)


@pytest.mark.parametrize("alpha,j,jt,expected", [
    (1.0, 2.1e-3, 1e-3, 1.5),          # above 2·J_t → ×1.5
    (1.0, 1.6e-3, 1e-3, 1.0),          # would double under the code rule; unchanged here
    (1.0, 2.0, 1.0, 1.0),              # exactly 2·J_t: strict >
    (1.0, 0.5, 1.0, 1.0),              # exactly J_t/2: strict <
    (1.0, 4.0e-4, 1e-3, 1.0 / 1.5),    # below J_t/2 → ÷1.5
    (1.0, 6.0e-4, 1e-3, 1.0),          # would halve under the code rule; unchanged here
    (64.0, 1.0, 1e-3, 96.0),           # no clip
    (2.0 ** -10, 0.0, 1e-3, 2.0 ** -10 / 1.5),
])
def test_adapt_alpha_paper_rule(alpha, j, jt, expected):
    out = adapt_alpha(jnp.float32(alpha), jnp.float32(j), jnp.float32(jt), "paper")
    close(out, expected)


def test_learning_rate_schedule():
    K = 488
    hp = Hyperparams()
    ks = np.arange(1, K + 1)
    out = np.asarray(learning_rate(hp, jnp.asarray(ks, jnp.float32), K))
    ref = np.array([max(1e-4, 3e-4 * (1.0 - (k - 1) / K)) for k in ks])
    close(out, ref)
    close(out[0], 3e-4)
    close(out[-1], 1e-4)
    assert (ref > 1e-4).any() and (ref == 1e-4).any()
    hp2 = Hyperparams(lr_init=1e-3, lr_floor=0.0)
    for k in (1, 5, 10):
        close(learning_rate(hp2, jnp.float32(k), 10), 1e-3 * (1.0 - (k - 1) / 10))


def test_sample_with_replacement_shapes_and_ranges():
    M, N, S = 5, 32, 4
    per = N // S  # 8
    included = np.array([True, False, True, False, True])
    n_act = int(included.sum())
    idx, mask = sample_with_replacement(jax.random.PRNGKey(0), jnp.asarray(included), N, S)
    idx, mask = np.asarray(idx), np.asarray(mask)
    k_max = (M - 1) * per
    assert idx.shape == (S, k_max + per) and mask.shape == idx.shape
    on, on_mask = idx[:, :per], mask[:, :per]  # newest batch first, then the old slots
    assert ((on >= (M - 1) * N) & (on < M * N)).all()
    assert (on_mask == 1.0).all()
    old, old_mask = idx[:, per:], mask[:, per:]
    # the unmasked columns are the first n_act·N/S: a minibatch cut to that width loses nothing
    assert (mask[:, :n_act * per] == 1.0).all() and (mask[:, n_act * per:] == 0.0).all()
    assert set(np.unique(old_mask).tolist()) <= {0.0, 1.0}
    np.testing.assert_array_equal(old_mask.sum(1), [(n_act - 1) * per] * S)
    valid_old = old[old_mask == 1.0]
    slots = valid_old // N
    assert set(slots.tolist()) == {0, 2}  # both included old slots are drawn, excluded ones never
    assert ((valid_old >= 0) & (valid_old < (M - 1) * N)).all()
    # with replacement: the draws are not forced distinct; over S·(n_act−1)·N/S = 64 draws from 64
    # samples a repeat is near certain
    assert len(np.unique(valid_old)) < valid_old.size


def test_sample_with_replacement_all_old_excluded_and_single_slot():
    M, N, S = 4, 16, 2
    idx, mask = sample_with_replacement(jax.random.PRNGKey(1), jnp.array([False, False, False, True]), N, S)
    idx, mask = np.asarray(idx), np.asarray(mask)
    k_max, per = (M - 1) * N // S, N // S
    assert idx.shape == (S, k_max + per)
    assert (mask[:, per:] == 0.0).all() and (mask[:, :per] == 1.0).all()
    assert ((idx[:, :per] >= (M - 1) * N) & (idx[:, :per] < M * N)).all()
    # M = 1: only on-policy samples
    idx1, mask1 = sample_with_replacement(jax.random.PRNGKey(2), jnp.array([True]), N, S)
    idx1, mask1 = np.asarray(idx1), np.asarray(mask1)
    assert idx1.shape == (S, N // S) and mask1.shape == (S, N // S)
    assert ((idx1 >= 0) & (idx1 < N)).all() and (mask1 == 1.0).all()


def test_sample_with_replacement_all_included():
    M, N, S = 3, 8, 2
    idx, mask = sample_with_replacement(jax.random.PRNGKey(3), jnp.array([True, True, True]), N, S)
    idx, mask = np.asarray(idx), np.asarray(mask)
    assert (mask == 1.0).all()
    per = N // S
    assert ((idx[:, per:] >= 0) & (idx[:, per:] < (M - 1) * N)).all()
    assert ((idx[:, :per] >= (M - 1) * N) & (idx[:, :per] < M * N)).all()


def test_sample_shuffled_permutation_of_included():
    M, N, S = 4, 24, 5
    included = np.array([False, True, True, True])
    idx, mask = sample_shuffled(jax.random.PRNGKey(4), jnp.asarray(included), N, S)
    idx, mask = np.asarray(idx), np.asarray(mask)
    n = int(included.sum()) * N  # 72
    size = n // S  # 14
    assert idx.shape == (S, (M * N) // S) and mask.shape == idx.shape
    np.testing.assert_array_equal(mask.sum(1), [size] * S)
    chosen = idx[mask == 1.0]
    assert chosen.size == S * size
    assert len(np.unique(chosen)) == chosen.size  # no repetition within the epoch
    allowed = {i for s in range(M) if included[s] for i in range(s * N, (s + 1) * N)}
    assert set(chosen.tolist()) <= allowed
    assert (idx >= 0).all() and (idx < M * N).all()
    # shuffled: not the sorted order
    assert not (np.diff(chosen) > 0).all()


def test_sample_shuffled_exact_partition():
    M, N, S = 2, 16, 4
    idx, mask = sample_shuffled(jax.random.PRNGKey(5), jnp.array([True, True]), N, S)
    idx, mask = np.asarray(idx), np.asarray(mask)
    assert idx.shape == (S, 8) and (mask == 1.0).all()
    np.testing.assert_array_equal(np.sort(idx.ravel()), np.arange(M * N))
    idx2, _ = sample_shuffled(jax.random.PRNGKey(6), jnp.array([True, True]), N, S)
    assert not np.array_equal(idx, np.asarray(idx2))  # different epochs, different order
