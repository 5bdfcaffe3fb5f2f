"""Minibatch samplers (docs/ALGORITHMS.md §5): which rows of the M·N buffer samples each gradient step of an
epoch reads. ``(key, included slots [M], N, steps S) -> (indices [S, B], mask [S, B])``; the shapes depend only
on the config, never on how many batches the filter kept, and the unmasked columns come first (the update cuts
each minibatch to the smallest static width that holds them: ``update.minibatch_widths``)."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def sample_with_replacement(key, included, batch_size: int, steps: int):
    """GeDISC code (docs/ALGORITHMS.md §5): per step, N/S samples from the newest batch and a fixed
    K_max = (M−1)·N/S slots from the included old batches, uniform with replacement; slots beyond
    (n_act − 1)·N/S are masked out. Columns: the N/S newest-batch samples first, then the old ones,
    so that the unmasked columns are always the first n_act·N/S (see ``update.minibatch_widths``)."""
    num_slots = included.shape[0]
    per_batch = batch_size // steps
    k_on, k_slot, k_row = jax.random.split(key, 3)
    newest_start = (num_slots - 1) * batch_size
    on_idx = newest_start + jax.random.randint(k_on, (steps, per_batch), 0, batch_size)
    if num_slots == 1:
        return on_idx, jnp.ones(on_idx.shape, jnp.float32)
    old_included = included[:-1]
    n_old = old_included.sum()
    # included old slots first (stable), then pick uniformly among the first n_old
    old_slots = jnp.argsort(~old_included, stable=True)
    k_max = (num_slots - 1) * per_batch
    pick = jax.random.randint(k_slot, (steps, k_max), 0, jnp.maximum(n_old, 1))
    old_idx = old_slots[pick] * batch_size + jax.random.randint(k_row, (steps, k_max), 0, batch_size)
    old_mask = (jnp.arange(k_max) < n_old * per_batch).astype(jnp.float32)
    idx = jnp.concatenate([on_idx, old_idx], axis=1)
    mask = jnp.concatenate([jnp.ones(on_idx.shape), jnp.broadcast_to(old_mask, (steps, k_max))], axis=1)
    return idx, mask


def sample_shuffled(key, included, batch_size: int, steps: int):
    """PPO/GePPO: shuffle all included samples and split them into S minibatches without
    replacement (size ⌊n/S⌋, remainder dropped); fixed shape M·N/S with a mask (unmasked columns first)."""
    num_slots = included.shape[0]
    total = num_slots * batch_size
    sample_ok = jnp.repeat(included, batch_size)
    order = jnp.argsort(jnp.where(sample_ok, jax.random.uniform(key, (total,)), 2.0))
    size = sample_ok.sum() // steps
    width = total // steps
    pos = jnp.arange(steps)[:, None] * size + jnp.arange(width)[None, :]
    mask = (jnp.arange(width)[None, :] < size).astype(jnp.float32)
    idx = order[jnp.clip(pos, 0, total - 1)]
    return idx, jnp.broadcast_to(mask, idx.shape)


SAMPLERS = {"replacement": sample_with_replacement, "shuffle": sample_shuffled}
