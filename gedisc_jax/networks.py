"""Stage 1a — networks: separate actor and critic MLPs (64, 64, tanh), orthogonal init (spec §1.8)."""
from __future__ import annotations

from typing import Sequence

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


def _dense(features: int, gain: float) -> nn.Dense:
    return nn.Dense(features, kernel_init=nn.initializers.orthogonal(gain), bias_init=nn.initializers.zeros)


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    out_gain: float

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = jnp.tanh(_dense(h, np.sqrt(2.0))(x))
        return _dense(self.out, self.out_gain)(x)


class GaussianActor(nn.Module):
    """Diagonal Gaussian policy with a state-independent log-std (init 0, no clamp)."""

    action_size: int
    hidden: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, obs):
        mean = MLP(self.hidden, self.action_size, 0.01)(obs)
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_size,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


class Critic(nn.Module):
    hidden: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden, 1, 1.0)(obs)[..., 0]


def policy_distribution(mean: jax.Array, log_std: jax.Array) -> distrax.Normal:
    """Per-dimension Normal; the joint log-prob is the sum over the last axis."""
    return distrax.Normal(mean, jnp.exp(log_std))


def log_prob(mean, log_std, action) -> tuple[jax.Array, jax.Array]:
    """(joint log-prob [...], per-dimension log-prob [..., D])."""
    per_dim = policy_distribution(mean, log_std).log_prob(action)
    return per_dim.sum(-1), per_dim


class Networks(struct.PyTreeNode):
    actor: GaussianActor = struct.field(pytree_node=False)
    critic: Critic = struct.field(pytree_node=False)

    def init(self, key: jax.Array, obs_size: int) -> dict:
        ka, kc = jax.random.split(key)
        dummy = jnp.zeros((1, obs_size), jnp.float32)
        return {"actor": self.actor.init(ka, dummy), "critic": self.critic.init(kc, dummy)}

    def policy(self, params: dict, obs: jax.Array):
        return self.actor.apply(params["actor"], obs)

    def value(self, params: dict, obs: jax.Array) -> jax.Array:
        return self.critic.apply(params["critic"], obs)


def make_networks(action_size: int, hidden: Sequence[int] = (64, 64)) -> Networks:
    return Networks(GaussianActor(action_size, tuple(hidden)), Critic(tuple(hidden)))
