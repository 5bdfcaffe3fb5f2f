"""The batch filter, eq. (4) (docs/ALGORITHMS.md §4): which stored batches the update reuses.

Computed once per iteration with ρ = π_k/μ, before the epochs. Inputs are per slot in time order
(oldest → newest); the newest batch is always kept.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp


def mean_rho_prime(log_rho: jax.Array, row_valid: jax.Array | None = None) -> jax.Array:
    """Per-slot mean of ρ' = |ρ − 1| + 1 over all other axes of ``log_rho`` ([M, ...]); with ``row_valid``
    ([M, T, E] bool, the rows that are transitions) over those rows only (and all their action dimensions)."""
    rho_prime = jnp.abs(jnp.exp(log_rho) - 1.0) + 1.0
    if row_valid is None:
        return rho_prime.reshape(rho_prime.shape[0], -1).mean(axis=1)
    w = jnp.broadcast_to(row_valid.reshape(row_valid.shape + (1,) * (rho_prime.ndim - row_valid.ndim)),
                         rho_prime.shape).astype(rho_prime.dtype)
    flat = lambda x: x.reshape(x.shape[0], -1)
    return jnp.sum(flat(w * rho_prime), axis=1) / jnp.maximum(jnp.sum(flat(w), axis=1), 1.0)


def _keep_newest(included: jax.Array) -> jax.Array:
    return included.at[-1].set(True)


def _passes(m, eps_b, inclusive: bool):
    return m <= 1.0 + eps_b if inclusive else m < 1.0 + eps_b


def threshold_batch_filter(log_rho: jax.Array, slot_valid: jax.Array, eps_b, inclusive: bool = True,
                           row_valid=None):
    """Keep slot b if the mean of ρ' = |ρ − 1| + 1 over its samples is ≤ 1 + ε_b (``inclusive``, the code's
    ``<=``; ``inclusive=False`` is the paper's ``<``). GeDISC (eq. 4) reads the joint log-ratios
    ``log_rho`` [M, ...]; DISC reads the per-dimension ones [M, ..., D], ρ_{t,d} = π_k,d/μ_d, and averages
    over the action dimensions too. Returns (included [M] bool, mean ρ' [M])."""
    m = mean_rho_prime(log_rho, row_valid)
    return _keep_newest(slot_valid & _passes(m, eps_b, inclusive)), m


def no_batch_filter(log_rho: jax.Array, slot_valid: jax.Array, eps_b, inclusive: bool = True, row_valid=None):
    """PPO / GePPO: every stored batch is used."""
    return _keep_newest(slot_valid), mean_rho_prime(log_rho, row_valid)


class BatchFilter(NamedTuple):
    """A batch filter and which log-ratio it reads: joint [M, T, E] or (``per_dim``) per-dimension [M, T, E, D]."""

    select: Callable
    per_dim: bool


BATCH_FILTERS = {"joint": BatchFilter(threshold_batch_filter, per_dim=False),  # GeDISC
                 "per_dim": BatchFilter(threshold_batch_filter, per_dim=True),  # DISC
                 "none": BatchFilter(no_batch_filter, per_dim=False)}
