"""Evaluation: the compiled while_loop against a plain Python loop over the same env,
for both evaluation policies."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from gedisc_jax.envs.registry import make_env
from gedisc_jax.core.evaluation import evaluate, evaluate_points
from gedisc_jax.core.networks import make_networks
from gedisc_jax.core.normalization import RunningMeanStd, normalize_obs

EPISODES = 4


def _loop_returns(env, networks, params, rms, key, policy):
    """Each episode's raw return, stepping until every episode has ended (rewards after an episode's
    end are not counted)."""
    action_key = jax.random.fold_in(key, 1)
    state = env.reset(key, EPISODES, with_pool=False)
    returns, alive = np.zeros(EPISODES), np.ones(EPISODES, bool)
    step = jax.jit(env.step)
    for t in range(env.episode_length):
        if not alive.any():
            break
        dist = networks.policy(params, normalize_obs(rms, state.obs))
        if policy == "sample":
            action = networks.sample(dist, jax.random.fold_in(action_key, t))
        else:
            action = np.argmax(np.asarray(dist), axis=-1)
        state, res = step(state, action)
        returns += np.where(alive, np.asarray(res.reward), 0.0)
        alive &= ~(np.asarray(res.termination) | np.asarray(res.truncation))
    return returns


@pytest.mark.parametrize("policy", ["mode", "sample"])
def test_evaluate_matches_python_loop(policy):
    env = make_env("cartpole")
    networks = make_networks(env.action_size, (16,), discrete=True)
    params = networks.init(jax.random.PRNGKey(3), env.obs_shape)
    rms = RunningMeanStd.create(env.obs_shape)
    key = jax.random.PRNGKey(11)
    got = float(jax.jit(evaluate, static_argnums=(0, 1, 5, 6))(env, networks, params, rms, key, EPISODES, policy))
    expected = _loop_returns(env, networks, params, rms, key, policy)
    np.testing.assert_allclose(got, expected.mean(), rtol=1e-6)
    assert 8 <= expected.min() and expected.max() < 500  # real episodes, none cut at the time limit


def test_sample_and_mode_differ():
    """evaluate() follows its policy flag: a near-uniform untrained policy, whose greedy version pushes one
    way and falls in ~10 steps, while sampled actions balance the pole longer. Each compiled evaluation
    equals its own loop, and the two differ by far more than rounding."""
    env = make_env("cartpole")
    networks = make_networks(env.action_size, (16,), discrete=True)
    params = networks.init(jax.random.PRNGKey(3), env.obs_shape)
    rms = RunningMeanStd.create(env.obs_shape)
    key = jax.random.PRNGKey(11)
    run = jax.jit(evaluate, static_argnums=(0, 1, 5, 6))
    got = {p: float(run(env, networks, params, rms, key, EPISODES, p)) for p in ("mode", "sample")}
    loops = {p: _loop_returns(env, networks, params, rms, key, p) for p in ("mode", "sample")}
    for p in got:
        np.testing.assert_allclose(got[p], loops[p].mean(), rtol=1e-6, err_msg=p)
    assert got["sample"] > got["mode"] + 3.0


@pytest.mark.parametrize("env_name,policy", [("cartpole", "sample"), ("inverted_pendulum", "mode")])
def test_evaluate_points_is_one_batch_with_the_per_point_results(env_name, policy):
    """P points as one batch of P·episodes envs: each point's returns equal ``evaluate`` of that point
    alone (its own params, statistics and key), computed here point by point with the Python loop."""
    env = make_env(env_name)
    discrete = env.discrete
    networks = make_networks(env.action_size, (16,), discrete=discrete)
    P = 3
    params = jax.vmap(lambda k: networks.init(k, env.obs_shape))(jax.random.split(jax.random.PRNGKey(5), P))
    rng = np.random.default_rng(7)
    rms = RunningMeanStd.create(env.obs_shape)
    rms = jax.tree_util.tree_map(lambda x: np.stack([np.asarray(x)] * P), rms)
    rms = rms.replace(mean=rng.normal(0, 0.1, rms.mean.shape).astype(np.float32))  # different statistics per point
    keys = jax.random.split(jax.random.PRNGKey(13), P)
    got = np.asarray(jax.jit(evaluate_points, static_argnums=(0, 1, 5, 6))(env, networks, params, rms, keys,
                                                                           EPISODES, policy))
    assert got.shape == (P,)
    for p in range(P):
        one = lambda tree: jax.tree_util.tree_map(lambda x: x[p], tree)
        if discrete:
            expected = _loop_returns(env, networks, one(params), one(rms), keys[p], policy).mean()
        else:  # continuous: the compiled single-point evaluation is the reference
            expected = float(jax.jit(evaluate, static_argnums=(0, 1, 5, 6))(env, networks, one(params), one(rms),
                                                                            keys[p], EPISODES, policy))
        np.testing.assert_allclose(got[p], expected, rtol=1e-5, err_msg=str(p))
    assert len(np.unique(got)) == P  # the points differ, so a mix-up between them would show
