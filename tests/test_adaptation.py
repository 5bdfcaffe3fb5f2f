"""The lr and α_IS rules of core/adaptation.py (docs/ALGORITHMS.md §7–§8), each looked up as the trainer looks it
up (``parts.parts_of``) and checked against exact values and a NumPy loop."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.config import Hyperparams, TrainConfig
from gedisc_jax.core.adaptation import adapt_actor_lr, learning_rate
from gedisc_jax.core.parts import parts_of
from helpers import close


def alpha_rule(name):
    """The α_IS rule the trainer calls for ``alpha_rule=name``."""
    return parts_of(TrainConfig(alpha_rule=name)).alpha_rule


def numpy_alpha(alpha, j, jt, rule):
    if rule == "code":
        alpha = alpha * 2.0 if j > 1.5 * jt else alpha / 2.0 if j < jt / 1.5 else alpha
        return min(max(alpha, 2.0 ** -10), 64.0)
    return alpha * 1.5 if j > 2.0 * jt else alpha / 1.5 if j < jt / 2.0 else alpha


@pytest.mark.parametrize("alpha,j,jt,expected", [
    (1.0, 1.6e-3, 1e-3, 2.0),          # above 1.5·J_t → ×2
    (1.0, 1.4e-3, 1e-3, 1.0),          # inside the band
    (1.0, 1.0e-3, 1e-3, 1.0),
    (1.0, 6.0e-4, 1e-3, 0.5),          # below J_t/1.5 = 6.67e-4 → ÷2
    (1.0, 7.0e-4, 1e-3, 1.0),          # above J_t/1.5 → unchanged
    (0.25, 1.5, 1.0, 0.25),            # exactly 1.5·J_t: strict > → unchanged
    (64.0, 1.0, 1e-3, 64.0),           # clipped at 64
    (48.0, 1.0, 1e-3, 64.0),           # 96 → 64
    (2.0 ** -10, 0.0, 1e-3, 2.0 ** -10),   # clipped at 2^-10
    (100.0, 1e-3, 1e-3, 64.0),         # the clip applies even without a change
])
def test_alpha_code_rule(alpha, j, jt, expected):
    close(alpha_rule("code")(jnp.float32(alpha), jnp.float32(j), jnp.float32(jt)), expected)


@pytest.mark.parametrize("alpha,j,jt,expected", [
    (1.0, 2.1e-3, 1e-3, 1.5),          # above 2·J_t → ×1.5
    (1.0, 1.6e-3, 1e-3, 1.0),          # would double under the code rule; unchanged here
    (1.0, 2.0, 1.0, 1.0),              # exactly 2·J_t: strict >
    (1.0, 0.5, 1.0, 1.0),              # exactly J_t/2: strict <
    (1.0, 4.0e-4, 1e-3, 1.0 / 1.5),    # below J_t/2 → ÷1.5
    (1.0, 6.0e-4, 1e-3, 1.0),          # would halve under the code rule; unchanged here
    (64.0, 1.0, 1e-3, 96.0),           # no clip
    (2.0 ** -10, 0.0, 1e-3, 2.0 ** -10 / 1.5),
])
def test_alpha_paper_rule(alpha, j, jt, expected):
    close(alpha_rule("paper")(jnp.float32(alpha), jnp.float32(j), jnp.float32(jt)), expected)


@pytest.mark.parametrize("rule", ["code", "paper"])
def test_alpha_rules_over_a_run_match_the_numpy_loop(rule):
    """α carried over 200 iterations of random mean J_IS around the target, as the trainer carries it."""
    j_is = np.random.default_rng(0).lognormal(np.log(1e-3), 1.0, 200).astype(np.float32)
    got, want = jnp.float32(1.0), 1.0
    for j in j_is:
        got, want = alpha_rule(rule)(got, jnp.float32(j), jnp.float32(1e-3)), numpy_alpha(want, float(j), 1e-3, rule)
        close(got, want)
    assert want != 1.0


def test_learning_rate_schedule():
    K = 488
    hp = Hyperparams()
    ks = np.arange(1, K + 1)
    out = np.asarray(learning_rate(hp, jnp.asarray(ks, jnp.float32), K))
    ref = np.array([max(1e-4, 3e-4 * (1.0 - (k - 1) / K)) for k in ks])
    close(out, ref)
    close(out[0], 3e-4)
    close(out[-1], 1e-4)
    assert (ref > 1e-4).any() and (ref == 1e-4).any()
    hp2 = Hyperparams(lr_init=1e-3, lr_floor=0.0)
    for k in (1, 5, 10):
        close(learning_rate(hp2, jnp.float32(k), 10), 1e-3 * (1.0 - (k - 1) / 10))


@pytest.mark.parametrize("tv,expected", [(0.06, 1 / 1.03), (0.05, 1.0), (0.03, 1.0), (0.025, 1.0), (0.01, 1.03)])
def test_tv_learning_rate_rule(tv, expected):
    # ε = 0.1: decrease above ε/2 = 0.05, increase below ε/4 = 0.025
    np.testing.assert_allclose(adapt_actor_lr(jnp.float32(3e-4), jnp.float32(tv), 0.1), 3e-4 * expected, rtol=1e-6)
