"""What ``core`` needs of a configuration: the static structure of a run (``TrainConfig``), the traced
hyperparameters (``Hyperparams``) and the checks of one value (``ConfigError``, ``check_*``). Imports nothing
else of the project, so every layer may import it; composing a config from conf/*.yaml, presets and the whole
config's validation live above core, in ``gedisc_jax.config``.

Anything that changes array shapes or which functions are plugged in is static; every number a sweep may vary
is a leaf of ``Hyperparams`` so that a grid is a ``vmap``, not a recompile. The defaults here, and the comment
beside each, are the one place a train key's default is written: ``gedisc_jax.config.compose`` builds the base
of conf/config.yaml from these fields. They are GeDISC's (Table II); conf/algo/<name>.yaml sets what another
algorithm changes (and the keys only an algorithm's preset sets: ``gedisc_jax.config.ALGO_KEYS``).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax.numpy as jnp
from flax import struct


class ConfigError(ValueError):
    """A bad configuration value; the message is one line naming the value and the valid choices."""


@struct.dataclass
class Hyperparams:
    """Traced hyperparameters (pytree leaves, in this order: the layout of saved checkpoints)."""

    gamma: Any = 0.99
    lam: Any = 0.95
    eps1: Any = 0.4  # inner clip around ρ_k (PPO: its clip range)
    eps2: Any = 0.8  # outer clip around 1 (inf = none)
    eps_b: Any = 0.45  # batch-filter threshold
    lr_init: Any = 3e-4
    lr_floor: Any = 1e-4
    j_target: Any = 1e-3
    alpha_init: Any = 1.0
    vf_coef: Any = 0.5
    ent_coef: Any = 0.0
    value_clip: Any = None  # None: follow eps1, as the GeDISC code does (vf clip = ε1)
    max_grad_norm: Any = math.inf
    lr_critic: Any = 3e-4  # critic learning rate when optimizer=split (GePPO)
    lr_scale: Any = 1.0  # multiplies every learning rate (a sweep axis that keeps the schedule's shape)
    # rewards × this after reward_scale (Brax's reward_scaling; 1 in the paper, preset=fast: 0.1)
    reward_multiplier: Any = 1.0
    # ACER only (core/acer.py, docs/ALGORITHMS.md §11)
    q_coef: Any = 0.5  # weight of the Q loss
    trunc_c: Any = 10.0  # importance-weight truncation c
    trust_delta: Any = 1.0  # trust-region δ (max KL to the average policy, linearised)
    polyak: Any = 0.99  # average policy network θ_avg ← α·θ_avg + (1 − α)·θ
    replay_ratio: Any = 4.0  # replay calls per on-policy call: n ~ Poisson(replay_ratio)

    def as_arrays(self) -> "Hyperparams":
        return Hyperparams(**{f.name: jnp.asarray(getattr(self, f.name), jnp.float32)
                              for f in dataclasses.fields(self)})


HYPERPARAM_KEYS = tuple(f.name for f in dataclasses.fields(Hyperparams))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static structure of a run."""

    env: str = "inverted_pendulum"
    algo: str = "gedisc"
    num_envs: int = 64  # E parallel envs; N = E × T (64 × 32 on a GPU; num_envs=1 is the paper's single stream)
    batch_size: int = 2048  # N samples per batch (per iteration)
    num_batches: int = 64  # M batches kept in the ring buffer
    epochs: int = 10
    minibatches: int = 32  # gradient steps per epoch
    # static minibatch widths M, M/2, M/4, M/8 batches: each iteration's epochs run at the smallest that holds its
    # n_act reused batches (same draws, same loss; 1: always the full width)
    minibatch_buckets: int = 4
    # the spacing of those widths: halving (M, M/2, …) or even (M/buckets, 2M/buckets, …, M: fewer masked rows,
    # each width one more compiled copy of the update)
    minibatch_spacing: str = "halving"
    total_steps: int = 1_000_000
    # the lr anneals over a run of this many steps (None: total_steps): a run cut short keeps the full run's lr
    lr_horizon_steps: int | None = None
    eval_every: int = 4096
    eval_episodes: int = 5
    eval_batch: int = 64  # eval points per run evaluated side by side in one call (every few chunks, ≥ 4 calls a run)
    eval_policy: str = "mode"  # mode: the mean / most likely action (the paper's MuJoCo protocol); sample (Atari)
    episode_length: int | None = None  # None: the env's own limit (MuJoCo 1000, CartPole 500, ...)
    # env i's first episode starts at step ⌊i·L/E⌋ (cut short, left out of the training-episode stats), so that
    # the E envs do not hit the time limit together; False: all start at 0
    stagger_starts: bool = True
    # host envs (gym/<id>): async (one slice per CPU core: slice 0 in this process, the rest in worker processes),
    # sync (one SyncVectorEnv in this process) or auto (async if > 1 core)
    host_vector: str = "auto"
    # atari/<Game>: host (ale-py stepped by a jax.pure_callback, same-step reset) or ffi (ale-py's XLA FFI custom
    # calls, next-step reset modelled as masked transitions; docs/ALGORITHMS.md §1)
    atari_engine: str = "host"
    truncation: str = "bootstrap"  # 'bootstrap': V(true final obs) at a time limit; 'terminal': the authors' code
    alpha_rule: str = "code"  # 'code': ×2/÷2 at 1.5·J_targ, clip [2^-10, 64]; 'paper': eq. (7)
    center: str = "behaviour"  # inner-clip centre ρ_k = π_k/μ ('behaviour') or 1 ('one', PPO)
    is_penalty: bool = True  # add α_IS·J_IS and adapt α_IS
    sampler: str = "replacement"  # 'replacement' (GeDISC code) or 'shuffle' (PPO: without replacement)
    batch_filter: str = "joint"  # 'joint' (GeDISC eq. 4), 'per_dim' (DISC), 'none'
    filter_inclusive: bool = True  # keep a batch at mean ρ' <= 1 + ε_b (the code); False: < (the paper)
    objective: str = "clip"  # 'clip' (double clip; PPO/GePPO special cases) or 'disc'
    # advantage-normalisation weight: truncated min(1, ρ_k) | untruncated ρ_k | weighted ρ_k·w
    adv_norm: str = "truncated"
    optimizer: str = "joint"  # 'joint': one lr, global clip; 'split': actor lr + clip, critic lr_critic
    lr_rule: str = "anneal"  # 'anneal': max(lr_floor, lr_init·frac); 'tv': GePPO's adaptive actor lr
    sample_weights: str = "uniform"  # 'age': GePPO policy weights by batch age
    policy_weights: tuple = (0.1, 0.2, 0.3, 0.4)  # oldest → newest, for sample_weights='age'
    adam_eps: float = 1e-5
    hidden: tuple = (64, 64)  # the actor's layer widths (and the critic's unless critic_hidden is set)
    critic_hidden: tuple | None = None  # None: as hidden (the paper); preset=fast: Brax's [256, 256, 256, 256, 256]
    activation: str = "tanh"  # hidden-layer activation of the MLPs: tanh (the paper) | swish (Brax) | relu
    network: str = "auto"  # auto (vectors → mlp, 84×84 frames → nature_cnn) | mlp | nature_cnn | minatar_cnn
    policy_head_gain: float = 0.1  # shared-trunk policy head's orthogonal gain (√0.01, the GeDISC Atari code)
    obs_norm: bool = True  # running observation normalisation (off for pixels: the CNN scales by 1/255)
    reward_scale: bool = True  # divide rewards by the discounted-return std (off where the env clips rewards)
    # ACER only (core/acer.py, docs/ALGORITHMS.md §11; checked by acer.AcerTrainer.validate_config)
    replay_size: int = 50_000  # baselines' buffer_size, steps per env: replay_size // T segments of all E envs
    replay_start: int = 10_000  # replay once replay_start // T segments are stored (baselines' replay_start)
    replay_max: int = 12  # static cap on the Poisson replay count (P(Poisson(4) > 12) ≈ 2.7e-4)
    replay_frames_once: bool = False  # store each frame of the stacked Atari observations once (acer.FrameSegment)
    trust_region: bool = True
    rmsprop_decay: float = 0.99  # baselines' rprop_alpha
    rmsprop_eps: float = 1e-5  # baselines' rprop_epsilon (inside the square root, as TF1)

    @property
    def num_steps(self) -> int:  # T
        return self.batch_size // self.num_envs

    @property
    def iters_per_eval(self) -> int:
        return self.eval_every // self.batch_size

    @property
    def num_evals(self) -> int:
        return self.total_steps // self.eval_every

    @property
    def num_iterations(self) -> int:  # K
        return self.num_evals * self.iters_per_eval

    @property
    def lr_iterations(self) -> int:
        """K_h, the iterations the lr schedule anneals over: those of a run of ``lr_horizon_steps`` env steps
        with this config (``num_iterations`` when None), so that a run cut short follows the full run's lr."""
        if self.lr_horizon_steps is None:
            return self.num_iterations
        return (self.lr_horizon_steps // self.eval_every) * self.iters_per_eval

    @property
    def env_steps(self) -> int:
        """Env steps actually trained on (total_steps rounded down to whole eval periods)."""
        return self.num_iterations * self.batch_size


def check_choice(name, value, choices):
    """ConfigError unless ``value`` is one of ``choices`` (the message lists them)."""
    if value not in choices:
        raise ConfigError(f"{name}={value!r} is not valid; choose one of: {', '.join(map(str, choices))}")


def check_positive_int(name, value):
    """ConfigError unless ``value`` is a positive int (an algorithm's own checks use it too)."""
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ConfigError(f"{name}={value!r} must be a positive integer")


def check_number(name, value, low, high, low_open=False, high_open=False):
    """ConfigError unless ``value`` is a number in [low, high] (``low_open``/``high_open``: that end excluded)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isnan(value)
    if ok:
        ok = (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise ConfigError(f"{name}={value!r} must be a number")
    if not ok:
        lo = "(" if low_open else "["
        hi = ")" if high_open else "]"
        raise ConfigError(f"{name}={value!r} is out of range; valid: {lo}{low}, {high}{hi}")
