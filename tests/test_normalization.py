"""Running observation normalisation and reward scaling (core/normalization.py; docs/ALGORITHMS.md §2)
against pooled NumPy statistics and a loop."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from gedisc_jax.core.normalization import Normalizer, RunningMeanStd, normalize_obs, scale_reward
from helpers import close, f32


def _clip(x, lo, hi):
    return min(max(x, lo), hi)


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
