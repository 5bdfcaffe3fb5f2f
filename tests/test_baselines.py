"""DISC and GePPO parts of the one pipeline, each against a NumPy loop written here from docs/ALGORITHMS.md §6–§8."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.core.batch_filter import BATCH_FILTERS
from gedisc_jax.config import preset
from gedisc_jax.core.networks import make_networks
from gedisc_jax.core.objectives import clipped_policy_loss, disc_policy_loss
from gedisc_jax.core.adaptation import total_variation
from gedisc_jax.core.parts import parts_of
from gedisc_jax.core.update import Samples, minibatch_loss

rng = np.random.default_rng(0)


def test_disc_sign_product_and_self_normalisation():
    B, D, eps = 40, 3, 0.4
    ratio = np.exp(rng.normal(0, 0.5, (B, D))).astype(np.float32)
    adv = rng.normal(0, 1, B).astype(np.float32)
    adv[3] = 0.0
    mask = (rng.uniform(size=B) > 0.2).astype(np.float32)
    r = np.zeros(B)
    for i in range(B):
        prod = 1.0
        for d in range(D):
            c = min(max(ratio[i, d], 1 - eps), 1 + eps)
            if adv[i] > 0:
                prod *= min(ratio[i, d], c)
            elif adv[i] < 0:
                prod *= max(ratio[i, d], c)
            else:
                prod *= 0.0
        r[i] = prod
    sel = mask > 0
    expected = np.mean(-r[sel] * adv[sel]) / np.mean(r[sel])
    loss, clip_frac, _ = disc_policy_loss(jnp.asarray(ratio), jnp.asarray(adv), eps, jnp.asarray(mask))
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    clipped = (ratio < 1 - eps) | (ratio > 1 + eps)
    np.testing.assert_allclose(clip_frac, clipped[sel].mean(), rtol=1e-6)
    assert 0 < clip_frac < 1


def test_disc_normaliser_carries_no_gradient():
    """d/dρ of −r·Â/sg(mean r) is −Â·dr/dρ / mean r: the mean is a constant."""
    ratio = jnp.array([[1.1, 0.95], [0.9, 1.05]])
    adv = jnp.array([1.0, -2.0])
    mask = jnp.ones(2)
    g = jax.grad(lambda x: disc_policy_loss(x, adv, 0.4, mask)[0])(ratio)
    r = jnp.prod(ratio, -1)
    expected = -(adv[:, None] * r[:, None] / ratio) / 2 / r.mean()
    np.testing.assert_allclose(g, expected, rtol=1e-5)


def test_per_dim_filter_matches_loop():
    M, T, E, D, eps_b = 5, 4, 3, 2, 0.1
    log_rho = rng.normal(0, 0.08, (M, T, E, D)).astype(np.float32)
    log_rho[1] *= 4  # a stale batch
    valid = np.array([False, True, True, True, True])
    inc, m = BATCH_FILTERS["per_dim"].select(jnp.asarray(log_rho), jnp.asarray(valid), eps_b)
    for b in range(M):
        mb = np.mean(np.abs(np.exp(log_rho[b]) - 1) + 1)
        np.testing.assert_allclose(m[b], mb, rtol=1e-5)
        expect = True if b == M - 1 else bool(valid[b] and mb <= 1 + eps_b)
        assert bool(inc[b]) == expect, b
    assert not inc[1] and not inc[0]


def test_weighted_generalized_clip_matches_loop():
    B, eps = 30, 0.1
    ratio = np.exp(rng.normal(0, 0.3, B)).astype(np.float32)
    center = np.exp(rng.normal(0, 0.2, B)).astype(np.float32)
    adv = rng.normal(0, 1, B).astype(np.float32)
    w = rng.uniform(0.2, 1.8, B).astype(np.float32)
    mask = np.ones(B, np.float32)
    expected = np.mean([w[i] * max(-adv[i] * ratio[i], -adv[i] * min(max(ratio[i], center[i] - eps), center[i] + eps))
                        for i in range(B)])
    loss, inner, outer = clipped_policy_loss(jnp.asarray(ratio), jnp.asarray(center), jnp.asarray(adv), eps,
                                             jnp.inf, jnp.asarray(mask), jnp.asarray(w))
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    assert float(outer) == 0.0 and 0 < float(inner) < 1


def _samples(key, params, networks, B=64, obs_size=5, act=2):
    ks = jax.random.split(key, 6)
    obs = jax.random.normal(ks[0], (B, obs_size))
    action = jax.random.normal(ks[1], (B, act))
    mean, log_std = networks.policy(params, obs)
    per_dim = jax.scipy.stats.norm.logpdf(action, mean, jnp.exp(log_std))
    behaviour_per_dim = per_dim + 0.2 * jax.random.normal(ks[2], per_dim.shape)
    return Samples(obs=obs, action=action, behaviour_log_prob=behaviour_per_dim.sum(-1), log_rho=jnp.zeros(B),
                   advantage=jax.random.normal(ks[3], (B,)), target=jax.random.normal(ks[4], (B,)),
                   old_value=networks.value(params, obs), on_policy=jnp.ones(B),
                   behaviour_log_prob_per_dim=behaviour_per_dim, weight=jnp.ones(B))


def _np_logp(params, networks, mb):
    mean, log_std = (np.asarray(x, np.float64) for x in networks.policy(params, mb.obs))
    a = np.asarray(mb.action, np.float64)
    per_dim = -0.5 * ((a - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    return per_dim.sum(-1), per_dim


def _np_normalise(adv, weight, mask):
    """Spec §8.6 by hand: centre Σ w·A / Σ w, scale the std of the product w·A, over the masked samples."""
    sel = mask > 0
    centre = np.sum(weight[sel] * adv[sel]) / np.sum(weight[sel])
    scale = np.std((weight * adv)[sel])
    return (adv - centre) / (scale + 1e-8)


@pytest.mark.parametrize("adv_norm", ["weighted", "untruncated", "truncated"])
def test_geppo_minibatch_loss_matches_numpy_loop(adv_norm):
    """GePPO's loss with ρ_k ≠ 1 and age weights ≠ 1: the generalized clip around ρ_k, the weighted
    value MSE, and the advantage normalisation weighted by ρ_k·w, ρ_k or min(1, ρ_k); the IS penalty
    on the newest batch's samples only (half of this minibatch), added as α·J_IS."""
    networks = make_networks(2)
    params = networks.init(jax.random.PRNGKey(0), 5)
    params = jax.tree_util.tree_map(lambda p: p + 0.05 * jnp.sign(p + 1e-3), params)
    mb = _samples(jax.random.PRNGKey(1), params, networks)
    ks = jax.random.split(jax.random.PRNGKey(2), 3)
    mb = mb.replace(log_rho=0.3 * jax.random.normal(ks[0], (64,)), weight=jax.random.uniform(ks[1], (64,), minval=0.3,
                                                                                           maxval=1.7),
                    on_policy=(jnp.arange(64) >= 32).astype(jnp.float32), advantage=mb.advantage * 2 + 0.7)
    mask = (jnp.arange(64) % 7 != 3).astype(jnp.float32)
    cfg, hp = preset("geppo", adv_norm=adv_norm)
    alpha = 0.7
    loss, aux = minibatch_loss(params, networks, mb, mask, hp, alpha, True, parts_of(cfg).objective, parts_of(cfg).adv_norm)
    m = np.asarray(mask)
    sel = m > 0
    logp, _ = _np_logp(params, networks, mb)
    mu = np.asarray(mb.behaviour_log_prob, np.float64)
    ratio, centre, w = np.exp(logp - mu), np.exp(np.asarray(mb.log_rho, np.float64)), np.asarray(mb.weight)
    norm_w = {"weighted": centre * w, "untruncated": centre, "truncated": np.minimum(1.0, centre)}[adv_norm]
    adv = _np_normalise(np.asarray(mb.advantage, np.float64), norm_w, m)
    eps = hp.eps1
    assert eps == 0.1 and hp.eps2 == np.inf
    pol = np.mean([w[i] * max(-adv[i] * ratio[i], -adv[i] * min(max(ratio[i], centre[i] - eps), centre[i] + eps))
                   for i in np.flatnonzero(sel)])
    v = np.asarray(networks.value(params, mb.obs), np.float64)
    val = 0.5 * np.mean((w * (v - np.asarray(mb.target)) ** 2)[sel])
    on = sel & (np.asarray(mb.on_policy) > 0)
    j_is = 0.5 * np.mean(((logp - mu) ** 2)[on])
    np.testing.assert_allclose(float(aux["policy_loss"]), pol, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(float(aux["value_loss"]), val, rtol=2e-5)
    np.testing.assert_allclose(float(aux["j_is"]), j_is, rtol=2e-5)
    ent = float(aux["entropy"])
    np.testing.assert_allclose(float(loss), pol + hp.vf_coef * val - hp.ent_coef * ent + alpha * j_is, rtol=2e-5)
    # over all samples J_IS would differ (the test would see a J_IS of the wrong samples)
    assert abs(0.5 * np.mean(((logp - mu) ** 2)[sel]) - j_is) > 0.02 * j_is
    assert 0.05 < float(aux["inner_clip_frac"]) < 0.95


def test_disc_loss_uses_per_dimension_ratios():
    """DISC inside minibatch_loss against a loop: per-dimension Gaussian ratios from the formula, the
    advantage normalised with c = min(1, ρ_k), the sign rule and self-normalisation written out."""
    networks = make_networks(2)
    params = networks.init(jax.random.PRNGKey(0), 5)
    params = jax.tree_util.tree_map(lambda p: p + 0.05 * jnp.sign(p + 1e-3), params)
    mb = _samples(jax.random.PRNGKey(1), params, networks)
    mb = mb.replace(log_rho=0.3 * jax.random.normal(jax.random.PRNGKey(4), (64,)))
    cfg, hp = preset("disc")
    mask = (jnp.arange(64) % 5 != 2).astype(jnp.float32)
    _, aux = minibatch_loss(params, networks, mb, mask, hp, 1.0, True, parts_of(cfg).objective,
                            parts_of(cfg).adv_norm)
    m = np.asarray(mask)
    _, per_dim = _np_logp(params, networks, mb)
    ratio = np.exp(per_dim - np.asarray(mb.behaviour_log_prob_per_dim, np.float64))  # [B, D]
    c = np.minimum(1.0, np.exp(np.asarray(mb.log_rho, np.float64)))
    adv = _np_normalise(np.asarray(mb.advantage, np.float64), c, m)
    eps = hp.eps1
    r = np.zeros(64)
    for i in range(64):
        prod = 1.0
        for d in range(2):
            cl = min(max(ratio[i, d], 1 - eps), 1 + eps)
            prod *= min(ratio[i, d], cl) if adv[i] > 0 else max(ratio[i, d], cl)
        r[i] = prod
    sel = m > 0
    expected = np.mean(-r[sel] * adv[sel]) / np.mean(r[sel])
    np.testing.assert_allclose(float(aux["policy_loss"]), expected, rtol=2e-5)
    clipped = (ratio < 1 - eps) | (ratio > 1 + eps)
    np.testing.assert_allclose(float(aux["inner_clip_frac"]), clipped[sel].mean(), rtol=1e-5)
    assert 0 < clipped[sel].mean() < 1
    # the joint ratio in every dimension would give another loss
    joint = np.prod(ratio, -1)
    assert not np.allclose(joint, r)


def test_total_variation_matches_numpy():
    networks = make_networks(2)
    params = networks.init(jax.random.PRNGKey(0), 5)
    mb = _samples(jax.random.PRNGKey(2), params, networks)
    mb = mb.replace(log_rho=0.1 * jax.random.normal(jax.random.PRNGKey(3), (64,)),
                    weight=jnp.linspace(0.5, 1.5, 64))
    mask = (jnp.arange(64) < 50).astype(jnp.float32)
    mean, log_std = networks.policy(params, mb.obs)
    logp = np.asarray(jax.scipy.stats.norm.logpdf(mb.action, mean, jnp.exp(log_std)).sum(-1))
    ratio = np.exp(logp - np.asarray(mb.behaviour_log_prob))
    tv = 0.5 * np.mean((np.asarray(mb.weight) * np.abs(ratio - np.exp(np.asarray(mb.log_rho))))[:50])
    np.testing.assert_allclose(total_variation(params, networks, mb, mask), tv, rtol=1e-5)


def test_presets_follow_table_ii():
    cfg, hp = preset("geppo")
    assert (cfg.batch_size, cfg.num_batches, cfg.sampler, cfg.batch_filter, cfg.is_penalty) == (1024, 4, "shuffle", "none", False)
    assert (hp.eps1, hp.eps2, hp.max_grad_norm, cfg.optimizer, cfg.lr_rule) == (0.1, np.inf, 0.5, "split", "tv")
    cfg, hp = preset("disc")
    assert (cfg.num_batches, cfg.batch_filter, cfg.objective, hp.eps1, hp.eps_b, hp.value_clip) == (64, "per_dim", "disc", 0.4, 0.1, 0.4)


def test_filter_comparison_flag_at_the_boundary():
    """mean ρ' exactly 1 + ε_b: kept with the code's <=, dropped with the paper's <."""
    log_rho = jnp.zeros((3, 4))  # ρ = 1 everywhere: mean ρ' = 1 = 1 + ε_b for ε_b = 0
    valid = jnp.array([True, True, True])
    inc_le, _ = BATCH_FILTERS["joint"].select(log_rho, valid, 0.0)
    inc_lt, _ = BATCH_FILTERS["joint"].select(log_rho, valid, 0.0, inclusive=False)
    np.testing.assert_array_equal(inc_le, [True, True, True])
    np.testing.assert_array_equal(inc_lt, [False, False, True])  # the newest is always kept
    cfg, _ = preset("gedisc", filter_inclusive=False)
    assert cfg.filter_inclusive is False
