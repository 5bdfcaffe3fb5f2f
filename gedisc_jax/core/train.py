"""The pipeline, composed: ``Trainer(cfg)`` (``algorithms.make_train``) → pure functions of (key, hyperparams).

One iteration (docs/ALGORITHMS.md §1): rollout → ring buffer → re-normalise → pre-update pass (values, current
log-probs, IS weights) → V-trace GAE → batch filter → epochs of minibatch updates → α_IS.
Iterations run in blocks of ``eval_every`` env steps, each followed by an evaluation; blocks are
grouped into chunks so that the host can report progress between compiled calls.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from gedisc_jax.envs.base import Env, EnvState, stagger_starts
from gedisc_jax.envs.registry import make_env

from .buffer import ReplayBuffer, add_batch, init_buffer
from .config import Hyperparams, TrainConfig
from .evaluation import evaluate, evaluate_points
from .networks import Networks, choose_network, make_networks
from .normalization import Normalizer
from .parts import Parts, parts_of
from .pre_update import PreUpdate, pre_update
from .rollout import EpisodeLog, collect_rollout
from .update import StepCoefficients, make_optimizer, run_epochs


class TrainState(struct.PyTreeNode):
    params: dict
    opt_state: object
    normalizer: Normalizer
    env_state: EnvState
    buffer: ReplayBuffer
    alpha: jax.Array  # α_IS
    actor_lr: jax.Array  # the actor's learning rate when lr_rule='tv' (GePPO); unused otherwise
    iteration: jax.Array  # k, number of updates done
    key: jax.Array
    train_return: jax.Array  # mean raw return of the latest finished training episodes
    episodes: EpisodeLog  # all finished training episodes (Table I metrics)


class EvalPoint(NamedTuple):
    """A policy to evaluate: parameters, the frozen observation statistics and the eval key."""

    params: dict
    obs_rms: object
    key: jax.Array


def estimate_run_bytes(cfg: TrainConfig, obs_size: int, action_size: int, obs_itemsize: int = 4) -> int:
    """Device memory one run (one seed of one point) needs, dominated by the M × N buffer: stored obs and
    next obs, actions, behaviour log-probs and distribution parameters, and the pre-update pass's
    float32 copies (normalised obs, next obs and the flattened samples), plus 10 % for the rest."""
    rows = cfg.num_batches * cfg.batch_size
    stored = 2 * obs_size * obs_itemsize + 4 * (4 * action_size + 8)
    temporaries = 3 * 4 * obs_size + 4 * 8
    return int(1.1 * rows * (stored + temporaries))


def latest_train_return(stats, previous):
    """Mean raw return of the training episodes that finished in this rollout (``rollout.RolloutStats``);
    ``previous`` when none did (metrics.csv's ``train_return``)."""
    return jnp.where(stats.finished_episodes > 0, stats.finished_return_sum / jnp.maximum(stats.finished_episodes, 1),
                     previous)


def all_finite(*trees):
    """Whether every leaf of ``trees`` is finite: the check behind metrics.csv's ``nonfinite`` flag (new params,
    losses and gradient norms), which the host turns into a NonFiniteError."""
    return jnp.all(jnp.asarray([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(trees)]))


FRESH_ENVS_SALT = 0x7E5E7  # Trainer.fresh_envs: folded into the state's key for the new resets


class Trainer:
    """Holds the static parts of a run (env, networks, config) and exposes pure functions."""

    def __init__(self, cfg: TrainConfig, env: Env | None = None, run_axis: str | None = None):
        """``run_axis``: the name of the ``vmap`` axis over runs when the caller vmaps with one (the
        runner does); the update then picks one minibatch width for all runs (``update.run_epochs``)."""
        self.cfg = cfg
        self.run_axis = run_axis
        self.parts: Parts = parts_of(cfg)  # the algorithm's pluggable parts, looked up once
        self.env = env or make_env(cfg.env, cfg.episode_length, cfg.host_vector, cfg.atari_engine)
        self.networks = self.build_networks()

    def build_networks(self) -> Networks:
        """The actor and critic (``networks.make_networks``); an algorithm with other heads overrides this."""
        cfg = self.cfg
        return make_networks(self.env.action_size, cfg.hidden, self.env.discrete, len(self.env.obs_shape),
                             choose_network(self.env.obs_shape, cfg.network), cfg.policy_head_gain,
                             cfg.critic_hidden, cfg.activation)

    # -- what the host asks of the algorithm before anything is built (an algorithm with its own trainer,
    #    such as acer.AcerTrainer, overrides these; algorithms.ALGORITHMS names the class) ---------
    @classmethod
    def validate_config(cls, cfg: TrainConfig, hp: Hyperparams) -> None:
        """The algorithm's own checks, raising ConfigError (one line); ``config.validate`` calls them after
        the env checks. None for this trainer's algorithms: the parts are checked as registry keys."""

    @classmethod
    def run_bytes(cls, cfg: TrainConfig, env: Env, obs_itemsize: int = 4) -> int:
        """Device memory one run needs (host.sweep's memory plan): the M × N buffer (``estimate_run_bytes``)."""
        return estimate_run_bytes(cfg, env.obs_size, env.action_size, obs_itemsize)

    @classmethod
    def memory_text(cls, cfg: TrainConfig) -> str:
        """What the run header (``reporting.console.run_header``) says the algorithm keeps between iterations."""
        return f"M = {cfg.num_batches}"

    # -- initialisation ------------------------------------------------------------------------
    def reset_envs(self, key: jax.Array):
        """The E training envs reset from ``key``, env i's first episode starting at step ⌊i·L/E⌋ with
        ``stagger_starts`` (``envs.stagger_starts``)."""
        env_state = self.env.reset(key, self.cfg.num_envs)
        return stagger_starts(self.env, env_state) if self.cfg.stagger_starts else env_state

    def start(self, key: jax.Array, hp: Hyperparams, warm_up: bool = True):
        """What every algorithm's state starts from (docs/ALGORITHMS.md §1): the network params, the envs
        reset, the normalisation statistics and, with ``warm_up``, one batch collected only to initialise
        those statistics, then discarded and not counted. Returns (params, env_state, normalizer, the
        warm-up batch or None, the key left for the state)."""
        cfg = self.cfg
        k_net, k_env, k_warm, key = jax.random.split(key, 4)
        params = self.networks.init(k_net, self.env.obs_shape)
        env_state = self.reset_envs(k_env)
        normalizer = Normalizer.create(self.env.obs_shape, cfg.num_envs, cfg.obs_norm, cfg.reward_scale)
        warm_batch = None
        if warm_up:
            env_state, normalizer, warm_batch, _ = collect_rollout(
                self.env, self.networks, params, env_state, normalizer, k_warm, cfg.num_steps, hp.gamma,
                refresh_pool=False)
        return params, env_state, normalizer, warm_batch, key

    def init(self, key: jax.Array, hp: Hyperparams) -> TrainState:
        """``start`` with the warm-up rollout (its batch gives the buffer its shapes), Adam, α_IS and the lr."""
        params, env_state, normalizer, warm_batch, key = self.start(key, hp)
        return TrainState(
            params=params,
            opt_state=make_optimizer(self.cfg.adam_eps).init(params),
            normalizer=normalizer,
            env_state=env_state,
            buffer=init_buffer(warm_batch, self.cfg.num_batches),
            alpha=jnp.asarray(hp.alpha_init, jnp.float32),
            actor_lr=jnp.asarray(hp.lr_init, jnp.float32),
            iteration=jnp.zeros((), jnp.int32),
            key=key,
            train_return=jnp.asarray(jnp.nan, jnp.float32),
            episodes=EpisodeLog.create(),
        )

    def fresh_envs(self, state):
        """``state`` (this trainer's, or ``acer.AcerState``: anything with ``env_state``, ``normalizer`` and
        ``key``) with its training envs reset afresh, as ``init`` resets them (staggered starts included), from a
        key derived from ``state.key`` (which is left as it is). For a checkpoint of a host-stepped env
        (gym/, atari/) resumed in a new process, where the engine instances behind ``state.env_state`` were
        never reset: the episodes in flight at the checkpoint are cut off there (their steps so far stay in the
        buffer; they never finish, so they are not counted as episodes), the per-env running returns of the
        reward scaling restart with the new episodes, and everything else (params, optimiser, statistics,
        buffer, keys, counters, episode log) is kept."""
        env_state = self.reset_envs(jax.random.fold_in(state.key, FRESH_ENVS_SALT))
        normalizer = state.normalizer.replace(running_return=jnp.zeros_like(state.normalizer.running_return))
        return state.replace(env_state=env_state, normalizer=normalizer)

    # -- one iteration -------------------------------------------------------------------------
    def pre_update(self, params, normalizer: Normalizer, buffer: ReplayBuffer, hp: Hyperparams) -> PreUpdate:
        """The pre-update pass over the whole buffer (``pre_update.pre_update``, docs/ALGORITHMS.md §2–§4)."""
        return pre_update(self.cfg, self.parts, self.networks, params, normalizer, buffer, hp)

    def iteration(self, state: TrainState, hp: Hyperparams):
        """One iteration (docs/ALGORITHMS.md §1): rollout → ring buffer → pre-update pass → epochs → α_IS and
        the actor's lr. Returns the new state and this iteration's metrics (metrics.csv)."""
        key, k_roll, k_upd = jax.random.split(state.key, 3)
        env_state, normalizer, batch, stats = collect_rollout(
            self.env, self.networks, state.params, state.env_state, state.normalizer, k_roll,
            self.cfg.num_steps, hp.gamma)
        buffer = add_batch(state.buffer, batch)
        pre = self.pre_update(state.params, normalizer, buffer, hp)
        k = state.iteration + 1
        lr, critic_lr = self._learning_rates(state, hp, k)
        params, opt_state, step_metrics = run_epochs(
            k_upd, state.params, state.opt_state, pre.samples, pre.included, self.networks,
            StepCoefficients(hp, state.alpha, lr, critic_lr), self.cfg, self.run_axis, self.parts,
            most_active=self.cfg.num_iterations)  # a run's k-th iteration keeps at most k batches
        alpha = self._adapt_alpha(state.alpha, step_metrics, hp)
        actor_lr, lr_metrics = self.parts.lr_rule.after_update(state.actor_lr, params, self.networks, pre, hp,
                                                                self.cfg)
        step_metrics = dict(step_metrics, **lr_metrics)
        train_return = latest_train_return(stats, state.train_return)
        metrics = self._metrics(step_metrics, params, pre, state.alpha, lr, train_return)
        new_state = state.replace(params=params, opt_state=opt_state, normalizer=normalizer, env_state=env_state,
                                  buffer=buffer, alpha=alpha, actor_lr=actor_lr, iteration=k, key=key,
                                  train_return=train_return, episodes=state.episodes.record(stats))
        return new_state, metrics

    def _learning_rates(self, state: TrainState, hp: Hyperparams, k):
        """(actor lr, critic lr) of iteration k: the lr rule's actor lr; the critic's is lr_critic with the
        split optimiser (GePPO), else the actor's; both × lr_scale."""
        lr = self.parts.lr_rule.actor_lr(state.actor_lr, hp, k, self.cfg)
        critic_lr = hp.lr_critic if self.cfg.optimizer == "split" else lr
        return lr * hp.lr_scale, critic_lr * hp.lr_scale

    def _adapt_alpha(self, alpha, step_metrics, hp: Hyperparams):
        """α_IS after the epochs from the iteration's mean J_IS (with the IS penalty on; eq. 7 or the code)."""
        return self.parts.alpha_rule(alpha, step_metrics["j_is"], hp.j_target) if self.cfg.is_penalty else alpha

    @staticmethod
    def _metrics(step_metrics, params, pre: PreUpdate, alpha, lr, train_return) -> dict:
        """The iteration's row of metrics.csv, with a NaN/Inf flag (checked on the host) for the new params
        and this iteration's losses and gradients."""
        n_act = pre.included.sum()
        finite = all_finite(params, [step_metrics[k] for k in ("policy_loss", "value_loss", "grad_norm")])
        return dict(
            step_metrics,
            nonfinite=(~finite).astype(jnp.float32),
            n_act=n_act,
            mean_rho_prime=jnp.sum(pre.rho_prime * pre.included) / n_act,
            alpha_is=alpha,  # the coefficient used during this iteration's update
            lr=lr,
            explained_variance=pre.explained_variance,
            train_return=train_return,
        )

    # -- evaluation, blocks, chunks, whole run ------------------------------------------------
    @staticmethod
    def eval_point(state: TrainState) -> EvalPoint:
        """What an evaluation of ``state`` needs (its key is derived from the state, so evaluation
        never changes the training random stream)."""
        return EvalPoint(state.params, state.normalizer.obs_rms, jax.random.fold_in(state.key, 7919))

    def evaluate_point(self, point: EvalPoint) -> jax.Array:
        """Mean raw return of ``eval_episodes`` episodes (actions as ``eval_policy`` says)."""
        return evaluate(self.env, self.networks, point.params, point.obs_rms, point.key, self.cfg.eval_episodes,
                        self.cfg.eval_policy)

    def evaluate(self, state: TrainState) -> jax.Array:
        return self.evaluate_point(self.eval_point(state))

    def evaluate_points(self, points: EvalPoint) -> jax.Array:
        """Evaluations of a stack of points [P, ...] run side by side: P·episodes envs in one
        ``while_loop`` instead of P loops one after another (each up to 1000 sequential steps)."""
        if getattr(self.env, "host_stepped", False):  # host instances are keyed by the vmapped shapes
            return jax.vmap(self.evaluate_point)(points)
        return evaluate_points(self.env, self.networks, points.params, points.obs_rms, points.key,
                               self.cfg.eval_episodes, self.cfg.eval_policy)

    def block(self, state: TrainState, hp: Hyperparams):
        """``eval_every`` env steps of training; returns the point to evaluate at its end."""
        state, metrics = jax.lax.scan(lambda s, _: self.iteration(s, hp), state, None,
                                      length=self.cfg.iters_per_eval)
        return state, (metrics, self.eval_point(state))

    def run_chunk(self, state: TrainState, hp: Hyperparams, num_blocks: int):
        """``num_blocks`` blocks in one compiled call: metrics [num_blocks, iters_per_eval] and the
        eval points [num_blocks, ...] (evaluated afterwards by ``evaluate_points``, a separate program:
        the chunk then holds one copy of the physics step, which halves its compile time)."""
        return jax.lax.scan(lambda s, _: self.block(s, hp), state, None, length=num_blocks)

    def train(self, key: jax.Array, hp: Hyperparams):
        """The whole run as one pure function: (final state, per-iteration metrics, eval returns
        with the evaluation at step 0 first)."""
        state = self.init(key, hp)
        eval0 = self.evaluate(state)
        state, (metrics, points) = self.run_chunk(state, hp, self.cfg.num_evals)
        return state, metrics, jnp.concatenate([eval0[None], self.evaluate_points(points)])
