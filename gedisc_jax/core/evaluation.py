"""Evaluation inside the compiled program: deterministic (mean) policy, frozen
normalisation, raw returns, on separate env instances."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from gedisc_jax.envs.base import Env

from .networks import Networks
from .normalization import RunningMeanStd, normalize_obs


def _act(networks: Networks, params, obs_rms: RunningMeanStd, obs, action_key, t, policy: str):
    dist = networks.policy(params, normalize_obs(obs_rms, obs))
    if policy == "sample":
        return networks.sample(dist, jax.random.fold_in(action_key, t))
    return networks.mode(dist)


def _episode_returns(env: Env, state, act, num_envs: int):
    """Raw return of one episode in each of ``num_envs`` envs, stepped together by ``act(t, obs)`` in a
    ``while_loop`` that stops as soon as every episode has ended (or at the time limit)."""
    def cond(carry):
        t, _, _, alive = carry
        return (t < env.episode_length) & jnp.any(alive)

    def body(carry):
        t, state, returns, alive = carry
        state, res = env.step(state, act(t, state.obs))
        returns = returns + jnp.where(alive, res.reward, 0.0)
        alive = alive & ~(res.termination | res.truncation)
        return t + 1, state, returns, alive

    init = (jnp.zeros((), jnp.int32), state, jnp.zeros((num_envs,)), jnp.ones((num_envs,), bool))
    return jax.lax.while_loop(cond, body, init)[2]


def evaluate(env: Env, networks: Networks, params, obs_rms: RunningMeanStd, key, episodes: int,
             policy: str = "mode"):
    """Mean raw return of ``episodes`` episodes run in parallel. A ``while_loop`` stops as soon as
    every episode has ended, so short early-training episodes cost little. ``policy='mode'`` acts
    deterministically (the paper's MuJoCo protocol); ``'sample'`` draws actions from the policy, which
    Atari needs: a deterministic policy that never presses FIRE after a lost life in Breakout plays
    on until the 27,000-step cut."""
    action_key = jax.random.fold_in(key, 1)  # the reset keeps ``key``: mode evaluations are unchanged
    state = env.reset(key, episodes, with_pool=False)  # each env runs one episode
    act = lambda t, obs: _act(networks, params, obs_rms, obs, action_key, t, policy)
    return _episode_returns(env, state, act, episodes).mean()


def evaluate_points(env: Env, networks: Networks, params, obs_rms: RunningMeanStd, keys, episodes: int,
                    policy: str = "mode"):
    """``evaluate`` of P points (params, obs_rms and keys stacked on a leading axis) side by side, as one
    batch of P·episodes envs: one physics step per time step for all of them (not a ``vmap`` of P
    loops, whose nested batching of the physics is slow to trace), the policy ``vmap``ped over the
    points. The same resets, actions and returns as ``vmap(evaluate)`` over the points. Returns [P]."""
    points = keys.shape[0]
    states = jax.vmap(lambda k: env.reset(k, episodes, with_pool=False))(keys)
    state = jax.tree_util.tree_map(lambda x: x.reshape((points * episodes,) + x.shape[2:]), states)
    action_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)

    def act(t, obs):
        obs = obs.reshape((points, episodes) + obs.shape[1:])
        actions = jax.vmap(lambda p, rms, k, o: _act(networks, p, rms, o, k, t, policy))(params, obs_rms,
                                                                                        action_keys, obs)
        return actions.reshape((points * episodes,) + actions.shape[2:])

    return _episode_returns(env, state, act, points * episodes).reshape(points, episodes).mean(axis=1)
