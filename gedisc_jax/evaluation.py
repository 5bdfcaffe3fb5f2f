"""Stage 10 — evaluation inside the compiled program: deterministic (mean) policy, frozen
normalisation, raw returns, on separate env instances."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .envs import BraxEnv
from .networks import Networks
from .normalization import RunningMeanStd, normalize_obs


def evaluate(env: BraxEnv, networks: Networks, params, obs_rms: RunningMeanStd, key, episodes: int,
             policy: str = "mode"):
    """Mean raw return of ``episodes`` episodes run in parallel. A ``while_loop`` stops as soon as
    every episode has ended, so short early-training episodes cost little. ``policy='mode'`` acts
    deterministically (the paper's MuJoCo protocol); ``'sample'`` draws actions from the policy, which
    Atari needs: a deterministic policy that never presses FIRE after a lost life in Breakout plays
    on until the 27,000-step cut."""
    action_key = jax.random.fold_in(key, 1)  # the reset keeps ``key``: mode evaluations are unchanged
    state = env.reset(key, episodes, with_pool=False)  # each env runs one episode

    def cond(carry):
        t, _, _, alive = carry
        return (t < env.episode_length) & jnp.any(alive)

    def body(carry):
        t, state, returns, alive = carry
        dist = networks.policy(params, normalize_obs(obs_rms, state.obs))
        if policy == "sample":
            action = networks.sample(dist, jax.random.fold_in(action_key, t))
        else:
            action = networks.mode(dist)
        state, res = env.step(state, action)
        returns = returns + jnp.where(alive, res.reward, 0.0)
        alive = alive & ~(res.termination | res.truncation)
        return t + 1, state, returns, alive

    init = (jnp.zeros((), jnp.int32), state, jnp.zeros((episodes,)), jnp.ones((episodes,), bool))
    _, _, returns, _ = jax.lax.while_loop(cond, body, init)
    return returns.mean()
