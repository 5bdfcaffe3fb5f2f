"""gymnax tasks (CartPole, Acrobot, MinAtar) as a jitted ``Env`` with discrete actions.

gymnax's own ``step`` resets at every step and folds its time limit in; here ``step_env`` is called
directly, the episode limit is this adapter's, and resets come from the per-rollout pool
(``base.PooledEnv``, ``base.auto_reset``)."""
from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from .base import EnvState, PooledEnv, StepResult, auto_reset

# env name -> (gymnax id, default episode limit). JAX-native discrete tasks.
GYMNAX_ENVS = {
    "cartpole": ("CartPole-v1", 500),
    "acrobot": ("Acrobot-v1", 500),
    "breakout_minatar": ("Breakout-MinAtar", 1000),
    "spaceinvaders_minatar": ("SpaceInvaders-MinAtar", 1000),
    "asterix_minatar": ("Asterix-MinAtar", 1000),
    "freeway_minatar": ("Freeway-MinAtar", 2500),
}


class GymnaxPhysics(struct.PyTreeNode):
    state: Any  # the gymnax env state
    obs: jax.Array  # float32 observation
    key: jax.Array  # per-env key for stochastic transitions


class GymnaxEnv(PooledEnv):
    """A gymnax task with the same pure interface as ``BraxEnv`` (discrete actions)."""

    def __init__(self, name: str, episode_length: int | None = None):
        if name not in GYMNAX_ENVS:
            raise ValueError(f"unknown gymnax env {name!r}; valid: {', '.join(GYMNAX_ENVS)}")
        import gymnax

        gym_id, default_len = GYMNAX_ENVS[name]
        self.name = name
        self.episode_length = episode_length or default_len
        self._env, params = gymnax.make(gym_id)
        # the adapter enforces the time limit; gymnax's own limit must never fire first
        self._params = params.replace(max_steps_in_episode=self.episode_length + 1)
        obs_shape = self._env.observation_space(self._params).shape
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.obs_size = int(math.prod(self.obs_shape))
        self.action_size = int(self._env.action_space(self._params).n)
        self.discrete = True

    def _reset_many(self, key, num_envs):
        k_reset, k_next = jax.random.split(key)
        obs, st = jax.vmap(self._env.reset_env, in_axes=(0, None))(jax.random.split(k_reset, num_envs), self._params)
        return GymnaxPhysics(st, obs.astype(jnp.float32), jax.random.split(k_next, num_envs))

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        phys = state.physics
        keys = jax.vmap(jax.random.split)(phys.key)
        obs, st, reward, terminated, _ = jax.vmap(self._env.step_env, in_axes=(0, 0, 0, None))(
            keys[:, 0], phys.state, action.astype(jnp.int32), self._params)
        obs = obs.astype(jnp.float32)
        return auto_reset(state, GymnaxPhysics(st, obs, keys[:, 1]), obs, reward.astype(jnp.float32),
                          terminated.astype(bool), self.episode_length)
