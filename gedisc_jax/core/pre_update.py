"""The pre-update pass (docs/ALGORITHMS.md §2–§4), once per iteration over the whole ring buffer and without
gradients: re-normalise every stored row with the current statistics, evaluate V and log π_k on it, take the
centre log ρ_k against the behaviour policy, V-trace advantages and targets, the batch filter (eq. 4), and
flatten the rows into the ``Samples`` the epochs of minibatch steps read (``update.run_epochs``)."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from .advantage import vtrace_gae
from .buffer import ReplayBuffer, time_ordered
from .normalization import Normalizer, normalize_obs, scale_reward


class Samples(struct.PyTreeNode):
    """Everything one gradient step needs, flattened over the buffer: leaves [M·N, ...]."""

    obs: jax.Array  # normalised with the current statistics
    action: jax.Array
    behaviour_log_prob: jax.Array
    log_rho: jax.Array  # log π_k/μ (0 where the centre is 1)
    advantage: jax.Array
    target: jax.Array
    old_value: jax.Array
    on_policy: jax.Array  # 1.0 for the newest batch
    behaviour_log_prob_per_dim: jax.Array | None = None  # [.., D], for DISC
    weight: jax.Array | None = None  # per-sample policy weight (GePPO's ν by batch age); None = 1
    valid: jax.Array | None = None  # 1.0 for transitions, 0.0 for an engine's reset steps (masked); None = all 1


class PreUpdate(NamedTuple):
    samples: Samples
    included: jax.Array  # [M] bool, time order
    rho_prime: jax.Array  # [M] mean ρ' per slot
    slot_valid: jax.Array
    explained_variance: jax.Array


def explained_variance(pred, target, mask):
    """1 − Var(target − pred)/Var(target), both variances over the rows where ``mask`` is 1."""
    def mvar(x):
        m = jnp.sum(x * mask) / jnp.sum(mask)
        return jnp.sum((x - m) ** 2 * mask) / jnp.sum(mask)

    return 1.0 - mvar(target - pred) / jnp.maximum(mvar(target), 1e-12)


# -- centre of the inner clip: log ρ_k = log π_k/μ per row (and per action dimension), docs/ALGORITHMS.md §3

def behaviour_centre(row_valid, logp_k, logp_k_per_dim, data):
    """GeDISC, DISC, GePPO: ρ_k = π_k/μ against each row's behaviour policy, 0 on never-written slots."""
    log_rho = jnp.where(row_valid, logp_k - data.behaviour_log_prob, 0.0)
    log_rho_per_dim = jnp.where(row_valid[..., None], logp_k_per_dim - data.behaviour_log_prob_per_dim, 0.0)
    return log_rho, log_rho_per_dim


def unit_centre(row_valid, logp_k, logp_k_per_dim, data):
    """PPO: ratios are taken against the behaviour policy with centre 1 (log ρ_k = 0, so c = 1)."""
    return jnp.zeros_like(logp_k), jnp.zeros_like(logp_k_per_dim)


CENTERS = {"behaviour": behaviour_centre, "one": unit_centre}


def age_weights(slot_valid, pol_weights):
    """GePPO's per-batch policy weights (docs/ALGORITHMS.md §8): ``pol_weights`` oldest → newest aligned with
    the time-ordered slots, renormalised over the valid ones to average 1 (w·M_act/Σw)."""
    w = jnp.where(slot_valid, jnp.asarray(pol_weights, jnp.float32), 0.0)
    return w / jnp.sum(w) * jnp.sum(slot_valid)


# -- the pass, step by step ---------------------------------------------------------------------------

def renormalise(normalizer: Normalizer, data, hp):
    """Observations and rewards of every stored row under the current statistics; the rewards then times
    ``reward_multiplier`` (1 in the paper's presets; Brax's ``reward_scaling`` 0.1 in preset=fast)."""
    return (normalize_obs(normalizer.obs_rms, data.obs), normalize_obs(normalizer.obs_rms, data.next_obs),
            hp.reward_multiplier * scale_reward(normalizer.ret_rms, data.reward))


def evaluate_buffer(networks, params, obs, next_obs, action):
    """V(s_t), V(s_{t+1}) and log π_k(a_t|s_t) (joint and per action dimension) on every row."""
    dist_k, values = networks.policy_and_value(params, obs)
    next_values = networks.value(params, next_obs)
    logp_k, logp_k_per_dim = networks.log_prob(dist_k, action)
    return values, next_values, logp_k, logp_k_per_dim


def buffer_advantages(data, rewards, values, next_values, log_rho, hp, truncation: str):
    """V-trace GAE over the time-ordered rows (docs/ALGORITHMS.md §3). ``truncation='bootstrap'``: a time
    limit bootstraps from V(true final obs); 'terminal': it ends the return like a termination (the
    authors' code). Traces are cut at every episode end either way."""
    if truncation == "bootstrap":
        terminations = data.termination
    else:
        terminations = data.termination | data.truncation
    dones = data.termination | data.truncation
    return vtrace_gae(rewards, values, next_values, terminations, dones, log_rho, hp.gamma, hp.lam)


def filter_batches(cfg, batch_filter, log_rho, log_rho_per_dim, slot_valid, transition_valid, hp):
    """Which stored batches the update reuses (eq. 4; DISC per dimension): (included [M], mean ρ' [M]).
    ``transition_valid`` ([M·T, E] or None): the mean ρ' of a slot is over its valid rows only."""
    per_slot = lambda x: x.reshape((cfg.num_batches, -1) + x.shape[2:])
    filter_input = log_rho_per_dim if batch_filter.per_dim else log_rho
    rows = None if transition_valid is None else per_slot(transition_valid)
    return batch_filter.select(per_slot(filter_input), slot_valid, hp.eps_b, cfg.filter_inclusive, rows)


def flatten_samples(cfg, data, obs, log_rho, advantages, targets, values, slot_valid, per_dim: bool) -> Samples:
    """The rows flattened to the samples of the update [M·N, ...], the newest batch marked on-policy;
    ``per_dim``: keep the per-dimension behaviour log-probs (the objective reads them: DISC)."""
    flat = lambda x: x.reshape((cfg.num_batches * cfg.num_steps * cfg.num_envs,) + x.shape[2:])
    on_policy = jnp.zeros((cfg.num_batches, cfg.num_steps * cfg.num_envs)).at[-1].set(1.0)
    return Samples(
        obs=flat(obs), action=flat(data.action), behaviour_log_prob=flat(data.behaviour_log_prob),
        log_rho=flat(log_rho), advantage=flat(advantages), target=flat(targets),
        old_value=flat(values), on_policy=on_policy.reshape(-1),
        behaviour_log_prob_per_dim=flat(data.behaviour_log_prob_per_dim) if per_dim else None,
        valid=None if data.valid is None else flat(data.valid).astype(jnp.float32),
        weight=(jnp.repeat(age_weights(slot_valid, cfg.policy_weights), cfg.num_steps * cfg.num_envs)
                if cfg.sample_weights == "age" else None))


def pre_update(cfg, parts, networks, params, normalizer: Normalizer, buffer: ReplayBuffer, hp) -> PreUpdate:
    """The whole pass: ``cfg`` (TrainConfig) sets the shapes, ``parts`` (``parts.parts_of(cfg)``) the centre,
    the batch filter and whether the objective reads per-dimension log-probs."""
    data, slot_valid = time_ordered(buffer)  # [M·T, E, ...], oldest slot first
    row_valid = jnp.repeat(slot_valid, cfg.num_steps)[:, None]  # [M·T, 1]
    if data.valid is not None:  # an engine's reset steps (Transition.valid) count as never written
        row_valid = row_valid & data.valid
    obs, next_obs, rewards = renormalise(normalizer, data, hp)
    values, next_values, logp_k, logp_k_per_dim = evaluate_buffer(networks, params, obs, next_obs, data.action)
    log_rho, log_rho_per_dim = parts.centre(row_valid, logp_k, logp_k_per_dim, data)
    # a reset step always follows an episode end, where the trace is cut, so it feeds no valid row
    advantages, targets = buffer_advantages(data, rewards, values, next_values, log_rho, hp, cfg.truncation)
    included, rho_prime = filter_batches(cfg, parts.batch_filter, log_rho, log_rho_per_dim, slot_valid, data.valid,
                                         hp)
    samples = flatten_samples(cfg, data, obs, log_rho, advantages, targets, values, slot_valid,
                              parts.objective.per_dim)
    ev = explained_variance(values, targets, jnp.broadcast_to(row_valid, values.shape).astype(jnp.float32))
    return PreUpdate(samples, included, rho_prime, slot_valid, ev)
