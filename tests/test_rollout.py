"""The rollout's stored transition on a scripted env written here: next_obs is the true final
observation at an episode end (not the reset one the agent sees next), the stored action is the unclipped
sample the log-probs refer to, and the policy sees each observation normalised with that moment's
statistics (replayed in NumPy)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gedisc_jax.envs.base import StepResult
from gedisc_jax.core.networks import make_networks
from gedisc_jax.core.normalization import Normalizer
from gedisc_jax.core.rollout import collect_rollout

E, T, OBS = 2, 7, 2
RESET = np.array([[50.0, -20.0], [-30.0, 40.0]], np.float32)  # far from any reachable obs


class _State(struct.PyTreeNode):
    obs: jax.Array
    t: jax.Array


class ScriptedEnv:
    """s' = s + clip(a, −1, 1); env 0 terminates every 3rd step, env 1 is truncated every 2nd step."""

    obs_shape = (OBS,)
    action_size = OBS
    discrete = False

    def step(self, state, action):
        a = jnp.clip(action, -1.0, 1.0)
        final = state.obs + a
        t = state.t + 1
        term = (jnp.arange(E) == 0) & (t % 3 == 0)
        trunc = (jnp.arange(E) == 1) & (t % 2 == 0)
        done = term | trunc
        obs = jnp.where(done[:, None], jnp.asarray(RESET), final)
        res = StepResult(obs=obs, final_obs=final, reward=a.sum(-1), termination=term, truncation=trunc,
                         finished_return=jnp.zeros(E))
        return _State(obs, t), res


def test_stored_transition_final_obs_unclipped_action_and_per_step_normalisation():
    env = ScriptedEnv()
    networks = make_networks(OBS, (8,))
    params = networks.init(jax.random.PRNGKey(0), OBS)
    params["actor"]["params"]["log_std"] = jnp.full((OBS,), 0.7)  # wide: many samples outside [−1, 1]
    state = _State(jnp.asarray(RESET), jnp.zeros(E, jnp.int32))
    normalizer = Normalizer.create(OBS, E)
    _, norm_after, batch, _ = jax.jit(
        lambda s, n, k: collect_rollout(env, networks, params, s, n, k, T, 0.9, refresh_pool=False))(
        state, normalizer, jax.random.PRNGKey(1))
    obs, nxt, act = (np.asarray(x, np.float64) for x in (batch.obs, batch.next_obs, batch.action))
    term, trunc = np.asarray(batch.termination), np.asarray(batch.truncation)
    t = np.arange(1, T + 1)[:, None]
    np.testing.assert_array_equal(term, (np.arange(E) == 0)[None] & (t % 3 == 0))
    np.testing.assert_array_equal(trunc, (np.arange(E) == 1)[None] & (t % 2 == 0))
    done = term | trunc
    # the stored action is the unclipped sample; the env saw its clip
    assert (np.abs(act) > 1.0).any()
    np.testing.assert_allclose(nxt, obs + np.clip(act, -1, 1), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(np.asarray(batch.reward), np.clip(act, -1, 1).sum(-1), rtol=1e-6, atol=1e-6)
    # next_obs at an end is the true final obs; the next row starts from the reset obs
    np.testing.assert_allclose(obs[0], RESET)
    for s in range(T - 1):
        want = np.where(done[s][:, None], RESET, nxt[s])
        np.testing.assert_allclose(obs[s + 1], want, rtol=1e-6, atol=1e-5)
    assert done[:-1].sum() >= 3 and not np.allclose(nxt[done], RESET[np.nonzero(done)[1]])
    # behaviour log-probs: the policy at each obs normalised with the statistics of that step, which
    # are updated (parallel-variance merge) with the obs the agent sees next
    mean, var, count = np.zeros(OBS), np.ones(OBS), 1e-4
    seen_next = np.concatenate([obs[1:], np.where(done[-1][:, None], RESET, nxt[-1])[None]])
    for s in range(T):
        x = np.clip((obs[s] - mean) / np.sqrt(var + 1e-8), -10, 10)
        m, log_std = (np.asarray(v, np.float64) for v in networks.policy(params, jnp.asarray(x, jnp.float32)))
        per_dim = -0.5 * ((act[s] - m) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
        np.testing.assert_allclose(np.asarray(batch.behaviour_log_prob_per_dim[s]), per_dim, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(np.asarray(batch.behaviour_log_prob[s]), per_dim.sum(-1), rtol=1e-4, atol=1e-4)
        b = seen_next[s]
        bm, bv, n = b.mean(0), b.var(0), b.shape[0]
        delta, tot = bm - mean, count + n
        mean, var, count = mean + delta * n / tot, (var * count + bv * n + delta ** 2 * count * n / tot) / tot, tot
    np.testing.assert_allclose(np.asarray(norm_after.obs_rms.mean), mean, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(norm_after.obs_rms.var), var, rtol=1e-4)
