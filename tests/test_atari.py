"""Atari through ale-py's vector engine inside a compiled rollout: the same frames, rewards and flags as
a plain ale-py loop with the same seeds and actions; Table III presets; the Nature CNN acting on frames."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.envs.registry import ATARI_ENVS, make_env

E, T = 3, 200


def _compiled_rollout(env, keys, actions):
    def one(key, acts):
        state = env.reset(key, E)

        def body(st, a):
            st, res = env.step(st, a)
            return st, (res.obs, res.reward, res.termination, res.truncation, res.episode_end, res.finished_return)

        return jax.lax.scan(body, state, acts)[1]

    return jax.jit(jax.vmap(one))(keys, actions)


def test_compiled_rollout_matches_a_plain_ale_loop():
    from ale_py.vector_env import AtariVectorEnv

    from gedisc_jax.envs.atari import rom_name
    from gedisc_jax.envs.gymnasium import instance_keys, seeds_from_keys

    env = make_env("atari/Breakout")
    assert (env.obs_shape, env.action_size, env.discrete) == ((84, 84, 4), 4, True)
    keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(4)])
    actions = jax.random.randint(jax.random.PRNGKey(5), (2, T, E), 0, env.action_size)
    obs, reward, term, trunc, game_over, finished = map(np.asarray, _compiled_rollout(env, keys, actions))
    assert obs.dtype == np.uint8 and obs.shape == (2, T, E, 84, 84, 4)
    assert set(np.unique(reward)) <= {-1.0, 0.0, 1.0}  # training rewards are clipped

    # the reference: one plain ale-py vector env over seeds × envs with the adapter's settings and seeds
    seeds = [s % 2 ** 31 for k in keys for s in seeds_from_keys(np.asarray(instance_keys(k, E)))]
    ref = AtariVectorEnv(rom_name("Breakout"), 2 * E, autoreset_mode="SameStep", life_loss_info=True,
                         reward_clipping=False, repeat_action_probability=0.0)
    ref_obs, info = ref.reset(seed=np.asarray(seeds))
    frame, game_return = np.asarray(info["episode_frame_number"]), np.zeros(2 * E)
    acts = np.asarray(actions).transpose(1, 0, 2).reshape(T, 2 * E)
    for t in range(T):
        ref_obs, r, te, tr, info = ref.step(acts[t])
        new_frame = np.asarray(info["episode_frame_number"])
        over = new_frame < frame
        frame = new_frame
        game_return += r
        got = lambda x: x[:, t].reshape(2 * E, *x.shape[3:])
        np.testing.assert_array_equal(got(obs), np.moveaxis(ref_obs, 1, -1), err_msg=f"step {t}")
        np.testing.assert_array_equal(got(reward), np.sign(r))
        np.testing.assert_array_equal(got(term), te)
        np.testing.assert_array_equal(got(game_over), over)
        np.testing.assert_allclose(got(finished), np.where(over, game_return, 0.0))
        game_return[over] = 0.0
    assert term.sum() > game_over.sum() > 0, "lives are lost before games end"


def test_atari_names_and_presets():
    from gedisc_jax.cli.arguments import resolve

    assert len(ATARI_ENVS) == 49 and "atari/SpaceInvaders" in ATARI_ENVS
    cfg, hp, _, _ = resolve(["env=atari/Pong", "algo=gedisc"])
    assert (cfg.num_envs, cfg.batch_size, cfg.num_batches, cfg.epochs, cfg.minibatches, cfg.network) == \
        (8, 1024, 16, 4, 4, "nature_cnn")
    assert (hp.eps1, hp.eps2, hp.eps_b, hp.max_grad_norm, hp.lr_floor, hp.value_clip) == (0.1, 0.4, 0.1, 1.0, 3e-5, 0.1)
    assert not cfg.obs_norm and not cfg.reward_scale
    cfg, hp, _, _ = resolve(["env=atari/Pong", "algo=ppo", "num_envs=16", "eps1=0.2"])  # the command line wins
    assert (cfg.num_envs, hp.eps1, hp.max_grad_norm, cfg.num_batches) == (16, 0.2, 0.5, 1)
    with pytest.raises(ValueError, match="unknown Atari env 'atari/Pongg'"):
        make_env("atari/Pongg")


def test_nature_cnn_policy_acts_on_frames_in_a_rollout():
    from helpers import cnn_rollout

    env = make_env("atari/Breakout")
    batch, stats, log, _ = cnn_rollout(env, E, 64)
    assert batch.obs.dtype == jnp.uint8 and batch.obs.shape == (64, E, 84, 84, 4)
    assert batch.behaviour_params.shape == (64, E, env.action_size)  # logits stored as the behaviour policy
    np.testing.assert_allclose(np.exp(batch.behaviour_log_prob), np.take_along_axis(
        np.asarray(jax.nn.softmax(batch.behaviour_params)), np.asarray(batch.action)[..., None], -1)[..., 0], rtol=1e-5)
    assert int(log.count) == int(stats.finished.sum())


def test_compare_expands_atari49_with_table_iii_presets():
    from gedisc_jax.cli.compare import plan

    p = plan(["envs=atari49", "algos=[gedisc,ppo]", "seeds=3"])
    assert len(p.programs) == 98 and [q.env for q in p.programs[:2]] == ["atari/Alien", "atari/Alien"]
    assert {(q.algo, q.cfg.num_batches, q.cfg.network) for q in p.programs} == {("gedisc", 16, "nature_cnn"),
                                                                               ("ppo", 1, "nature_cnn")}


CAP_FRAMES = 600  # a small stand-in for the 108,000-frame cap (MAX_FRAMES), so the cut happens within T steps


def test_frame_cap_truncates_and_final_obs_at_life_and_game_ends(monkeypatch):
    """The cap is a module constant (no config key reaches it), so the test lowers it; the adapter reads it
    when it builds its engine. The reference is a plain ale-py vector env in whole-game mode
    (life_loss_info=False): its own terminated/truncated flags say where a game ended and why, and its
    info["final_obs"] is the true last frame, independent of the adapter's frame-counter rule. A second
    plain env with life_loss_info=True gives the life-loss terminations."""
    from ale_py.vector_env import AtariVectorEnv

    from gedisc_jax.envs import atari
    from gedisc_jax.envs.gymnasium import instance_keys, seeds_from_keys

    monkeypatch.setattr(atari, "MAX_FRAMES", CAP_FRAMES)
    monkeypatch.setattr(atari, "_SETS", {})  # engines built with the real cap are not reused
    env = make_env("atari/Breakout")
    keys = jnp.stack([jax.random.PRNGKey(11), jax.random.PRNGKey(12)])
    steps = 300
    actions = jax.random.randint(jax.random.PRNGKey(13), (2, steps, E), 0, env.action_size)

    def one(key, acts):
        state = env.reset(key, E)

        def body(st, a):
            st, res = env.step(st, a)
            return st, (res.obs, res.final_obs, res.termination, res.truncation, res.episode_end)

        return jax.lax.scan(body, state, acts)[1]

    obs, final_obs, term, trunc, game_end = map(np.asarray, jax.jit(jax.vmap(one))(keys, actions))
    n = 2 * E
    seeds = np.asarray([s % 2 ** 31 for k in keys for s in seeds_from_keys(np.asarray(instance_keys(k, E)))])
    plain = dict(autoreset_mode="SameStep", reward_clipping=False, repeat_action_probability=0.0,
                 max_num_frames_per_episode=CAP_FRAMES)
    games = AtariVectorEnv("breakout", n, life_loss_info=False, **plain)
    lives = AtariVectorEnv("breakout", n, life_loss_info=True, **plain)
    first_obs, _ = games.reset(seed=seeds)
    lives.reset(seed=seeds)
    acts = np.asarray(actions).transpose(1, 0, 2).reshape(steps, n)
    got = lambda x, t: x[:, t].reshape(n, *x.shape[3:])
    counts = np.zeros(3, int)  # game over, truncation, life lost with the game going on
    for t in range(steps):
        g_obs, _, g_term, g_trunc, g_info = games.step(acts[t])
        l_obs, _, l_term, _, _ = lives.step(acts[t])
        np.testing.assert_array_equal(g_obs, l_obs)  # life-loss reporting does not change the game
        g_term, g_trunc = np.asarray(g_term, bool), np.asarray(g_trunc, bool)
        ended = g_term | g_trunc
        np.testing.assert_array_equal(got(game_end, t), ended, err_msg=f"step {t}")
        # the cap is a truncation (bootstrapped), never a termination; a lost life or game over terminates
        np.testing.assert_array_equal(got(trunc, t), g_trunc & ~g_term, err_msg=f"step {t}")
        np.testing.assert_array_equal(got(term, t), np.asarray(l_term, bool) | g_term, err_msg=f"step {t}")
        np.testing.assert_array_equal(got(obs, t), np.moveaxis(g_obs, 1, -1))  # the new game's first frame
        # s_{t+1} continues s_t's frame stack (its 3 oldest frames are s_t's 3 newest), also where the game
        # ended and obs is the new game's first frame; a check that needs no engine's word on final obs
        before = got(obs, t - 1) if t else np.moveaxis(first_obs, 1, -1)
        np.testing.assert_array_equal(got(final_obs, t)[..., :3], before[..., 1:], err_msg=f"step {t}")
        want_final = np.moveaxis(g_obs, 1, -1).copy()  # the game goes on after a lost life: s_{t+1} is obs
        for i in np.flatnonzero(ended):  # the engine's last frame of a game it reset in this step
            want_final[i] = np.moveaxis(g_info["final_obs"][i], 0, -1)
        np.testing.assert_array_equal(got(final_obs, t), want_final, err_msg=f"step {t}")
        assert not (got(obs, t)[ended][..., :3] == before[ended][..., 1:]).all(axis=(1, 2, 3)).any()  # reset
        counts += [(g_term & ~g_trunc).sum(), (g_trunc & ~g_term).sum(), (np.asarray(l_term, bool) & ~ended).sum()]
    assert (counts > 0).all(), counts  # every kind of end happened, so each comparison above was exercised
    ends = game_end.reshape(-1)
    assert (final_obs.reshape(-1, 84 * 84 * 4)[ends] != obs.reshape(-1, 84 * 84 * 4)[ends]).any(axis=1).all()
