"""GeDISC with M = 1, ε₂ = ∞ and α = 0 gives exactly PPO's loss and gradient.

The PPO reference below is written independently (the PPO2 recipe: ratio to the behaviour policy,
(A − mean)/(std + 1e-8), pessimistic clipped surrogate, clipped value loss)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.config import preset
from gedisc_jax.core.networks import make_networks
from gedisc_jax.core.update import Samples, minibatch_loss

OBS, ACT, B = 5, 3, 64


def _minibatch(key, params, networks, log_rho_zero=True):
    ks = jax.random.split(key, 6)
    obs = jax.random.normal(ks[0], (B, OBS))
    action = jax.random.normal(ks[1], (B, ACT))
    mean, log_std = networks.policy(params, obs)
    logp = jax.scipy.stats.norm.logpdf(action, mean, jnp.exp(log_std)).sum(-1)
    behaviour = logp + 0.3 * jax.random.normal(ks[2], (B,))  # an older policy generated the data
    return Samples(obs=obs, action=action, behaviour_log_prob=behaviour,
                   log_rho=jnp.zeros(B) if log_rho_zero else 0.1 * jax.random.normal(ks[3], (B,)),
                   advantage=jax.random.normal(ks[4], (B,)) * 2 + 0.5,
                   target=jax.random.normal(ks[5], (B,)),
                   old_value=networks.value(params, obs) + 0.05, on_policy=jnp.ones(B))


def ppo_reference_loss(params, networks, mb, clip, value_clip, vf_coef):
    mean, log_std = networks.policy(params, mb.obs)
    var = jnp.exp(2 * log_std)
    logp = jnp.sum(-0.5 * (mb.action - mean) ** 2 / var - log_std - 0.5 * jnp.log(2 * jnp.pi), -1)
    ratio = jnp.exp(logp - mb.behaviour_log_prob)
    adv = (mb.advantage - mb.advantage.mean()) / (mb.advantage.std() + 1e-8)
    pg = jnp.mean(jnp.maximum(-adv * ratio, -adv * jnp.clip(ratio, 1 - clip, 1 + clip)))
    v = networks.value(params, mb.obs)
    v_clipped = mb.old_value + jnp.clip(v - mb.old_value, -value_clip, value_clip)
    vf = 0.5 * jnp.mean(jnp.maximum((v - mb.target) ** 2, (v_clipped - mb.target) ** 2))
    return pg + vf_coef * vf


def test_gedisc_m1_no_second_clip_no_penalty_is_ppo():
    networks = make_networks(ACT)
    params = networks.init(jax.random.PRNGKey(0), OBS)
    # move the policy away from the data so that clipping is active
    params = jax.tree_util.tree_map(lambda p: p + 0.05 * jnp.sign(p + 1e-3), params)
    mb = _minibatch(jax.random.PRNGKey(1), params, networks)
    mask = jnp.ones(B)
    _, ppo_hp = preset("ppo")
    g_cfg, g_hp = preset("gedisc", num_batches=1, eps1=0.2, eps2=float("inf"), alpha_init=0.0, value_clip=0.2)
    assert g_cfg.num_batches == 1
    g_loss_fn = lambda p: minibatch_loss(p, networks, mb, mask, g_hp, 0.0, True)[0]
    p_loss_fn = lambda p: minibatch_loss(p, networks, mb, mask, ppo_hp, 0.0, False)[0]
    ref_fn = lambda p: ppo_reference_loss(p, networks, mb, 0.2, 0.2, 0.5)
    g_loss, g_grad = jax.value_and_grad(g_loss_fn)(params)
    p_loss, p_grad = jax.value_and_grad(p_loss_fn)(params)
    r_loss, r_grad = jax.value_and_grad(ref_fn)(params)
    # the clip is active on some samples, so this is not a vacuous comparison
    _, aux = minibatch_loss(params, networks, mb, mask, g_hp, 0.0, True)
    assert 0.05 < float(aux["inner_clip_frac"]) < 0.95
    np.testing.assert_allclose(g_loss, p_loss, rtol=1e-6)
    np.testing.assert_allclose(g_loss, r_loss, rtol=1e-5)
    for a, b, c in zip(jax.tree_util.tree_leaves(g_grad), jax.tree_util.tree_leaves(p_grad),
                       jax.tree_util.tree_leaves(r_grad)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(a, c, rtol=2e-4, atol=1e-6)


def double_clip_reference_loss(params, networks, mb, mask, eps1, eps2):
    """The double-clip surrogate (eq. 5-6) by hand in NumPy: ratio to μ, centre ρ_k = exp(log_rho),
    inner clip around ρ_k, outer clip around 1 inside the clipped branch only, advantages normalised
    with c = min(1, ρ_k)."""
    mean, log_std = (np.asarray(x, np.float64) for x in networks.policy(params, mb.obs))
    a = np.asarray(mb.action, np.float64)
    logp = np.sum(-0.5 * ((a - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1)
    ratio = np.exp(logp - np.asarray(mb.behaviour_log_prob, np.float64))
    centre = np.exp(np.asarray(mb.log_rho, np.float64))
    c = np.minimum(1.0, centre)
    sel = np.asarray(mask) > 0
    adv = np.asarray(mb.advantage, np.float64)
    adv = (adv - np.sum((c * adv)[sel]) / np.sum(c[sel])) / (np.std((c * adv)[sel]) + 1e-8)
    terms = []
    for i in np.flatnonzero(sel):
        inner = min(max(ratio[i], centre[i] - eps1), centre[i] + eps1)
        outer = min(max(inner, 1 - eps2), 1 + eps2)
        terms.append(min(ratio[i] * adv[i], outer * adv[i]))
    return -np.mean(terms), ratio


@pytest.mark.parametrize("eps2,centred", [(0.1, False), (np.inf, True), (0.25, True)])
def test_second_clip_and_centre_change_the_loss(eps2, centred):
    """With ε₂ < ∞ or a centre ≠ 1 the GeDISC policy loss equals the hand-written double clip, and is
    not PPO's (by more than the comparison's tolerance)."""
    networks = make_networks(ACT)
    params = networks.init(jax.random.PRNGKey(0), OBS)
    params = jax.tree_util.tree_map(lambda p: p + 0.05 * jnp.sign(p + 1e-3), params)
    mask = (jnp.arange(B) % 9 != 4).astype(jnp.float32)
    _, ppo_hp = preset("ppo")
    _, g_hp = preset("gedisc", eps1=0.2, eps2=eps2, value_clip=0.2)
    mb = _minibatch(jax.random.PRNGKey(1), params, networks)
    if centred:  # a stale batch: π_k/μ well away from 1
        mb = mb.replace(log_rho=0.4 * jax.random.normal(jax.random.PRNGKey(2), (B,)))
    _, aux = minibatch_loss(params, networks, mb, mask, g_hp, 0.0, False)
    want, ratio = double_clip_reference_loss(params, networks, mb, mask, 0.2, eps2)
    np.testing.assert_allclose(float(aux["policy_loss"]), want, rtol=1e-5, atol=1e-7)
    ppo, _ = double_clip_reference_loss(params, networks, mb.replace(log_rho=jnp.zeros(B)), mask, 0.2, np.inf)
    assert abs(want - ppo) > 1e-3
    if np.isfinite(eps2):  # the outer clip binds on some samples
        assert float(aux["outer_clip_frac"]) > 0.02
