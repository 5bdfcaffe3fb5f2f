"""The pluggable parts an algorithm is built from, one registry per part, keyed by the config's names.

``parts_of(cfg)`` looks every part up once, when the trainer is built; the pipeline then calls the
entries it was handed and holds no ``if cfg.<part> == ...`` of its own. The config's valid choices are
these registries' keys (``config.validate``), and an algorithm preset (conf/algo/<name>.yaml) is a list
of parts: a new variant is an entry here (or a new part in a registry) plus a YAML file. Which equation
of the paper each part implements: docs/ALGORITHMS.md.

| part | registry | GeDISC | PPO | DISC | GePPO |
|---|---|---|---|---|---|
| centre of the inner clip (log ρ_k) | ``CENTERS`` | behaviour | one | behaviour | behaviour |
| batch filter | ``batch_filter.BATCH_FILTERS`` | joint | none | per_dim | none |
| minibatch sampler | ``SAMPLERS`` | replacement | shuffle | replacement | shuffle |
| policy objective | ``objectives.OBJECTIVES`` | clip | clip | disc | clip |
| advantage-normalisation weight | ``objectives.ADV_NORMS`` | truncated | truncated | truncated | untruncated |
| learning-rate rule | ``LR_RULES`` | anneal | anneal | anneal | tv |
| α_IS rule (with ``is_penalty``) | ``ALPHA_RULES`` | code | — | code | — |
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from .batch_filter import BATCH_FILTERS, BatchFilter
from .objectives import ADV_NORMS, OBJECTIVES, Objective, masked_mean


# ---------------------------------------------------------------------------------------------
# Centre of the inner clip: log ρ_k = log π_k/μ per row (and per action dimension), docs/ALGORITHMS.md §3.

def behaviour_centre(row_valid, logp_k, logp_k_per_dim, data):
    """GeDISC, DISC, GePPO: ρ_k = π_k/μ against each row's behaviour policy, 0 on never-written slots."""
    log_rho = jnp.where(row_valid, logp_k - data.behaviour_log_prob, 0.0)
    log_rho_per_dim = jnp.where(row_valid[..., None], logp_k_per_dim - data.behaviour_log_prob_per_dim, 0.0)
    return log_rho, log_rho_per_dim


def unit_centre(row_valid, logp_k, logp_k_per_dim, data):
    """PPO: ratios are taken against the behaviour policy with centre 1 (log ρ_k = 0, so c = 1)."""
    return jnp.zeros_like(logp_k), jnp.zeros_like(logp_k_per_dim)


CENTERS = {"behaviour": behaviour_centre, "one": unit_centre}


# ---------------------------------------------------------------------------------------------
# Minibatch samplers: (key, included slots [M], N, steps S) -> indices [S, B], mask [S, B].
# Shapes depend only on the config, never on how many batches the filter kept.

def sample_with_replacement(key, included, batch_size: int, steps: int):
    """GeDISC code (docs/ALGORITHMS.md §5): per step, N/S samples from the newest batch and a fixed
    K_max = (M−1)·N/S slots from the included old batches, uniform with replacement; slots beyond
    (n_act − 1)·N/S are masked out. Columns: the N/S newest-batch samples first, then the old ones,
    so that the unmasked columns are always the first n_act·N/S (see ``minibatch_widths``)."""
    num_slots = included.shape[0]
    per_batch = batch_size // steps
    k_on, k_slot, k_row = jax.random.split(key, 3)
    newest_start = (num_slots - 1) * batch_size
    on_idx = newest_start + jax.random.randint(k_on, (steps, per_batch), 0, batch_size)
    if num_slots == 1:
        return on_idx, jnp.ones(on_idx.shape, jnp.float32)
    old_included = included[:-1]
    n_old = old_included.sum()
    # included old slots first (stable), then pick uniformly among the first n_old
    old_slots = jnp.argsort(~old_included, stable=True)
    k_max = (num_slots - 1) * per_batch
    pick = jax.random.randint(k_slot, (steps, k_max), 0, jnp.maximum(n_old, 1))
    old_idx = old_slots[pick] * batch_size + jax.random.randint(k_row, (steps, k_max), 0, batch_size)
    old_mask = (jnp.arange(k_max) < n_old * per_batch).astype(jnp.float32)
    idx = jnp.concatenate([on_idx, old_idx], axis=1)
    mask = jnp.concatenate([jnp.ones(on_idx.shape), jnp.broadcast_to(old_mask, (steps, k_max))], axis=1)
    return idx, mask


def sample_shuffled(key, included, batch_size: int, steps: int):
    """PPO/GePPO: shuffle all included samples and split them into S minibatches without
    replacement (size ⌊n/S⌋, remainder dropped); fixed shape M·N/S with a mask (unmasked columns first)."""
    num_slots = included.shape[0]
    total = num_slots * batch_size
    sample_ok = jnp.repeat(included, batch_size)
    order = jnp.argsort(jnp.where(sample_ok, jax.random.uniform(key, (total,)), 2.0))
    size = sample_ok.sum() // steps
    width = total // steps
    pos = jnp.arange(steps)[:, None] * size + jnp.arange(width)[None, :]
    mask = (jnp.arange(width)[None, :] < size).astype(jnp.float32)
    idx = order[jnp.clip(pos, 0, total - 1)]
    return idx, jnp.broadcast_to(mask, idx.shape)


SAMPLERS = {"replacement": sample_with_replacement, "shuffle": sample_shuffled}


# ---------------------------------------------------------------------------------------------
# Learning-rate rules: the actor's lr for iteration k and its update after the epochs.

def learning_rate(hp, iteration, num_iterations: int):
    """max(lr_floor, lr_init·(1 − (k−1)/K)) for k = 1..K; K is the schedule's horizon in iterations
    (``TrainConfig.lr_iterations``: the run's own K, or that of a run of ``lr_horizon_steps``)."""
    frac = 1.0 - (iteration - 1.0) / num_iterations
    return jnp.maximum(hp.lr_floor, hp.lr_init * frac)


TV_STEP = 0.03  # GePPO: lr ← lr/(1 + 0.03) above ε/2, lr·(1 + 0.03) below ε/4


def adapt_actor_lr(lr, total_variation, eps):
    """GePPO's adaptive actor learning rate from the total-variation distance after the epochs."""
    return jnp.where(total_variation > eps / 2.0, lr / (1.0 + TV_STEP),
                     jnp.where(total_variation < eps / 4.0, lr * (1.0 + TV_STEP), lr))


def total_variation(params, networks, samples, sample_mask):
    """½ mean(w·|ρ_θ − ρ_k|) over the used buffer samples, after the epochs (GePPO's lr rule)."""
    logp, _ = networks.log_prob(networks.policy(params, samples.obs), samples.action)
    ratio = jnp.exp(logp - samples.behaviour_log_prob)
    weight = 1.0 if samples.weight is None else samples.weight
    return 0.5 * masked_mean(weight * jnp.abs(ratio - jnp.exp(samples.log_rho)), sample_mask)


class AnnealLR:
    """'anneal': lr_k = max(lr_floor, lr_init·(1 − (k−1)/K_h)) (Table II), fixed by the iteration."""

    @staticmethod
    def actor_lr(actor_lr, hp, k, cfg):
        return learning_rate(hp, k.astype(jnp.float32), cfg.lr_iterations)  # K_h: lr_horizon_steps

    @staticmethod
    def after_update(actor_lr, params, networks, pre, hp, cfg):
        return actor_lr, {}


class TotalVariationLR:
    """'tv': GePPO's adaptive actor lr, carried in the state and moved after the epochs by the total
    variation distance of the new policy (``adapt_actor_lr``)."""

    @staticmethod
    def actor_lr(actor_lr, hp, k, cfg):
        return actor_lr

    @staticmethod
    def after_update(actor_lr, params, networks, pre, hp, cfg):
        sample_mask = jnp.repeat(pre.included, cfg.batch_size).astype(jnp.float32)
        if pre.samples.valid is not None:
            sample_mask = sample_mask * pre.samples.valid
        tv = total_variation(params, networks, pre.samples, sample_mask)
        return adapt_actor_lr(actor_lr, tv, hp.eps1), {"total_variation": tv}


LR_RULES = {"anneal": AnnealLR, "tv": TotalVariationLR}


# ---------------------------------------------------------------------------------------------
# α_IS rules: the IS-penalty coefficient after the epochs, from the mean J_IS of the iteration.

ALPHA_MIN, ALPHA_MAX = 2.0 ** -10, 64.0


def alpha_code_rule(alpha, mean_j_is, j_target):
    """The DISC/GeDISC code: ×2 above 1.5·J_targ, ÷2 below J_targ/1.5, clipped to [2^-10, 64]."""
    alpha = jnp.where(mean_j_is > 1.5 * j_target, alpha * 2.0,
                      jnp.where(mean_j_is < j_target / 1.5, alpha / 2.0, alpha))
    return jnp.clip(alpha, ALPHA_MIN, ALPHA_MAX)


def alpha_paper_rule(alpha, mean_j_is, j_target):
    """The paper's eq. (7): ×1.5 above 2·J_targ, ÷1.5 below J_targ/2, no clip."""
    return jnp.where(mean_j_is > 2.0 * j_target, alpha * 1.5,
                     jnp.where(mean_j_is < j_target / 2.0, alpha / 1.5, alpha))


ALPHA_RULES = {"code": alpha_code_rule, "paper": alpha_paper_rule}


def adapt_alpha(alpha, mean_j_is, j_target, rule: str):
    """α_IS update after the epochs by the named rule (``ALPHA_RULES``: 'code' default, 'paper' eq. 7)."""
    return ALPHA_RULES[rule](alpha, mean_j_is, j_target)


def age_weights(slot_valid, pol_weights):
    """GePPO's per-batch policy weights (docs/ALGORITHMS.md §8): ``pol_weights`` oldest → newest aligned with
    the time-ordered slots, renormalised over the valid ones to average 1 (w·M_act/Σw)."""
    w = jnp.where(slot_valid, jnp.asarray(pol_weights, jnp.float32), 0.0)
    return w / jnp.sum(w) * jnp.sum(slot_valid)


# ---------------------------------------------------------------------------------------------
# Algorithms and the parts of one config.

@dataclasses.dataclass(frozen=True)
class Algorithm:
    """An ``algo=`` name: its trainer ("module:Class", built by ``train.make_train``) and what it needs of
    the env. Its parts are the keys of its preset, conf/algo/<name>.yaml. What else the host asks of an
    algorithm before anything is built (its own config checks, a run's memory, what the run header says
    it keeps) its trainer class answers (``Trainer.validate_config``, ``run_bytes``, ``memory_text``), so
    no module outside the algorithm's own tests its name."""

    trainer: str = "gedisc_jax.core.train:Trainer"
    factorised_policy: bool = False  # needs per-dimension policy ratios (DISC): continuous actions only
    discrete_only: bool = False  # a Q head over the actions (ACER): discrete actions only
    one_network: bool = False  # policy and Q heads on one tanh MLP of hidden (ACER): no critic_hidden, activation

    def trainer_class(self) -> type:
        """The trainer class ``trainer`` names (its module imported on first use)."""
        module, _, name = self.trainer.partition(":")
        return getattr(importlib.import_module(module), name)


ALGORITHMS = {
    "gedisc": Algorithm(),
    "ppo": Algorithm(),
    "disc": Algorithm(factorised_policy=True),
    "geppo": Algorithm(),
    "acer": Algorithm(trainer="gedisc_jax.core.acer:AcerTrainer", discrete_only=True,  # its own iteration
                      one_network=True),
}


class Parts(NamedTuple):
    """The parts of one config, looked up once (``parts_of``)."""

    centre: Callable
    batch_filter: BatchFilter
    sampler: Callable
    objective: Objective
    adv_norm: Callable
    lr_rule: type
    alpha_rule: Callable


def parts_of(cfg) -> Parts:
    return Parts(centre=CENTERS[cfg.center], batch_filter=BATCH_FILTERS[cfg.batch_filter],
                 sampler=SAMPLERS[cfg.sampler], objective=OBJECTIVES[cfg.objective],
                 adv_norm=ADV_NORMS[cfg.adv_norm], lr_rule=LR_RULES[cfg.lr_rule],
                 alpha_rule=ALPHA_RULES[cfg.alpha_rule])
