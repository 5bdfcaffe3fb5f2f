"""Unit tests: each pure function of gedisc_jax against an independent NumPy (Python-loop) reference
written from the spec (shared/spec/ALGORITHMS.md §1, §9) and the docstrings.

Run:  python -m pytest -q tests/test_units.py
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", False)

from gedisc_jax.core.advantage import vtrace_gae  # noqa: E402
from gedisc_jax.core.batch_filter import joint_batch_filter, no_batch_filter  # noqa: E402
from gedisc_jax.core.buffer import add_batch, init_buffer, slot_order, time_ordered  # noqa: E402
from gedisc_jax.config import Hyperparams  # noqa: E402
from gedisc_jax.core.networks import log_prob, make_networks, orthogonal  # noqa: E402
from gedisc_jax.core.normalization import Normalizer, RunningMeanStd, normalize_obs, scale_reward  # noqa: E402
from gedisc_jax.core.objectives import (clipped_policy_loss, clipped_value_loss, double_clip,  # noqa: E402
                                        is_penalty, masked_mean, normalize_advantages)
from gedisc_jax.core.rollout import Transition  # noqa: E402
from gedisc_jax.core.parts import adapt_alpha, learning_rate, sample_shuffled, sample_with_replacement  # noqa: E402
from gedisc_jax.core.update import clip_by_global_norm  # noqa: E402

RTOL = 1e-5
ATOL = 1e-6


def f32(x):
    return np.asarray(x, dtype=np.float32)


def close(actual, desired, rtol=RTOL, atol=ATOL):
    np.testing.assert_allclose(np.asarray(actual, np.float64), np.asarray(desired, np.float64),
                               rtol=rtol, atol=atol)


# =============================================================================================
# 1. V-trace GAE
# =============================================================================================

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


def test_vtrace_gae_matches_loop_reference():
    rng = np.random.default_rng(0)
    inputs = _vtrace_inputs(rng, 37, (3, 2))
    r, v, nv, term, done, lr = inputs
    # the case must exercise everything: cuts, terminations without/with truncation, c < 1 and c = 1
    assert term.any() and (done & ~term).any() and (lr > 0).any() and (lr < 0).any()
    gamma, lam = 0.99, 0.95
    adv, tgt = vtrace_gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(term),
                          jnp.asarray(done), jnp.asarray(lr), gamma, lam)
    assert adv.shape == (37, 3, 2) and tgt.shape == (37, 3, 2)
    ref_adv, ref_tgt = _vtrace_reference(r, v, nv, term, done, lr, gamma, lam)
    close(adv, ref_adv, atol=1e-5)
    close(tgt, ref_tgt, atol=1e-5)


def test_vtrace_gae_float_flags_and_other_gamma_lam():
    rng = np.random.default_rng(1)
    r, v, nv, term, done, lr = _vtrace_inputs(rng, 37, (3, 2))
    gamma, lam = 0.9, 0.7
    adv, tgt = vtrace_gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(f32(term)),
                          jnp.asarray(f32(done)), jnp.asarray(lr), jnp.float32(gamma), jnp.float32(lam))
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


# =============================================================================================
# 2./3. objectives
# =============================================================================================

def _clip(x, lo, hi):
    return min(max(x, lo), hi)


def test_double_clip_elementwise_with_broadcasting():
    rng = np.random.default_rng(3)
    ratio = f32(rng.uniform(0.0, 3.0, size=(5, 4)))
    center = f32(rng.uniform(0.3, 2.5, size=(4,)))
    eps1, eps2 = 0.4, 0.8
    out = np.asarray(double_clip(jnp.asarray(ratio), jnp.asarray(center), eps1, eps2))
    assert out.shape == (5, 4)
    ref = np.zeros((5, 4))
    for i in range(5):
        for j in range(4):
            inner = _clip(float(ratio[i, j]), float(center[j]) - eps1, float(center[j]) + eps1)
            ref[i, j] = _clip(inner, 1.0 - eps2, 1.0 + eps2)
    close(out, ref)
    # both clips actually active somewhere
    assert (ref == 1.8).any() or np.isclose(ref, 1.8).any()
    assert (np.abs(ref - ratio) > 1e-6).any()


def test_double_clip_order_of_clips():
    # centre + ε1 < 1 − ε2: the inner clip gives 0.15, the outer one then lifts it to 0.2.
    # (the other order would give 0.15)
    out = double_clip(jnp.float32(1.0), jnp.float32(0.1), 0.05, 0.8)
    close(out, 0.2)
    close(double_clip(jnp.float32(2.0), jnp.float32(1.9), 0.4, 0.8), 1.8)
    close(double_clip(jnp.float32(0.1), jnp.float32(2.0), 0.4, 0.8), 1.6)


def test_double_clip_eps2_inf_is_single_clip():
    rng = np.random.default_rng(4)
    ratio = f32(rng.uniform(0.0, 5.0, size=(7, 3)))
    center = f32(rng.uniform(0.0, 5.0, size=(7, 1)))
    out = np.asarray(double_clip(jnp.asarray(ratio), jnp.asarray(center), 0.2, jnp.inf))
    ref = np.array([[_clip(float(ratio[i, j]), float(center[i, 0]) - 0.2, float(center[i, 0]) + 0.2)
                     for j in range(3)] for i in range(7)])
    close(out, ref)
    assert (ref > 1.8).any()  # values that a finite ε2 = 0.8 would have cut


def _mask(rng, n, p=0.6):
    m = (rng.random(n) < p).astype(np.float32)
    m[0] = 1.0
    m[1] = 0.0
    return m


def test_masked_mean():
    rng = np.random.default_rng(5)
    x = f32(rng.normal(size=50))
    m = _mask(rng, 50)
    sel = [float(x[i]) for i in range(50) if m[i] == 1.0]
    close(masked_mean(jnp.asarray(x), jnp.asarray(m)), sum(sel) / len(sel))
    # an empty mask gives 0 (denominator floored at 1), not NaN
    close(masked_mean(jnp.asarray(x), jnp.zeros(50)), 0.0)


def test_normalize_advantages_masked():
    rng = np.random.default_rng(6)
    n = 60
    adv = f32(rng.normal(loc=0.5, scale=2.0, size=n))
    tw = f32(np.minimum(1.0, np.exp(rng.normal(scale=0.5, size=n))))
    m = _mask(rng, n)
    # make padding obviously different so that leaking it into the statistics shows
    adv[m == 0] += 100.0
    out = np.asarray(normalize_advantages(jnp.asarray(adv), jnp.asarray(tw), jnp.asarray(m)))
    idx = [i for i in range(n) if m[i] == 1.0]
    a = np.array([float(adv[i]) for i in idx])
    c = np.array([float(tw[i]) for i in idx])
    centre = sum(c[k] * a[k] for k in range(len(idx))) / sum(c)
    prod = [c[k] * a[k] for k in range(len(idx))]
    pm = sum(prod) / len(prod)
    std = math.sqrt(sum((p - pm) ** 2 for p in prod) / len(prod))  # population std of c·A
    ref = (adv.astype(np.float64) - centre) / (std + 1e-8)  # applied to every sample
    close(out[m == 1], ref[m == 1], atol=1e-5)
    close(out, ref, rtol=1e-5, atol=1e-4)


def _policy_loss_reference(ratio, center, adv, eps1, eps2, mask):
    terms, inner_c, outer_c = [], [], []
    for i in range(len(ratio)):
        if mask[i] != 1.0:
            continue
        r, cen, a = float(ratio[i]), float(center[i]), float(adv[i])
        inner = _clip(r, cen - eps1, cen + eps1)
        outer = _clip(inner, 1.0 - eps2, 1.0 + eps2)
        terms.append(min(r * a, outer * a))
        inner_c.append(1.0 if inner != r else 0.0)
        outer_c.append(1.0 if outer != inner else 0.0)
    k = len(terms)
    return -sum(terms) / k, sum(inner_c) / k, sum(outer_c) / k


def test_clipped_policy_loss_masked():
    rng = np.random.default_rng(7)
    n = 200
    # float32 values are exact in float64, so the clip decisions of both sides agree
    ratio = f32(np.exp(rng.normal(scale=0.6, size=n)))
    center = f32(np.exp(rng.normal(scale=0.5, size=n)))
    adv = f32(rng.normal(size=n))
    m = _mask(rng, n)
    eps1, eps2 = 0.4, 0.8
    loss, fin, fout = clipped_policy_loss(jnp.asarray(ratio), jnp.asarray(center), jnp.asarray(adv),
                                          eps1, eps2, jnp.asarray(m))
    # the library computes bounds in float32; do the same for the clip decisions
    ref_loss, ref_in, ref_out = _policy_loss_reference(
        ratio, center, adv, np.float32(eps1), np.float32(eps2), m)
    assert 0.0 < ref_in < 1.0 and 0.0 < ref_out < 1.0
    close(loss, ref_loss, atol=1e-5)
    close(fin, ref_in)
    close(fout, ref_out)


def test_clipped_policy_loss_unclipped_branch_never_outer_clipped():
    # Â < 0 and ρ_θ = 2.5 far above 1+ε2: min(ρÂ, ρ̃Â) = ρÂ, so the loss is −ρÂ = 2.5
    loss, fin, fout = clipped_policy_loss(jnp.array([2.5]), jnp.array([1.0]), jnp.array([-1.0]),
                                          0.4, 0.8, jnp.array([1.0]))
    close(loss, 2.5)
    close(fin, 1.0)  # 2.5 → 1.4 by the inner clip
    close(fout, 0.0)  # 1.4 lies inside [0.2, 1.8]
    # Â > 0: the clipped branch wins, −1.4
    loss, _, _ = clipped_policy_loss(jnp.array([2.5]), jnp.array([1.0]), jnp.array([1.0]),
                                     0.4, 0.8, jnp.array([1.0]))
    close(loss, -1.4)


def test_is_penalty_masked():
    rng = np.random.default_rng(8)
    n = 40
    lp = f32(rng.normal(size=n))
    lb = f32(rng.normal(size=n))
    on = _mask(rng, n, 0.3)
    out = is_penalty(jnp.asarray(lp), jnp.asarray(lb), jnp.asarray(on))
    sq = [(float(lp[i]) - float(lb[i])) ** 2 for i in range(n) if on[i] == 1.0]
    close(out, 0.5 * sum(sq) / len(sq))


def test_clipped_value_loss_masked():
    rng = np.random.default_rng(9)
    n = 80
    v = f32(rng.normal(size=n))
    v_old = f32(v + rng.normal(scale=0.6, size=n))
    tgt = f32(rng.normal(size=n))
    m = _mask(rng, n)
    clip = 0.4
    out = clipped_value_loss(jnp.asarray(v), jnp.asarray(v_old), jnp.asarray(tgt), clip, jnp.asarray(m))
    terms = []
    n_clipped = 0
    for i in range(n):
        if m[i] != 1.0:
            continue
        d = float(v[i]) - float(v_old[i])
        vc = float(v_old[i]) + _clip(d, -clip, clip)
        n_clipped += abs(d) > clip
        terms.append(max((float(v[i]) - float(tgt[i])) ** 2, (vc - float(tgt[i])) ** 2))
    assert n_clipped > 0
    close(out, 0.5 * sum(terms) / len(terms), atol=1e-5)
    # clip = ∞: plain ½ masked MSE
    out_inf = clipped_value_loss(jnp.asarray(v), jnp.asarray(v_old), jnp.asarray(tgt), jnp.inf, jnp.asarray(m))
    mse = [(float(v[i]) - float(tgt[i])) ** 2 for i in range(n) if m[i] == 1.0]
    close(out_inf, 0.5 * sum(mse) / len(mse), atol=1e-5)


# =============================================================================================
# 4. normalisation
# =============================================================================================

def _rms_parallel_loop(batches, shape):
    """float64 reference: the parallel (Chan et al.) merge, one batch at a time."""
    mean = np.zeros(shape)
    var = np.ones(shape)
    count = 1e-4
    for b in batches:
        b = np.asarray(b, np.float64)
        bm, bv, bc = b.mean(0), b.var(0), b.shape[0]
        delta = bm - mean
        tot = count + bc
        new_mean = mean + delta * bc / tot
        m2 = var * count + bv * bc + delta ** 2 * count * bc / tot
        mean, var, count = new_mean, m2 / tot, tot
    return mean, var, count


def test_running_mean_std_matches_pooled_statistics():
    rng = np.random.default_rng(10)
    batches = [f32(rng.normal(loc=[2.0, -1.0, 0.0], scale=[3.0, 0.5, 1.0], size=(n, 3))) for n in (5, 1, 7, 16)]
    rms = RunningMeanStd.create((3,))
    close(rms.mean, np.zeros(3))
    close(rms.var, np.ones(3))
    close(rms.count, 1e-4)
    for b in batches:
        rms = rms.update(jnp.asarray(b))
    # pooled: all data plus a pseudo-group of weight 1e-4 with mean 0 and var 1
    data = np.concatenate(batches).astype(np.float64)
    w0 = 1e-4
    n = data.shape[0]
    pooled_mean = data.sum(0) / (w0 + n)
    pooled_var = (w0 * (1.0 + pooled_mean ** 2) + ((data - pooled_mean) ** 2).sum(0)) / (w0 + n)
    close(rms.mean, pooled_mean, atol=1e-6)
    close(rms.var, pooled_var, atol=1e-6)
    close(rms.count, w0 + n)
    # ... and np.mean / np.var of all data up to the 1e-4 pseudo-count
    close(rms.mean, data.mean(0), rtol=1e-4, atol=1e-4)
    close(rms.var, data.var(0), rtol=1e-4, atol=1e-4)
    # ... and the loop of the parallel formula
    lm, lv, lc = _rms_parallel_loop(batches, (3,))
    close(rms.mean, lm, atol=1e-6)
    close(rms.var, lv, atol=1e-6)


def test_running_mean_std_scalar_shape():
    rng = np.random.default_rng(11)
    batches = [f32(rng.normal(loc=5.0, size=(n,))) for n in (3, 4, 2)]
    rms = RunningMeanStd.create(())
    for b in batches:
        rms = rms.update(jnp.asarray(b))
    lm, lv, lc = _rms_parallel_loop(batches, ())
    assert rms.mean.shape == () and rms.var.shape == ()
    close(rms.mean, lm)
    close(rms.var, lv, atol=1e-6)
    close(rms.count, lc)


def test_normalize_obs_and_clip():
    mean = f32([1.0, -2.0, 0.0])
    var = f32([4.0, 0.25, 1e-6])
    rms = RunningMeanStd(jnp.asarray(mean), jnp.asarray(var), jnp.asarray(10.0, jnp.float32))
    obs = f32([[3.0, -2.5, 0.0], [100.0, -100.0, 0.05], [-1.0, 0.0, -0.05]])
    out = np.asarray(normalize_obs(rms, jnp.asarray(obs)))
    ref = np.zeros(obs.shape)
    for i in range(3):
        for j in range(3):
            ref[i, j] = _clip((float(obs[i, j]) - float(mean[j])) / math.sqrt(float(var[j]) + 1e-8), -10.0, 10.0)
    close(out, ref)
    assert (np.abs(ref) == 10.0).any()


def test_scale_reward_no_centring_and_clip():
    rms = RunningMeanStd(jnp.float32(7.0), jnp.float32(0.04), jnp.float32(3.0))
    r = f32([0.1, -0.3, 5.0, -5.0, 0.0])
    out = np.asarray(scale_reward(rms, jnp.asarray(r)))
    ref = [_clip(float(x) / math.sqrt(float(np.float32(0.04)) + 1e-8), -10.0, 10.0) for x in r]
    close(out, ref)
    # var = 0: the 1e-8 epsilon, then the ±10 clip
    rms0 = RunningMeanStd(jnp.float32(0.0), jnp.float32(0.0), jnp.float32(3.0))
    close(scale_reward(rms0, jnp.asarray(f32([1e-5, -1e-7, 1.0]))), [_clip(1e-5 / 1e-4, -10, 10), -1e-3, 10.0])


def test_normalizer_observe_running_return():
    rng = np.random.default_rng(12)
    E, D, steps, gamma = 3, 2, 8, 0.9
    obs = f32(rng.normal(size=(steps, E, D)))
    rew = f32(rng.normal(size=(steps, E)))
    done = rng.random((steps, E)) < 0.3
    done[2, 0] = True
    norm = Normalizer.create(D, E)
    observe = jax.jit(lambda n, o, r, d: n.observe(o, r, d, gamma))
    ret = np.zeros(E)
    returns_seen = []
    for t in range(steps):
        norm = observe(norm, jnp.asarray(obs[t]), jnp.asarray(rew[t]), jnp.asarray(done[t]))
        for e in range(E):
            ret[e] = gamma * ret[e] + float(rew[t, e])
        returns_seen.append(ret.copy())  # ret_rms sees the return before it is zeroed
        for e in range(E):
            if done[t, e]:
                ret[e] = 0.0
        close(norm.running_return, ret, atol=1e-6)
    om, ov, oc = _rms_parallel_loop([obs[t] for t in range(steps)], (D,))
    rm, rv, rc = _rms_parallel_loop(returns_seen, ())
    close(norm.obs_rms.mean, om)
    close(norm.obs_rms.var, ov, atol=1e-6)
    close(norm.obs_rms.count, oc)
    close(norm.ret_rms.mean, rm)
    close(norm.ret_rms.var, rv, atol=1e-6)
    close(norm.ret_rms.count, rc)


# =============================================================================================
# 5. ring buffer
# =============================================================================================

T_BUF, E_BUF, M_BUF = 3, 2, 4


def _fake_batch(b):
    """Every leaf tagged with 1000·(b+1) + 10·t + e (+ a leaf-specific offset)."""
    t = np.arange(T_BUF)[:, None]
    e = np.arange(E_BUF)[None, :]
    tag = f32(1000 * (b + 1) + 10 * t + e)  # [T, E]
    return Transition(
        obs=jnp.asarray(np.stack([tag, tag + 0.5], -1)),
        next_obs=jnp.asarray(np.stack([tag + 1, tag + 1.5], -1)),
        action=jnp.asarray(tag[..., None] + 0.25),
        reward=jnp.asarray(tag + 0.125),
        termination=jnp.asarray((tag.astype(np.int64) + b) % 2 == 0),
        truncation=jnp.asarray(np.full((T_BUF, E_BUF), b % 2 == 1)),
        behaviour_log_prob=jnp.asarray(-tag),
        behaviour_log_prob_per_dim=jnp.asarray(-tag[..., None]),
        behaviour_params=jnp.asarray(tag[..., None] * 2),  # e.g. logits; any pytree is stored
    )


def test_replay_buffer_wraparound_and_time_order():
    batches = [_fake_batch(b) for b in range(6)]
    buf = init_buffer(batches[0], M_BUF)
    assert buf.num_slots == M_BUF
    assert not np.asarray(buf.slot_valid).any()
    assert int(buf.write_ptr) == 0
    for leaf, ex in zip(jax.tree_util.tree_leaves(buf.data), jax.tree_util.tree_leaves(batches[0])):
        assert leaf.shape == (M_BUF,) + ex.shape and leaf.dtype == ex.dtype
        assert not np.asarray(leaf).any()  # zero-initialised
    add = jax.jit(add_batch)
    view = jax.jit(time_ordered)
    order_fn = jax.jit(slot_order)
    zero = jax.tree_util.tree_map(lambda x: np.zeros_like(np.asarray(x)), batches[0])
    for k in range(1, 7):  # k batches added so far
        buf = add(buf, batches[k - 1])
        # reference written without modular arithmetic on the pointer: batch j lives in slot j mod M
        slot_of = {}
        for j in range(k):
            slot_of[j % M_BUF] = j  # later batches overwrite
        kept = sorted(slot_of.values())  # batch ids present, oldest → newest
        unwritten = [s for s in range(M_BUF) if s not in slot_of]
        assert int(buf.write_ptr) == k % M_BUF
        valid_ref = np.array([s in slot_of for s in range(M_BUF)])
        np.testing.assert_array_equal(np.asarray(buf.slot_valid), valid_ref)

        order = np.asarray(order_fn(buf))
        assert sorted(order.tolist()) == list(range(M_BUF))
        n_invalid = len(unwritten)
        # never-written slots first, then the written ones oldest → newest
        assert sorted(order[:n_invalid].tolist()) == unwritten
        assert order[n_invalid:].tolist() == [j % M_BUF for j in kept]

        data, valid = view(buf)
        np.testing.assert_array_equal(np.asarray(valid), [False] * n_invalid + [True] * len(kept))
        expected_slots = [zero] * n_invalid + [jax.tree_util.tree_map(np.asarray, batches[j]) for j in kept]
        for name in Transition.__dataclass_fields__:
            got = np.asarray(getattr(data, name))
            want = np.concatenate([np.asarray(getattr(s, name)) for s in expected_slots], axis=0)
            assert got.shape == (M_BUF * T_BUF,) + np.asarray(getattr(batches[0], name)).shape[1:]
            assert got.dtype == want.dtype
            np.testing.assert_array_equal(got, want, err_msg=f"{name} after {k} batches")
        # the newest batch is the last T rows
        np.testing.assert_array_equal(np.asarray(data.obs)[-T_BUF:], np.asarray(batches[k - 1].obs))
        # the oldest row of a full buffer is batch k−M
        if k >= M_BUF:
            np.testing.assert_array_equal(np.asarray(data.reward)[:T_BUF], np.asarray(batches[k - M_BUF].reward))
    # after 6 batches: slots hold [4, 5, 2, 3], ptr 2, time order 2, 3, 4, 5
    np.testing.assert_array_equal(np.asarray(buf.data.reward)[:, 0, 0],
                                  [5000.125, 6000.125, 3000.125, 4000.125])


# =============================================================================================
# 6. batch filter
# =============================================================================================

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
    inc, m = joint_batch_filter(jnp.asarray(log_rho), jnp.asarray(slot_valid), eps_b)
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
    inc, m = joint_batch_filter(jnp.asarray(log_rho), valid, 0.0)
    np.testing.assert_array_equal(np.asarray(inc), [True, False, True])
    close(m[0], 1.0, rtol=0, atol=0)
    inc, _ = joint_batch_filter(jnp.asarray(log_rho), valid, jnp.float32(0.0))
    np.testing.assert_array_equal(np.asarray(inc), [True, False, True])


def test_joint_batch_filter_newest_forced_even_if_invalid_or_failing():
    log_rho = f32(np.full((3, 4), 2.0))  # ρ' = e² ≫ 1.45 everywhere
    inc, _ = joint_batch_filter(jnp.asarray(log_rho), jnp.array([True, True, False]), 0.45)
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


# =============================================================================================
# 7. α_IS adaptation and learning-rate schedule
# =============================================================================================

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


# =============================================================================================
# 8. minibatch samplers
# =============================================================================================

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


# =============================================================================================
# 9. networks
# =============================================================================================

def test_log_prob_gaussian_formula():
    rng = np.random.default_rng(15)
    mean = f32(rng.normal(size=(4, 3)))
    log_std = f32(rng.normal(scale=0.5, size=(4, 3)))
    action = f32(rng.normal(size=(4, 3)) * 2)
    joint, per_dim = log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(action))
    assert joint.shape == (4,) and per_dim.shape == (4, 3)
    ref = np.zeros((4, 3))
    for i in range(4):
        for d in range(3):
            s = math.exp(float(log_std[i, d]))
            z = (float(action[i, d]) - float(mean[i, d])) / s
            ref[i, d] = -0.5 * z * z - 0.5 * math.log(2 * math.pi) - float(log_std[i, d])
    close(per_dim, ref, atol=1e-5)
    close(joint, ref.sum(1), atol=1e-5)


@pytest.mark.parametrize("shape", [(5, 64), (64, 64), (64, 3), (8, 8, 4, 32)])
def test_orthogonal_init_matches_numpy_qr(shape):
    """Q of a NumPy QR (Householder, LAPACK) of the same Gaussian draw, signs fixed so diag(R) > 0."""
    key = jax.random.PRNGKey(7)
    rows, cols = math.prod(shape[:-1]), shape[-1]
    tall = rows >= cols
    a = np.asarray(jax.random.normal(key, (rows, cols) if tall else (cols, rows)), np.float64)
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))
    expected = 1.5 * (q if tall else q.T).reshape(shape)
    got = np.asarray(orthogonal(1.5)(key, shape))
    close(got, expected, atol=2e-6)
    # and vmapped over keys (the runner's seed axis) it is the same per key
    keys = jax.random.split(key, 3)
    batched = np.asarray(jax.vmap(lambda k: orthogonal(1.5)(k, shape))(keys))
    close(batched[1], np.asarray(orthogonal(1.5)(keys[1], shape)), atol=1e-6)


def test_make_networks_init_structure_and_forward():
    D, obs_size = 3, 5
    nets = make_networks(D)
    params = nets.init(jax.random.PRNGKey(0), obs_size)
    a = jax.tree_util.tree_map(np.asarray, params["actor"]["params"])
    c = jax.tree_util.tree_map(np.asarray, params["critic"]["params"])
    np.testing.assert_array_equal(a["log_std"], np.zeros(D))
    for net, out in ((a, D), (c, 1)):
        layers = net["MLP_0"]
        assert layers["Dense_0"]["kernel"].shape == (obs_size, 64)
        assert layers["Dense_1"]["kernel"].shape == (64, 64)
        assert layers["Dense_2"]["kernel"].shape == (64, out)
        for name in ("Dense_0", "Dense_1", "Dense_2"):
            np.testing.assert_array_equal(layers[name]["bias"], 0.0)
        # orthogonal: rows of the wide kernel, columns of the tall ones; gain √2 on hidden layers
        k0 = layers["Dense_0"]["kernel"]
        close(k0 @ k0.T, 2.0 * np.eye(obs_size), atol=1e-5)
        k1 = layers["Dense_1"]["kernel"]
        close(k1.T @ k1, 2.0 * np.eye(64), atol=1e-5)
    ka = a["MLP_0"]["Dense_2"]["kernel"]
    close(ka.T @ ka, 0.01 ** 2 * np.eye(D), atol=1e-8)  # actor output gain 0.01
    kc = c["MLP_0"]["Dense_2"]["kernel"]
    close(kc.T @ kc, np.eye(1), atol=1e-5)  # critic output gain 1
    # forward pass vs a NumPy MLP on the same parameters
    obs = f32(np.random.default_rng(16).normal(size=(7, obs_size)))

    def mlp(net, x):
        L = net["MLP_0"]
        h = np.tanh(x @ L["Dense_0"]["kernel"] + L["Dense_0"]["bias"])
        h = np.tanh(h @ L["Dense_1"]["kernel"] + L["Dense_1"]["bias"])
        return h @ L["Dense_2"]["kernel"] + L["Dense_2"]["bias"]

    mean, log_std = nets.policy(params, jnp.asarray(obs))
    close(mean, mlp(a, obs.astype(np.float64)), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(log_std), np.zeros((7, D)))
    assert np.abs(np.asarray(mean)).max() < 0.01 * 8 + 1e-6  # |h| ≤ 1 in 64 dims ⇒ ‖h‖ ≤ 8
    value = nets.value(params, jnp.asarray(obs))
    assert value.shape == (7,)
    close(value, mlp(c, obs.astype(np.float64))[:, 0], atol=1e-5)


# =============================================================================================
# 10. global-norm clipping
# =============================================================================================

def test_clip_by_global_norm():
    rng = np.random.default_rng(17)
    grads = {"a": f32(rng.normal(size=(3, 4))), "b": {"c": f32(rng.normal(size=(5,)))}}
    flat = [grads["a"].ravel(), grads["b"]["c"].ravel()]
    norm = math.sqrt(sum(float(x) ** 2 for arr in flat for x in arr))
    jg = jax.tree_util.tree_map(jnp.asarray, grads)
    for max_norm in (0.5, norm / 2, norm * 2, math.inf):
        out, n = clip_by_global_norm(jg, jnp.float32(max_norm))
        close(n, norm)
        scale = 1.0 if norm < max_norm else max_norm / norm
        close(out["a"], grads["a"] * scale)
        close(out["b"]["c"], grads["b"]["c"] * scale)
        new_norm = math.sqrt(float(sum(np.sum(np.asarray(x, np.float64) ** 2)
                                       for x in jax.tree_util.tree_leaves(out))))
        close(new_norm, min(norm, max_norm))
    # zero gradients stay zero (no division by zero)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, jg)
    out, n = clip_by_global_norm(zeros, jnp.float32(0.5))
    close(n, 0.0)
    assert all(np.isfinite(np.asarray(x)).all() and not np.asarray(x).any() for x in jax.tree_util.tree_leaves(out))
