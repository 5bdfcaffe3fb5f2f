"""Running observation normalisation and discounted-return reward scaling (docs/ALGORITHMS.md §2)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

CLIP = 10.0
EPS = 1e-8


class RunningMeanStd(struct.PyTreeNode):
    mean: jax.Array
    var: jax.Array
    count: jax.Array
    # False: statistics are not kept and normalize_obs / scale_reward pass values through (Atari:
    # pixels are scaled by /255 in the network and rewards are clipped by the env, Table III)
    enabled: bool = struct.field(pytree_node=False, default=True)

    @classmethod
    def create(cls, shape=(), enabled: bool = True) -> "RunningMeanStd":
        # count starts at 1e-4 with var 1, as in baselines' RunningMeanStd
        shape = shape if enabled else ()
        return cls(jnp.zeros(shape, jnp.float32), jnp.ones(shape, jnp.float32), jnp.asarray(1e-4, jnp.float32),
                   enabled)

    def update(self, batch: jax.Array, valid: jax.Array | None = None) -> "RunningMeanStd":
        """Merge a batch (leading axis = samples) with the parallel-variance formula. ``valid`` [B] bool: only
        those samples (none valid: unchanged); None: all."""
        if not self.enabled:
            return self
        if valid is None:
            batch_mean = jnp.mean(batch, axis=0)
            batch_var = jnp.var(batch, axis=0)
            batch_count = jnp.asarray(batch.shape[0], jnp.float32)
        else:
            w = valid.reshape(valid.shape + (1,) * (batch.ndim - 1)).astype(jnp.float32)
            batch_count = jnp.sum(valid).astype(jnp.float32)
            batch_mean = jnp.sum(w * batch, axis=0) / jnp.maximum(batch_count, 1.0)
            batch_var = jnp.sum(w * (batch - batch_mean) ** 2, axis=0) / jnp.maximum(batch_count, 1.0)
        delta = batch_mean - self.mean
        total = self.count + batch_count
        mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        return RunningMeanStd(mean, m2 / total, total, self.enabled)


def normalize_obs(rms: RunningMeanStd, obs: jax.Array) -> jax.Array:
    if not rms.enabled:
        return obs
    return jnp.clip((obs - rms.mean) / jnp.sqrt(rms.var + EPS), -CLIP, CLIP)


def scale_reward(rms: RunningMeanStd, reward: jax.Array) -> jax.Array:
    """Divide by the std of the discounted return (no centring), as VecNormalize does."""
    if not rms.enabled:
        return reward
    return jnp.clip(reward / jnp.sqrt(rms.var + EPS), -CLIP, CLIP)


class Normalizer(struct.PyTreeNode):
    """Per-seed statistics: observations, discounted return, and the running return per env."""

    obs_rms: RunningMeanStd
    ret_rms: RunningMeanStd
    running_return: jax.Array  # [E]

    @classmethod
    def create(cls, obs_shape, num_envs: int, obs_norm: bool = True, reward_scale: bool = True) -> "Normalizer":
        shape = (obs_shape,) if isinstance(obs_shape, int) else tuple(obs_shape)
        return cls(RunningMeanStd.create(shape, obs_norm), RunningMeanStd.create((), reward_scale),
                   jnp.zeros((num_envs,), jnp.float32))

    def observe(self, next_obs: jax.Array, reward: jax.Array, done: jax.Array, gamma,
                valid: jax.Array | None = None) -> "Normalizer":
        """One env step: update obs stats with the obs the agent sees next, and the return stats. ``valid``
        (StepResult.valid): envs whose step was no transition (an engine's reset step) leave both alone."""
        running_return = gamma * self.running_return + reward
        if valid is not None:
            running_return = jnp.where(valid, running_return, self.running_return)
        return Normalizer(
            obs_rms=self.obs_rms.update(next_obs, valid),
            ret_rms=self.ret_rms.update(running_return, valid),
            running_return=jnp.where(done, 0.0, running_return),
        )
