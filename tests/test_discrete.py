"""Discrete control on gymnax: the categorical policy, the gymnax adapter, learning CartPole-v1."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.config import ConfigError, preset
from gedisc_jax.envs import make_env
from gedisc_jax.networks import make_networks
from gedisc_jax.runner import run


def test_categorical_log_prob_and_is_weight_match_numpy():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(7, 4)).astype(np.float32)
    behaviour_logits = logits + rng.normal(scale=0.5, size=(7, 4)).astype(np.float32)
    action = rng.integers(0, 4, size=7)
    nets = make_networks(4, discrete=True)
    joint, per_dim = nets.log_prob(jnp.asarray(logits), jnp.asarray(action))
    p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    q = np.exp(behaviour_logits) / np.exp(behaviour_logits).sum(-1, keepdims=True)
    expected = np.log([p[i, action[i]] for i in range(7)])
    np.testing.assert_allclose(joint, expected, rtol=1e-5)
    assert per_dim.shape == (7, 1)
    behaviour, _ = nets.log_prob(jnp.asarray(behaviour_logits), jnp.asarray(action))
    ratio = np.exp(np.asarray(joint) - np.asarray(behaviour))
    np.testing.assert_allclose(ratio, [p[i, action[i]] / q[i, action[i]] for i in range(7)], rtol=1e-5)
    np.testing.assert_array_equal(nets.mode(jnp.asarray(logits)), logits.argmax(-1))
    np.testing.assert_allclose(nets.entropy(jnp.asarray(logits)), -(p * np.log(p)).sum(-1), rtol=1e-5)


def test_image_observations_are_flattened_per_sample():
    nets = make_networks(3, discrete=True, obs_ndim=3)
    params = nets.init(jax.random.PRNGKey(0), (10, 10, 4))
    obs = jnp.ones((5, 2, 10, 10, 4))
    assert nets.policy(params, obs).shape == (5, 2, 3)
    assert nets.value(params, obs).shape == (5, 2)


def test_gymnax_adapter_matches_gymnax_step_env():
    import gymnax

    env = make_env("cartpole", episode_length=8)
    raw, params = gymnax.make("CartPole-v1")
    state = env.reset(jax.random.PRNGKey(1), 3)
    step = jax.jit(env.step)
    raw_step = jax.jit(jax.vmap(raw.step_env, in_axes=(0, 0, 0, None)))
    ep_len = np.zeros(3, int)
    saw_trunc = saw_term = False
    for t in range(20):
        action = jnp.array([0, 1, t % 2])  # env 0 and 1 push one way and fall; env 2 alternates
        keys = jax.vmap(jax.random.split)(state.physics.key)[:, 0]
        exp_obs, _, exp_rew, exp_term, _ = raw_step(keys, state.physics.state, action, params)
        pool_obs = np.asarray(state.reset_pool.obs)
        state, res = step(state, action)
        ep_len += 1
        term = np.asarray(exp_term)
        trunc = (ep_len >= 8) & ~term
        np.testing.assert_allclose(res.final_obs, exp_obs, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(res.termination, term)
        np.testing.assert_array_equal(res.truncation, trunc)
        np.testing.assert_allclose(res.reward, exp_rew)
        done = term | trunc
        np.testing.assert_allclose(res.obs, np.where(done[:, None], pool_obs, np.asarray(exp_obs)), rtol=1e-5, atol=1e-6)
        saw_trunc |= trunc.any()
        saw_term |= term.any()
        ep_len[done] = 0
    assert saw_trunc and saw_term


def test_disc_refuses_discrete_envs():
    with pytest.raises(ConfigError, match="algo=disc .* discrete env='cartpole'"):
        preset("disc", env="cartpole")


@pytest.mark.parametrize("algo,extra", [("ppo", {}), ("gedisc", {"num_batches": 16})])
def test_cartpole_is_learned_on_every_seed(algo, extra):
    cfg, hp = preset(algo, env="cartpole", num_envs=16, batch_size=512, eval_every=4096, total_steps=49152, **extra)
    r = run(cfg, hp, seeds=2, chunks=2)
    assert r.eval_returns[:, 0].max() < 100
    assert (r.eval_returns[:, -1] >= 475).all(), r.eval_returns
