"""What moves between iterations, after the epochs: the actor's learning rate (Table II's annealing, or GePPO's
total-variation rule) and the IS-penalty coefficient α_IS (eq. 7, or the GeDISC code's rule); docs/ALGORITHMS.md
§7–§8. ``LR_RULES`` and ``ALPHA_RULES`` are the registries ``parts.parts_of`` looks the config's choices up in."""
from __future__ import annotations

import jax.numpy as jnp

from .objectives import masked_mean


# -- learning-rate rules: the actor's lr for iteration k and its update after the epochs ------------------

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


# -- α_IS rules: the IS-penalty coefficient after the epochs, from the mean J_IS of the iteration --------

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
