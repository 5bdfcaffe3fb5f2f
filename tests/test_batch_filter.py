"""The batch filter, eq. (4) (core/batch_filter.py; docs/ALGORITHMS.md §4), against a loop over the slots."""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from gedisc_jax.core.batch_filter import BATCH_FILTERS, no_batch_filter
from helpers import close, f32


def _filter_reference(log_rho, slot_valid, eps_b, use_filter=True):
    M = log_rho.shape[0]
    means, inc = [], []
    for s in range(M):
        vals = [abs(math.exp(float(x)) - 1.0) + 1.0 for x in log_rho[s].ravel()]
        m = sum(vals) / len(vals)
        means.append(m)
        ok = bool(slot_valid[s]) and (m <= 1.0 + eps_b if use_filter else True)
        inc.append(ok)
    inc[-1] = True
    return np.array(inc), np.array(means)


def test_joint_batch_filter_matches_loop():
    rng = np.random.default_rng(13)
    M = 6
    scales = [0.05, 0.8, 0.3, 0.05, 0.9, 1.5]  # last (newest) slot fails the test
    log_rho = f32(np.stack([rng.normal(scale=s, size=(4, 3)) for s in scales]))
    slot_valid = np.array([False, True, True, True, True, True])  # slot 0 would pass but is invalid
    eps_b = 0.45
    inc, m = BATCH_FILTERS["joint"].select(jnp.asarray(log_rho), jnp.asarray(slot_valid), eps_b)
    ref_inc, ref_m = _filter_reference(log_rho, slot_valid, eps_b)
    close(m, ref_m)
    np.testing.assert_array_equal(np.asarray(inc), ref_inc)
    assert ref_m[-1] > 1 + eps_b and ref_m[0] <= 1 + eps_b  # the case is meaningful
    assert ref_inc[1:-1].any() and not ref_inc[1:-1].all()
    assert np.asarray(inc).dtype == bool


def test_joint_batch_filter_boundary_is_inclusive():
    # ρ = 1 exactly ⇒ mean ρ' = 1 = 1 + ε_b with ε_b = 0: kept with `<=` (dropped with `<`)
    log_rho = np.zeros((3, 5, 2), np.float32)
    log_rho[1, 0, 0] = 1e-3  # just above the boundary
    valid = jnp.array([True, True, True])
    inc, m = BATCH_FILTERS["joint"].select(jnp.asarray(log_rho), valid, 0.0)
    np.testing.assert_array_equal(np.asarray(inc), [True, False, True])
    close(m[0], 1.0, rtol=0, atol=0)
    inc, _ = BATCH_FILTERS["joint"].select(jnp.asarray(log_rho), valid, jnp.float32(0.0))
    np.testing.assert_array_equal(np.asarray(inc), [True, False, True])


def test_joint_batch_filter_newest_forced_even_if_invalid_or_failing():
    log_rho = f32(np.full((3, 4), 2.0))  # ρ' = e² ≫ 1.45 everywhere
    inc, _ = BATCH_FILTERS["joint"].select(jnp.asarray(log_rho), jnp.array([True, True, False]), 0.45)
    np.testing.assert_array_equal(np.asarray(inc), [False, False, True])


def test_no_batch_filter():
    rng = np.random.default_rng(14)
    log_rho = f32(rng.normal(scale=1.0, size=(5, 6)))
    valid = np.array([False, True, True, True, True])
    inc, m = no_batch_filter(jnp.asarray(log_rho), jnp.asarray(valid), 0.0)
    ref_inc, ref_m = _filter_reference(log_rho, valid, 0.0, use_filter=False)
    np.testing.assert_array_equal(np.asarray(inc), [False, True, True, True, True])
    np.testing.assert_array_equal(np.asarray(inc), ref_inc)
    close(m, ref_m)
