"""GeDISC with M = 1, ε₂ = ∞ and α = 0 gives exactly PPO's loss and gradient.

The PPO reference below is written independently (the PPO2 recipe: ratio to the behaviour policy,
(A − mean)/(std + 1e-8), pessimistic clipped surrogate, clipped value loss)."""
import jax
import jax.numpy as jnp
import numpy as np

from gedisc_jax.config import preset
from gedisc_jax.networks import make_networks
from gedisc_jax.update import Samples, minibatch_loss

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


def test_second_clip_and_centre_change_the_loss():
    """The reduction is not trivial: with ε₂ < ∞ or a centre ≠ 1 the GeDISC loss differs from PPO's."""
    networks = make_networks(ACT)
    params = networks.init(jax.random.PRNGKey(0), OBS)
    params = jax.tree_util.tree_map(lambda p: p + 0.05 * jnp.sign(p + 1e-3), params)
    mask = jnp.ones(B)
    _, ppo_hp = preset("ppo")
    _, g_hp = preset("gedisc", eps1=0.2, eps2=0.1, value_clip=0.2)
    mb = _minibatch(jax.random.PRNGKey(1), params, networks)
    base = minibatch_loss(params, networks, mb, mask, ppo_hp, 0.0, False)[0]
    outer = minibatch_loss(params, networks, mb, mask, g_hp, 0.0, False)[0]
    mb_c = _minibatch(jax.random.PRNGKey(1), params, networks, log_rho_zero=False)
    centred = minibatch_loss(params, networks, mb_c, mask, ppo_hp, 0.0, False)[0]
    assert abs(float(outer - base)) > 1e-4
    assert abs(float(centred - base)) > 1e-4
