"""The Brax/MJX adapter: auto-reset keeps the true final observation, separate termination and
truncation, episode return tracking, action clipping — checked against the raw brax env."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.envs.brax import BRAX_ENVS, BraxEnv
from gedisc_jax.envs.registry import make_env


@pytest.fixture(scope="module")
def env():
    return make_env("inverted_pendulum", episode_length=6)


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


def test_unknown_env_is_rejected():
    with pytest.raises(ValueError, match="unknown env 'nope'"):
        BraxEnv("nope")


def test_adapter_class_and_host_stepped_follow_the_adapters():
    """registry.host_stepped reads the adapter's own flag (nothing built): gym/ and both Atari engines are
    stepped outside JAX, Brax and gymnax are not; an unknown name is the one-line ValueError."""
    from gedisc_jax.envs.atari import AtariEnv
    from gedisc_jax.envs.atari_ffi import AtariFfiEnv
    from gedisc_jax.envs.gymnax import GymnaxEnv
    from gedisc_jax.envs.gymnasium import HostEnv
    from gedisc_jax.envs.registry import adapter_class, host_stepped

    cases = {("humanoid", "host"): (BraxEnv, False), ("cartpole", "host"): (GymnaxEnv, False),
             ("gym/Hopper-v5", "host"): (HostEnv, True), ("atari/Pong", "host"): (AtariEnv, True),
             ("atari/Pong", "ffi"): (AtariFfiEnv, True)}
    for (name, engine), (cls, stepped) in cases.items():
        assert adapter_class(name, engine) is cls and host_stepped(name, engine) is stepped, (name, engine)
    with pytest.raises(ValueError, match="unknown env 'nope'; valid: "):
        make_env("nope")


def test_registry_uses_mjx_where_brax_supports_it():
    assert BRAX_ENVS["humanoid"] == BRAX_ENVS["ant"] == BRAX_ENVS["inverted_pendulum"] == "mjx"


def test_autoreset_truncation_termination_and_final_obs(env, step):
    raw = env._env
    num_envs, steps = 3, 14
    # env 0: zero action (the pole stays up for a while -> time limit at step 6),
    # env 1 and 2: full push (the pole falls -> termination)
    actions = jnp.array([[0.0], [1.0], [-7.0]])
    state = jax.jit(env.reset, static_argnums=1)(jax.random.PRNGKey(3), num_envs)
    raw_step = jax.jit(jax.vmap(raw.step))
    ep_len = np.zeros(num_envs, int)
    ep_ret = np.zeros(num_envs)
    saw_trunc = saw_term = False
    for t in range(steps):
        expected = raw_step(state.physics, jnp.clip(actions, -1, 1))  # independent: brax directly
        state_before = state
        state, res = step(state, actions)
        ep_len += 1
        ep_ret += np.asarray(expected.reward)
        np.testing.assert_allclose(res.final_obs, expected.obs, rtol=1e-6, atol=1e-6)
        term = np.asarray(expected.done) > 0.5
        trunc = (ep_len >= 6) & ~term
        np.testing.assert_array_equal(res.termination, term)
        np.testing.assert_array_equal(res.truncation, trunc)
        done = term | trunc
        np.testing.assert_allclose(res.finished_return, np.where(done, ep_ret, 0.0), rtol=1e-6)
        # ended envs restart from the reset pool; the others continue
        pool_obs = np.asarray(state_before.reset_pool.obs)
        np.testing.assert_allclose(res.obs, np.where(done[:, None], pool_obs, np.asarray(expected.obs)), atol=1e-6)
        np.testing.assert_array_equal(state.step_count, np.where(done, 0, ep_len))
        saw_trunc |= trunc.any()
        saw_term |= term.any()
        ep_len[done] = 0
        ep_ret[done] = 0.0
    assert saw_trunc and saw_term


def test_actions_are_clipped_to_bounds(env, step):
    state = jax.jit(env.reset, static_argnums=1)(jax.random.PRNGKey(0), 3)
    _, a = step(state, jnp.array([[1.0], [-1.0], [0.5]]))
    _, b = step(state, jnp.array([[9.0], [-3.0], [0.5]]))
    np.testing.assert_array_equal(a.final_obs, b.final_obs)


def test_reset_pool_refresh_changes_initial_states(env):
    state = jax.jit(env.reset, static_argnums=1)(jax.random.PRNGKey(0), 3)
    fresh = jax.jit(env.refresh_reset_pool)(state, jax.random.PRNGKey(1))
    assert not np.allclose(state.reset_pool.obs, fresh.reset_pool.obs)
