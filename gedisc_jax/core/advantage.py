"""V-trace GAE over the whole time-ordered buffer, cut only at episode ends (docs/ALGORITHMS.md §3, eq. 8)."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def vtrace_gae(rewards, values, next_values, terminations, dones, log_rhos, gamma, lam):
    """V-trace-corrected GAE.

    Inputs are time-major ``[T, ...]`` with any trailing batch shape. With c_t = min(1, exp(log_rhos_t)):

        δ_t       = r_t + γ (1 − terminations_t) next_values_t − values_t
        A_t       = δ_t + γλ (1 − dones_t) c_{t+1} A_{t+1}      (A = 0 past the last row)
        targets_t = values_t + c_t A_t

    ``dones`` = termination or truncation (where the trace is cut); ``terminations`` decide the
    bootstrap. Returns ``(advantages, targets)``.

    The recursion A_t = δ_t + b_t A_{t+1} is linear, so it runs as an associative scan
    (log-depth) instead of M·T sequential steps.
    """
    terminations = terminations.astype(values.dtype)
    dones = dones.astype(values.dtype)
    c = jnp.minimum(1.0, jnp.exp(log_rhos))
    deltas = rewards + gamma * (1.0 - terminations) * next_values - values
    c_next = jnp.concatenate([c[1:], jnp.zeros_like(c[:1])], axis=0)
    decay = gamma * lam * (1.0 - dones) * c_next  # b_t

    def compose(later, earlier):
        # x_t = δ_t + b_t x_{t+1}: applying `earlier` after the already-composed `later` suffix
        d_l, b_l = later
        d_e, b_e = earlier
        return d_e + b_e * d_l, b_e * b_l

    advantages, _ = jax.lax.associative_scan(compose, (deltas, decay), reverse=True)
    return advantages, values + c * advantages
