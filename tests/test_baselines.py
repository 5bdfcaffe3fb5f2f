"""DISC and GePPO parts of the one pipeline, each against a NumPy loop written here from spec §2–3."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.batch_filter import per_dim_batch_filter
from gedisc_jax.config import preset
from gedisc_jax.networks import make_networks
from gedisc_jax.objectives import clipped_policy_loss, disc_policy_loss
from gedisc_jax.update import Samples, adapt_actor_lr, age_weights, minibatch_loss, total_variation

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
    inc, m = per_dim_batch_filter(jnp.asarray(log_rho), jnp.asarray(valid), eps_b)
    for b in range(M):
        mb = np.mean(np.abs(np.exp(log_rho[b]) - 1) + 1)
        np.testing.assert_allclose(m[b], mb, rtol=1e-5)
        expect = True if b == M - 1 else bool(valid[b] and mb <= 1 + eps_b)
        assert bool(inc[b]) == expect, b
    assert not inc[1] and not inc[0]


@pytest.mark.parametrize("valid", [[False, False, False, True], [False, False, True, True], [True] * 4])
def test_geppo_age_weights(valid):
    pol = [0.1, 0.2, 0.3, 0.4]
    w = np.asarray(age_weights(jnp.asarray(valid), pol))
    n = sum(valid)
    raw = np.array([p if v else 0.0 for p, v in zip(pol, valid)])
    np.testing.assert_allclose(w, raw / raw.sum() * n, rtol=1e-6)
    np.testing.assert_allclose(w.sum(), n, rtol=1e-6)  # average weight 1 over the stored batches


@pytest.mark.parametrize("tv,expected", [(0.06, 1 / 1.03), (0.05, 1.0), (0.03, 1.0), (0.025, 1.0), (0.01, 1.03)])
def test_tv_learning_rate_rule(tv, expected):
    # ε = 0.1: decrease above ε/2 = 0.05, increase below ε/4 = 0.025
    np.testing.assert_allclose(adapt_actor_lr(jnp.float32(3e-4), jnp.float32(tv), 0.1), 3e-4 * expected, rtol=1e-6)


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


def test_geppo_with_one_batch_and_eps_02_is_ppo_policy_loss():
    networks = make_networks(2)
    params = networks.init(jax.random.PRNGKey(0), 5)
    mb = _samples(jax.random.PRNGKey(1), params, networks)
    mask = jnp.ones(64)
    _, ppo_hp = preset("ppo")
    g_cfg, g_hp = preset("geppo", eps1=0.2, num_batches=1, policy_weights=[1.0])
    _, g_aux = minibatch_loss(params, networks, mb, mask, g_hp, 0.0, g_cfg.is_penalty, g_cfg.objective,
                              g_cfg.adv_norm)
    _, p_aux = minibatch_loss(params, networks, mb, mask, ppo_hp, 0.0, False)
    np.testing.assert_allclose(g_aux["policy_loss"], p_aux["policy_loss"], rtol=1e-6)
    assert float(p_aux["inner_clip_frac"]) > 0.05


def test_disc_loss_uses_per_dimension_ratios():
    networks = make_networks(2)
    params = networks.init(jax.random.PRNGKey(0), 5)
    mb = _samples(jax.random.PRNGKey(1), params, networks)
    cfg, hp = preset("disc")
    loss, aux = minibatch_loss(params, networks, mb, jnp.ones(64), hp, 1.0, True, cfg.objective, cfg.adv_norm)
    mean, log_std = networks.policy(params, mb.obs)
    per_dim = jax.scipy.stats.norm.logpdf(mb.action, mean, jnp.exp(log_std))
    ratio = jnp.exp(per_dim - mb.behaviour_log_prob_per_dim)
    from gedisc_jax.objectives import normalize_advantages
    adv = normalize_advantages(mb.advantage, jnp.ones(64), jnp.ones(64))
    expected, _, _ = disc_policy_loss(ratio, adv, 0.4, jnp.ones(64))
    np.testing.assert_allclose(aux["policy_loss"], expected, rtol=1e-5)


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
    from gedisc_jax.batch_filter import joint_batch_filter

    log_rho = jnp.zeros((3, 4))  # ρ = 1 everywhere: mean ρ' = 1 = 1 + ε_b for ε_b = 0
    valid = jnp.array([True, True, True])
    inc_le, _ = joint_batch_filter(log_rho, valid, 0.0)
    inc_lt, _ = joint_batch_filter(log_rho, valid, 0.0, inclusive=False)
    np.testing.assert_array_equal(inc_le, [True, True, True])
    np.testing.assert_array_equal(inc_lt, [False, False, True])  # the newest is always kept
    cfg, _ = preset("gedisc", filter_inclusive=False)
    assert cfg.filter_inclusive is False
