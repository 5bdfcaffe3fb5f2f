"""Stage 2 — acting: collect one batch of E envs × T steps with the current policy (``lax.scan``)."""
from __future__ import annotations

import jax
from flax import struct

from .envs import BraxEnv, EnvState
from .networks import Networks
from .normalization import Normalizer, normalize_obs


class Transition(struct.PyTreeNode):
    """One stored sample; in a batch every leaf is [T, E, ...]. Observations and rewards are raw."""

    obs: jax.Array
    next_obs: jax.Array  # true s_{t+1}, the final observation at episode ends
    action: jax.Array  # unclipped sample (the env clips); log-probs refer to this
    reward: jax.Array
    termination: jax.Array
    truncation: jax.Array
    behaviour_log_prob: jax.Array  # joint log mu(a|s) at collection time
    behaviour_log_prob_per_dim: jax.Array  # [.., D], for DISC's per-dimension ratios
    behaviour_params: object  # the behaviour distribution's parameters: (mean, log_std) or logits


class RolloutStats(struct.PyTreeNode):
    finished_return_sum: jax.Array
    finished_episodes: jax.Array


def collect_rollout(env: BraxEnv, networks: Networks, params, env_state: EnvState, normalizer: Normalizer,
                    key: jax.Array, num_steps: int, gamma):
    """Run T steps; returns (env_state, normalizer, batch [T, E, ...], stats).

    The normaliser is updated at every step (as VecNormalize does), so the policy sees each
    observation normalised with the statistics of that moment.
    """
    key, pool_key = jax.random.split(key)
    env_state = env.refresh_reset_pool(env_state, pool_key)

    def step(carry, step_key):
        env_state, normalizer = carry
        raw_obs = env_state.obs
        dist_params = networks.policy(params, normalize_obs(normalizer.obs_rms, raw_obs))
        action = networks.sample(dist_params, step_key)
        joint, per_dim = networks.log_prob(dist_params, action)
        env_state, res = env.step(env_state, action)
        normalizer = normalizer.observe(res.obs, res.reward, res.termination | res.truncation, gamma)
        transition = Transition(raw_obs, res.final_obs, action, res.reward, res.termination, res.truncation,
                                joint, per_dim, dist_params)
        done = res.termination | res.truncation
        return (env_state, normalizer), (transition, res.finished_return.sum(), done.sum())

    (env_state, normalizer), (batch, ret_sum, n_done) = jax.lax.scan(
        step, (env_state, normalizer), jax.random.split(key, num_steps))
    return env_state, normalizer, batch, RolloutStats(ret_sum.sum(), n_done.sum())
