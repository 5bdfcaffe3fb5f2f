"""Stage 8 — the update: minibatch sampling, the loss of one gradient step, epochs as a ``lax.scan``,
the adaptive IS-penalty coefficient and the learning-rate schedule."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct

from .networks import Networks
from .objectives import (clipped_policy_loss, clipped_value_loss, disc_policy_loss, is_penalty, masked_mean,
                         normalize_advantages)

ALPHA_MIN, ALPHA_MAX = 2.0 ** -10, 64.0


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


def age_weights(slot_valid, pol_weights):
    """GePPO's per-batch policy weights (spec §3.2): ``pol_weights`` oldest → newest aligned with the
    time-ordered slots, renormalised over the valid ones to average 1 (w·M_act/Σw)."""
    w = jnp.where(slot_valid, jnp.asarray(pol_weights, jnp.float32), 0.0)
    return w / jnp.sum(w) * jnp.sum(slot_valid)


def adapt_alpha(alpha, mean_j_is, j_target, rule: str):
    """α_IS update after the epochs. 'code' (default; the DISC/GeDISC code): ×2 above 1.5·J_targ,
    ÷2 below J_targ/1.5, clipped to [2^-10, 64]. 'paper': eq. (7), ×1.5 above 2·J_targ,
    ÷1.5 below J_targ/2, no clip."""
    if rule == "code":
        alpha = jnp.where(mean_j_is > 1.5 * j_target, alpha * 2.0,
                          jnp.where(mean_j_is < j_target / 1.5, alpha / 2.0, alpha))
        return jnp.clip(alpha, ALPHA_MIN, ALPHA_MAX)
    return jnp.where(mean_j_is > 2.0 * j_target, alpha * 1.5,
                     jnp.where(mean_j_is < j_target / 2.0, alpha / 1.5, alpha))


# ---------------------------------------------------------------------------------------------
# Minibatch samplers: (key, included slots, num_slots, N, steps) -> indices [S, B], mask [S, B].
# Shapes depend only on the config, never on how many batches the filter kept.

def sample_with_replacement(key, included, batch_size: int, steps: int):
    """GeDISC code (spec §1.5): per step, N/S samples from the newest batch and a fixed
    K_max = (M−1)·N/S slots from the included old batches, uniform with replacement; slots beyond
    (n_act − 1)·N/S are masked out."""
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
    idx = jnp.concatenate([old_idx, on_idx], axis=1)
    mask = jnp.concatenate([jnp.broadcast_to(old_mask, (steps, k_max)), jnp.ones(on_idx.shape)], axis=1)
    return idx, mask


def sample_shuffled(key, included, batch_size: int, steps: int):
    """PPO/GePPO: shuffle all included samples and split them into S minibatches without
    replacement (size ⌊n/S⌋, remainder dropped); fixed shape M·N/S with a mask."""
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
def minibatch_loss(params, networks: Networks, mb: Samples, mask, hp, alpha, use_is_penalty: bool,
                   objective: str = "clip", adv_norm: str = "truncated"):
    """Loss of one gradient step (spec §1.6): L_π + α·J_IS + vf_coef·L_V − ent_coef·H.

    ``objective``: 'clip' (double clip, eq. 6; PPO and GePPO are its special cases) or 'disc'.
    ``adv_norm``: the weight of the advantage normalisation: 'truncated' c = min(1, ρ_k) (GeDISC,
    DISC), 'untruncated' ρ_k (GePPO in the GeDISC code), 'weighted' ρ_k·w (original GePPO)."""
    dist_params, values = networks.policy_and_value(params, mb.obs)
    logp, logp_per_dim = networks.log_prob(dist_params, mb.action)
    log_ratio = logp - mb.behaviour_log_prob  # log ρ_θ = log π_θ/μ
    ratio = jnp.exp(log_ratio)
    center = jnp.exp(mb.log_rho)
    weight = jnp.ones_like(ratio) if mb.weight is None else mb.weight
    norm_weight = {"truncated": jnp.minimum(1.0, center), "untruncated": center,
                   "weighted": center * weight}[adv_norm]
    norm_adv = normalize_advantages(mb.advantage, norm_weight, mask)
    if objective == "disc":
        ratio_per_dim = jnp.exp(logp_per_dim - mb.behaviour_log_prob_per_dim)
        policy_loss, inner_frac, outer_frac = disc_policy_loss(ratio_per_dim, norm_adv, hp.eps1, mask)
    else:
        policy_loss, inner_frac, outer_frac = clipped_policy_loss(ratio, center, norm_adv, hp.eps1, hp.eps2,
                                                                  mask, weight)
    on_mask = mask * mb.on_policy
    j_is = is_penalty(logp, mb.behaviour_log_prob, on_mask)
    value_loss = clipped_value_loss(values, mb.old_value, mb.target, hp.value_clip, mask, weight)
    entropy = masked_mean(networks.entropy(dist_params), mask)
    loss = policy_loss + hp.vf_coef * value_loss - hp.ent_coef * entropy
    if use_is_penalty:
        loss = loss + alpha * j_is
    log_pi_ratio = log_ratio - mb.log_rho  # log π_θ/π_k
    approx_kl = masked_mean(jnp.expm1(log_pi_ratio) - log_pi_ratio, mask)
    aux = dict(policy_loss=policy_loss, value_loss=value_loss, j_is=j_is, entropy=entropy,
               inner_clip_frac=inner_frac, outer_clip_frac=outer_frac, approx_kl=approx_kl,
               max_is_weight=jnp.max(jnp.where(mask > 0, ratio, -jnp.inf)),
               min_is_weight=jnp.min(jnp.where(mask > 0, ratio, jnp.inf)))
    return loss, aux


def clip_by_global_norm(grads, max_norm):
    """optax's rule with a traced ``max_norm`` (inf = no clipping)."""
    norm = optax.global_norm(grads)
    scale = jnp.where(norm < max_norm, 1.0, max_norm / jnp.maximum(norm, 1e-12))
    return jax.tree_util.tree_map(lambda g: g * scale, grads), norm


def make_optimizer(eps: float = 1e-5):
    # Adam; the learning rate is applied by hand so that it stays a traced value (and may differ
    # between actor and critic: Adam is elementwise, so one Adam with per-group learning rates is
    # the same as separate actor and critic Adams).
    return optax.scale_by_adam(eps=eps)


def run_epochs(key, params, opt_state, samples: Samples, included, networks: Networks, hp, alpha,
               actor_lr, critic_lr, cfg):
    """Epochs × minibatches gradient steps as nested ``lax.scan``s. ``cfg`` (a TrainConfig, static)
    selects the sampler, objective, advantage normalisation and optimiser split. Returns
    (params, opt_state, step metrics averaged over all steps)."""
    optimizer = make_optimizer(cfg.adam_eps)
    sample_fn = SAMPLERS[cfg.sampler]
    grad_fn = jax.grad(minibatch_loss, has_aux=True)

    def gradient_step(carry, step_in):
        params, opt_state = carry
        idx, mask = step_in
        mb = jax.tree_util.tree_map(lambda x: jnp.take(x, idx, axis=0), samples)
        grads, aux = grad_fn(params, networks, mb, mask, hp, alpha, cfg.is_penalty, cfg.objective, cfg.adv_norm)
        if cfg.optimizer == "split":  # GePPO: only the actor's gradient is clipped
            actor_grads, grad_norm = clip_by_global_norm(grads["actor"], hp.max_grad_norm)
            grads = {**grads, "actor": actor_grads}
        else:
            grads, grad_norm = clip_by_global_norm(grads, hp.max_grad_norm)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        lrs = {"actor": actor_lr, "critic": critic_lr, "shared": actor_lr}
        params = {g: jax.tree_util.tree_map(lambda p, u: p - lrs[g] * u, params[g], updates[g]) for g in params}
        return (params, opt_state), dict(aux, grad_norm=grad_norm)

    def epoch(carry, epoch_key):
        idx, mask = sample_fn(epoch_key, included, cfg.batch_size, cfg.minibatches)
        return jax.lax.scan(gradient_step, carry, (idx, mask))

    (params, opt_state), metrics = jax.lax.scan(epoch, (params, opt_state), jax.random.split(key, cfg.epochs))
    return params, opt_state, jax.tree_util.tree_map(jnp.mean, metrics)


def total_variation(params, networks: Networks, samples: Samples, sample_mask):
    """½ mean(w·|ρ_θ − ρ_k|) over the used buffer samples, after the epochs (GePPO's lr rule)."""
    logp, _ = networks.log_prob(networks.policy(params, samples.obs), samples.action)
    ratio = jnp.exp(logp - samples.behaviour_log_prob)
    weight = 1.0 if samples.weight is None else samples.weight
    return 0.5 * masked_mean(weight * jnp.abs(ratio - jnp.exp(samples.log_rho)), sample_mask)
