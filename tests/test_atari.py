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
    from gedisc_jax.envs.host import instance_keys, seeds_from_keys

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
    from gedisc_jax.host.cli import resolve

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
    from gedisc_jax.core.networks import make_networks
    from gedisc_jax.core.normalization import Normalizer
    from gedisc_jax.core.rollout import EpisodeLog, collect_rollout

    env = make_env("atari/Breakout")
    nets = make_networks(env.action_size, discrete=True, obs_ndim=3, network="nature_cnn")
    params = nets.init(jax.random.PRNGKey(0), env.obs_shape)

    @jax.jit
    def go(key):
        state = env.reset(key, E)
        norm = Normalizer.create(env.obs_shape, E, obs_norm=False, reward_scale=False)
        _, _, batch, stats = collect_rollout(env, nets, params, state, norm, key, 64, 0.99)
        return batch, stats, EpisodeLog.create().record(stats)

    batch, stats, log = go(jax.random.PRNGKey(1))
    assert batch.obs.dtype == jnp.uint8 and batch.obs.shape == (64, E, 84, 84, 4)
    assert batch.behaviour_params.shape == (64, E, env.action_size)  # logits stored as the behaviour policy
    np.testing.assert_allclose(np.exp(batch.behaviour_log_prob), np.take_along_axis(
        np.asarray(jax.nn.softmax(batch.behaviour_params)), np.asarray(batch.action)[..., None], -1)[..., 0], rtol=1e-5)
    assert int(log.count) == int(stats.finished.sum())


def test_compare_expands_atari49_with_table_iii_presets():
    from experiments.compare import plan

    p = plan(["envs=atari49", "algos=[gedisc,ppo]", "seeds=3"])
    assert len(p.programs) == 98 and [q.env for q in p.programs[:2]] == ["atari/Alien", "atari/Alien"]
    assert {(q.algo, q.cfg.num_batches, q.cfg.network) for q in p.programs} == {("gedisc", 16, "nature_cnn"),
                                                                               ("ppo", 1, "nature_cnn")}
