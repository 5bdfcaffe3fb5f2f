"""V-trace GAE (core/advantage.py; docs/ALGORITHMS.md §3, eq. 8) against a Python loop over the rows."""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.core.advantage import vtrace_gae
from helpers import close, f32


def _vtrace_inputs(rng, T, batch):
    shape = (T,) + batch
    rewards = f32(rng.normal(size=shape))
    values = f32(rng.normal(size=shape))
    next_values = f32(rng.normal(size=shape))
    terminations = rng.random(shape) < 0.1
    truncations = rng.random(shape) < 0.1
    dones = terminations | truncations  # dones ⊇ terminations
    log_rhos = f32(rng.normal(scale=0.7, size=shape))  # both sides of 0
    return rewards, values, next_values, terminations, dones, log_rhos


def _vtrace_reference(rewards, values, next_values, terminations, dones, log_rhos, gamma, lam):
    """Sequential loop in float64 over time, and explicitly over every batch element."""
    r, v, nv = (np.asarray(x, np.float64) for x in (rewards, values, next_values))
    term = np.asarray(terminations, np.float64)
    done = np.asarray(dones, np.float64)
    lr = np.asarray(log_rhos, np.float64)
    T = r.shape[0]
    adv = np.zeros_like(r)
    tgt = np.zeros_like(r)
    for b in np.ndindex(*r.shape[1:]):
        a_next = 0.0
        c_next = 0.0
        for t in reversed(range(T)):
            c_t = min(1.0, math.exp(lr[(t,) + b]))
            delta = r[(t,) + b] + gamma * (1.0 - term[(t,) + b]) * nv[(t,) + b] - v[(t,) + b]
            a_t = delta + gamma * lam * (1.0 - done[(t,) + b]) * c_next * a_next
            adv[(t,) + b] = a_t
            tgt[(t,) + b] = v[(t,) + b] + c_t * a_t
            a_next, c_next = a_t, c_t
    return adv, tgt


@pytest.mark.parametrize("seed, gamma, lam, float_flags", [(0, 0.99, 0.95, False), (1, 0.9, 0.7, True)],
                         ids=["bool_flags", "float_flags_other_gamma_lam"])
def test_vtrace_gae_matches_loop_reference(seed, gamma, lam, float_flags):
    rng = np.random.default_rng(seed)
    r, v, nv, term, done, lr = _vtrace_inputs(rng, 37, (3, 2))
    # the case must exercise everything: cuts, terminations without/with truncation, c < 1 and c = 1
    assert term.any() and (done & ~term).any() and (lr > 0).any() and (lr < 0).any()
    flag = f32 if float_flags else (lambda x: x)
    adv, tgt = vtrace_gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(flag(term)),
                          jnp.asarray(flag(done)), jnp.asarray(lr), jnp.float32(gamma), jnp.float32(lam))
    assert adv.shape == (37, 3, 2) and tgt.shape == (37, 3, 2)
    ref_adv, ref_tgt = _vtrace_reference(r, v, nv, term, done, lr, gamma, lam)
    close(adv, ref_adv, atol=1e-5)
    close(tgt, ref_tgt, atol=1e-5)


def test_vtrace_gae_zero_log_rho_is_ordinary_gae():
    rng = np.random.default_rng(2)
    r, v, nv, term, done, _ = _vtrace_inputs(rng, 37, (3, 2))
    zeros = np.zeros_like(r)
    gamma, lam = 0.99, 0.95
    adv, tgt = vtrace_gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(term),
                          jnp.asarray(done), jnp.asarray(zeros), gamma, lam)
    # ordinary GAE written out independently: A_t = δ_t + γλ(1−d_t) A_{t+1}, returns = A + V
    ref = np.zeros(r.shape, np.float64)
    last = np.zeros(r.shape[1:], np.float64)
    for t in reversed(range(r.shape[0])):
        delta = r[t] + gamma * (1.0 - term[t]) * nv[t] - v[t]
        last = delta + gamma * lam * (1.0 - done[t]) * last
        ref[t] = last
    close(adv, ref, atol=1e-5)
    close(tgt, ref + v, atol=1e-5)


def test_vtrace_gae_single_step():
    r = f32([[1.0, -2.0, 0.5]])
    v = f32([[0.3, 0.1, -0.4]])
    nv = f32([[2.0, 1.0, 3.0]])
    term = np.array([[False, True, False]])
    done = np.array([[True, True, False]])
    lr = f32([[-1.0, 0.5, -0.2]])
    gamma, lam = 0.99, 0.95
    adv, tgt = vtrace_gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(term),
                          jnp.asarray(done), jnp.asarray(lr), gamma, lam)
    delta = f32([1.0 + 0.99 * 2.0 - 0.3, -2.0 - 0.1, 0.5 + 0.99 * 3.0 + 0.4])[None]
    c = np.minimum(1.0, np.exp(lr.astype(np.float64)))
    close(adv, delta)
    close(tgt, v + c * delta)


def test_vtrace_gae_trace_cut_by_done_not_by_termination():
    """A truncation (done without termination) still bootstraps in δ but cuts the trace."""
    T = 4
    r = f32([1.0, 1.0, 1.0, 1.0])
    v = np.zeros(T, np.float32)
    nv = f32([10.0, 10.0, 10.0, 10.0])
    term = np.array([False, False, False, False])
    done = np.array([False, True, False, False])
    lr = np.zeros(T, np.float32)
    gamma, lam = 0.5, 0.5
    adv, _ = vtrace_gae(*(jnp.asarray(x) for x in (r, v, nv, term, done, lr)), gamma, lam)
    d = 1.0 + 0.5 * 10.0  # every δ = 6
    a3 = d
    a2 = d + 0.25 * a3
    a1 = d  # cut at t = 1
    a0 = d + 0.25 * a1
    close(adv, [a0, a1, a2, a3])


# 2./3. objectives
