"""Networks: separate actor and critic MLPs (64, 64, tanh), orthogonal init (docs/ALGORITHMS.md §9) for
vector observations; a shared CNN trunk with policy and value heads for pixels (Nature CNN, docs/ALGORITHMS.md §9)
and small image grids (MinAtar)."""
from __future__ import annotations

from typing import Sequence

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


def _orthonormal_columns(a: jax.Array) -> jax.Array:
    """Q of the QR factorisation of a tall ``a`` [m, n] (m ≥ n) with diag(R) > 0, by Gram–Schmidt with
    one re-orthogonalisation per column (CGS2, orthogonal to float rounding).

    The same Q as ``jnp.linalg.qr`` with the sign fix of ``jax.nn.initializers.orthogonal``, but no
    LAPACK call: under the runner's vmap over seeds that is a batched ``geqrf``, whose CPU kernel waits
    on XLA:CPU's intra-op pool from inside it, and two at once (e.g. 4 seeds on a 2-core machine,
    or 2 per device on 2 host devices) deadlock the pool."""
    def column(j, q):  # q's columns j, j+1, … are still zero
        v = a[:, j]
        for _ in range(2):
            v = v - q @ (q.T @ v)
        return q.at[:, j].set(v / jnp.linalg.norm(v))

    return jax.lax.fori_loop(0, a.shape[1], column, jnp.zeros_like(a))


def orthogonal(gain: float):
    """Orthogonal initializer (Saxe et al. 2014) as ``flax.linen.initializers.orthogonal(gain)``: the
    kernel reshaped to [fan_in·…, features] has orthonormal columns (tall) or rows (wide), times gain."""
    def init(key, shape, dtype=jnp.float32):
        rows, cols = int(np.prod(shape[:-1])), shape[-1]
        tall = rows >= cols
        a = jax.random.normal(key, (rows, cols) if tall else (cols, rows), dtype)
        q = _orthonormal_columns(a)
        return gain * (q if tall else q.T).reshape(shape)

    return init


def dense(features: int, gain: float) -> nn.Dense:
    return nn.Dense(features, kernel_init=orthogonal(gain), bias_init=nn.initializers.zeros)


# Hidden-layer activations by config name (``activation=``): tanh is the paper's (docs/ALGORITHMS.md §9),
# swish Brax's PPO default (preset=fast)
ACTIVATIONS = {"tanh": jnp.tanh, "swish": nn.swish, "relu": nn.relu}


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    out_gain: float
    activation: str = "tanh"

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        for h in self.hidden:
            x = act(dense(h, np.sqrt(2.0))(x))
        return dense(self.out, self.out_gain)(x)


class GaussianActor(nn.Module):
    """Diagonal Gaussian policy with a state-independent log-std (init 0, no clamp)."""

    action_size: int
    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, obs):
        mean = MLP(self.hidden, self.action_size, 0.01, self.activation)(obs)
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_size,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


class CategoricalActor(nn.Module):
    """Logits of a categorical policy (discrete actions); output gain 0.01 as for the Gaussian mean."""

    num_actions: int
    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden, self.num_actions, 0.01, self.activation)(obs)


class Critic(nn.Module):
    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden, 1, 1.0, self.activation)(obs)[..., 0]


def _conv(features: int, kernel: int, stride: int) -> nn.Conv:
    return nn.Conv(features, (kernel, kernel), (stride, stride), padding="VALID",
                   kernel_init=orthogonal(np.sqrt(2.0)), bias_init=nn.initializers.zeros)


class NatureCNN(nn.Module):
    """Nature-DQN trunk: conv 32×8×8/4, 64×4×4/2, 64×3×3/1, FC 512, ReLU; uint8 pixels scaled by 1/255.
    Input [..., H, W, C] (channels last, e.g. 84×84×4 stacked frames)."""

    @nn.compact
    def __call__(self, obs):
        x = obs.astype(jnp.float32) / 255.0
        for features, kernel, stride in ((32, 8, 4), (64, 4, 2), (64, 3, 1)):
            x = nn.relu(_conv(features, kernel, stride)(x))
        x = x.reshape(x.shape[:-3] + (-1,))
        return nn.relu(dense(512, np.sqrt(2.0))(x))


class MinAtarCNN(nn.Module):
    """The MinAtar baselines' network: conv 16×3×3/1, FC 128, ReLU, on the 10×10×C 0/1 planes."""

    @nn.compact
    def __call__(self, obs):
        x = nn.relu(_conv(16, 3, 1)(obs.astype(jnp.float32)))
        x = x.reshape(x.shape[:-3] + (-1,))
        return nn.relu(dense(128, np.sqrt(2.0))(x))


TRUNKS = {"nature_cnn": NatureCNN, "minatar_cnn": MinAtarCNN}


class SharedActorCritic(nn.Module):
    """One trunk, two heads: (logits, value). The policy head's orthogonal gain is ``policy_gain``
    (0.1 = √0.01 in the GeDISC Atari code, docs/ALGORITHMS.md §9), the value head's 1."""

    trunk: str
    num_actions: int
    policy_gain: float = 0.1

    @nn.compact
    def __call__(self, obs):
        h = TRUNKS[self.trunk]()(obs)
        return dense(self.num_actions, self.policy_gain)(h), dense(1, 1.0)(h)[..., 0]


def policy_distribution(mean: jax.Array, log_std: jax.Array) -> distrax.Normal:
    """Per-dimension Normal; the joint log-prob is the sum over the last axis."""
    return distrax.Normal(mean, jnp.exp(log_std))


def log_prob(mean, log_std, action) -> tuple[jax.Array, jax.Array]:
    """(joint log-prob [...], per-dimension log-prob [..., D])."""
    per_dim = policy_distribution(mean, log_std).log_prob(action)
    return per_dim.sum(-1), per_dim


class Networks(struct.PyTreeNode):
    """Actor + critic (or one shared actor-critic) and the policy distribution they define.

    ``policy(params, obs)`` returns the distribution parameters: ``(mean, log_std)`` for the Gaussian
    policy, ``logits`` for the categorical one. The rest of the pipeline only uses the methods below,
    so it never depends on which it is (the buffer stores the parameters as the behaviour distribution).
    Params are ``{"actor", "critic"}`` for separate networks and ``{"shared"}`` for a shared trunk."""

    actor: nn.Module | None = struct.field(pytree_node=False)
    critic: Critic | None = struct.field(pytree_node=False)
    discrete: bool = struct.field(pytree_node=False, default=False)
    obs_ndim: int = struct.field(pytree_node=False, default=1)  # >1: image-like obs, flattened for the MLPs
    shared: SharedActorCritic | None = struct.field(pytree_node=False, default=None)

    def _flat(self, obs):
        return obs if self.obs_ndim == 1 else obs.reshape(obs.shape[:obs.ndim - self.obs_ndim] + (-1,))

    def init(self, key: jax.Array, obs_shape) -> dict:
        ka, kc = jax.random.split(key)
        shape = (obs_shape,) if isinstance(obs_shape, int) else tuple(obs_shape)
        if self.shared is not None:
            return {"shared": self.shared.init(ka, jnp.zeros((1,) + shape, jnp.float32))}
        dummy = self._flat(jnp.zeros((1,) + shape, jnp.float32))
        return {"actor": self.actor.init(ka, dummy), "critic": self.critic.init(kc, dummy)}

    def policy_and_value(self, params: dict, obs: jax.Array):
        """(distribution parameters, value): one trunk pass when the trunk is shared."""
        if self.shared is not None:
            return self.shared.apply(params["shared"], obs)
        return self.policy(params, obs), self.value(params, obs)

    def policy(self, params: dict, obs: jax.Array):
        if self.shared is not None:
            return self.shared.apply(params["shared"], obs)[0]
        return self.actor.apply(params["actor"], self._flat(obs))

    def value(self, params: dict, obs: jax.Array) -> jax.Array:
        if self.shared is not None:
            return self.shared.apply(params["shared"], obs)[1]
        return self.critic.apply(params["critic"], self._flat(obs))

    def log_prob(self, dist_params, action) -> tuple[jax.Array, jax.Array]:
        """(joint log-prob, per-dimension log-prob [..., D]); D = 1 for a categorical policy."""
        if self.discrete:
            joint = distrax.Categorical(logits=dist_params).log_prob(action)
            return joint, joint[..., None]
        return log_prob(*dist_params, action)

    def sample(self, dist_params, key):
        if self.discrete:
            return distrax.Categorical(logits=dist_params).sample(seed=key)
        mean, log_std = dist_params
        return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)

    def mode(self, dist_params):
        """The deterministic action used in evaluation (mean or most likely action)."""
        return jnp.argmax(dist_params, axis=-1) if self.discrete else dist_params[0]

    def entropy(self, dist_params):
        if self.discrete:
            return distrax.Categorical(logits=dist_params).entropy()
        return policy_distribution(*dist_params).entropy().sum(-1)


def choose_network(obs_shape, requested: str = "auto") -> str:
    """``auto``: vector obs → mlp; pixel frames (height ≥ 36, e.g. 84×84×4) → nature_cnn; small grids
    (MinAtar 10×10×C) → mlp on the flattened planes (conv gradients in ``lax.scan`` are slow on XLA:CPU;
    ``network=minatar_cnn`` selects the MinAtar CNN)."""
    if requested != "auto":
        return requested
    return "nature_cnn" if len(obs_shape) == 3 and obs_shape[0] >= 36 else "mlp"


def make_networks(action_size: int, hidden: Sequence[int] = (64, 64), discrete: bool = False,
                  obs_ndim: int = 1, network: str = "mlp", policy_gain: float = 0.1,
                  critic_hidden: Sequence[int] | None = None, activation: str = "tanh") -> Networks:
    """``hidden``: the actor's layer widths, and the critic's unless ``critic_hidden`` is given (Brax's PPO:
    4 × 32 for the policy, 5 × 256 for the value, swish; preset=fast)."""
    if network in TRUNKS:
        if not discrete:
            raise ValueError(f"network={network!r} has a categorical head; it needs a discrete env")
        return Networks(None, None, True, obs_ndim, SharedActorCritic(network, action_size, policy_gain))
    actor_cls = CategoricalActor if discrete else GaussianActor
    actor = actor_cls(action_size, tuple(hidden), activation)
    critic = Critic(tuple(hidden if critic_hidden is None else critic_hidden), activation)
    return Networks(actor, critic, discrete, obs_ndim)
