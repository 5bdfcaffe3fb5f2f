"""Atari on ale-py's XLA FFI engine (``atari_engine=ffi``, envs/atari_ffi.py): its stream is the host adapter's
(tested against plain ale-py in test_atari.py) with one masked reset step after every game end; the rollout
stores those steps as masked rows and books the games; the runner keeps such a run on one device (PPO, ACER)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.envs import atari, atari_ffi
from gedisc_jax.envs.registry import make_env

E, T = 3, 300
CAP_FRAMES = 600  # for the 108,000-frame cap (atari.MAX_FRAMES): every env is cut or ends a game within T steps


@pytest.fixture
def low_cap(monkeypatch):
    monkeypatch.setattr(atari, "MAX_FRAMES", CAP_FRAMES)
    monkeypatch.setattr(atari, "_SETS", {})  # engines built with the real cap are not reused
    monkeypatch.setattr(atari_ffi, "_SETS", {})


def _rollout(env, keys, actions):
    def one(key, acts):
        state = env.reset(key, E)

        def body(st, a):
            st, r = env.step(st, a)
            valid = jnp.ones((E,), bool) if r.valid is None else r.valid
            return st, (r.obs, r.final_obs, r.reward, r.termination, r.truncation, r.episode_end,
                        r.finished_return, valid)

        return jax.lax.scan(body, state, acts)[1]

    return [np.asarray(x) for x in jax.jit(jax.vmap(one))(keys, actions)]


def test_ffi_stream_is_the_host_stream_with_a_masked_reset_step_after_each_game(low_cap):
    """The same seeds and the FFI run's actions at its valid steps, fed to the host adapter: every valid FFI
    step is the host's step (reward, flags, true final frame; the observation too, except at a game end, where
    the FFI engine shows the last frame and resets one step later), and each host game end is followed in the
    FFI stream by exactly one invalid step that returns the host's reset frame and books the game's score."""
    ffi, host = make_env("atari/Breakout", atari_engine="ffi"), make_env("atari/Breakout")
    assert type(ffi) is atari_ffi.AtariFfiEnv and ffi.single_device and not getattr(host, "single_device", False)
    keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(4)])
    actions = np.asarray(jax.random.randint(jax.random.PRNGKey(5), (2, T, E), 0, ffi.action_size))
    f_obs, f_final, f_rew, f_term, f_trunc, f_end, f_fin, f_valid = _rollout(ffi, keys, jnp.asarray(actions))
    host_actions = np.zeros_like(actions)
    for s in range(2):
        for e in range(E):
            seq = actions[s, f_valid[s, :, e], e]
            host_actions[s, :len(seq), e] = seq
    h_obs, h_final, h_rew, h_term, h_trunc, h_end, h_fin, _ = _rollout(host, keys, jnp.asarray(host_actions))
    games = truncations = 0
    for s in range(2):
        for e in range(E):
            idx = np.flatnonzero(f_valid[s, :, e])  # FFI step of each host step
            n = len(idx)
            at = lambda x: x[s, idx, e]
            ref = lambda x: x[s, :n, e]
            np.testing.assert_array_equal(at(f_rew), ref(h_rew))
            np.testing.assert_array_equal(at(f_term), ref(h_term))
            np.testing.assert_array_equal(at(f_trunc), ref(h_trunc))
            np.testing.assert_array_equal(at(f_final), ref(h_final))
            game_end = ref(h_end)
            np.testing.assert_array_equal(at(f_obs)[~game_end], ref(h_obs)[~game_end])
            np.testing.assert_array_equal(at(f_obs)[game_end], ref(h_final)[game_end])  # the true last frame
            assert not at(f_end).any() and not at(f_fin).any()  # games are booked at the reset step only
            ends = np.flatnonzero(game_end)
            ends = ends[idx[ends] + 1 < T]  # a game that ended at the FFI run's last step has no reset step yet
            reset_steps = idx[ends] + 1
            np.testing.assert_array_equal(np.flatnonzero(~f_valid[s, :, e]), reset_steps)
            np.testing.assert_array_equal(f_obs[s, reset_steps, e], h_obs[s, ends, e])  # the new game's first frame
            np.testing.assert_array_equal(f_rew[s, reset_steps, e], 0.0)
            np.testing.assert_array_equal(f_end[s, :, e], ~f_valid[s, :, e])
            np.testing.assert_allclose(f_fin[s, reset_steps, e], h_fin[s, ends, e])
            games += len(ends)
            truncations += int(ref(h_trunc).sum())
    assert games >= 2 * E and truncations > 0 and f_term.sum() > games  # lives lost, games over, games cut


def test_evaluations_equal_the_host_engines(low_cap):
    """Whole games with raw scores on the eval instances (role "eval"): the same returns from both engines,
    for one point and for a vmapped stack of points evaluated twice on the same instances."""
    from gedisc_jax.core.evaluation import evaluate
    from gedisc_jax.core.networks import make_networks
    from gedisc_jax.core.normalization import RunningMeanStd

    ffi, host = make_env("atari/Breakout", atari_engine="ffi"), make_env("atari/Breakout")
    nets = make_networks(ffi.action_size, (8,), True, 3, "mlp")
    params = jax.vmap(lambda k: nets.init(k, ffi.obs_shape))(jax.random.split(jax.random.PRNGKey(0), 2))
    rms = RunningMeanStd.create(enabled=False)
    keys = jax.random.split(jax.random.PRNGKey(7), 2)

    def returns(env):
        one = lambda p, k: evaluate(env, nets, p, rms, k, 3, "sample")
        stack = jax.jit(jax.vmap(one))
        return np.asarray(stack(params, keys)), np.asarray(stack(params, keys[::-1]))

    got, want = returns(ffi), returns(host)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert (want[0] > 0).all() and (want[1] > 0).all()  # whole games scored (a lost life does not end them)


def test_rollout_stores_reset_steps_as_masked_rows_and_books_the_games(low_cap):
    from helpers import cnn_rollout

    env = make_env("atari/Breakout", atari_engine="ffi")
    batch, stats, log, norm = cnn_rollout(env, E, 200, reward_scale=True)
    valid = np.asarray(batch.valid)
    assert valid.shape == (200, E) and 0 < (~valid).sum() < valid.size
    np.testing.assert_array_equal(np.asarray(stats.finished), ~valid)  # a game is booked at its reset step
    assert int(log.count) == int((~valid).sum())
    ended = np.asarray(batch.termination | batch.truncation)
    rows, cols = np.nonzero(~valid)
    assert (rows > 0).all() and ended[rows - 1, cols].all()  # every reset step follows an episode end
    # the return statistics took one sample per valid env step (count starts at 1e-4)
    np.testing.assert_allclose(float(norm.ret_rms.count), 1e-4 + valid.sum(), rtol=1e-6)


def test_ffi_runs_train_on_one_device_with_ppo_and_acer(low_cap, capsys):
    from gedisc_jax.cli.arguments import resolve
    from gedisc_jax.faults import BadInput
    from gedisc_jax.host.runner import run, seed_sharding

    assert len(seed_sharding(2).mesh.devices.flat) == 2 and len(seed_sharding(2, one_device=True).mesh.devices.flat) == 1
    cfg, hp, _, _ = resolve(["env=atari/Breakout", "algo=ppo", "atari_engine=ffi", "num_envs=2", "batch_size=128",
                             "epochs=1", "minibatches=2", "total_steps=256", "eval_every=128", "eval_episodes=1",
                             "network=mlp"])  # an MLP on the frames: the engine, not the CNN, is under test
    result = run(cfg, hp, seeds=2, seed=0)
    assert all(len(x.sharding.device_set) == 1 for x in jax.tree_util.tree_leaves(result.final_state.params))
    assert result.eval_returns.shape == (2, 3) and np.isfinite(result.eval_returns).all()
    assert (result.eval_returns >= 0).all() and np.isfinite(result.metrics["value_loss"]).all()
    assert (result.train_episodes["train_episodes"] >= 1).all()  # a game is at most 150 steps under the low cap
    # ACER keeps the reset steps in its replayed segments (Segment.valid) and leaves them out of its gradient
    cfg, hp, _, _ = resolve(["env=atari/Breakout", "algo=acer", "atari_engine=ffi", "num_envs=2", "batch_size=64",
                             "total_steps=512", "eval_every=256", "eval_episodes=1", "replay_size=96",
                             "replay_start=64", "network=mlp"])
    result = run(cfg, hp, seeds=1, seed=0)
    assert result.final_state.buffer.data.valid.shape == (1, 3, 32, 2)  # seeds × slots × T × E
    assert np.isfinite(result.metrics["q_loss"]).all() and result.metrics["updates"].sum() > 8  # replay ran
    assert result.train_episodes["train_episodes"][0] >= 2  # each env's game was cut by the cap: reset steps
    for overrides, line in ((["atari_engine=fast"], "error: atari_engine='fast' is not valid; choose one of: host, ffi"),
                            (["atari_engine=ffi", "distributed=true"], "error: atari_engine=ffi runs on one device of "
                             "one process (XLA cannot split its custom calls); use atari_engine=host with "
                             "distributed=true")):
        with pytest.raises(BadInput) as stop:  # one line, exit 2 (cli.process), before anything is built
            resolve(["env=atari/Breakout"] + overrides)
        assert stop.value.exit_code == 2 and f"{stop.value.prefix}{stop.value}" == line


def test_ffi_programs_bypass_the_persistent_compilation_cache():
    """Their constants hold the engine's address, valid in this process only (host/runner.no_persistent_cache)."""
    from gedisc_jax.host.runner import no_persistent_cache

    before = jax.config.jax_enable_compilation_cache
    with no_persistent_cache(False):
        assert jax.config.jax_enable_compilation_cache == before
    with pytest.raises(RuntimeError):
        with no_persistent_cache(True):
            assert jax.config.jax_enable_compilation_cache is False
            raise RuntimeError("a failed compile")
    assert jax.config.jax_enable_compilation_cache == before  # restored, even after an error
