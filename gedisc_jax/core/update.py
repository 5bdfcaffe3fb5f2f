"""The update (docs/ALGORITHMS.md §5–§6): the loss of one gradient step and the epochs of minibatch steps as a
``lax.scan``, on the ``Samples`` of the pre-update pass (the minibatch sampler it is handed is in ``sampling``)."""
from __future__ import annotations

import dataclasses
import functools
import operator
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from .networks import Networks
from .objectives import (ADV_NORMS, OBJECTIVES, Objective, clipped_value_loss, is_penalty, masked_mean,
                         normalize_advantages)
from .parts import Parts, parts_of
from .pre_update import Samples


MINIBATCH_SPACINGS = ("halving", "even")  # minibatch_widths' spacing (config minibatch_spacing)


def minibatch_widths(num_batches: int, buckets: int, most_active: int | None = None,
                     spacing: str = "halving") -> tuple[int, ...]:
    """The static minibatch widths, in batches of N/S rows, ascending: ``spacing='halving'`` M, M/2, …,
    M/2^(buckets−1) (at least 1); 'even' ⌈j·M/buckets⌉ for j = 1, …, buckets (M = 64, 8 buckets: 8, 16, …,
    64, so at most 7 masked batches run where halving runs up to 31 at n_act = 33). Both samplers put their
    unmasked columns first, n_act·N/S of them, so an iteration that keeps n_act batches can run its epochs on
    the first ``w·N/S`` columns for the smallest width w ≥ n_act: the same draws, the same loss (the cut columns
    are all masked), less work; the sums over a minibatch's rows differ only by float rounding between widths.
    ``most_active``: the most batches an iteration can keep (a run of K iterations never has more than K
    batches written); the widths above the smallest that holds it would never be chosen and are left out,
    so their epochs are not compiled (each is ≈ 4 s of XLA:CPU; the same width is chosen every iteration)."""
    if spacing == "even":
        widths = sorted({max(1, -(-j * num_batches // buckets)) for j in range(1, buckets + 1)})
    else:
        widths = sorted({max(1, num_batches >> i) for i in range(buckets)})
    if most_active is not None:
        widths = [w for i, w in enumerate(widths) if i == 0 or widths[i - 1] < most_active]
    return tuple(widths)


def width_index(n_act, widths: tuple[int, ...]):
    """Index of the smallest width ≥ n_act (the branch ``lax.switch`` runs)."""
    return jnp.sum(jnp.asarray(widths) < n_act).astype(jnp.int32)


# ---------------------------------------------------------------------------------------------
def minibatch_loss(params, networks: Networks, mb: Samples, mask, hp, alpha, use_is_penalty: bool,
                   objective: Objective = OBJECTIVES["clip"], adv_norm=ADV_NORMS["truncated"],
                   diagnostics: bool = True):
    """Loss of one gradient step (docs/ALGORITHMS.md §6): L_π + α·J_IS + vf_coef·L_V − ent_coef·H.

    ``objective``: an entry of ``objectives.OBJECTIVES``: 'clip' (double clip, eq. 6; PPO and GePPO are
    its special cases) or 'disc'. ``adv_norm``: an entry of ``objectives.ADV_NORMS``, the weight of the
    advantage normalisation: 'truncated' c = min(1, ρ_k) (GeDISC, DISC), 'untruncated' ρ_k (GePPO in the
    GeDISC code), 'weighted' ρ_k·w (original GePPO).
    ``diagnostics``: also return the log-only statistics (clip fractions, approximate KL, max/min IS
    weight) of this step's forward pass (a few reductions; the gradient is the same without them)."""
    if mb.valid is not None:  # an engine's reset steps are not transitions: masked out of every term
        mask = mask * mb.valid
    dist_params, values = networks.policy_and_value(params, mb.obs)
    logp, logp_per_dim = networks.log_prob(dist_params, mb.action)
    log_ratio = logp - mb.behaviour_log_prob  # log ρ_θ = log π_θ/μ
    ratio = jnp.exp(log_ratio)
    center = jnp.exp(mb.log_rho)
    weight = jnp.ones_like(ratio) if mb.weight is None else mb.weight
    norm_adv = normalize_advantages(mb.advantage, adv_norm(center, weight), mask)
    policy_loss, inner_frac, outer_frac = objective.loss(ratio, logp_per_dim, mb, center, norm_adv, hp, mask, weight)
    on_mask = mask * mb.on_policy
    j_is = is_penalty(logp, mb.behaviour_log_prob, on_mask)
    value_loss = clipped_value_loss(values, mb.old_value, mb.target, hp.value_clip, mask, weight)
    entropy = masked_mean(networks.entropy(dist_params), mask)
    loss = policy_loss + hp.vf_coef * value_loss - hp.ent_coef * entropy
    if use_is_penalty:
        loss = loss + alpha * j_is
    aux = dict(policy_loss=policy_loss, value_loss=value_loss, j_is=j_is, entropy=entropy)
    if diagnostics:
        log_pi_ratio = log_ratio - mb.log_rho  # log π_θ/π_k
        aux.update(inner_clip_frac=inner_frac, outer_clip_frac=outer_frac,
                   approx_kl=masked_mean(jnp.expm1(log_pi_ratio) - log_pi_ratio, mask),
                   max_is_weight=jnp.max(jnp.where(mask > 0, ratio, -jnp.inf)),
                   min_is_weight=jnp.min(jnp.where(mask > 0, ratio, jnp.inf)))
    return loss, aux


STEP_METRICS = ("policy_loss", "value_loss", "j_is", "entropy", "grad_norm")  # mean over every gradient step
# log-only (Fig 3): also the mean over every gradient step, each at the parameters that step's gradient is
# taken at (the earlier steps' updates included, so they measure how far the update moved the policy)
DIAGNOSTIC_METRICS = ("inner_clip_frac", "outer_clip_frac", "approx_kl", "max_is_weight", "min_is_weight")


def clip_by_global_norm(grads, max_norm, counted=None):
    """Gradient clipping to global norm ``max_norm`` (traced; inf = no clipping), as optax.clip_by_global_norm:
    every entry × max_norm/‖g‖ when ‖g‖ ≥ max_norm. ``counted``: a 0/1 pytree like ``grads`` (None: all 1);
    only its entries are measured and scaled (optimizer='split': GePPO clips the actor alone). The one
    clipping rule of every gradient step (``run_epochs``, ACER's). Returns (clipped grads, ‖g‖)."""
    if counted is None:
        norm = optax.tree.norm(grads)
    else:  # √Σ g²·c over the counted entries
        leaves = zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(counted))
        norm = jnp.sqrt(functools.reduce(operator.add, [jnp.sum(g * g * c) for g, c in leaves]))
    scale = jnp.where(norm < max_norm, 1.0, max_norm / jnp.maximum(norm, 1e-12))
    if counted is None:
        return jax.tree_util.tree_map(lambda g: g * scale, grads), norm
    return jax.tree_util.tree_map(lambda g, c: g * jnp.where(c > 0, scale, 1.0), grads, counted), norm


def make_optimizer(eps: float = 1e-5):
    # Adam; the learning rate is applied by hand so that it stays a traced value (and may differ
    # between actor and critic: Adam is elementwise, so one Adam with per-group learning rates is
    # the same as separate actor and critic Adams).
    return optax.scale_by_adam(eps=eps)


def pack_samples(samples: Samples):
    """The leaves of ``samples`` as few 2-D arrays [R, F] (one per storage dtype: float32, with the
    integer actions of discrete envs cast exactly; uint8 frames apart), so that a minibatch is one
    gather per array instead of one per leaf. Returns (arrays, unpack) with ``unpack(rows)`` → Samples."""
    leaves = {f.name: getattr(samples, f.name) for f in dataclasses.fields(samples)
              if getattr(samples, f.name) is not None}
    groups: dict = {}
    for name, x in leaves.items():
        storage = jnp.float32 if x.dtype in (jnp.float32, jnp.int32) else x.dtype
        groups.setdefault(jnp.dtype(storage), []).append(name)
    arrays, layout = [], []
    for storage, names in groups.items():
        cols, parts = 0, []
        for name in names:
            x = leaves[name]
            width = int(np.prod(x.shape[1:], dtype=np.int64))
            layout.append((name, len(arrays), cols, width, x.shape[1:], x.dtype))
            parts.append(x.reshape(x.shape[0], width).astype(storage))
            cols += width
        arrays.append(parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=1))

    def unpack(rows) -> Samples:
        fields = {name: rows[a][:, c:c + w].reshape((rows[a].shape[0],) + shape).astype(dtype)
                  for name, a, c, w, shape, dtype in layout}
        return Samples(**fields)

    return tuple(arrays), unpack


class StepCoefficients(NamedTuple):
    """What an iteration's gradient steps are taken with: the traced hyperparameters, α_IS and the learning
    rates of the actor and (``optimizer='split'``) the critic."""

    hp: object
    alpha: object
    actor_lr: object
    critic_lr: object


def flat_step_sizes(params, actor_lr, critic_lr, split: bool):
    """(learning rate per parameter, mask of the parameters whose gradient is clipped: the actor's when
    ``split``, else None) as flat vectors in ``ravel_pytree(params)``'s order."""
    lrs = {"actor": actor_lr, "critic": critic_lr, "shared": actor_lr}
    lr_vec, _ = ravel_pytree({g: jax.tree_util.tree_map(lambda p, g=g: jnp.full(p.shape, lrs[g], p.dtype), params[g])
                              for g in params})
    clip_mask = None
    if split:  # GePPO: only the actor's gradient is clipped
        clip_mask, _ = ravel_pytree({g: jax.tree_util.tree_map(lambda p, g=g: jnp.full(p.shape, g == "actor", p.dtype),
                                                               params[g]) for g in params})
    return lr_vec, clip_mask


def run_epochs(key, params, opt_state, samples: Samples, included, networks: Networks, coefficients: StepCoefficients,
               cfg, run_axis: str | None = None, parts: Parts | None = None, diagnostics: bool = True,
               most_active: int | None = None):
    """Epochs × minibatches gradient steps as nested ``lax.scan``s. ``cfg`` (a TrainConfig, static) sets the
    sizes and the optimiser split; ``parts`` (default ``parts_of(cfg)``, as the trainer looked them up)
    the sampler, objective and advantage normalisation. Returns
    (params, opt_state, metrics): the loss terms, the gradient norm and (``diagnostics``) the log-only
    DIAGNOSTIC_METRICS averaged over all steps, and the minibatch rows used.

    Few kernels per step (the steps are sequential and latency-bound on a GPU): the samples are
    packed into one or two arrays (one gather per step), params and Adam's moments are flat vectors
    (one fused update), and the epochs run at the smallest static width that holds every unmasked
    column (``minibatch_widths``; ``lax.switch`` once per iteration). ``run_axis``: the name of a
    ``vmap`` axis over runs; the width then follows the largest n_act over the runs, so the switch is
    not batched (a batched switch would run every branch). ``most_active``: see ``minibatch_widths``."""
    parts = parts_of(cfg) if parts is None else parts
    per_batch = cfg.batch_size // cfg.minibatches
    flat, unravel = ravel_pytree(params)
    gradient_step, step_names = make_gradient_step(params, unravel, samples, networks, coefficients, cfg, parts,
                                                   diagnostics)
    mu, _ = ravel_pytree(opt_state.mu)
    nu, _ = ravel_pytree(opt_state.nu)
    adam_state = optax.ScaleByAdamState(count=opt_state.count, mu=mu, nu=nu)
    widths = minibatch_widths(included.shape[0], cfg.minibatch_buckets, most_active, cfg.minibatch_spacing)
    n_act = included.sum()
    if run_axis is not None:
        n_act = jax.lax.pmax(n_act, run_axis)
    branches = [functools.partial(epochs_at_width, key, w * per_batch, gradient_step, len(step_names) + 1, included,
                                  cfg, parts.sampler) for w in widths]
    choice = width_index(n_act, widths)
    flat, adam_state, means = (branches[0](flat, adam_state) if len(branches) == 1 else
                               jax.lax.switch(choice, branches, flat, adam_state))
    metrics = {**dict(zip(step_names + ("grad_norm",), means)), "minibatch_rows": jnp.asarray(widths)[choice] * per_batch}
    new_opt_state = optax.ScaleByAdamState(count=adam_state.count, mu=unravel(adam_state.mu),
                                           nu=unravel(adam_state.nu))
    return unravel(flat), new_opt_state, metrics


def make_gradient_step(params, unravel, samples: Samples, networks: Networks, coefficients: StepCoefficients, cfg,
                       parts: Parts, diagnostics: bool):
    """(one gradient step for ``lax.scan``: (flat params, flat Adam state, metric sums), (rows, mask) → the same,
    the names of the metrics it sums; the gradient norm is summed after them). Params and Adam's moments are
    flat vectors in ``ravel_pytree(params)``'s order (``unravel`` its inverse), so that a step is one fused
    update."""
    hp, alpha = coefficients.hp, coefficients.alpha
    optimizer = make_optimizer(cfg.adam_eps)
    packs, unpack = pack_samples(samples)
    lr_vec, clip_mask = flat_step_sizes(params, coefficients.actor_lr, coefficients.critic_lr, cfg.optimizer == "split")

    def loss_fn(flat_params, mb, mask, diagnostics):
        return minibatch_loss(unravel(flat_params), networks, mb, mask, hp, alpha, cfg.is_penalty, parts.objective,
                              parts.adv_norm, diagnostics)

    grad_fn = jax.grad(lambda p, mb, mask: loss_fn(p, mb, mask, diagnostics), has_aux=True)
    step_names = STEP_METRICS[:-1] + (DIAGNOSTIC_METRICS if diagnostics else ())  # summed over steps, then grad_norm

    def minibatch(step_idx):
        return unpack(tuple(jnp.take(x, step_idx, axis=0) for x in packs))

    def gradient_step(carry, step_in):
        flat, adam_state, sums = carry
        idx, mask = step_in
        grads, aux = grad_fn(flat, minibatch(idx), mask)
        grads, grad_norm = clip_by_global_norm(grads, hp.max_grad_norm, clip_mask)
        updates, adam_state = optimizer.update(grads, adam_state)
        step_values = jnp.stack([aux[k] for k in step_names] + [grad_norm])
        return (flat - lr_vec * updates, adam_state, sums + step_values), None

    return gradient_step, step_names


def epochs_at_width(key, width: int, gradient_step, n_sums: int, included, cfg, sampler, flat, adam_state):
    """``cfg.epochs`` epochs of ``gradient_step`` over minibatches of the first ``width`` sampled columns (one
    static width: a branch of ``run_epochs``' switch). Returns (flat params, Adam state, the step metrics'
    means)."""
    def epoch(carry, epoch_key):
        idx, mask = sampler(epoch_key, included, cfg.batch_size, cfg.minibatches)
        idx, mask = idx[:, :width], mask[:, :width]
        carry, _ = jax.lax.scan(gradient_step, carry, (idx, mask))
        return carry, None

    init = (flat, adam_state, jnp.zeros(n_sums, jnp.float32))
    (flat, adam_state, sums), _ = jax.lax.scan(epoch, init, jax.random.split(key, cfg.epochs))
    return flat, adam_state, sums / (cfg.epochs * cfg.minibatches)
