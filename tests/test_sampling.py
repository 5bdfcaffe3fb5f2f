"""The minibatch samplers of core/sampling.py (docs/ALGORITHMS.md §5): against a NumPy loop over the same random
draws, and their shapes, ranges and masks."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.core.sampling import SAMPLERS, sample_shuffled, sample_with_replacement


def numpy_with_replacement(key, included, N, S):
    """The GeDISC code's sampler as a loop: per step N/S newest-batch rows, then (M−1)·N/S draws among the
    included old slots (in slot order), the draws past (n_act − 1)·N/S masked."""
    M, per = len(included), N // S
    k_on, k_slot, k_row = jax.random.split(key, 3)
    on = np.asarray(jax.random.randint(k_on, (S, per), 0, N))
    if M == 1:
        return on, np.ones(on.shape)
    old = [b for b in range(M - 1) if included[b]] + [b for b in range(M - 1) if not included[b]]
    n_old, k_max = sum(included[:-1]), (M - 1) * per
    pick = np.asarray(jax.random.randint(k_slot, (S, k_max), 0, max(n_old, 1)))
    row = np.asarray(jax.random.randint(k_row, (S, k_max), 0, N))
    idx, mask = np.zeros((S, per + k_max), np.int64), np.zeros((S, per + k_max))
    for s in range(S):
        for j in range(per):
            idx[s, j], mask[s, j] = (M - 1) * N + on[s, j], 1.0
        for j in range(k_max):
            idx[s, per + j] = old[pick[s, j]] * N + row[s, j]
            mask[s, per + j] = 1.0 if j < n_old * per else 0.0
    return idx, mask


def numpy_shuffled(key, included, N, S):
    """PPO's sampler as a loop: the included rows in the order of their uniform keys, cut into S minibatches of
    ⌊n/S⌋ (the rest of each row of width M·N/S masked)."""
    M = len(included)
    u = np.asarray(jax.random.uniform(key, (M * N,)))
    ok = np.repeat(included, N)
    order = np.argsort(np.where(ok, u, 2.0), kind="stable")
    size, width = ok.sum() // S, M * N // S
    idx, mask = np.zeros((S, width), np.int64), np.zeros((S, width))
    for s in range(S):
        for j in range(width):
            idx[s, j] = order[min(s * size + j, M * N - 1)]
            mask[s, j] = 1.0 if j < size else 0.0
    return idx, mask


@pytest.mark.parametrize("included", [[True], [False, False, True], [True, False, True, False, True],
                                      [True, True, True, True]])
@pytest.mark.parametrize("name,reference", [("replacement", numpy_with_replacement), ("shuffle", numpy_shuffled)])
def test_samplers_match_the_numpy_loop(name, reference, included):
    N, S = 16, 4
    key = jax.random.PRNGKey(len(included))
    idx, mask = SAMPLERS[name](key, jnp.asarray(included), N, S)
    want_idx, want_mask = reference(key, included, N, S)
    np.testing.assert_array_equal(np.asarray(mask), want_mask)
    np.testing.assert_array_equal(np.asarray(idx)[want_mask > 0], want_idx[want_mask > 0])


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
