"""The update stage (core/update.py: run_epochs, clip_by_global_norm) against a plain loop written here: per-leaf gathers, gradients of
``minibatch_loss`` on the parameter tree, global-norm clipping and Adam in NumPy, the full minibatch
width. The compiled path packs the samples, flattens params and Adam's moments and cuts the minibatch
to a static width that follows n_act; none of that may change the maths."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from gedisc_jax.config import Hyperparams, TrainConfig
from gedisc_jax.core.networks import make_networks
from gedisc_jax.core.parts import parts_of
from gedisc_jax.core.sampling import SAMPLERS
from gedisc_jax.core.update import (DIAGNOSTIC_METRICS, STEP_METRICS, Samples, clip_by_global_norm, minibatch_loss,
                                    StepCoefficients, minibatch_widths, pack_samples, run_epochs,
                                    width_index)
from helpers import close, f32

OBS, ACT, N, S = 3, 2, 32, 4  # obs dim, action dim, batch size, minibatches


def make_samples(rng, M, discrete=False, per_dim=False, weight=False, uint8_obs=False):
    R = M * N
    obs = rng.integers(0, 255, (R, OBS)).astype(np.uint8) if uint8_obs else rng.normal(size=(R, OBS)).astype(np.float32)
    action = rng.integers(0, 3, R).astype(np.int32) if discrete else rng.normal(size=(R, ACT)).astype(np.float32)
    on_policy = np.zeros(R, np.float32)
    on_policy[-N:] = 1.0
    return Samples(
        obs=jnp.asarray(obs), action=jnp.asarray(action),
        behaviour_log_prob=jnp.asarray(rng.normal(-2.0, 0.3, R).astype(np.float32)),
        log_rho=jnp.asarray(rng.normal(0.0, 0.2, R).astype(np.float32)),
        advantage=jnp.asarray(rng.normal(size=R).astype(np.float32)),
        target=jnp.asarray(rng.normal(size=R).astype(np.float32)),
        old_value=jnp.asarray(rng.normal(size=R).astype(np.float32)),
        on_policy=jnp.asarray(on_policy),
        behaviour_log_prob_per_dim=(jnp.asarray(rng.normal(-1.0, 0.2, (R, ACT)).astype(np.float32))
                                    if per_dim else None),
        weight=jnp.asarray(rng.uniform(0.5, 1.5, R).astype(np.float32)) if weight else None)


def test_pack_samples_round_trip_with_one_array_per_storage_dtype():
    rng = np.random.default_rng(0)
    for kwargs, n_arrays in ((dict(per_dim=True, weight=True), 1), (dict(discrete=True), 1),
                             (dict(discrete=True, uint8_obs=True), 2)):
        samples = make_samples(rng, 3, **kwargs)
        arrays, unpack = pack_samples(samples)
        assert len(arrays) == n_arrays
        idx = jnp.asarray(rng.integers(0, 3 * N, 17))
        got = unpack(tuple(jnp.take(a, idx, axis=0) for a in arrays))
        for f in dataclasses.fields(Samples):
            want = getattr(samples, f.name)
            if want is None:
                assert getattr(got, f.name) is None
                continue
            want = np.asarray(want)[np.asarray(idx)]
            assert getattr(got, f.name).dtype == want.dtype, f.name
            np.testing.assert_array_equal(np.asarray(getattr(got, f.name)), want, err_msg=f.name)


def test_minibatch_widths_and_index():
    assert minibatch_widths(64, 4) == (8, 16, 32, 64)
    assert minibatch_widths(64, 1) == (64,)
    assert minibatch_widths(4, 4) == (1, 2, 4)
    assert minibatch_widths(1, 4) == (1,)
    assert TrainConfig().minibatch_spacing == "halving"  # the default: the widths above
    assert minibatch_widths(64, 8, spacing="even") == (8, 16, 24, 32, 40, 48, 56, 64)
    assert minibatch_widths(64, 4, spacing="even") == (16, 32, 48, 64)
    assert minibatch_widths(4, 8, spacing="even") == (1, 2, 3, 4)
    assert minibatch_widths(1, 4, spacing="even") == (1,)
    widths = minibatch_widths(64, 8, spacing="even")
    for n_act, want in ((1, 0), (8, 0), (9, 1), (32, 3), (33, 4), (40, 4), (41, 5), (64, 7)):
        assert int(width_index(jnp.int32(n_act), widths)) == want, n_act
    widths = (8, 16, 32, 64)
    for n_act, want in ((1, 0), (8, 0), (9, 1), (16, 1), (17, 2), (33, 3), (64, 3)):
        assert int(width_index(jnp.int32(n_act), widths)) == want, n_act


def test_widths_a_run_cannot_reach_are_left_out_and_every_choice_is_the_same():
    """A run of K iterations keeps at most K batches, so the widths above the smallest that holds K are never
    chosen (not compiled); for every n_act ≤ K the cut list chooses the very width the full list chooses."""
    assert minibatch_widths(64, 4, 24) == minibatch_widths(64, 4, 32) == (8, 16, 32)  # preset=quick, GEDISC_SMALL
    assert minibatch_widths(64, 4, 33) == minibatch_widths(64, 4, 10**6) == (8, 16, 32, 64)
    assert minibatch_widths(64, 4, 1) == minibatch_widths(64, 4, 8) == (8,)
    assert minibatch_widths(64, 4, 9) == (8, 16)
    assert minibatch_widths(4, 4, 128) == (1, 2, 4) and minibatch_widths(1, 4, 3) == (1,)
    index = jax.jit(width_index, static_argnums=1)  # one small program per list of widths
    for m, buckets, spacing in ((64, 4, "halving"), (64, 1, "halving"), (4, 4, "halving"), (1, 4, "halving"),
                                (48, 3, "halving"), (64, 8, "even"), (10, 4, "even")):
        full = minibatch_widths(m, buckets, spacing=spacing)
        by_full = [full[int(index(jnp.int32(n_act), full))] for n_act in range(1, m + 1)]
        for most in range(1, m + 2):
            cut = minibatch_widths(m, buckets, most, spacing)
            assert set(cut) <= set(full)
            by_cut = [cut[int(index(jnp.int32(n_act), cut))] for n_act in range(1, min(most, m) + 1)]
            assert by_cut == by_full[:len(by_cut)], (m, buckets, most)


def reference_diagnostics(params, networks, mb, mask, hp, cfg) -> list[float]:
    """Fig 3's statistics of one gradient step in NumPy, at the parameters its gradient is taken at:
    inner and outer clip fractions, approximate KL(π_k‖π_θ), max and min IS weight π_θ/μ (masked rows)."""
    dist_params, _ = networks.policy_and_value(params, mb.obs)
    logp, logp_per_dim = (np.asarray(x, np.float64) for x in networks.log_prob(dist_params, mb.action))
    m = np.asarray(mask, np.float64)
    mean = lambda x: float(np.sum(x * m) / max(np.sum(m), 1.0))  # noqa: E731
    log_ratio = logp - np.asarray(mb.behaviour_log_prob, np.float64)
    ratio, log_rho = np.exp(log_ratio), np.asarray(mb.log_rho, np.float64)
    if cfg.objective == "disc":
        ratio_d = np.exp(logp_per_dim - np.asarray(mb.behaviour_log_prob_per_dim, np.float64))
        clipped = np.clip(ratio_d, 1 - hp.eps1, 1 + hp.eps1)
        inner, outer = mean((clipped != ratio_d).mean(axis=-1)), 0.0
    else:
        centre = np.exp(log_rho)
        inner_clip = np.clip(ratio, centre - hp.eps1, centre + hp.eps1)
        outer_clip = np.clip(inner_clip, 1 - hp.eps2, 1 + hp.eps2)
        inner, outer = mean(inner_clip != ratio), mean(outer_clip != inner_clip)
    log_pi = log_ratio - log_rho  # log π_θ/π_k
    kept = ratio[m > 0]
    return [inner, outer, mean(np.expm1(log_pi) - log_pi), float(kept.max()), float(kept.min())]


def reference_epochs(key, params, samples, included, networks, hp, alpha, actor_lr, critic_lr, cfg):
    """A plain loop: the sampler's full-width draws, per-leaf gathers, jax.grad of minibatch_loss on the
    parameter tree, clipping and Adam (optax's formulas) in NumPy float32, per-group learning rates."""
    sample_fn = SAMPLERS[cfg.sampler]
    p = jax.tree_util.tree_map(np.asarray, params)
    mu = jax.tree_util.tree_map(np.zeros_like, p)
    nu = jax.tree_util.tree_map(np.zeros_like, p)
    b1, b2 = np.float32(0.9), np.float32(0.999)
    count = 0
    steps, diags = [], []
    lrs = {"actor": actor_lr, "critic": critic_lr, "shared": actor_lr}
    parts = parts_of(cfg)
    grad = jax.jit(jax.grad(lambda q, mb, m: minibatch_loss(q, networks, mb, m, hp, alpha, cfg.is_penalty,
                                                            parts.objective, parts.adv_norm), has_aux=True))
    for epoch_key in jax.random.split(key, cfg.epochs):
        idx, mask = map(np.asarray, sample_fn(epoch_key, included, cfg.batch_size, cfg.minibatches))
        for s in range(cfg.minibatches):
            mb = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[idx[s]]), samples)
            g, aux = grad(p, mb, jnp.asarray(mask[s]))
            diags.append(reference_diagnostics(p, networks, mb, mask[s], hp, cfg))
            g = jax.tree_util.tree_map(np.asarray, g)
            clipped = ["actor"] if cfg.optimizer == "split" else list(g)
            norm = np.sqrt(sum(np.sum(leaf.astype(np.float64) ** 2) for grp in clipped
                               for leaf in jax.tree_util.tree_leaves(g[grp])))
            scale = np.float32(1.0 if norm < hp.max_grad_norm else hp.max_grad_norm / norm)
            g = {grp: jax.tree_util.tree_map(lambda x: x * scale, g[grp]) if grp in clipped else g[grp] for grp in g}
            count += 1
            mu = jax.tree_util.tree_map(lambda m, x: b1 * m + (1 - b1) * x, mu, g)
            nu = jax.tree_util.tree_map(lambda v, x: b2 * v + (1 - b2) * x * x, nu, g)
            upd = jax.tree_util.tree_map(lambda m, v: (m / (1 - b1 ** count)) / (np.sqrt(v / (1 - b2 ** count))
                                                                                   + np.float32(cfg.adam_eps)), mu, nu)
            p = {grp: jax.tree_util.tree_map(lambda w, u: w - np.float32(lrs[grp]) * u, p[grp], upd[grp]) for grp in p}
            steps.append([float(aux[k]) for k in STEP_METRICS[:-1]] + [norm])
    return p, mu, nu, np.mean(steps, axis=0), np.mean(diags, axis=0)


CASES = {
    # GeDISC: replacement sampler, 3 of 8 batches kept → width 4 of 8 (half the rows cut), no clipping
    "gedisc": (dict(sampler="replacement", num_batches=8), dict(max_grad_norm=np.inf),
               [True, False, False, True, False, False, False, True], {}),
    # the same with evenly spaced widths (2, 4, 6, 8): 5 of 8 batches kept → width 6 (halving: 8, the full width)
    "gedisc_even": (dict(sampler="replacement", num_batches=8, minibatch_spacing="even"), dict(max_grad_norm=np.inf),
                    [True, False, True, True, False, True, False, True], {}),
    # DISC objective with per-dimension ratios, clipping that binds
    "disc": (dict(sampler="replacement", num_batches=8, objective="disc"), dict(max_grad_norm=0.05),
             [True, True, False, True, False, True, True, True], dict(per_dim=True)),
    # GePPO: shuffle sampler, age weights, split optimiser (actor-only clipping, its own critic lr)
    "geppo": (dict(sampler="shuffle", num_batches=4, optimizer="split", adv_norm="weighted", is_penalty=False),
              dict(max_grad_norm=0.05, eps2=np.inf, eps1=0.1), [False, True, False, True], dict(weight=True)),
    # PPO-like on a discrete env: one batch, centre 1
    "discrete": (dict(sampler="shuffle", num_batches=1, is_penalty=False), dict(max_grad_norm=0.5, eps2=np.inf),
                 [True], dict(discrete=True)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_run_epochs_equals_the_plain_loop(case):
    cfg_kw, hp_kw, included, sample_kw = CASES[case]
    cfg = TrainConfig(batch_size=N, minibatches=S, epochs=2, **cfg_kw)
    hp = Hyperparams(**{**dict(eps1=0.2, eps2=0.8, value_clip=0.2, ent_coef=0.01), **hp_kw})
    rng = np.random.default_rng(1)
    discrete = sample_kw.get("discrete", False)
    networks = make_networks(3 if discrete else ACT, (8, 8), discrete)
    params = networks.init(jax.random.PRNGKey(2), OBS)
    samples = make_samples(rng, cfg.num_batches, **sample_kw)
    included = jnp.asarray(included)
    key = jax.random.PRNGKey(3)
    actor_lr, critic_lr = 3e-3, 1e-3 if cfg.optimizer == "split" else 3e-3
    opt_state = optax.scale_by_adam(eps=cfg.adam_eps).init(params)
    got_params, got_opt, metrics = jax.jit(
        lambda p, o, smp: run_epochs(key, p, o, smp, included, networks, StepCoefficients(
            hp.as_arrays(), jnp.float32(0.5), jnp.float32(actor_lr), jnp.float32(critic_lr)), cfg))(
        params, opt_state, samples)
    want_params, want_mu, want_nu, want_steps, want_diags = reference_epochs(
        key, params, samples, included, networks, hp, 0.5, actor_lr, critic_lr, cfg)
    tol = dict(rtol=2e-4, atol=2e-6)
    for got, want in ((got_params, want_params), (got_opt.mu, want_mu), (got_opt.nu, want_nu)):
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(np.asarray(a), b, **tol), got, want)
    assert int(got_opt.count) == cfg.epochs * cfg.minibatches
    for k, want in zip(STEP_METRICS, want_steps):
        np.testing.assert_allclose(float(metrics[k]), want, rtol=1e-4, atol=1e-6, err_msg=k)
    # Fig 3's diagnostics: the mean over every gradient step of the step's statistic (NumPy, at its parameters)
    for k, want in zip(DIAGNOSTIC_METRICS, want_diags):
        np.testing.assert_allclose(float(metrics[k]), want, rtol=1e-4, atol=1e-6, err_msg=k)
    assert float(metrics["approx_kl"]) > 1e-6 and float(metrics["max_is_weight"]) > float(metrics["min_is_weight"])
    # the static width: the smallest of M, M/2, … batches that holds n_act
    n_act = int(np.sum(included))
    width = min(w for w in minibatch_widths(cfg.num_batches, cfg.minibatch_buckets, spacing=cfg.minibatch_spacing)
                if w >= n_act)
    assert int(metrics["minibatch_rows"]) == width * (N // S)
    if case == "gedisc":
        assert width == 4  # the cut ran: 32 of 64 rows per step
    if case == "gedisc_even":
        assert width == 6  # 48 of 64 rows per step
    # the parameters moved (a no-op update would pass the comparisons only by accident)
    assert max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in
               zip(jax.tree_util.tree_leaves(got_params), jax.tree_util.tree_leaves(params))) > 1e-4


@pytest.mark.parametrize("case", ["gedisc", "disc"])
def test_diagnostics_do_not_change_the_update(case):
    """Fig 3's diagnostics are taken in every gradient step: the trained params, Adam's moments and the loss
    terms must be bit-identical to an update that does not compute them."""
    cfg_kw, hp_kw, included, sample_kw = CASES[case]
    cfg = TrainConfig(batch_size=N, minibatches=S, epochs=2, **cfg_kw)
    hp = Hyperparams(**{**dict(eps1=0.2, eps2=0.8, value_clip=0.2, ent_coef=0.01), **hp_kw}).as_arrays()
    networks = make_networks(ACT, (8, 8))
    params = networks.init(jax.random.PRNGKey(2), OBS)
    samples = make_samples(np.random.default_rng(1), cfg.num_batches, **sample_kw)
    opt_state = optax.scale_by_adam(eps=cfg.adam_eps).init(params)

    def update(diagnostics):
        return jax.jit(lambda p, o, smp: run_epochs(jax.random.PRNGKey(3), p, o, smp, jnp.asarray(included),
                                                    networks, StepCoefficients(hp, jnp.float32(0.5), jnp.float32(3e-3),
                                                                               jnp.float32(3e-3)),
                                                    cfg, diagnostics=diagnostics))(
            params, opt_state, samples)

    with_diag, without = update(True), update(False)
    for a, b in zip(jax.tree_util.tree_leaves(with_diag[:2]), jax.tree_util.tree_leaves(without[:2])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for k in STEP_METRICS:
        assert float(with_diag[2][k]) == float(without[2][k]), k
    assert set(DIAGNOSTIC_METRICS) <= set(with_diag[2]) and not set(DIAGNOSTIC_METRICS) & set(without[2])


def test_width_follows_the_largest_n_act_over_a_named_run_axis():
    """Under the runner's vmap (axis name) the switch is not batched: every run uses the width of the
    largest n_act, and each run's result equals the same run alone (its cut columns are all masked)."""
    cfg = TrainConfig(batch_size=N, minibatches=S, epochs=1, num_batches=8)
    hp = Hyperparams(eps1=0.2, eps2=0.8, value_clip=0.2).as_arrays()
    networks = make_networks(ACT, (8, 8))
    params = networks.init(jax.random.PRNGKey(4), OBS)
    opt_state = optax.scale_by_adam(eps=cfg.adam_eps).init(params)
    samples = make_samples(np.random.default_rng(5), 8)
    included = jnp.asarray([[False] * 7 + [True], [True, True, False, True, True, False, False, True]])
    keys = jax.random.split(jax.random.PRNGKey(6), 2)

    def one(key, inc, axis):
        return run_epochs(key, params, opt_state, samples, inc, networks,
                          StepCoefficients(hp, jnp.float32(1.0), jnp.float32(3e-3), jnp.float32(3e-3)), cfg, axis)

    together = jax.jit(jax.vmap(lambda k, i: one(k, i, "runs"), axis_name="runs"))(keys, included)
    np.testing.assert_array_equal(np.asarray(together[2]["minibatch_rows"]), [8 * (N // S)] * 2)  # n_act 5 → 8
    for r in range(2):
        alone = jax.jit(lambda k, i: one(k, i, None))(keys[r], included[r])
        assert int(alone[2]["minibatch_rows"]) == (1 if r == 0 else 8) * (N // S)
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(np.asarray(a)[r], np.asarray(b),
                                                                       rtol=2e-5, atol=1e-7), together[0], alone[0])


def test_even_widths_change_only_the_rounding():
    """minibatch_spacing='even' runs fewer masked rows (width 6 of 8 batches at n_act = 5, where halving runs
    all 8): the same draws and the same loss, so params, Adam's moments and every logged mean agree with the
    halving widths' to float32 rounding; where both choose the same width (n_act = 4: 4 of 8) they are
    bit-identical."""
    cfg_kw, hp_kw, included, sample_kw = CASES["gedisc_even"]
    hp = Hyperparams(**{**dict(eps1=0.2, eps2=0.8, value_clip=0.2, ent_coef=0.01), **hp_kw}).as_arrays()
    networks = make_networks(ACT, (8, 8))
    params = networks.init(jax.random.PRNGKey(2), OBS)
    samples = make_samples(np.random.default_rng(1), 8, **sample_kw)
    opt_state = optax.scale_by_adam(eps=1e-5).init(params)

    coefficients = StepCoefficients(hp, jnp.float32(0.5), jnp.float32(3e-3), jnp.float32(3e-3))
    programs = {}  # one compiled update per spacing: the kept batches are an argument

    def update(spacing, included=included):
        if spacing not in programs:
            cfg = TrainConfig(batch_size=N, minibatches=S, epochs=2, **{**cfg_kw, "minibatch_spacing": spacing})
            programs[spacing] = jax.jit(lambda p, o, smp, inc: run_epochs(jax.random.PRNGKey(3), p, o, smp, inc,
                                                                          networks, coefficients, cfg))
        return programs[spacing](params, opt_state, samples, jnp.asarray(included))

    four = [True, False, False, True, False, True, False, True]
    same = update("even", four), update("halving", four)
    assert int(same[0][2]["minibatch_rows"]) == int(same[1][2]["minibatch_rows"]) == 4 * N // S
    for a, b in zip(jax.tree_util.tree_leaves(same[0]), jax.tree_util.tree_leaves(same[1])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    even, halving = update("even"), update("halving")
    assert (int(even[2]["minibatch_rows"]), int(halving[2]["minibatch_rows"])) == (6 * N // S, 8 * N // S)
    for a, b in zip(jax.tree_util.tree_leaves(even[:2]), jax.tree_util.tree_leaves(halving[:2])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=1e-7)
    for k in STEP_METRICS + DIAGNOSTIC_METRICS:
        np.testing.assert_allclose(float(even[2][k]), float(halving[2][k]), rtol=2e-5, atol=1e-7, err_msg=k)
    assert max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in
               zip(jax.tree_util.tree_leaves(even[0]), jax.tree_util.tree_leaves(params))) > 1e-4


def test_clip_by_global_norm():
    rng = np.random.default_rng(17)
    grads = {"a": f32(rng.normal(size=(3, 4))), "b": {"c": f32(rng.normal(size=(5,)))}}
    flat = [grads["a"].ravel(), grads["b"]["c"].ravel()]
    norm = math.sqrt(sum(float(x) ** 2 for arr in flat for x in arr))
    jg = jax.tree_util.tree_map(jnp.asarray, grads)
    for max_norm in (0.5, norm / 2, norm * 2, math.inf):
        out, n = clip_by_global_norm(jg, jnp.float32(max_norm))
        close(n, norm)
        scale = 1.0 if norm < max_norm else max_norm / norm
        close(out["a"], grads["a"] * scale)
        close(out["b"]["c"], grads["b"]["c"] * scale)
        new_norm = math.sqrt(float(sum(np.sum(np.asarray(x, np.float64) ** 2)
                                       for x in jax.tree_util.tree_leaves(out))))
        close(new_norm, min(norm, max_norm))
    # zero gradients stay zero (no division by zero)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, jg)
    out, n = clip_by_global_norm(zeros, jnp.float32(0.5))
    close(n, 0.0)
    assert all(np.isfinite(np.asarray(x)).all() and not np.asarray(x).any() for x in jax.tree_util.tree_leaves(out))


def test_clip_by_global_norm_of_the_counted_entries_only():
    """optimizer='split' (GePPO): only the actor's entries are measured and scaled; the rest pass unchanged."""
    rng = np.random.default_rng(18)
    grads, counted = f32(rng.normal(size=12)), f32(np.arange(12) < 5)
    norm = math.sqrt(sum(float(grads[i]) ** 2 for i in range(12) if counted[i]))
    for max_norm in (norm / 3, norm * 2):
        out, n = clip_by_global_norm(jnp.asarray(grads), jnp.float32(max_norm), jnp.asarray(counted))
        close(n, norm)
        scale = 1.0 if norm < max_norm else max_norm / norm
        close(out, [grads[i] * (scale if counted[i] else 1.0) for i in range(12)])


def test_clip_by_global_norm_is_bitwise_the_inline_rule_it_replaced():
    """The gradient step's clip before it became ``clip_by_global_norm`` (a flat vector, the split mask):
    bit for bit the same under jit, so the training maths did not move."""
    rng = np.random.default_rng(19)
    grads, counted = jnp.asarray(f32(rng.normal(size=4099))), jnp.asarray(f32(rng.uniform(size=4099) < 0.6))

    def inline(g, mask, max_norm):
        sq = g * g
        norm = jnp.sqrt(jnp.sum(sq if mask is None else sq * mask))
        scale = jnp.where(norm < max_norm, 1.0, max_norm / jnp.maximum(norm, 1e-12))
        return g * (scale if mask is None else jnp.where(mask > 0, scale, 1.0)), norm

    for mask in (None, counted):
        for max_norm in (0.5, 1e9):
            got = jax.jit(lambda g: clip_by_global_norm(g, jnp.float32(max_norm), mask))(grads)
            want = jax.jit(lambda g: inline(g, mask, jnp.float32(max_norm)))(grads)
            for a, b in zip(got, want):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
