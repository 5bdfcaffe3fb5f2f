"""ACER (Wang et al. 2017, "Sample Efficient Actor-Critic with Experience Replay") for discrete actions,
as OpenAI baselines implements it and the GeDISC paper ran it as its third Atari baseline (docs/ALGORITHMS.md §11:
``baselines/acer/acer.py::learn`` and ``acer/defaults.py``; paper Table III).

One iteration (``AcerTrainer.iteration``, all inside the compiled chunk) is baselines' ``learn`` loop body:

1. an on-policy call: E envs × T steps (8 × 20) are collected with the current policy, stored in the replay
   buffer, and trained on at once;
2. then, once the buffer holds ``replay_start`` steps per env, n ~ Poisson(``replay_ratio``) replay calls,
   each on one stored segment per env drawn uniformly (baselines' ``Buffer.get``: an independent slot for
   every env). n is capped at the static ``replay_max`` (default 12: P(Poisson(4) > 12) ≈ 2.7e-4), and
   the on-policy call and the replay calls run in one ``lax.while_loop`` of 1 + min(n, replay_max) trips (one
   copy of the update in the program; trip 0 reads the segment just stored): under the runner's ``vmap`` over seeds
   XLA runs the loop to the largest count among the seeds and masks each seed's extra trips (the batched
   ``while_loop`` keeps a seed's carry unchanged once its own predicate is false), so shapes are fixed and a
   seed's update count is exactly its own n (``masked_repeat``, tested in tests/test_acer.py).

Every call (``AcerTrainer.train_call``) is one RMSProp step on the segment:

* heads: policy logits and Q(s, ·) on one trunk (``AcerNet``: the Nature CNN on Atari, the MinAtar CNN, or
  the tanh MLP of ``hidden``), an average policy network θ_avg ← α·θ_avg + (1 − α)·θ after every step
  (TF's ExponentialMovingAverage, α = ``polyak`` = 0.99);
* f = π(·|s), ρ = f/(μ + ε) against the stored behaviour probabilities μ, V = Σ_a f·Q;
* Q_ret by Retrace with ρ̄ = min(1, ρ_a) (``retrace_targets``), bootstrapped with V of the observation after
  the segment;
* policy gain: truncated importance sampling log f_a · [Q_ret − V]·min(c, ρ_a) plus the bias-correction term
  Σ_a log f_a · [Q(s,a) − V]·relu(1 − c/ρ_a)·f_a (``bias_correction_gain``), c = ``trunc_c`` = 10, plus
  ``ent_coef``·H(f);
* the efficient trust region (``trust_region_step``, δ = ``trust_delta`` = 1) on the gradient of that
  gain with respect to the policy statistics f, with k = ∇_f KL(f_avg ‖ f) = −f_avg/f, then back-propagated
  through the network together with the Q loss ``q_coef``·½(Q_ret − Q(s,a))²;
* gradients clipped to global norm ``max_grad_norm`` = 10; ``optax.rmsprop`` with TF1's RMSProp settings
  (decay ``rmsprop_decay`` = 0.99, ε = ``rmsprop_eps`` = 1e-5 inside the square root, the mean square
  started at 1 as TF1's slot is); lr 7e-4, constant on Atari (``lr_floor = lr_init``: baselines' atari
  default ``lrschedule='constant'``), annealed linearly to 0 elsewhere (``learn()``'s default ``'linear'``).

Replay buffer (``AcerBuffer``): baselines' layout. ``replay_size`` is baselines' ``buffer_size``, counted in
steps *per env*: it keeps replay_size // T segments, each holding the T steps of all E envs, and replay starts
once replay_start // T segments are stored. Atari keeps Table III's 50,000 and 10,000 (2,500 × 8 × 20 =
400,000 transitions, replay after 500 segments); the small tasks (gymnax) take stable-baselines' 5,000 and
1,000 (250 segments, replay after 50; conf/algo/acer.yaml). A segment stores its T + 1 observations (the last one
bootstraps), actions, raw rewards, termination/truncation flags and the behaviour probabilities μ [T, E, A];
with ``truncation=bootstrap`` also the true final observations (V of the final observation at a time
limit). Observations are normalised at use with the current statistics, as the other algorithms' buffers are.
With ``replay_frames_once`` (the Atari preset) every frame of the 84×84×4 uint8 stacks is stored once
(``FrameSegment``: 27 frames per env and segment instead of 21 × 4; ≈ 3.8 GB per seed at 2,500 segments, where
whole stacks would take 11.9 GB): a stack is the previous one shifted by one frame except after a new game
(ale-py keeps the stack through a lost life and starts a new game's stack with zeros, as baselines'
``VecFrameStack``; checked on Breakout, Pong and SpaceInvaders: every discontinuity was a game over, at most
one per env in a 20-step segment), so the newest frame of each step, the older frames of s_0 and of one restart
stack rebuild the segment exactly.

Deviations from baselines, each a config key: ``truncation`` (bootstrap at time limits, the project default;
``terminal`` is baselines' treatment, and the Atari preset uses it), ``obs_norm``/``reward_scale`` (off in the
presets, as in baselines), ``replay_max`` (the static cap on n), ``replay_frames_once`` (off: whole stacks).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from .adaptation import learning_rate
from .config import ConfigError, Hyperparams, TrainConfig, check_number, check_positive_int
from .networks import TRUNKS, dense, choose_network
from .normalization import Normalizer, normalize_obs, scale_reward
from .pre_update import explained_variance
from .rollout import EpisodeLog, collect_rollout
from .train import Trainer, all_finite, latest_train_return
from .update import clip_by_global_norm

EPS = 1e-6  # baselines' ε in ρ = f/(μ + ε), log(f + ε), relu(1 − c/(ρ + ε)) and the trust-region denominator


# -- the estimators (public, tested against NumPy loops) ------------------------------------------------
def retrace_targets(rewards, dones, q_taken, values, rho_bar, bootstrap_value, gamma,
                    truncated=None, truncation_value=None):
    """Retrace Q targets (Munos et al. 2016; ACER §3.1; baselines ``q_retrace``), time-major ``[T, ...]``::

        Q_ret ← bootstrap_value
        for t = T−1 … 0:
            Q_ret ← r_t + γ(1 − done_t)·Q_ret ;  out_t = Q_ret
            Q_ret ← ρ̄_t·(Q_ret − q_taken_t) + values_t

    ``rho_bar`` = min(1, ρ_t) of the taken actions, ``values`` = V(s_t) = Σ_a π(a|s_t)·Q(s_t, a),
    ``bootstrap_value`` [...] = V of the observation after the segment. Optional: where ``truncated_t``
    (a time limit cut the episode after step t; then ``done_t`` must be False), the carried Q_ret is
    replaced by ``truncation_value_t`` (V of the true final observation) before step t, so the return is
    bootstrapped there and not carried over from the next episode. Nothing is differentiated through."""
    if truncated is None:
        truncated = jnp.zeros_like(dones, bool)
        truncation_value = jnp.zeros_like(values)

    def step(q_ret, x):
        r, d, q, v, rb, tr, tv = x
        q_ret = jnp.where(tr, tv, q_ret)
        q_ret = r + gamma * (1.0 - d.astype(q_ret.dtype)) * q_ret
        out = q_ret
        return rb * (q_ret - q) + v, out

    _, out = jax.lax.scan(step, jnp.asarray(bootstrap_value, jnp.float32),
                          (rewards, dones, q_taken, values, rho_bar, truncated, truncation_value), reverse=True)
    return out


def truncated_is_gain(probs_taken, advantage, rho_taken, c):
    """log(f_a + ε)·[Q_ret − V]·min(c, ρ_a) per sample, the weight held constant (baselines ``gain_f``)."""
    weight = jax.lax.stop_gradient(advantage * jnp.minimum(c, rho_taken))
    return jnp.log(probs_taken + EPS) * weight


def bias_correction_gain(probs, q, values, rho, c):
    """ACER's bias correction for the truncation (baselines ``gain_bc``), per sample [...]:
    Σ_a log(f_a + ε)·[Q(s,a) − V(s)]·relu(1 − c/(ρ_a + ε))·f_a, everything but log f_a held constant
    (an expectation under the current policy, so a sum over actions). ``probs``, ``q``, ``rho``: [..., A];
    ``values``: [...]."""
    weight = jax.lax.stop_gradient((q - values[..., None]) * jax.nn.relu(1.0 - c / (rho + EPS)) * probs)
    return jnp.sum(jnp.log(probs + EPS) * weight, axis=-1)


def entropy_of_probs(probs):
    """−Σ_a f_a·log(f_a + ε) (baselines ``cat_entropy_softmax``)."""
    return -jnp.sum(probs * jnp.log(probs + EPS), axis=-1)


def trust_region_step(g, k, delta):
    """ACER's efficient trust-region update (§3.3): the z closest to ``g`` with kᵀz ≤ δ, in closed form
    z* = g − max(0, (kᵀg − δ)/‖k‖²)·k, per sample over the last axis (baselines adds ε to ‖k‖²).
    Returns (z*, the coefficient max(0, …) [...])."""
    adj = jnp.maximum(0.0, (jnp.sum(k * g, axis=-1) - delta) / (jnp.sum(k * k, axis=-1) + EPS))
    return g - adj[..., None] * k, adj


def replay_calls(key, replay_ratio, replay_max: int, can_replay):
    """n ~ Poisson(replay_ratio) replay calls after an on-policy call, capped at the static ``replay_max``;
    0 while the buffer holds fewer than ``replay_start`` steps per env (``can_replay`` False)."""
    n = jax.random.poisson(key, replay_ratio, dtype=jnp.int32)
    return jnp.where(can_replay, jnp.minimum(n, replay_max), 0)


def masked_repeat(body, carry, n, replay_max: int):
    """``carry = body(i, carry)`` for i = 0 … min(n, replay_max) − 1 in a ``while_loop``. Vmapped with a
    different n per run, the loop runs to the largest n and each run's carry stops changing after its own
    n trips (JAX's batched ``while_loop`` selects the old carry where a run's predicate is false)."""
    n = jnp.minimum(n, replay_max)

    def cond(state):
        return state[0] < n

    def step(state):
        i, c = state
        return i + 1, body(i, c)

    return jax.lax.while_loop(cond, step, (jnp.zeros((), jnp.int32), carry))[1]


# -- network --------------------------------------------------------------------------------------------
class AcerNet(nn.Module):
    """Policy logits and Q(s, ·) on one trunk (baselines ``acer/policies.py``: ``pi`` with init scale 0.01,
    ``q`` with 1): the Nature CNN (Atari), the MinAtar CNN, or a tanh MLP of ``hidden``."""

    trunk: str  # 'mlp' | a key of networks.TRUNKS
    num_actions: int
    hidden: Sequence[int] = (64, 64)
    policy_gain: float = 0.01
    obs_ndim: int = 1

    @nn.compact
    def __call__(self, obs):
        if self.trunk == "mlp":
            h = obs.reshape(obs.shape[:obs.ndim - self.obs_ndim] + (-1,)).astype(jnp.float32)
            for width in self.hidden:
                h = jnp.tanh(dense(width, jnp.sqrt(2.0))(h))
        else:
            h = TRUNKS[self.trunk]()(obs)
        return dense(self.num_actions, self.policy_gain)(h), dense(self.num_actions, 1.0)(h)


class AcerNetworks(struct.PyTreeNode):
    """``AcerNet`` behind the part of ``networks.Networks``' interface that acting and evaluation use
    (``policy`` → logits, ``sample``, ``mode``, ``log_prob``), so ``rollout.collect_rollout`` and
    ``evaluation.evaluate_points`` serve ACER unchanged."""

    net: AcerNet = struct.field(pytree_node=False)
    discrete: bool = struct.field(pytree_node=False, default=True)

    def init(self, key, obs_shape) -> dict:
        return self.net.init(key, jnp.zeros((1,) + tuple(obs_shape), jnp.float32))

    def logits_and_q(self, params, obs):
        return self.net.apply(params, obs)

    def policy(self, params, obs):
        return self.net.apply(params, obs)[0]

    def log_prob(self, logits, action):
        joint = jnp.take_along_axis(jax.nn.log_softmax(logits), action[..., None].astype(jnp.int32), -1)[..., 0]
        return joint, joint[..., None]

    def sample(self, logits, key):
        return jax.random.categorical(key, logits)

    def mode(self, logits):
        return jnp.argmax(logits, axis=-1)


# -- frames stored once (Atari) ------------------------------------------------------------------------
class FrameSegment(struct.PyTreeNode):
    """The T + 1 stacked observations [T+1, E, H, W, C] of a segment with every frame stored once (baselines'
    ``enc_obs`` idea): the C − 1 older frames of s_0, the newest frame of each s_t, and, for an episode
    restart inside the segment (a stack that is not the previous one shifted by a frame: a new game), the C − 1
    older frames of the restart stack and where it is. Every leaf has the time-like axis first, then E, so the
    buffer stores and samples it like any other field. Exact when each env restarts at most once in a segment
    (a whole game in fewer than T = 20 agent steps); ``lost`` counts the extra restarts (logged as
    ``frame_restarts_lost``; 0 in every run seen)."""

    head: jax.Array  # [C−1, E, H, W] s_0's older frames
    newest: jax.Array  # [T+1, E, H, W] s_t[..., −1]
    restart: jax.Array  # [C−1, E, H, W] older frames of s_{r+1} where the stack restarted after step r
    restart_at: jax.Array  # [1, E] int32: r (−1: none)
    lost: jax.Array  # [1, E] int32: restarts beyond the one stored


def encode_frames(obs) -> FrameSegment:
    """[T+1, E, H, W, C] stacks → ``FrameSegment`` (C frames per stack, newest last)."""
    shifted = jnp.all(obs[1:, ..., :-1] == obs[:-1, ..., 1:], axis=(2, 3, 4))  # [T, E]: s_{t+1} continues s_t
    steps = jnp.arange(obs.shape[0] - 1)[:, None]
    restart_at = jnp.max(jnp.where(shifted, -1, steps), axis=0)  # the last restart (−1: none)
    lost = jnp.maximum(jnp.sum(~shifted, axis=0) - 1, 0)
    env = jnp.arange(obs.shape[1])
    restart = obs[jnp.maximum(restart_at, 0) + 1, env][..., :-1]  # [E, H, W, C−1]
    older = lambda x: jnp.moveaxis(x, -1, 0)  # [E, H, W, C−1] → [C−1, E, H, W]
    return FrameSegment(head=older(obs[0, ..., :-1]), newest=obs[..., -1], restart=older(restart),
                        restart_at=restart_at[None].astype(jnp.int32), lost=lost[None].astype(jnp.int32))


def decode_frames(fs: FrameSegment):
    """``FrameSegment`` → the [T+1, E, H, W, C] stacks. Channel c of s_t is the frame of time τ = t − (C−1) + c:
    the newest frame of s_τ (τ ≥ 0), s_0's older frames (τ < 0), or the restart stack's older frames where
    s_t lies after the restart r and τ ≤ r."""
    older, steps = fs.head.shape[0], fs.newest.shape[0]
    pool = jnp.concatenate([fs.head, fs.newest, fs.restart])  # [(C−1) + (T+1) + (C−1), E, H, W]
    t = jnp.arange(steps)[:, None, None]
    ch = jnp.arange(older + 1)[None, None, :]
    r = fs.restart_at[0][None, :, None]  # [1, E, 1]
    tau = t - older + ch
    from_restart = (r >= 0) & (t >= r + 1) & (tau <= r)
    index = jnp.where(from_restart, older + steps + ch + t - r - 1, t + ch)  # [T+1, E, C]
    env = jnp.arange(fs.newest.shape[1])[None, :, None]
    return jnp.moveaxis(pool[index, env], 2, -1)  # [T+1, E, C, H, W] → [T+1, E, H, W, C]


# -- replay buffer --------------------------------------------------------------------------------------
class Segment(struct.PyTreeNode):
    """T steps of E envs, time-major. Observations raw (as the env gives them)."""

    obs: Any  # [T + 1, E, *obs]: s_0 … s_T (s_T bootstraps; a reset observation where step T−1 ended), or a
    # FrameSegment of them (replay_frames_once)
    final_obs: Any  # [T, E, *obs] true s_{t+1} (truncation=bootstrap), else None
    action: jax.Array  # [T, E] int32
    reward: jax.Array  # [T, E] raw
    termination: jax.Array  # [T, E] bool
    truncation: jax.Array  # [T, E] bool
    mu: jax.Array  # [T, E, A] behaviour probabilities at collection time
    valid: jax.Array | None = None  # [T, E] bool: False at an engine's reset steps (atari_engine=ffi); None: all


class AcerBuffer(struct.PyTreeNode):
    """A ring of ``slots`` segments (every leaf of ``data`` [slots, ...]), written at ``next_slot``."""

    data: Segment
    next_slot: jax.Array  # int32
    count: jax.Array  # int32, segments stored (≤ slots)

    @classmethod
    def create(cls, example: Segment, slots: int) -> "AcerBuffer":
        data = jax.tree_util.tree_map(lambda x: jnp.zeros((slots,) + x.shape, x.dtype), example)
        return cls(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    @property
    def slots(self) -> int:
        return self.data.action.shape[0]

    def add(self, segment: Segment) -> "AcerBuffer":
        data = jax.tree_util.tree_map(lambda buf, x: buf.at[self.next_slot].set(x), self.data, segment)
        return AcerBuffer(data, (self.next_slot + 1) % self.slots, jnp.minimum(self.count + 1, self.slots))

    def sample(self, key, newest=False) -> Segment:
        """One stored segment per env, drawn independently and uniformly (baselines ``Buffer.get``: the same
        slot for all envs would correlate the batch); where ``newest``, the segment written last instead."""
        num_envs = self.data.action.shape[2]
        slot = jax.random.randint(key, (num_envs,), 0, jnp.maximum(self.count, 1))
        slot = jnp.where(newest, (self.next_slot - 1) % self.slots, slot)
        env = jnp.arange(num_envs)
        # leaf [slots, T(+1), E, ...] → [E, T(+1), ...] → time-major [T(+1), E, ...]
        return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x[slot, :, env], 0, 1), self.data)


def estimate_run_bytes(cfg: TrainConfig, obs_shape, action_size: int, obs_itemsize: int = 4) -> int:
    """Device memory one ACER run needs (the sweep's memory plan, through ``AcerTrainer.run_bytes``;
    ``train.estimate_run_bytes`` for the other algorithms): the replay buffer of replay_size // T segments
    (observations as stored, with ``replay_frames_once`` T + 1 + 2(C − 1) frames per env; final observations
    with ``truncation=bootstrap``; actions, rewards, flags, μ), plus 10 % for the rest (one segment's
    activations are small next to it)."""
    T, E = cfg.num_steps, cfg.num_envs
    obs_bytes = math.prod(obs_shape) * obs_itemsize
    if cfg.replay_frames_once:
        frames = T + 1 + 2 * (obs_shape[-1] - 1)
        stored_obs = frames * E * (obs_bytes // obs_shape[-1]) + 8 * E
    else:
        stored_obs = (T + 1) * E * obs_bytes
    if cfg.truncation == "bootstrap":
        stored_obs += T * E * obs_bytes
    per_segment = stored_obs + T * E * (4 * action_size + 4 + 4 + 2)
    return int(1.1 * (cfg.replay_size // T) * per_segment)


# -- trainer --------------------------------------------------------------------------------------------
class AcerState(struct.PyTreeNode):
    params: dict
    avg_params: dict  # the average policy network (Polyak)
    opt_state: Any
    normalizer: Normalizer
    env_state: Any
    buffer: AcerBuffer
    iteration: jax.Array  # on-policy calls done
    key: jax.Array
    train_return: jax.Array
    episodes: EpisodeLog


def rmsprop(lr, cfg: TrainConfig):
    """TF1's ``RMSPropOptimizer(lr, decay, epsilon)`` as optax: mean square started at 1 (TF's slot
    initialiser), ε inside the square root, no momentum."""
    return optax.rmsprop(lr, decay=cfg.rmsprop_decay, eps=cfg.rmsprop_eps, initial_scale=1.0, eps_in_sqrt=True)


class AcerTrainer(Trainer):
    """ACER with the ``train.Trainer`` interface the runner drives (``init``, ``run_chunk``, ``eval_point``,
    ``evaluate_points``): the same seeds ``vmap``, sharding, chunks, evaluation, logs and checkpoints."""

    def __init__(self, cfg: TrainConfig, env=None, run_axis: str | None = None):
        super().__init__(cfg, env, run_axis)  # run_axis unused: ACER has no per-run choice the vmap must agree on
        self.slots = cfg.replay_size // cfg.num_steps  # baselines: size // nsteps segments of all envs
        self.start_slots = cfg.replay_start // cfg.num_steps  # baselines ``has_atleast(replay_start)``

    def build_networks(self) -> AcerNetworks:
        """Policy logits and Q(s, ·) on one trunk (``AcerNet``)."""
        cfg = self.cfg
        if not self.env.discrete:
            raise ValueError(f"algo=acer needs a discrete env, not env={cfg.env!r}")
        trunk = choose_network(self.env.obs_shape, cfg.network)
        return AcerNetworks(AcerNet(trunk, self.env.action_size, tuple(cfg.hidden), cfg.policy_head_gain,
                                    len(self.env.obs_shape)))

    # -- what the host asks of ACER before anything is built (train.Trainer's defaults are GeDISC's) ----
    @classmethod
    def validate_config(cls, cfg: TrainConfig, hp: Hyperparams) -> None:
        """ACER's own keys (``config.validate`` calls this after the env checks): the replay buffer, the
        trust region and TF1's RMSProp."""
        for name in ("replay_size", "replay_start", "replay_max"):
            check_positive_int(name, getattr(cfg, name))
        if cfg.batch_size % cfg.num_envs == 0 and cfg.replay_size < cfg.batch_size // cfg.num_envs:
            raise ConfigError(f"replay_size={cfg.replay_size} must hold one segment: at least T = batch_size / num_envs "
                              f"= {cfg.batch_size // cfg.num_envs} steps per env")
        if cfg.replay_start > cfg.replay_size:
            raise ConfigError(f"replay_start={cfg.replay_start} must be at most replay_size={cfg.replay_size}")
        if not isinstance(cfg.replay_frames_once, bool):
            raise ConfigError(f"replay_frames_once={cfg.replay_frames_once!r} must be true or false")
        if cfg.replay_frames_once and not cfg.env.startswith("atari/"):
            raise ConfigError(f"replay_frames_once=true needs stacked frames (env=atari/<Game>), not env={cfg.env!r}; "
                              f"use replay_frames_once=false")
        if not isinstance(cfg.trust_region, bool):
            raise ConfigError(f"trust_region={cfg.trust_region!r} must be true or false")
        check_number("rmsprop_decay", cfg.rmsprop_decay, 0.0, 1.0, high_open=True)
        check_number("rmsprop_eps", cfg.rmsprop_eps, 0.0, math.inf, low_open=True, high_open=True)
        check_number("q_coef", hp.q_coef, 0.0, math.inf, high_open=True)
        check_number("trunc_c", hp.trunc_c, 0.0, math.inf, low_open=True)
        check_number("trust_delta", hp.trust_delta, 0.0, math.inf, low_open=True, high_open=True)
        check_number("polyak", hp.polyak, 0.0, 1.0, high_open=True)
        check_number("replay_ratio", hp.replay_ratio, 0.0, math.inf, high_open=True)

    @classmethod
    def run_bytes(cls, cfg: TrainConfig, env, obs_itemsize: int = 4) -> int:
        """Device memory one run needs: the replay buffer of segments (``estimate_run_bytes``), not M batches."""
        return estimate_run_bytes(cfg, env.obs_shape, env.action_size, obs_itemsize)

    @classmethod
    def memory_text(cls, cfg: TrainConfig) -> str:
        return f"replay {cfg.replay_size // cfg.num_steps} segments"

    def _segment(self, batch, next_obs) -> Segment:
        obs = jnp.concatenate([batch.obs, next_obs[None]])
        return Segment(obs=encode_frames(obs) if self.cfg.replay_frames_once else obs,
                       final_obs=batch.next_obs if self.cfg.truncation == "bootstrap" else None,
                       action=batch.action.astype(jnp.int32), reward=batch.reward,
                       termination=batch.termination, truncation=batch.truncation,
                       mu=jax.nn.softmax(batch.behaviour_params, axis=-1), valid=batch.valid)

    def init(self, key: jax.Array, hp: Hyperparams) -> AcerState:
        cfg = self.cfg
        # as the other algorithms, but the warm-up rollout only where there are statistics to initialise
        params, env_state, normalizer, _, key = self.start(key, hp, warm_up=cfg.obs_norm or cfg.reward_scale)
        T, E, A = cfg.num_steps, cfg.num_envs, self.env.action_size
        obs = lambda t: jnp.zeros((t, E) + tuple(self.env.obs_shape), env_state.obs.dtype)
        flags = jnp.zeros((T, E), bool)
        example = Segment(obs=jax.eval_shape(encode_frames, obs(T + 1)) if cfg.replay_frames_once else obs(T + 1),
                          final_obs=obs(T) if cfg.truncation == "bootstrap" else None,
                          action=jnp.zeros((T, E), jnp.int32), reward=jnp.zeros((T, E), jnp.float32),
                          termination=flags, truncation=flags, mu=jnp.zeros((T, E, A), jnp.float32),
                          valid=flags if getattr(self.env, "masks_transitions", False) else None)
        return AcerState(params=params, avg_params=params, opt_state=rmsprop(0.0, cfg).init(params),
                         normalizer=normalizer, env_state=env_state, buffer=AcerBuffer.create(example, self.slots),
                         iteration=jnp.zeros((), jnp.int32), key=key, train_return=jnp.asarray(jnp.nan, jnp.float32),
                         episodes=EpisodeLog.create())

    # -- one call: an RMSProp step on one segment (baselines ``Model.train``) --------------------------
    def gradients(self, params, avg_params, seg: Segment, normalizer: Normalizer, hp: Hyperparams):
        """Gradients of one call with respect to the params (before clipping), and its metrics: the
        trust-region-adjusted policy gradient, back-propagated from the policy statistics f, plus the Q loss's
        (baselines ``grads_policy + grads_q``; without ``trust_region`` the gradient of loss_policy +
        q_coef·loss_q − ent_coef·entropy)."""
        cfg = self.cfg
        T = cfg.num_steps
        obs = decode_frames(seg.obs) if cfg.replay_frames_once else seg.obs
        obs = normalize_obs(normalizer.obs_rms, obs)  # [T+1, E, ...]
        rewards = hp.reward_multiplier * scale_reward(normalizer.ret_rms, seg.reward)
        net = self.networks.logits_and_q
        probs_q = lambda p: (lambda lq: (jax.nn.softmax(lq[0], axis=-1), lq[1]))(net(p, obs))
        (f_all, q_all), vjp = jax.vjp(probs_q, params)  # [T+1, E, A] each
        f_avg = jax.nn.softmax(self.networks.policy(avg_params, obs[:T]), axis=-1)
        v_all = jnp.sum(f_all * q_all, axis=-1)  # V(s) = E_π Q(s, ·), [T+1, E]
        f, q, v = f_all[:T], q_all[:T], v_all[:T]
        take = lambda x: jnp.take_along_axis(x, seg.action[..., None], -1)[..., 0]
        rho = f / (seg.mu + EPS)
        rho_taken, q_taken = take(rho), take(q)
        if cfg.truncation == "bootstrap":
            fo_logits, fo_q = net(params, normalize_obs(normalizer.obs_rms, seg.final_obs))
            v_final = jnp.sum(jax.nn.softmax(fo_logits, axis=-1) * fo_q, axis=-1)
            q_ret = retrace_targets(rewards, seg.termination, q_taken, v, jnp.minimum(1.0, rho_taken), v_all[T],
                                    hp.gamma, seg.truncation, v_final)
        else:  # baselines: every episode end (time limits too) cuts the return
            q_ret = retrace_targets(rewards, seg.termination | seg.truncation, q_taken, v,
                                    jnp.minimum(1.0, rho_taken), v_all[T], hp.gamma)
        q_ret = jax.lax.stop_gradient(q_ret)
        # an engine's reset steps (seg.valid, docs/ALGORITHMS.md §1) are left out: their samples weigh 0 and the
        # means are over the valid ones (a reset step follows an episode end, so Retrace never reads it)
        if seg.valid is None:  # every row a transition: the plain sums and means (the program is unchanged)
            weigh, n, mean = (lambda x: x), T * cfg.num_envs, jnp.mean
        else:
            w = seg.valid.astype(q_ret.dtype)
            weigh, n = (lambda x: w * x), jnp.maximum(jnp.sum(w), 1.0)
            mean = lambda x: jnp.sum(w * x) / n

        def policy_gain(probs):  # Σ over samples of the gain the policy ascends (f is the variable)
            gain = truncated_is_gain(take(probs), q_ret - v, rho_taken, hp.trunc_c)
            gain += bias_correction_gain(probs, q, v, rho, hp.trunc_c)
            return jnp.sum(weigh(gain + hp.ent_coef * entropy_of_probs(probs))), gain

        g, gain = jax.grad(policy_gain, has_aux=True)(f)  # baselines: ∂(−(loss_policy − c_ent·H)·N)/∂f
        if cfg.trust_region:
            k = -f_avg / (f + EPS)  # ∇_f KL(f_avg ‖ f)
            g, adj = trust_region_step(g, k, hp.trust_delta)
        else:
            adj = jnp.zeros(g.shape[:-1])
        # cotangents of (f, Q) for one backward pass: −z/N on the policy statistics (the bootstrap row's
        # statistics feed only held-constant targets: zero), and ∂(q_coef·½·mean (Q_ret − Q_a)²)/∂Q
        ct_f = jnp.concatenate([-g / n, jnp.zeros_like(f_all[:1])])
        ct_q_taken = hp.q_coef * weigh(q_taken - q_ret) / n
        ct_q = jnp.concatenate([jax.nn.one_hot(seg.action, q.shape[-1]) * ct_q_taken[..., None],
                                jnp.zeros_like(q_all[:1])])
        (grads,) = vjp((ct_f, ct_q))
        metrics = dict(policy_loss=-mean(gain), q_loss=0.5 * mean((q_ret - q_taken) ** 2),
                       entropy=mean(entropy_of_probs(f)), trust_region_adj=mean(jnp.abs(adj)),
                       mean_rho=mean(rho_taken),
                       explained_variance=explained_variance(q_taken, q_ret, weigh(jnp.ones_like(q_taken))))
        return grads, metrics

    def train_call(self, params, avg_params, opt_state, seg: Segment, normalizer: Normalizer, hp: Hyperparams, lr):
        """``gradients``, clipped to ``max_grad_norm``, one RMSProp step, then the average network's update."""
        grads, metrics = self.gradients(params, avg_params, seg, normalizer, hp)
        grads, grad_norm = clip_by_global_norm(grads, hp.max_grad_norm)
        updates, opt_state = rmsprop(lr, self.cfg).update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        avg_params = jax.tree_util.tree_map(lambda a, p: hp.polyak * a + (1.0 - hp.polyak) * p, avg_params, params)
        return params, avg_params, opt_state, dict(metrics, grad_norm=grad_norm)

    # -- one iteration: an on-policy call, then n ~ Poisson(replay_ratio) replay calls ------------------
    def iteration(self, state: AcerState, hp: Hyperparams):
        cfg = self.cfg
        key, k_roll, k_n, k_replay = jax.random.split(state.key, 4)
        env_state, normalizer, batch, stats = collect_rollout(
            self.env, self.networks, state.params, state.env_state, state.normalizer, k_roll, cfg.num_steps,
            hp.gamma)
        segment = self._segment(batch, env_state.obs)
        buffer = state.buffer.add(segment)
        k = state.iteration + 1
        lr = learning_rate(hp, k.astype(jnp.float32), cfg.lr_iterations) * hp.lr_scale
        n = replay_calls(k_n, hp.replay_ratio, cfg.replay_max, buffer.count >= self.start_slots)

        # call 0 trains on the segment just collected (the on-policy call), calls 1 … n on replayed ones:
        # one copy of the update in the program (half the compile time of a separate on-policy call)
        def call(i, carry):
            params, avg_params, opt_state, first, replay_q_loss, finite, updates = carry
            seg = buffer.sample(jax.random.fold_in(k_replay, i), newest=i == 0)
            params, avg_params, opt_state, m = self.train_call(params, avg_params, opt_state, seg, normalizer, hp, lr)
            finite &= all_finite([m[k] for k in ("policy_loss", "q_loss", "grad_norm")])
            first = jax.tree_util.tree_map(lambda a, b: jnp.where(i == 0, b, a), first, m)
            replay_q_loss += jnp.where(i > 0, m["q_loss"], 0.0)
            return params, avg_params, opt_state, first, replay_q_loss, finite, updates + 1

        metric_shapes = jax.eval_shape(lambda: self.train_call(state.params, state.avg_params, state.opt_state,
                                                               segment, normalizer, hp, lr)[3])
        zeros = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), metric_shapes)
        params, avg_params, opt_state, metrics, replay_q_loss, finite, updates = masked_repeat(
            call, (state.params, state.avg_params, state.opt_state, zeros, jnp.zeros(()), jnp.ones((), bool),
                   jnp.zeros((), jnp.int32)), n + 1, cfg.replay_max + 1)
        train_return = latest_train_return(stats, state.train_return)
        finite &= all_finite(params)
        metrics = dict(metrics, nonfinite=(~finite).astype(jnp.float32), replay_calls=n.astype(jnp.float32),
                       updates=updates.astype(jnp.float32),  # RMSProp steps taken: 1 + n (counted in the loop)
                       replay_q_loss=replay_q_loss / jnp.maximum(n, 1),  # mean over the replay calls (0: none)
                       buffer_segments=buffer.count.astype(jnp.float32), lr=lr, train_return=train_return)
        if cfg.replay_frames_once:
            metrics["frame_restarts_lost"] = jnp.sum(segment.obs.lost).astype(jnp.float32)
        new_state = AcerState(params, avg_params, opt_state, normalizer, env_state, buffer, k, key, train_return,
                              state.episodes.record(stats))
        return new_state, metrics
