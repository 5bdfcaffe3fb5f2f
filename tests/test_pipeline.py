"""The stages that join the pure functions: Trainer.pre_update on a hand-built ring buffer, against an
independent NumPy loop over the time-ordered valid rows written here (normalisation, Gaussian log-probs,
V-trace across slot boundaries, truncation modes, batch filter, age weights, explained variance)."""
from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.core.buffer import add_batch, init_buffer
from gedisc_jax.config import Hyperparams, TrainConfig
from gedisc_jax.core.normalization import Normalizer, RunningMeanStd
from gedisc_jax.core.rollout import Transition
from gedisc_jax.core.train import Trainer

M, T, E, OBS, ACT = 3, 4, 2, 3, 2
GAMMA, LAM = 0.9, 0.8
OBS_MEAN = np.array([0.5, -1.0, 2.0], np.float32)
OBS_VAR = np.array([4.0, 0.25, 9.0], np.float32)
RET_VAR = np.float32(2.25)  # rewards are divided by 1.5
# episode ends in global time (batch b, step t), per env; none at t = T−1 except one, so that most
# episodes run across slot boundaries
TERMINATIONS = {(1, 1, 0), (2, 3, 1), (3, 2, 1)}  # (batch, t, env)
TRUNCATIONS = {(0, 2, 1), (2, 2, 0), (3, 0, 0)}


def _batch(rng, b, networks, params):
    obs = rng.normal(size=(T, E, OBS)).astype(np.float32) * 2.0
    next_obs = rng.normal(size=(T, E, OBS)).astype(np.float32) * 2.0
    action = rng.normal(size=(T, E, ACT)).astype(np.float32)
    reward = rng.uniform(-1.0, 2.0, (T, E)).astype(np.float32)
    term = np.zeros((T, E), bool)
    trunc = np.zeros((T, E), bool)
    for (bb, t, e) in TERMINATIONS:
        term[t, e] |= bb == b
    for (bb, t, e) in TRUNCATIONS:
        trunc[t, e] |= bb == b
    # behaviour log-probs: a perturbation of the current policy's, so log ρ takes both signs
    per_dim = rng.normal(-1.5, 0.4, (T, E, ACT)).astype(np.float32)
    return dict(obs=obs, next_obs=next_obs, action=action, reward=reward, termination=term, truncation=trunc,
                behaviour_log_prob=per_dim.sum(-1), behaviour_log_prob_per_dim=per_dim)


def _transition(d):
    zeros = jnp.zeros((T, E, ACT))
    return Transition(**{k: jnp.asarray(v) for k, v in d.items()}, behaviour_params=(zeros, zeros))


def _np_gauss_logp(mean, log_std, action):
    per_dim = -0.5 * ((action - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    return per_dim.sum(-1), per_dim


def _reference(trainer, params, batches, truncation, center, eps_b, policy_weights, per_dim=False,
               reward_multiplier=1.0):
    """The loop: rows of the valid batches in time order, A = 0 past the newest row."""
    d = {k: np.concatenate([b[k] for b in batches], axis=0) for k in batches[0]}
    norm = lambda o: np.clip((o - OBS_MEAN) / np.sqrt(OBS_VAR + 1e-8), -10, 10)
    obs, next_obs = norm(d["obs"]), norm(d["next_obs"])
    (mean, log_std), v = trainer.networks.policy_and_value(params, jnp.asarray(obs))
    mean, log_std, v = np.asarray(mean, np.float64), np.asarray(log_std, np.float64), np.asarray(v, np.float64)
    v_next = np.asarray(trainer.networks.value(params, jnp.asarray(next_obs)), np.float64)
    logp, logp_dim = _np_gauss_logp(mean, log_std, d["action"].astype(np.float64))
    if center == "behaviour":
        log_rho = logp - d["behaviour_log_prob"]
        log_rho_dim = logp_dim - d["behaviour_log_prob_per_dim"]
    else:
        log_rho, log_rho_dim = np.zeros_like(logp), np.zeros_like(logp_dim)
    r = reward_multiplier * np.clip(d["reward"] / np.sqrt(RET_VAR + 1e-8), -10, 10)
    rows = r.shape[0]
    adv = np.zeros((rows, E))
    tgt = np.zeros((rows, E))
    for e in range(E):
        a_next = 0.0
        for t in reversed(range(rows)):
            term = d["termination"][t, e] or (truncation == "terminal" and d["truncation"][t, e])
            done = d["termination"][t, e] or d["truncation"][t, e]
            delta = r[t, e] + GAMMA * (0.0 if term else v_next[t, e]) - v[t, e]
            c_next = min(1.0, np.exp(log_rho[t + 1, e])) if t + 1 < rows else 0.0
            a = delta + (0.0 if done else GAMMA * LAM * c_next * a_next)
            adv[t, e] = a
            tgt[t, e] = v[t, e] + min(1.0, np.exp(log_rho[t, e])) * a
            a_next = a
    # batch filter (joint): mean over the slot of |ρ − 1| + 1, the newest always kept
    n = len(batches)
    x = log_rho_dim if per_dim else log_rho  # DISC: per-dimension ratios [rows, E, D]
    m = [np.mean(np.abs(np.exp(x[i * T:(i + 1) * T]) - 1.0) + 1.0) for i in range(n)]
    inc = [x <= 1.0 + eps_b for x in m]
    inc[-1] = True
    w = np.asarray(policy_weights[M - n:], np.float64)
    w = w / w.sum() * n
    resid = tgt - v
    ev = 1.0 - resid.var() / tgt.var()
    return dict(obs=obs, log_rho=log_rho, adv=adv, tgt=tgt, v=v, m=np.array(m), inc=np.array(inc), w=w, ev=ev)


CASES = {
    # 2 of 3 slots written (the oldest slot invalid, zeros), bootstrap at time limits
    "partial_bootstrap": (2, "bootstrap", "behaviour", "joint"),
    # 4 batches into 3 slots (wrapped: time order is slots 1, 2, 0), a time limit ends the return
    "wrapped_terminal": (4, "terminal", "behaviour", "joint"),
    # DISC: the per-dimension filter on log ρ_k,d, 5 batches into 3 slots
    "wrapped_disc_per_dim": (5, "bootstrap", "behaviour", "per_dim"),
    # PPO: centre 1, no V-trace (c = 1)
    "wrapped_ppo": (4, "bootstrap", "one", "joint"),
    # preset=fast's reward_multiplier (Brax's reward_scaling), applied after the return scaling
    "wrapped_reward_multiplier": (4, "bootstrap", "behaviour", "joint", 0.1),
}


@pytest.mark.parametrize("case", list(CASES))
def test_pre_update_matches_numpy_loop_over_time_ordered_rows(case):
    n_added, truncation, center, batch_filter, *multiplier = CASES[case]
    reward_multiplier = multiplier[0] if multiplier else 1.0
    per_dim = batch_filter == "per_dim"
    weights = (1.0, 2.0, 4.0)
    cfg = TrainConfig(num_envs=E, batch_size=T * E, num_batches=M, hidden=(8,), truncation=truncation,
                      center=center, batch_filter=batch_filter,
                      objective="disc" if per_dim else "clip", sample_weights="age", policy_weights=weights)
    env = types.SimpleNamespace(action_size=ACT, discrete=False, obs_shape=(OBS,))
    trainer = Trainer(cfg, env=env)
    params = trainer.networks.init(jax.random.PRNGKey(0), (OBS,))
    params = jax.tree_util.tree_map(lambda p: p + 0.3 * jnp.sign(p + 1e-3), params)  # non-trivial V and π
    rng = np.random.default_rng(7)
    batches = [_batch(rng, b, trainer.networks, params) for b in range(n_added)]
    buf = init_buffer(_transition(batches[0]), M)
    for b in batches:
        buf = add_batch(buf, _transition(b))
    normalizer = Normalizer(RunningMeanStd(jnp.asarray(OBS_MEAN), jnp.asarray(OBS_VAR), jnp.asarray(10.0)),
                            RunningMeanStd(jnp.zeros(()), jnp.asarray(RET_VAR), jnp.asarray(10.0)), jnp.zeros(E))
    # ε_b between the slots' mean ρ' so that the filter keeps some old slots and drops others
    hp = Hyperparams(gamma=GAMMA, lam=LAM, eps_b=0.0, value_clip=0.2, reward_multiplier=reward_multiplier).as_arrays()
    kept = batches[-M:]
    ref0 = _reference(trainer, params, kept, truncation, center, 0.0, weights, per_dim, reward_multiplier)
    eps_b = float(np.median(ref0["m"][:-1])) - 1.0 if center == "behaviour" else 0.0
    hp = hp.replace(eps_b=jnp.float32(eps_b))
    ref = _reference(trainer, params, kept, truncation, center, eps_b, weights, per_dim, reward_multiplier)
    pre = jax.jit(trainer.pre_update)(params, normalizer, buf, hp)
    s = pre.samples
    n_invalid = M - len(kept)
    np.testing.assert_array_equal(np.asarray(pre.slot_valid), [False] * n_invalid + [True] * len(kept))
    lo = n_invalid * T * E  # first valid sample (rows are time-major, envs inside)
    shape = lambda x: np.asarray(x)[lo:].reshape(len(kept) * T, E, *np.asarray(x).shape[1:])
    tol = dict(rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(shape(s.obs), ref["obs"], **tol)
    np.testing.assert_allclose(shape(s.log_rho), ref["log_rho"], **tol)
    np.testing.assert_allclose(shape(s.old_value), ref["v"], **tol)
    np.testing.assert_allclose(shape(s.advantage), ref["adv"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(shape(s.target), ref["tgt"], rtol=1e-4, atol=1e-4)
    # the stored behaviour log-probs and actions pass through unchanged, in time order
    np.testing.assert_array_equal(shape(s.behaviour_log_prob),
                                  np.concatenate([b["behaviour_log_prob"] for b in kept]))
    np.testing.assert_array_equal(shape(s.action), np.concatenate([b["action"] for b in kept]))
    if per_dim:  # DISC's behaviour log-probs per dimension travel with the samples
        np.testing.assert_array_equal(shape(s.behaviour_log_prob_per_dim),
                                      np.concatenate([b["behaviour_log_prob_per_dim"] for b in kept]))
    # invalid rows: log ρ exactly 0 (their zero log μ would give a huge ratio otherwise)
    np.testing.assert_array_equal(np.asarray(s.log_rho)[:lo], 0.0)
    # on-policy = the newest slot's samples, the last T·E
    want_on = np.zeros(M * T * E)
    want_on[-T * E:] = 1.0
    np.testing.assert_array_equal(np.asarray(s.on_policy), want_on)
    # batch filter and mean ρ'
    np.testing.assert_allclose(np.asarray(pre.rho_prime)[n_invalid:], ref["m"], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(pre.included), [False] * n_invalid + list(ref["inc"]))
    if center == "behaviour":
        assert 0 < ref["inc"][:-1].sum() < len(kept) - 1 or len(kept) == 2  # the filter bites
    # GePPO's age weights, oldest → newest, over the valid slots
    np.testing.assert_allclose(shape(s.weight)[::T, 0], ref["w"], rtol=1e-6)
    np.testing.assert_allclose(float(pre.explained_variance), ref["ev"], rtol=1e-4, atol=1e-5)
    # the case exercises what it claims: log ρ of both signs, traces across slot boundaries
    if center == "behaviour":
        assert (ref["log_rho"] > 0.05).any() and (ref["log_rho"] < -0.05).any()


def test_seed_keys_are_distinct_and_do_not_depend_on_the_number_of_seeds():
    from gedisc_jax.host.runner import seed_keys

    k3, k2 = np.asarray(seed_keys(5, 3)), np.asarray(seed_keys(5, 2))
    np.testing.assert_array_equal(k3[:2], k2)
    assert len({tuple(k) for k in k3}) == 3
    np.testing.assert_array_equal(k3[2], np.asarray(jax.random.fold_in(jax.random.PRNGKey(5), 2)))


def test_iteration_split_optimizer_alpha_and_discarded_warmup():
    """One Trainer.iteration on tiny CartPole with GePPO's split optimiser and the IS penalty on. The same
    compiled program runs twice: (A) the critic's lr ~ 0 and J_targ tiny: only the actor moves and α
    doubles (J_IS > 1.5·J_targ); (B) the actor's lr ~ 0 and J_targ huge: only the critic moves, α halves.
    The warm-up batch fed the normaliser and is not in the buffer."""
    from tests.helpers import CARTPOLE_TINY

    cfg = TrainConfig(**{**CARTPOLE_TINY, "hidden": (8,)}, optimizer="split", is_penalty=True, center="behaviour")
    trainer = Trainer(cfg)
    base = dict(value_clip=0.2, lr_floor=0.0, alpha_init=0.5, max_grad_norm=1e9)
    hp_a = Hyperparams(**base, lr_init=3e-3, lr_critic=1e-30, j_target=1e-12).as_arrays()
    hp_b = Hyperparams(**base, lr_init=1e-30, lr_critic=3e-3, j_target=1e9).as_arrays()
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0), hp_a)
    assert not np.asarray(state.buffer.slot_valid).any()  # the warm-up batch was discarded
    np.testing.assert_allclose(float(state.normalizer.obs_rms.count), 1e-4 + cfg.batch_size, rtol=1e-6)
    step = jax.jit(trainer.iteration)
    moved = lambda new, group: max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(
        jax.tree_util.tree_leaves(new.params[group]), jax.tree_util.tree_leaves(state.params[group])))
    new_a, m_a = step(state, hp_a)
    new_b, m_b = step(state, hp_b)
    np.testing.assert_array_equal(np.asarray(new_a.buffer.slot_valid), [True, False, False, False])
    assert int(new_a.iteration) == 1
    assert moved(new_a, "actor") > 1e-4 and moved(new_a, "critic") < 1e-20  # lr 1e-30 × Adam steps ≤ ~1
    assert moved(new_b, "critic") > 1e-4 and moved(new_b, "actor") < 1e-20
    assert float(m_a["alpha_is"]) == 0.5 and float(m_a["j_is"]) > 1e-9
    assert float(new_a.alpha) == 1.0 and float(new_b.alpha) == 0.25
