"""Loss terms of one minibatch step (docs/ALGORITHMS.md §6): double clip (eq. 5), objective (eq. 6), J_IS, value loss.

Every function takes a ``mask`` (1 for samples in the minibatch, 0 for padding) so that
minibatches keep one fixed shape while the number of reused batches changes.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp


def masked_mean(x, mask):
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def double_clip(ratio, center, eps1, eps2):
    """clip(clip(ratio, center − ε1, center + ε1), 1 − ε2, 1 + ε2), elementwise, broadcasting (eq. 5)."""
    inner = jnp.clip(ratio, center - eps1, center + eps1)
    return jnp.clip(inner, 1.0 - eps2, 1.0 + eps2)


def normalize_advantages(advantages, trace_weight, mask, eps=1e-8):
    """Per-minibatch normalisation with c = min(1, ρ_k) (docs/ALGORITHMS.md §6): centre Σc·A/Σc over the
    masked samples, scale = std of the product c·A (not a weighted std)."""
    w = trace_weight * mask
    centre = jnp.sum(w * advantages) / jnp.maximum(jnp.sum(w), 1e-12)
    product = trace_weight * advantages
    mean_product = masked_mean(product, mask)
    scale = jnp.sqrt(masked_mean((product - mean_product) ** 2, mask))
    return (advantages - centre) / (scale + eps)


def clipped_policy_loss(ratio, center, norm_adv, eps1, eps2, mask, weight=1.0):
    """L_π = −mean(w · min(ρ_θ Â, dclip(ρ_θ) Â)), eq. (6). The outer clip acts only inside the clipped
    branch. With ε₂ = ∞ this is GePPO's generalized clip around ρ_k (centre = ρ_k), and with centre 1
    PPO's clip. ``weight`` w: per-sample policy weights (GePPO), 1 otherwise.

    Returns (loss, inner clip fraction, outer clip fraction)."""
    inner = jnp.clip(ratio, center - eps1, center + eps1)  # only to count the inner clip's samples
    clipped = double_clip(ratio, center, eps1, eps2)
    loss = -masked_mean(weight * jnp.minimum(ratio * norm_adv, clipped * norm_adv), mask)
    inner_frac = masked_mean((inner != ratio).astype(ratio.dtype), mask)
    outer_frac = masked_mean((clipped != inner).astype(ratio.dtype), mask)
    return loss, inner_frac, outer_frac


def disc_policy_loss(ratio_per_dim, norm_adv, eps, mask):
    """DISC (docs/ALGORITHMS.md §6, §8): dimension-wise clipping with the sign-product rule and self-normalisation.

        r = Π_d sgn(Â)·min(sgn(Â)·ρ_d, sgn(Â)·clip(ρ_d, 1 − ε, 1 + ε))
          (Â > 0: Π_d min(ρ_d, clip ρ_d);  Â < 0: Π_d max(ρ_d, clip ρ_d);  Â = 0: 0)
        L = mean(−r·Â / stop_gradient(mean r))

    ``ratio_per_dim``: [B, D] per-dimension ratios π_θ,d/μ_d. Returns (loss, clip fraction over
    samples and dims, 0)."""
    sgn = jnp.sign(norm_adv)[..., None]
    clipped = jnp.clip(ratio_per_dim, 1.0 - eps, 1.0 + eps)
    r = jnp.prod(sgn * jnp.minimum(sgn * ratio_per_dim, sgn * clipped), axis=-1)
    r_mean = jax.lax.stop_gradient(masked_mean(r, mask))
    loss = masked_mean(-r * norm_adv, mask) / r_mean
    clip_frac = masked_mean(jnp.mean((clipped != ratio_per_dim).astype(r.dtype), axis=-1), mask)
    return loss, clip_frac, jnp.zeros_like(clip_frac)


def is_penalty(log_prob, behaviour_log_prob, on_policy_mask):
    """J_IS = ½ mean over the newest batch's samples of (log π_θ − log μ)²."""
    return 0.5 * masked_mean((log_prob - behaviour_log_prob) ** 2, on_policy_mask)


def clipped_value_loss(values, old_values, targets, value_clip, mask, weight=1.0):
    """½ mean(w · max((V − tgt)², (V_old + clip(V − V_old, ±clip) − tgt)²)); clip = ∞ gives the
    (weighted) MSE of GePPO."""
    clipped = old_values + jnp.clip(values - old_values, -value_clip, value_clip)
    return 0.5 * masked_mean(weight * jnp.maximum((values - targets) ** 2, (clipped - targets) ** 2), mask)


# ---------------------------------------------------------------------------------------------
# Registries (``parts.parts_of``): the policy objective and the advantage-normalisation weight.

def clip_objective(ratio, logp_per_dim, mb, center, norm_adv, hp, mask, weight):
    """'clip': the double clip around ρ_k and 1, eq. (6); PPO (centre 1, ε₂ = ∞) and GePPO (ε₂ = ∞) are
    its special cases."""
    return clipped_policy_loss(ratio, center, norm_adv, hp.eps1, hp.eps2, mask, weight)


def disc_objective(ratio, logp_per_dim, mb, center, norm_adv, hp, mask, weight):
    """'disc': DISC's dimension-wise clip of the per-dimension ratios π_θ,d/μ_d."""
    ratio_per_dim = jnp.exp(logp_per_dim - mb.behaviour_log_prob_per_dim)
    return disc_policy_loss(ratio_per_dim, norm_adv, hp.eps1, mask)


class Objective(NamedTuple):
    """A policy objective: ``loss(ratio, logp_per_dim, mb, centre, Â, hp, mask, w)`` → (L_π, inner clip
    fraction, outer clip fraction); ``per_dim``: it reads the per-dimension behaviour log-probs."""

    loss: Callable
    per_dim: bool


OBJECTIVES = {"clip": Objective(clip_objective, per_dim=False), "disc": Objective(disc_objective, per_dim=True)}

# The weight c of the advantage normalisation (``normalize_advantages``), from the centre ρ_k and the
# per-sample policy weight w: 'truncated' min(1, ρ_k) (GeDISC, DISC), 'untruncated' ρ_k (GePPO in the
# GeDISC code), 'weighted' ρ_k·w (the original GePPO).
ADV_NORMS = {
    "truncated": lambda center, weight: jnp.minimum(1.0, center),
    "untruncated": lambda center, weight: center,
    "weighted": lambda center, weight: center * weight,
}
