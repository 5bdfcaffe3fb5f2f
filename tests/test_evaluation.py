"""Evaluation (stage 10): the compiled while_loop against a plain Python loop over the same env,
for both evaluation policies."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from gedisc_jax.envs import make_env
from gedisc_jax.evaluation import evaluate
from gedisc_jax.networks import make_networks
from gedisc_jax.normalization import RunningMeanStd, normalize_obs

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
