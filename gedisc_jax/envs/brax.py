"""Brax tasks (MJX physics; ``generalized`` for swimmer) as a jitted ``Env``.

Brax's own AutoResetWrapper hands back the *reset* observation at an episode end, and folds time limits
into ``done``; this adapter does the auto-reset itself (``base.auto_reset``) to report the true final
observation and separate termination/truncation flags."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .base import EnvState, PooledEnv, StepResult, auto_reset

# Every Brax task takes actions in [-1, 1] (those with other actuator ranges rescale inside step).
ACTION_LOW, ACTION_HIGH = -1.0, 1.0

# env name -> physics backend. MJX wherever brax 0.14.2 supports it; swimmer has only 'generalized'.
BRAX_ENVS = {
    "ant": "mjx",
    "halfcheetah": "mjx",
    "hopper": "mjx",
    "humanoid": "mjx",
    "humanoidstandup": "mjx",
    "inverted_pendulum": "mjx",
    "inverted_double_pendulum": "mjx",
    "walker2d": "mjx",
    "reacher": "mjx",
    "pusher": "mjx",
    "swimmer": "generalized",
}


@functools.lru_cache(maxsize=None)
def _load_brax(name: str):
    from brax import envs as brax_envs  # imported lazily: brax's import is slow

    return brax_envs.get_environment(name, backend=BRAX_ENVS[name])


class BraxEnv(PooledEnv):
    """A Brax task as pure functions over batched ``EnvState`` (reset pool: ``base.PooledEnv``)."""

    def __init__(self, name: str, episode_length: int = 1000):
        if name not in BRAX_ENVS:
            raise ValueError(f"unknown env {name!r}; valid Brax envs: {', '.join(sorted(BRAX_ENVS))}")
        self.name = name
        self.episode_length = episode_length
        self.backend = BRAX_ENVS[name]
        self._env = _load_brax(name)
        # brax's ``observation_size`` runs ``reset`` eagerly, op by op (≈ 1,300 small XLA compiles for
        # humanoid: 100 s on a 2-core CPU, 41 s on the GPU machine's); the shape alone needs only a trace
        self.obs_size = int(jax.eval_shape(self._env.reset, jax.random.PRNGKey(0)).obs.shape[-1])
        self.obs_shape = (self.obs_size,)
        self.action_size = int(self._env.action_size)
        self.discrete = False
        # jitted pieces are traced once per shape and reused by every program that calls them at that
        # shape (the init program's warm-up rollout and the chunk's rollouts step the same E envs), so
        # tracing the physics, the slowest part of building the programs, is not repeated
        self._physics_step = jax.jit(jax.vmap(self._env.step))
        self._reset_keys = jax.jit(jax.vmap(self._env.reset))

    def _reset_many(self, key: jax.Array, num_envs: int):
        return self._reset_keys(jax.random.split(key, num_envs))

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        """Step every env with ``action`` clipped to the action bounds, then auto-reset ended ones."""
        action = jnp.clip(action, ACTION_LOW, ACTION_HIGH)
        nxt = self._physics_step(state.physics, action)
        return auto_reset(state, nxt, nxt.obs, nxt.reward, nxt.done > 0.5, self.episode_length)
