"""Masked transitions (StepResult/Transition/Samples.valid: an engine's reset steps, which are no MDP
transition) through every stage that masks them, each against a NumPy computation over the valid rows written
here: the running statistics and the normaliser's running return, the batch filter's mean ρ' (joint and per
action dimension) and its decision, one minibatch's loss, aux values and gradient (equal to those of the
minibatch with the invalid rows removed), GePPO's total variation, and Trainer.pre_update on a hand-built ring
buffer whose invalid rows each follow an episode end (they feed no valid row; V-trace, explained variance,
mean ρ' and the filter over the valid rows; samples.valid; valid all True gives what no valid field gives)."""
from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.config import Hyperparams, TrainConfig
from gedisc_jax.core.adaptation import TotalVariationLR
from gedisc_jax.core.batch_filter import BATCH_FILTERS, mean_rho_prime, no_batch_filter
from gedisc_jax.core.buffer import add_batch, init_buffer
from gedisc_jax.core.networks import make_networks
from gedisc_jax.core.normalization import Normalizer, RunningMeanStd
from gedisc_jax.core.parts import parts_of
from gedisc_jax.core.pre_update import PreUpdate, Samples
from gedisc_jax.core.rollout import Transition
from gedisc_jax.core.train import Trainer
from gedisc_jax.core.update import minibatch_loss
from helpers import close, f32


# ---------------------------------------------------------------------------------------------
# 1. Running statistics and the normaliser

def _np_merge(mean, var, count, rows):
    """float64 parallel-variance (Chan et al.) merge of ``rows`` into (mean, var, count); no rows: unchanged."""
    rows = np.asarray(rows, np.float64)
    if rows.shape[0] == 0:
        return mean, var, count
    bm, bv, bc = rows.mean(0), rows.var(0), rows.shape[0]
    delta = bm - mean
    tot = count + bc
    return mean + delta * bc / tot, (var * count + bv * bc + delta ** 2 * count * bc / tot) / tot, tot


@pytest.mark.parametrize("shape", [(3,), ()])
def test_running_mean_std_update_merges_only_the_valid_rows(shape):
    rng = np.random.default_rng(20)
    B = 6
    start = (f32(np.full(shape, 1.5)), f32(np.full(shape, 2.0)), 7.0)
    rms = RunningMeanStd(*(jnp.asarray(x, jnp.float32) for x in start))
    mean, var, count = (np.asarray(x, np.float64) for x in start)
    update = jax.jit(lambda r, b, v: r.update(b, v))
    masks = [[True, False, True, True, False, False], [False] * B, [True] * B,
             [False, False, False, False, True, False]]
    for valid in map(np.array, masks):
        batch = f32(rng.normal(-1.0, 2.0, (B,) + shape))
        batch[~valid] = 1e3  # an invalid row counted anywhere moves mean and var by far more than the tolerance
        before = rms
        rms = update(rms, jnp.asarray(batch), jnp.asarray(valid))
        mean, var, count = _np_merge(mean, var, count, batch[valid])
        close(rms.count, count, rtol=1e-6)
        close(rms.mean, mean, rtol=1e-5, atol=1e-6)
        close(rms.var, var, rtol=1e-5, atol=1e-6)
        if not valid.any():  # nothing valid: mean and count exactly as they were; var = var·count/count (≤ 1 ulp)
            np.testing.assert_array_equal(np.asarray(rms.mean), np.asarray(before.mean))
            np.testing.assert_array_equal(np.asarray(rms.count), np.asarray(before.count))
            np.testing.assert_allclose(np.asarray(rms.var), np.asarray(before.var), rtol=2e-7, atol=0)
    assert count == 7.0 + 3 + 6 + 1
    # valid all True is the unmasked update
    batch = f32(rng.normal(size=(B,) + shape))
    for a, b in zip(jax.tree_util.tree_leaves(update(rms, jnp.asarray(batch), jnp.ones(B, bool))),
                    jax.tree_util.tree_leaves(rms.update(jnp.asarray(batch)))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


def test_normalizer_observe_leaves_invalid_envs_alone():
    """Invalid envs keep their running return and feed neither statistic; the others update as γ·R + r, the
    return stats see that before it is zeroed at done. The invalid steps carry rewards and follow no episode
    end here (unlike the engine's, whose reward is 0 after an end, where R is already 0), so a running return
    updated at an invalid step would show."""
    rng = np.random.default_rng(21)
    E, D, steps, gamma = 4, 2, 10, 0.9
    obs = f32(rng.normal(size=(steps, E, D)))
    rew = f32(rng.uniform(0.5, 2.0, (steps, E)))
    valid = rng.random((steps, E)) > 0.35
    valid[3] = False  # a step with no valid env: nothing moves
    done = (rng.random((steps, E)) < 0.25) & valid
    obs[~valid] = 50.0
    norm = Normalizer.create(D, E)
    observe = jax.jit(lambda n, o, r, d, v: n.observe(o, r, d, gamma, v))
    ret = np.zeros(E)
    om, ov, oc = np.zeros(D), np.ones(D), 1e-4
    rm, rv, rc = 0.0, 1.0, 1e-4
    for t in range(steps):
        norm = observe(norm, jnp.asarray(obs[t]), jnp.asarray(rew[t]), jnp.asarray(done[t]), jnp.asarray(valid[t]))
        for e in range(E):
            if valid[t, e]:
                ret[e] = gamma * ret[e] + float(rew[t, e])
        om, ov, oc = _np_merge(om, ov, oc, obs[t][valid[t]])
        rm, rv, rc = _np_merge(rm, rv, rc, ret[valid[t]])
        ret[done[t]] = 0.0
        close(norm.running_return, ret, rtol=1e-5, atol=1e-6)
    close(norm.obs_rms.mean, om, atol=1e-6)
    close(norm.obs_rms.var, ov, atol=1e-6)
    close(norm.obs_rms.count, oc)
    close(norm.ret_rms.mean, rm, atol=1e-6)
    close(norm.ret_rms.var, rv, atol=1e-6)
    close(norm.ret_rms.count, rc)
    assert oc == 1e-4 + valid.sum() and done.any() and (ret > 0).any()


# ---------------------------------------------------------------------------------------------
# 2. The batch filter

def _np_mean_rho_prime(log_rho, row_valid):
    """Per slot: the mean of |ρ − 1| + 1 over the valid (t, e) rows and, per dimension, all their dims."""
    out = []
    for s in range(log_rho.shape[0]):
        vals = [abs(np.exp(float(x)) - 1.0) + 1.0
                for t in range(log_rho.shape[1]) for e in range(log_rho.shape[2]) if row_valid[s, t, e]
                for x in np.ravel(log_rho[s, t, e])]
        out.append(sum(vals) / len(vals))
    return np.array(out)


def test_mean_rho_prime_over_valid_rows_joint_and_per_dim():
    rng = np.random.default_rng(22)
    M, T, E, D = 4, 5, 3, 2
    row_valid = rng.random((M, T, E)) > 0.3
    row_valid[:, 0, 0] = True
    joint = f32(rng.normal(0.0, 0.4, (M, T, E)))
    per_dim = f32(rng.normal(0.0, 0.3, (M, T, E, D)))
    joint[~row_valid] = 2.5  # ρ' ≈ 11 on every invalid row
    per_dim[~row_valid] = 2.0
    for x in (joint, per_dim):
        got = np.asarray(mean_rho_prime(jnp.asarray(x), jnp.asarray(row_valid)))
        close(got, _np_mean_rho_prime(x, row_valid), rtol=1e-5)
        # the unmasked mean (row_valid None) is over every row, and here far from the masked one
        close(mean_rho_prime(jnp.asarray(x)), _np_mean_rho_prime(x, np.ones_like(row_valid)), rtol=1e-5)
        assert np.all(np.abs(np.asarray(mean_rho_prime(jnp.asarray(x))) - got) > 0.05)


def test_batch_filter_decisions_follow_the_valid_rows():
    """Slots built so that the invalid rows' ρ' would flip the decision: slot 0's valid rows pass and its
    invalid rows (log ρ = 3) would sink it; slot 1's valid rows fail and its invalid rows, half of them, at
    ρ' = 1 (log ρ = 0, as pre_update's centre leaves them) would carry it; slot 2 passes either way; the newest
    slot 3 fails and is kept."""
    M, T, E, D, eps_b = 4, 4, 2, 2, 0.3
    row_valid = np.ones((M, T, E), bool)
    row_valid[0, 1, 0] = row_valid[0, 3, 1] = False
    row_valid[1, :2] = False  # half of slot 1
    row_valid[3, 2, 1] = False
    log_rho = np.zeros((M, T, E), np.float32)
    log_rho[0] = np.log(1.1)
    log_rho[0][~row_valid[0]] = 3.0
    log_rho[1] = np.log(1.5)
    log_rho[1][~row_valid[1]] = 0.0
    log_rho[2] = np.log(0.9)
    log_rho[3] = np.log(2.0)
    slot_valid = jnp.ones(M, bool)
    m_valid = _np_mean_rho_prime(log_rho, row_valid)
    m_all = _np_mean_rho_prime(log_rho, np.ones_like(row_valid))
    want = np.array([m <= 1 + eps_b for m in m_valid])
    want[-1] = True
    assert list(want) == [True, False, True, True]
    assert [m <= 1 + eps_b for m in m_all[:3]] == [False, True, True]  # the invalid rows would flip slots 0, 1
    inc, m = BATCH_FILTERS["joint"].select(jnp.asarray(log_rho), slot_valid, eps_b, True, jnp.asarray(row_valid))
    close(m, m_valid, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(inc), want)
    # DISC's per-dimension filter: the same ratios on both dimensions, one dimension of slot 1's valid rows
    # moved so that its mean over rows and dims stays above the threshold
    log_rho_dim = np.repeat(log_rho[..., None], D, axis=-1)
    log_rho_dim[1][row_valid[1], 1] = np.log(1.4)
    inc, m = BATCH_FILTERS["per_dim"].select(jnp.asarray(log_rho_dim), slot_valid, eps_b, True, jnp.asarray(row_valid))
    m_dim = _np_mean_rho_prime(log_rho_dim, row_valid)
    close(m, m_dim, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(inc), [m_dim[0] <= 1 + eps_b, m_dim[1] <= 1 + eps_b, True, True])
    np.testing.assert_array_equal(np.asarray(inc), want)
    # no filter keeps every valid slot and reports the masked mean
    inc, m = no_batch_filter(jnp.asarray(log_rho), slot_valid, eps_b, True, jnp.asarray(row_valid))
    close(m, m_valid, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(inc), [True] * M)


# ---------------------------------------------------------------------------------------------
# 3. One minibatch's loss, and GePPO's total variation

B, OBS, ACT, N_ACTIONS = 24, 3, 2, 3
INVALID_ROWS = [1, 4, 9, 13, 18, 22]  # some in the newest batch's half (J_IS), 13 also masked as padding
PADDING_ROWS = [6, 13, 20]

LOSS_CASES = {  # TrainConfig overrides, Hyperparams overrides, discrete
    "gedisc": (dict(), dict(eps1=0.2, eps2=0.5), False),
    "disc": (dict(objective="disc"), dict(eps1=0.2), False),
    "geppo_weighted": (dict(adv_norm="weighted", sample_weights="age"), dict(eps1=0.1, eps2=np.inf), False),
    "discrete": (dict(), dict(eps1=0.2, eps2=0.5), True),
}


def _loss_samples(rng, networks, params, discrete, weight):
    obs = f32(rng.normal(size=(B, OBS)))
    if discrete:
        action = rng.integers(0, N_ACTIONS, B).astype(np.int32)
    else:
        action = f32(rng.normal(size=(B, ACT)))
    _, per_dim = networks.log_prob(networks.policy(params, jnp.asarray(obs)), jnp.asarray(action))
    behaviour_per_dim = f32(np.asarray(per_dim) + rng.normal(0.0, 0.25, np.shape(per_dim)))
    s = dict(obs=obs, action=action, behaviour_log_prob=behaviour_per_dim.sum(-1),
             log_rho=f32(rng.normal(0.0, 0.3, B)), advantage=f32(rng.normal(0.5, 1.0, B)),
             target=f32(rng.normal(size=B)), old_value=f32(rng.normal(size=B)),
             on_policy=f32(np.arange(B) >= B // 2), behaviour_log_prob_per_dim=behaviour_per_dim,
             weight=f32(rng.uniform(0.5, 1.5, B)) if weight else None)
    # the invalid rows: what an engine's reset step might hold, far from the rest
    bad = np.array(INVALID_ROWS)
    s["obs"][bad] *= 6.0
    s["behaviour_log_prob"][bad] -= 8.0  # ratio e^8 ≫ any valid row's: max IS weight and J_IS would show it
    s["behaviour_log_prob_per_dim"][bad] -= 4.0
    s["advantage"][bad] = 40.0
    s["target"][bad] = -30.0
    s["log_rho"][bad] = 0.0
    valid = np.ones(B, np.float32)
    valid[bad] = 0.0
    return s, valid


@pytest.mark.parametrize("case", list(LOSS_CASES))
def test_minibatch_loss_with_invalid_rows_equals_the_minibatch_without_them(case):
    cfg_kw, hp_kw, discrete = LOSS_CASES[case]
    cfg = TrainConfig(**cfg_kw)
    parts = parts_of(cfg)
    hp = Hyperparams(**{**dict(value_clip=0.2, ent_coef=0.01, vf_coef=0.5), **hp_kw}).as_arrays()
    networks = make_networks(N_ACTIONS if discrete else ACT, (8,), discrete)
    params = networks.init(jax.random.PRNGKey(3), OBS)
    params = jax.tree_util.tree_map(lambda p: p + 0.2 * jnp.sign(p + 1e-3), params)
    rng = np.random.default_rng(23)
    s, valid = _loss_samples(rng, networks, params, discrete, weight=cfg.sample_weights == "age")
    if not parts.objective.per_dim:
        s["behaviour_log_prob_per_dim"] = None
    mask = np.ones(B, np.float32)
    mask[PADDING_ROWS] = 0.0
    keep = valid > 0

    def samples(rows, valid_field):
        return Samples(**{k: None if v is None else jnp.asarray(v[rows]) for k, v in s.items()},
                       valid=None if valid_field is None else jnp.asarray(valid_field))

    fn = jax.jit(jax.value_and_grad(
        lambda p, mb, m: minibatch_loss(p, networks, mb, m, hp, jnp.float32(0.7), True, parts.objective,
                                        parts.adv_norm), has_aux=True))
    (loss, aux), grad = fn(params, samples(slice(None), valid), jnp.asarray(mask))
    (want_loss, want_aux), want_grad = fn(params, samples(keep, None), jnp.asarray(mask[keep]))
    keys = ("policy_loss", "value_loss", "j_is", "entropy", "inner_clip_frac", "outer_clip_frac", "approx_kl",
            "max_is_weight", "min_is_weight")
    assert set(keys) <= set(aux)
    close(loss, want_loss, rtol=1e-5, atol=1e-6)
    for k in keys:
        close(aux[k], want_aux[k], rtol=1e-5, atol=1e-6)
    jax.tree_util.tree_map(lambda a, b: close(a, b, rtol=1e-4, atol=1e-6), grad, want_grad)
    # the case can fail: the same minibatch with its invalid rows counted (valid all 1) differs in each term
    # (the Gaussian entropy does not depend on obs, so it cannot show it; the categorical one does)
    (loss_all, aux_all), grad_all = fn(params, samples(slice(None), np.ones(B, np.float32)), jnp.asarray(mask))
    assert abs(float(loss_all) - float(want_loss)) > 1e-2
    differing = {"policy_loss", "value_loss", "j_is", "approx_kl", "max_is_weight"}
    differing |= {"entropy"} if discrete else set()
    for k in differing:
        assert abs(float(aux_all[k]) - float(want_aux[k])) > 1e-3 * max(1.0, abs(float(want_aux[k]))), k
    assert float(want_aux["max_is_weight"]) < 20.0 < float(aux_all["max_is_weight"])
    assert 0 < float(want_aux["inner_clip_frac"]) < 1
    diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
               for a, b in zip(jax.tree_util.tree_leaves(grad_all), jax.tree_util.tree_leaves(want_grad)))
    assert diff > 1e-3


def test_total_variation_lr_rule_over_valid_rows_of_used_slots():
    """GePPO's TV after the epochs: ½ mean(w·|π_θ/μ − ρ_k|) over the rows of the included slots that are
    transitions, the Gaussian log-probs written here."""
    M, N = 3, 8
    cfg = TrainConfig(batch_size=N, num_envs=2, num_batches=M, lr_rule="tv")
    networks = make_networks(ACT, (8,))
    params = networks.init(jax.random.PRNGKey(4), OBS)
    rng = np.random.default_rng(24)
    R = M * N
    obs, action = f32(rng.normal(size=(R, OBS))), f32(rng.normal(size=(R, ACT)))
    blp = f32(rng.normal(-2.5, 0.5, R))
    log_rho = f32(rng.normal(0.0, 0.2, R))
    w = f32(rng.uniform(0.5, 1.5, R))
    valid = np.ones(R, np.float32)
    valid[[2, 9, 10, 21]] = 0.0
    blp[valid == 0] = -15.0  # |ρ_θ − ρ_k| ~ e^12 on the invalid rows
    included = np.array([True, False, True])
    z = jnp.zeros(R)
    samples = Samples(obs=jnp.asarray(obs), action=jnp.asarray(action), behaviour_log_prob=jnp.asarray(blp),
                      log_rho=jnp.asarray(log_rho), advantage=z, target=z, old_value=z, on_policy=z,
                      weight=jnp.asarray(w), valid=jnp.asarray(valid))
    pre = PreUpdate(samples, jnp.asarray(included), jnp.ones(M), jnp.ones(M, bool), jnp.float32(0.0))
    hp = Hyperparams(eps1=0.1, value_clip=0.2).as_arrays()
    lr, metrics = jax.jit(lambda p, pr: TotalVariationLR.after_update(jnp.float32(3e-4), p, networks, pr, hp, cfg))(
        params, pre)
    mean, log_std = (np.asarray(x, np.float64) for x in networks.policy(params, jnp.asarray(obs)))
    logp = (-0.5 * ((action - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
    used = np.repeat(included, N) & (valid > 0)
    tv = 0.5 * np.mean((w * np.abs(np.exp(logp - blp) - np.exp(log_rho)))[used])
    close(metrics["total_variation"], tv, rtol=1e-5)
    assert 0.0 < tv < 10.0
    # the lr rule on it: ÷ 1.03 above ε₁/2, × 1.03 below ε₁/4
    close(lr, 3e-4 / 1.03 if tv > 0.05 else 3e-4 * 1.03 if tv < 0.025 else 3e-4, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# 4. Trainer.pre_update on a hand-built ring buffer with invalid rows

M, T, E = 3, 4, 2
GAMMA, LAM = 0.9, 0.8
OBS_MEAN = np.array([0.5, -1.0, 2.0], np.float32)
OBS_VAR = np.array([4.0, 0.25, 9.0], np.float32)
RET_VAR = np.float32(2.25)
# (batch, t, env) in global time. Each invalid row is the step right after an episode end (the engine's
# next-step reset), one of them across a slot boundary; the termination at (1, 1, 0) is a life loss (no reset
# step after it), the one at (3, 3, 0) is the newest row.
TERMINATIONS = {(0, 1, 0), (1, 1, 0), (2, 2, 0), (3, 3, 0)}
TRUNCATIONS = {(0, 2, 1), (1, 3, 1), (3, 1, 1)}
INVALID = {(0, 2, 0), (0, 3, 1), (2, 0, 1), (2, 3, 0), (3, 2, 1)}


def _flags(b, events):
    x = np.zeros((T, E), bool)
    for (bb, t, e) in events:
        x[t, e] |= bb == b
    return x


def _batch(rng, b):
    per_dim = f32(rng.normal(-1.5, 0.4, (T, E, ACT)))
    return dict(obs=f32(rng.normal(size=(T, E, OBS)) * 2.0), next_obs=f32(rng.normal(size=(T, E, OBS)) * 2.0),
                action=f32(rng.normal(size=(T, E, ACT))), reward=f32(rng.uniform(-1.0, 2.0, (T, E))),
                termination=_flags(b, TERMINATIONS), truncation=_flags(b, TRUNCATIONS),
                behaviour_log_prob=per_dim.sum(-1), behaviour_log_prob_per_dim=per_dim,
                valid=~_flags(b, INVALID))


def _buffer(batches, with_valid=True):
    buf = None
    for d in batches:
        zeros = jnp.zeros((T, E, ACT))
        tr = Transition(**{k: jnp.asarray(v) for k, v in d.items() if k != "valid"}, behaviour_params=(zeros, zeros),
                        valid=jnp.asarray(d["valid"]) if with_valid else None)
        buf = init_buffer(tr, M) if buf is None else buf
        buf = add_batch(buf, tr)
    return buf


def _reference(trainer, params, kept, truncation, per_dim, eps_b):
    """NumPy over the time-ordered rows of the written slots, the invalid rows absent: no log ρ, no trace into
    them, left out of mean ρ' and the explained variance."""
    d = {k: np.concatenate([b[k] for b in kept], axis=0) for k in kept[0]}
    V = d["valid"]
    norm = lambda o: np.clip((o - OBS_MEAN) / np.sqrt(OBS_VAR + 1e-8), -10, 10)
    obs, next_obs = norm(d["obs"]), norm(d["next_obs"])
    (mean, log_std), v = trainer.networks.policy_and_value(params, jnp.asarray(obs))
    mean, log_std, v = (np.asarray(x, np.float64) for x in (mean, log_std, v))
    v_next = np.asarray(trainer.networks.value(params, jnp.asarray(next_obs)), np.float64)
    logp_dim = -0.5 * ((d["action"] - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    log_rho = np.where(V, logp_dim.sum(-1) - d["behaviour_log_prob"], 0.0)
    log_rho_dim = np.where(V[..., None], logp_dim - d["behaviour_log_prob_per_dim"], 0.0)
    r = np.clip(d["reward"] / np.sqrt(RET_VAR + 1e-8), -10, 10)
    rows = r.shape[0]
    adv, tgt = np.full((rows, E), np.nan), np.full((rows, E), np.nan)
    for e in range(E):
        for t in reversed(range(rows)):
            if not V[t, e]:
                continue
            term = d["termination"][t, e] or (truncation == "terminal" and d["truncation"][t, e])
            done = d["termination"][t, e] or d["truncation"][t, e]
            delta = r[t, e] + GAMMA * (0.0 if term else v_next[t, e]) - v[t, e]
            follows = t + 1 < rows and V[t + 1, e] and not done
            a = delta + (GAMMA * LAM * min(1.0, np.exp(log_rho[t + 1, e])) * adv[t + 1, e] if follows else 0.0)
            adv[t, e] = a
            tgt[t, e] = v[t, e] + min(1.0, np.exp(log_rho[t, e])) * a
    x = log_rho_dim if per_dim else log_rho
    n = len(kept)
    m_valid = _np_mean_rho_prime(x.reshape((n, T) + x.shape[1:]), V.reshape(n, T, E))
    m_all = _np_mean_rho_prime(x.reshape((n, T) + x.shape[1:]), np.ones((n, T, E), bool))
    inc = m_valid <= 1.0 + eps_b
    inc[-1] = True
    ev = 1.0 - np.var(tgt[V] - v[V]) / np.var(tgt[V])
    return dict(obs=obs, log_rho=log_rho, adv=adv, tgt=tgt, v=v, m=m_valid, m_all=m_all, inc=inc, ev=ev, valid=V)


PRE_CASES = {  # batches written, truncation, batch filter
    # 4 batches into 3 slots (time order: slots 1, 2, 0), GeDISC's joint filter, bootstrap at time limits
    "wrapped_joint": (4, "bootstrap", "joint"),
    # 2 of 3 slots written (the oldest invalid), DISC's per-dimension filter, a time limit ends the return
    "partial_per_dim": (2, "terminal", "per_dim"),
}


def _setup(case):
    n_added, truncation, batch_filter = PRE_CASES[case]
    per_dim = batch_filter == "per_dim"
    cfg = TrainConfig(num_envs=E, batch_size=T * E, num_batches=M, hidden=(8,), truncation=truncation,
                      center="behaviour", batch_filter=batch_filter, objective="disc" if per_dim else "clip")
    trainer = Trainer(cfg, env=types.SimpleNamespace(action_size=ACT, discrete=False, obs_shape=(OBS,)))
    params = trainer.networks.init(jax.random.PRNGKey(0), (OBS,))
    params = jax.tree_util.tree_map(lambda p: p + 0.3 * jnp.sign(p + 1e-3), params)
    rng = np.random.default_rng(25)
    batches = [_batch(rng, b) for b in range(n_added)]
    normalizer = Normalizer(RunningMeanStd(jnp.asarray(OBS_MEAN), jnp.asarray(OBS_VAR), jnp.asarray(10.0)),
                            RunningMeanStd(jnp.zeros(()), jnp.asarray(RET_VAR), jnp.asarray(10.0)), jnp.zeros(E))
    return trainer, params, batches, normalizer, truncation, per_dim


@pytest.mark.parametrize("case", list(PRE_CASES))
def test_pre_update_masks_the_invalid_rows(case):
    trainer, params, batches, normalizer, truncation, per_dim = _setup(case)
    kept = batches[-M:]
    n_invalid_slots = M - len(kept)
    # the construction: each invalid row directly follows an episode end in its env, and carries no flags
    d = {k: np.concatenate([b[k] for b in batches]) for k in ("termination", "truncation", "valid")}
    for t, e in zip(*np.nonzero(~d["valid"])):
        assert t > 0 and (d["termination"][t - 1, e] or d["truncation"][t - 1, e])
        assert not (d["termination"][t, e] or d["truncation"][t, e])
    # ε_b halfway between the masked and the unmasked mean ρ' of the old slot with the most invalid rows:
    # the masked filter drops it, a filter over every row would keep it
    ref = _reference(trainer, params, kept, truncation, per_dim, 0.0)
    s_old = int(np.argmax((~ref["valid"]).reshape(len(kept), -1)[:-1].sum(1)))
    assert ref["m_all"][s_old] < ref["m"][s_old]
    eps_b = float(ref["m"][s_old] + ref["m_all"][s_old]) / 2 - 1.0
    ref = _reference(trainer, params, kept, truncation, per_dim, eps_b)
    assert not ref["inc"][s_old]
    hp = Hyperparams(gamma=GAMMA, lam=LAM, eps_b=eps_b, value_clip=0.2).as_arrays()
    pre_update = jax.jit(trainer.pre_update)
    pre = pre_update(params, normalizer, _buffer(batches), hp)
    s = pre.samples
    lo = n_invalid_slots * T * E
    shape = lambda x: np.asarray(x)[lo:].reshape(len(kept) * T, E, *np.asarray(x).shape[1:])
    V = ref["valid"]
    np.testing.assert_array_equal(np.asarray(pre.slot_valid), [False] * n_invalid_slots + [True] * len(kept))
    # (d) samples.valid: the time-ordered rows' valid as float (a never-written slot's rows are 0)
    want_valid = np.concatenate([np.zeros(lo, np.float32), V.reshape(-1).astype(np.float32)])
    assert s.valid.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(s.valid), want_valid)
    # the valid rows against the loop; log ρ exactly 0 on the invalid rows (the centre's row mask)
    tol = dict(rtol=2e-5, atol=2e-5)
    close(shape(s.obs), ref["obs"], **tol)
    close(shape(s.old_value), ref["v"], **tol)
    close(shape(s.log_rho), ref["log_rho"], **tol)
    np.testing.assert_array_equal(shape(s.log_rho)[~V], 0.0)
    close(shape(s.advantage)[V], ref["adv"][V], rtol=1e-4, atol=1e-4)
    close(shape(s.target)[V], ref["tgt"][V], rtol=1e-4, atol=1e-4)
    # (c) mean ρ' per slot over its valid rows, and the filter's decision on it
    close(np.asarray(pre.rho_prime)[n_invalid_slots:], ref["m"], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(pre.included), [False] * n_invalid_slots + list(ref["inc"]))
    # (b) explained variance over the valid rows of the valid slots
    close(pre.explained_variance, ref["ev"], rtol=1e-4, atol=1e-5)
    # ... which the invalid rows (the code's own numbers on them) would move
    tgt_all, v_all = shape(s.target), shape(s.old_value)
    ev_all = 1.0 - np.var(tgt_all - v_all) / np.var(tgt_all)
    assert abs(ev_all - ref["ev"]) > 1e-2, (ev_all, ref["ev"])
    # (a) the invalid rows feed no valid row: other obs, next obs, rewards, actions and behaviour log-probs on
    # them leave every valid row's numbers, mean ρ', the filter and the explained variance bit for bit as they were
    rng = np.random.default_rng(26)
    other = []
    for b in batches:
        b = {k: v.copy() for k, v in b.items()}
        bad = ~b["valid"]
        for k in ("obs", "next_obs", "action", "reward", "behaviour_log_prob", "behaviour_log_prob_per_dim"):
            b[k][bad] = f32(rng.normal(3.0, 4.0, b[k][bad].shape))
        other.append(b)
    pre2 = pre_update(params, normalizer, _buffer(other), hp)
    rows = np.asarray(s.valid) > 0
    for k in ("advantage", "target", "log_rho", "old_value", "obs", "weight"):
        a, b = getattr(s, k), getattr(pre2.samples, k)
        if a is not None:
            np.testing.assert_array_equal(np.asarray(a)[rows], np.asarray(b)[rows], err_msg=k)
    assert np.abs(np.asarray(pre2.samples.obs)[~rows & (np.arange(len(rows)) >= lo)]
                  - np.asarray(s.obs)[~rows & (np.arange(len(rows)) >= lo)]).max() > 0.5  # they did change
    np.testing.assert_array_equal(np.asarray(pre2.rho_prime), np.asarray(pre.rho_prime))
    np.testing.assert_array_equal(np.asarray(pre2.included), np.asarray(pre.included))
    np.testing.assert_array_equal(np.asarray(pre2.explained_variance), np.asarray(pre.explained_variance))


@pytest.mark.parametrize("case", list(PRE_CASES))
def test_pre_update_with_valid_all_true_equals_no_valid_field(case):
    """A buffer with valid all True gives what the same buffer without a valid field (every adapter but
    atari_engine=ffi) gives: every sample field but valid and the filter bit for bit (log ρ, V-trace and the explained
    variance mask are the same arrays either way); mean ρ' to 1e-6 relative, as the masked mean
    Σ w·ρ' / Σ w over all-ones w and the plain mean may round differently in the last place. Samples.valid is
    None without the field, and with it 1 on the written slots' rows (0 on a never-written slot's, whose mean ρ'
    is then 0 instead of 1: not compared)."""
    trainer, params, batches, normalizer, truncation, per_dim = _setup(case)
    batches = [dict(b, valid=np.ones((T, E), bool)) for b in batches]
    pre_update = jax.jit(trainer.pre_update)
    hp = Hyperparams(gamma=GAMMA, lam=LAM, eps_b=0.0, value_clip=0.2).as_arrays()
    # ε_b between the two old slots' mean ρ' (wrapped), just above the one old slot's (partial)
    first = pre_update(params, normalizer, _buffer(batches, True), hp)
    m = np.sort(np.asarray(first.rho_prime)[M - len(batches[-M:]):-1])
    hp = hp.replace(eps_b=jnp.float32((m[0] + m[-1]) / 2 - 1.0 if len(m) > 1 else m[0] - 1.0 + 1e-3))
    with_valid = pre_update(params, normalizer, _buffer(batches, True), hp)
    without = jax.jit(trainer.pre_update)(params, normalizer, _buffer(batches, False), hp)
    assert without.samples.valid is None
    lo = (M - len(batches[-M:])) * T * E  # a never-written slot's rows hold the buffer's zeros: valid 0
    np.testing.assert_array_equal(np.asarray(with_valid.samples.valid), (np.arange(M * T * E) >= lo).astype(np.float32))
    for a, b in zip(jax.tree_util.tree_leaves(with_valid.samples.replace(valid=None)),
                    jax.tree_util.tree_leaves(without.samples)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(with_valid.included), np.asarray(without.included))
    np.testing.assert_array_equal(np.asarray(with_valid.explained_variance), np.asarray(without.explained_variance))
    n_unwritten = M - len(batches[-M:])
    np.testing.assert_allclose(np.asarray(with_valid.rho_prime)[n_unwritten:],
                               np.asarray(without.rho_prime)[n_unwritten:], rtol=1e-6, atol=0)
    # a never-written slot has no valid row: its mean ρ' is 0 (Σ w = 0, the max(Σ w, 1) guard), not 1; nothing
    # reads it, as the slot is never included and the logged mean ρ' is weighted by included
    np.testing.assert_array_equal(np.asarray(with_valid.rho_prime)[:n_unwritten], 0.0)
    assert not np.asarray(with_valid.included)[:n_unwritten].any()
