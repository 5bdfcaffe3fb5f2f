"""Staggered episode starts (``stagger_starts``): env i's first episode begins at step ⌊i·L/E⌋, so the E envs'
time limits fall on different steps; the shortened first episodes stay out of the training-episode
statistics; evaluation is unchanged; with the stagger off every array is as before (values recorded at
commit 3189852, before the stagger existed)."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax import make_train, preset
from gedisc_jax.envs.gymnax import GymnaxEnv
from gedisc_jax.envs.base import start_offsets, stagger_starts
from gedisc_jax.core.rollout import collect_rollout
from helpers import CARTPOLE_TINY

L, E, T = 12, 4, 30


def test_start_offsets_are_floor_i_L_over_E():
    np.testing.assert_array_equal(start_offsets(4, 12), [0, 3, 6, 9])
    np.testing.assert_array_equal(start_offsets(8, 20), [0, 2, 5, 7, 10, 12, 15, 17])
    big = np.asarray(start_offsets(64, 1000))
    assert big[0] == 0 and big[1] == 15 and big[63] == 984 and (np.diff(big) > 0).all()
    np.testing.assert_array_equal(start_offsets(1, 1000), [0])  # one env: the paper's single stream, unchanged


def _balanced_actions(steps, envs):
    """CartPole pushed left, right, left, …: the pole stays up for these few steps, so every episode
    ends at the time limit."""
    return jnp.broadcast_to((jnp.arange(steps) % 2)[:, None], (steps, envs)).astype(jnp.int32)


def expected_truncations(offsets, limit, steps):
    """1-based steps at which env i is truncated: L − o_i, then every L steps (a NumPy-free loop)."""
    out = []
    for o in offsets:
        t, ends = limit - o, []
        while t <= steps:
            ends.append(t)
            t += limit
        out.append(ends)
    return out


def _trunc_steps(truncation):
    tr = np.asarray(truncation)
    return [list(np.flatnonzero(tr[:, e]) + 1) for e in range(tr.shape[1])]


def _scan(env, state, actions):
    return jax.jit(lambda s, a: jax.lax.scan(env.step, s, a))(state, actions)


def test_staggered_truncation_steps_and_uncounted_first_episodes():
    env = GymnaxEnv("cartpole", L)
    state = stagger_starts(env, env.reset(jax.random.PRNGKey(0), E))
    np.testing.assert_array_equal(state.step_count, [0, 3, 6, 9])
    np.testing.assert_array_equal(state.uncounted, [False, True, True, True])
    _, res = _scan(env, state, _balanced_actions(T, E))
    assert not np.asarray(res.termination).any()
    assert _trunc_steps(res.truncation) == expected_truncations([0, 3, 6, 9], L, T) == [
        [12, 24], [9, 21], [6, 18, 30], [3, 15, 27]]
    # Table I statistics: env 0's first episode counts (12 steps × reward 1); the shortened first episodes
    # of envs 1–3 neither report a return nor count as ended; every later episode is a full one
    ended = np.asarray(res.episode_end)
    returns = np.asarray(res.finished_return)
    for e, ends in enumerate(expected_truncations([0, 3, 6, 9], L, T)):
        counted = ends if e == 0 else ends[1:]
        assert list(np.flatnonzero(ended[:, e]) + 1) == counted
        np.testing.assert_array_equal(returns[np.asarray(counted) - 1, e], 12.0)
        assert returns[:, e].sum() == 12.0 * len(counted)

    # without the stagger: every env truncates on the same steps, every episode counts
    plain = env.reset(jax.random.PRNGKey(0), E)
    assert plain.uncounted is None
    _, res = _scan(env, plain, _balanced_actions(T, E))
    assert _trunc_steps(res.truncation) == [[12, 24]] * E
    assert res.episode_end is None and float(np.asarray(res.finished_return).sum()) == 12.0 * 2 * E


def test_rollout_statistics_leave_out_the_shortened_episodes():
    """Through collect_rollout and EpisodeLog (what summary.json's train_return_* read)."""
    from gedisc_jax.core.rollout import EpisodeLog

    cfg, hp = preset("ppo", **{**CARTPOLE_TINY, "episode_length": 20})
    tr = make_train(cfg)
    params = tr.networks.init(jax.random.PRNGKey(1), tr.env.obs_shape)
    from gedisc_jax.core.normalization import Normalizer

    norm = Normalizer.create(tr.env.obs_shape, cfg.num_envs, cfg.obs_norm, cfg.reward_scale)
    state = stagger_starts(tr.env, tr.env.reset(jax.random.PRNGKey(2), cfg.num_envs))
    _, _, batch, stats = jax.jit(lambda s: collect_rollout(tr.env, tr.networks, params, s, norm,
                                                           jax.random.PRNGKey(3), cfg.num_steps, hp.gamma))(state)
    done = np.asarray(batch.termination | batch.truncation)  # [T, E]
    first_end = done.argmax(axis=0)
    # a NumPy reference: count every episode end except each staggered env's first one
    counted = done.copy()
    counted[first_end[1:], np.arange(1, cfg.num_envs)] = False
    assert done.sum() > counted.sum() > 0
    assert int(stats.finished_episodes) == counted.sum()
    np.testing.assert_array_equal(np.asarray(stats.finished), counted)
    rewards = np.asarray(batch.reward)
    ref_sum = 0.0
    for e in range(cfg.num_envs):  # episode returns by a loop over each env's steps
        ret, first = 0.0, True
        for t in range(cfg.num_steps):
            ret += rewards[t, e]
            if done[t, e]:
                if not (first and e > 0):
                    ref_sum += ret
                ret, first = 0.0, False
    assert float(stats.finished_return_sum) == pytest.approx(ref_sum)
    log = EpisodeLog.create().record(stats)
    assert int(log.count) == counted.sum() and float(log.return_sum) == pytest.approx(ref_sum)


# Recorded at commit 3189852 (before stagger_starts existed) by Trainer.init(PRNGKey(0)) of this config and two
# collect_rollout calls with the init params (keys PRNGKey(10), PRNGKey(11)): the env and rollout path.
BEFORE = {
    "init_step_count": [12, 12, 0, 15, 12, 2, 12, 18],
    "r0": {"obs": 6.862045292953553, "reward": 256.0, "finished": 16, "ret": 274.0,
           "term": [[0, 6], [4, 3], [7, 4], [11, 5], [14, 6], [16, 3], [16, 7], [18, 2], [21, 0], [26, 4], [27, 1],
                    [30, 7]],
           "trunc": [[1, 7], [7, 0], [7, 1], [31, 5]]},
    "r1": {"obs": 11.522476080783235, "reward": 256.0, "finished": 15, "ret": 260.0,
           "term": [[1, 3], [2, 2], [16, 2], [16, 3], [16, 7], [25, 0], [28, 4], [31, 2], [31, 3]],
           "trunc": [[2, 6], [9, 0], [14, 4], [15, 1], [19, 5], [22, 6]]},
    "step_count": [6, 16, 0, 0, 3, 12, 9, 15],
}


def _digest(cfg, hp):
    tr = make_train(cfg)
    st = jax.jit(tr.init)(jax.random.PRNGKey(0), hp.as_arrays())
    out = {"init_step_count": np.asarray(st.env_state.step_count).tolist()}
    es, norm = st.env_state, st.normalizer
    roll = jax.jit(lambda es, norm, k: collect_rollout(tr.env, tr.networks, st.params, es, norm, k, cfg.num_steps,
                                                       hp.gamma))
    for i in range(2):
        es, norm, batch, stats = roll(es, norm, jax.random.PRNGKey(10 + i))
        out[f"r{i}"] = dict(obs=float(np.asarray(batch.obs, np.float64).sum()),
                            reward=float(np.asarray(batch.reward, np.float64).sum()),
                            term=np.argwhere(np.asarray(batch.termination)).tolist(),
                            trunc=np.argwhere(np.asarray(batch.truncation)).tolist(),
                            finished=int(stats.finished_episodes), ret=float(stats.finished_return_sum))
    out["step_count"] = np.asarray(es.step_count).tolist()
    return out, st, tr


def test_stagger_off_is_bit_identical_to_before_and_evaluation_is_unaffected():
    cfg_on, hp = preset("gedisc", **{**CARTPOLE_TINY, "episode_length": 20})
    assert cfg_on.stagger_starts  # the default
    cfg_off = dataclasses.replace(cfg_on, stagger_starts=False)
    off, st_off, tr_off = _digest(cfg_off, hp)
    assert off == BEFORE
    assert st_off.env_state.uncounted is None  # the same state tree as before (checkpoints included)
    on, st_on, tr_on = _digest(cfg_on, hp)
    assert on != BEFORE and st_on.env_state.uncounted is not None
    # evaluation resets its own envs without the stagger: the same point evaluates the same either way
    point = tr_off.eval_point(st_off)
    assert float(jax.jit(tr_on.evaluate_point)(point)) == float(jax.jit(tr_off.evaluate_point)(point))


def test_stagger_flag_is_validated():
    from gedisc_jax import ConfigError

    with pytest.raises(ConfigError, match="stagger_starts='yes' must be true or false"):
        preset("gedisc", stagger_starts="yes")
