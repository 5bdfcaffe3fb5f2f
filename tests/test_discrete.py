"""Discrete control on gymnax: the categorical policy, the gymnax adapter, learning CartPole-v1."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.config import ConfigError, preset
from gedisc_jax.envs.registry import make_env
from gedisc_jax.core.networks import make_networks
from gedisc_jax.host.runner import run


def test_categorical_log_prob_and_is_weight_match_numpy():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(7, 4)).astype(np.float32)
    behaviour_logits = logits + rng.normal(scale=0.5, size=(7, 4)).astype(np.float32)
    action = rng.integers(0, 4, size=7)
    nets = make_networks(4, discrete=True)
    joint, per_dim = nets.log_prob(jnp.asarray(logits), jnp.asarray(action))
    p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    q = np.exp(behaviour_logits) / np.exp(behaviour_logits).sum(-1, keepdims=True)
    expected = np.log([p[i, action[i]] for i in range(7)])
    np.testing.assert_allclose(joint, expected, rtol=1e-5)
    assert per_dim.shape == (7, 1)
    behaviour, _ = nets.log_prob(jnp.asarray(behaviour_logits), jnp.asarray(action))
    ratio = np.exp(np.asarray(joint) - np.asarray(behaviour))
    np.testing.assert_allclose(ratio, [p[i, action[i]] / q[i, action[i]] for i in range(7)], rtol=1e-5)
    np.testing.assert_array_equal(nets.mode(jnp.asarray(logits)), logits.argmax(-1))
    np.testing.assert_allclose(nets.entropy(jnp.asarray(logits)), -(p * np.log(p)).sum(-1), rtol=1e-5)


def test_image_observations_are_flattened_per_sample():
    nets = make_networks(3, discrete=True, obs_ndim=3)
    params = nets.init(jax.random.PRNGKey(0), (10, 10, 4))
    obs = jnp.ones((5, 2, 10, 10, 4))
    assert nets.policy(params, obs).shape == (5, 2, 3)
    assert nets.value(params, obs).shape == (5, 2)


def test_gymnax_adapter_matches_gymnax_step_env():
    import gymnax

    env = make_env("cartpole", episode_length=8)
    raw, params = gymnax.make("CartPole-v1")
    state = env.reset(jax.random.PRNGKey(1), 3)
    step = jax.jit(env.step)
    raw_step = jax.jit(jax.vmap(raw.step_env, in_axes=(0, 0, 0, None)))
    ep_len = np.zeros(3, int)
    saw_trunc = saw_term = False
    for t in range(20):
        action = jnp.array([0, 1, t % 2])  # env 0 and 1 push one way and fall; env 2 alternates
        keys = jax.vmap(jax.random.split)(state.physics.key)[:, 0]
        exp_obs, _, exp_rew, exp_term, _ = raw_step(keys, state.physics.state, action, params)
        pool_obs = np.asarray(state.reset_pool.obs)
        state, res = step(state, action)
        ep_len += 1
        term = np.asarray(exp_term)
        trunc = (ep_len >= 8) & ~term
        np.testing.assert_allclose(res.final_obs, exp_obs, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(res.termination, term)
        np.testing.assert_array_equal(res.truncation, trunc)
        np.testing.assert_allclose(res.reward, exp_rew)
        done = term | trunc
        np.testing.assert_allclose(res.obs, np.where(done[:, None], pool_obs, np.asarray(exp_obs)), rtol=1e-5, atol=1e-6)
        saw_trunc |= trunc.any()
        saw_term |= term.any()
        ep_len[done] = 0
    assert saw_trunc and saw_term


def test_disc_refuses_discrete_envs():
    with pytest.raises(ConfigError, match="algo=disc .* discrete env='cartpole'"):
        preset("disc", env="cartpole")


@pytest.mark.parametrize("algo,extra", [("ppo", {}), ("gedisc", {"num_batches": 16})])
def test_cartpole_is_learned_on_every_seed(algo, extra):
    cfg, hp = preset(algo, env="cartpole", num_envs=16, batch_size=512, eval_every=4096, total_steps=49152, **extra)
    r = run(cfg, hp, seeds=2, chunks=2)
    assert r.eval_returns[:, 0].max() < 100
    # solved (475) on every seed: the median of the last 5 evaluations, robust to one late dip
    assert (np.median(r.eval_returns[:, -5:], axis=1) >= 475).all(), r.eval_returns


def _conv_valid_numpy(x, w, b, stride):
    """Plain VALID cross-correlation, NHWC input, HWIO kernel: the reference for the CNN's first layer."""
    kh, kw, _, co = w.shape
    oh = (x.shape[0] - kh) // stride + 1
    ow = (x.shape[1] - kw) // stride + 1
    out = np.zeros((oh, ow, co), np.float64)
    for i in range(oh):
        for j in range(ow):
            patch = x[i * stride:i * stride + kh, j * stride:j * stride + kw, :]
            out[i, j] = np.tensordot(patch, w, axes=([0, 1, 2], [0, 1, 2])) + b
    return out


def test_nature_cnn_shapes_scaling_and_first_layer_match_numpy():
    nets = make_networks(6, discrete=True, obs_ndim=3, network="nature_cnn", policy_gain=0.1)
    params = nets.init(jax.random.PRNGKey(0), (84, 84, 4))
    p = params["shared"]["params"]
    trunk = p["NatureCNN_0"]
    assert [trunk[f"Conv_{i}"]["kernel"].shape for i in range(3)] == [(8, 8, 4, 32), (4, 4, 32, 64), (3, 3, 64, 64)]
    assert trunk["Dense_0"]["kernel"].shape == (7 * 7 * 64, 512)  # 84 → 20 → 9 → 7
    # heads: policy gain 0.1 and value gain 1 (orthogonal: singular values equal the gain)
    np.testing.assert_allclose(np.linalg.svd(np.asarray(p["Dense_0"]["kernel"]), compute_uv=False), 0.1, rtol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(p["Dense_1"]["kernel"])), 1.0, rtol=1e-4)
    obs = jax.random.randint(jax.random.PRNGKey(1), (3, 2, 84, 84, 4), 0, 256).astype(jnp.uint8)
    logits, value = nets.policy_and_value(params, obs)
    assert logits.shape == (3, 2, 6) and value.shape == (3, 2)
    np.testing.assert_allclose(nets.policy(params, obs), logits, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(nets.value(params, obs), value, rtol=1e-5, atol=1e-6)
    # the first conv on obs/255, against a NumPy loop
    x = np.asarray(obs[0, 0], np.float64) / 255.0
    w, b = np.asarray(trunk["Conv_0"]["kernel"], np.float64), np.asarray(trunk["Conv_0"]["bias"], np.float64)
    conv = jax.lax.conv_general_dilated(jnp.asarray(x[None], jnp.float32), jnp.asarray(w, jnp.float32), (4, 4),
                                        "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))[0]
    np.testing.assert_allclose(conv, _conv_valid_numpy(x, w, b, 4), rtol=1e-4, atol=1e-4)


def test_minatar_cnn_and_network_choice():
    from gedisc_jax.core.networks import choose_network

    nets = make_networks(3, discrete=True, obs_ndim=3, network="minatar_cnn")
    params = nets.init(jax.random.PRNGKey(0), (10, 10, 4))
    trunk = params["shared"]["params"]["MinAtarCNN_0"]
    assert trunk["Conv_0"]["kernel"].shape == (3, 3, 4, 16) and trunk["Dense_0"]["kernel"].shape == (8 * 8 * 16, 128)
    logits, value = nets.policy_and_value(params, jnp.ones((5, 10, 10, 4), bool))
    assert logits.shape == (5, 3) and value.shape == (5,)
    assert choose_network((84, 84, 4)) == "nature_cnn"
    assert choose_network((10, 10, 4)) == "mlp"
    assert choose_network((4,)) == "mlp"
    assert choose_network((10, 10, 4), "minatar_cnn") == "minatar_cnn"
    with pytest.raises(ValueError, match="discrete"):
        make_networks(3, discrete=False, network="nature_cnn")


def test_cnn_needs_a_discrete_env_and_the_joint_optimizer():
    with pytest.raises(ConfigError, match="network='nature_cnn' .* discrete env"):
        preset("ppo", network="nature_cnn")
    with pytest.raises(ConfigError, match="optimizer='split'"):
        preset("geppo", env="breakout_minatar", network="minatar_cnn")


def test_atari_presets_follow_table_iii():
    from gedisc_jax.config import load_defaults

    g = load_defaults("gedisc", "atari/Breakout")
    assert (g["num_envs"], g["batch_size"], g["num_batches"], g["epochs"], g["minibatches"]) == (8, 1024, 16, 4, 4)
    assert (g["eps1"], g["eps2"], g["eps_b"], g["ent_coef"], g["value_clip"], g["max_grad_norm"]) == \
        (0.1, 0.4, 0.1, 0.01, 0.1, 1.0)
    assert (g["lr_init"], g["lr_floor"], g["network"], g["obs_norm"], g["reward_scale"]) == \
        (2.5e-4, 3e-5, "nature_cnn", False, False)
    p = load_defaults("ppo", "atari/Breakout")
    assert (p["eps1"], p["lr_init"], p["lr_floor"], p["epochs"], p["minibatches"], p["max_grad_norm"]) == \
        (0.1, 2.5e-4, 0.0, 4, 4, 0.5)
    assert p["num_batches"] == 1 and p["center"] == "one"  # PPO's own preset underneath
    # other envs keep Table II
    assert load_defaults("gedisc", "hopper")["num_batches"] == 64


def test_disabled_normalisation_passes_values_through():
    from gedisc_jax.core.normalization import Normalizer, normalize_obs, scale_reward

    norm = Normalizer.create((84, 84, 4), 3, obs_norm=False, reward_scale=False)
    assert norm.obs_rms.mean.shape == ()  # no per-pixel statistics are kept
    obs = jnp.arange(2 * 84 * 84 * 4, dtype=jnp.uint8).reshape(2, 84, 84, 4)
    after = norm.observe(obs[:1].repeat(3, 0), jnp.asarray([1.0, -1.0, 0.0]), jnp.zeros(3, bool), 0.99)
    np.testing.assert_array_equal(normalize_obs(after.obs_rms, obs), obs)
    np.testing.assert_array_equal(scale_reward(after.ret_rms, jnp.asarray([5.0, -3.0])), [5.0, -3.0])


def test_episode_log_matches_a_numpy_record_of_finished_episodes():
    from gedisc_jax.core.rollout import LAST_EPISODES, EpisodeLog, RolloutStats

    rng = np.random.default_rng(3)
    log, history = EpisodeLog.create(), []
    for rollout in range(6):  # some rollouts finish more than LAST_EPISODES episodes at once
        T, E = 16, 12
        finished = rng.random((T, E)) < (0.9 if rollout == 2 else 0.2)
        returns = np.where(finished, rng.normal(size=(T, E)) * 10, 0.0).astype(np.float32)
        for t in range(T):
            for e in range(E):
                if finished[t, e]:
                    history.append(float(returns[t, e]))
        stats = RolloutStats(jnp.asarray(returns.sum()), jnp.asarray(finished.sum()), jnp.asarray(returns),
                             jnp.asarray(finished))
        log = jax.jit(EpisodeLog.record)(log, stats)
        s = log.summary()
        assert int(log.count) == len(history)
        np.testing.assert_allclose(s["train_return_all"], np.mean(history), rtol=1e-4)
        np.testing.assert_allclose(s["train_return_last100"], np.mean(history[-LAST_EPISODES:]), rtol=1e-4)
