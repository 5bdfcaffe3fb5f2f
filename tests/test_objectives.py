"""The loss terms of core/objectives.py (docs/ALGORITHMS.md §6: the double clip, eq. 5; the objective, eq. 6;
J_IS; the clipped value loss; the advantage normalisation) against NumPy written here."""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from gedisc_jax.core.objectives import clipped_policy_loss, clipped_value_loss, double_clip, is_penalty, masked_mean, normalize_advantages
from helpers import close, f32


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
