"""The networks (core/networks.py; docs/ALGORITHMS.md §9): the Gaussian log-prob formula, orthogonal init,
structure and forward pass."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.core.networks import log_prob, make_networks, orthogonal
from helpers import close, f32


def test_log_prob_gaussian_formula():
    rng = np.random.default_rng(15)
    mean = f32(rng.normal(size=(4, 3)))
    log_std = f32(rng.normal(scale=0.5, size=(4, 3)))
    action = f32(rng.normal(size=(4, 3)) * 2)
    joint, per_dim = log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(action))
    assert joint.shape == (4,) and per_dim.shape == (4, 3)
    ref = np.zeros((4, 3))
    for i in range(4):
        for d in range(3):
            s = math.exp(float(log_std[i, d]))
            z = (float(action[i, d]) - float(mean[i, d])) / s
            ref[i, d] = -0.5 * z * z - 0.5 * math.log(2 * math.pi) - float(log_std[i, d])
    close(per_dim, ref, atol=1e-5)
    close(joint, ref.sum(1), atol=1e-5)


@pytest.mark.parametrize("shape", [(5, 64), (64, 64), (64, 3), (8, 8, 4, 32)])
def test_orthogonal_init_matches_numpy_qr(shape):
    """Q of a NumPy QR (Householder, LAPACK) of the same Gaussian draw, signs fixed so diag(R) > 0."""
    key = jax.random.PRNGKey(7)
    rows, cols = math.prod(shape[:-1]), shape[-1]
    tall = rows >= cols
    a = np.asarray(jax.random.normal(key, (rows, cols) if tall else (cols, rows)), np.float64)
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))
    expected = 1.5 * (q if tall else q.T).reshape(shape)
    got = np.asarray(orthogonal(1.5)(key, shape))
    close(got, expected, atol=2e-6)
    # and vmapped over keys (the runner's seed axis) it is the same per key
    keys = jax.random.split(key, 3)
    batched = np.asarray(jax.vmap(lambda k: orthogonal(1.5)(k, shape))(keys))
    close(batched[1], np.asarray(orthogonal(1.5)(keys[1], shape)), atol=1e-6)


def test_make_networks_init_structure_and_forward():
    D, obs_size = 3, 5
    nets = make_networks(D)
    params = nets.init(jax.random.PRNGKey(0), obs_size)
    a = jax.tree_util.tree_map(np.asarray, params["actor"]["params"])
    c = jax.tree_util.tree_map(np.asarray, params["critic"]["params"])
    np.testing.assert_array_equal(a["log_std"], np.zeros(D))
    for net, out in ((a, D), (c, 1)):
        layers = net["MLP_0"]
        assert layers["Dense_0"]["kernel"].shape == (obs_size, 64)
        assert layers["Dense_1"]["kernel"].shape == (64, 64)
        assert layers["Dense_2"]["kernel"].shape == (64, out)
        for name in ("Dense_0", "Dense_1", "Dense_2"):
            np.testing.assert_array_equal(layers[name]["bias"], 0.0)
        # orthogonal: rows of the wide kernel, columns of the tall ones; gain √2 on hidden layers
        k0 = layers["Dense_0"]["kernel"]
        close(k0 @ k0.T, 2.0 * np.eye(obs_size), atol=1e-5)
        k1 = layers["Dense_1"]["kernel"]
        close(k1.T @ k1, 2.0 * np.eye(64), atol=1e-5)
    ka = a["MLP_0"]["Dense_2"]["kernel"]
    close(ka.T @ ka, 0.01 ** 2 * np.eye(D), atol=1e-8)  # actor output gain 0.01
    kc = c["MLP_0"]["Dense_2"]["kernel"]
    close(kc.T @ kc, np.eye(1), atol=1e-5)  # critic output gain 1
    # forward pass vs a NumPy MLP on the same parameters
    obs = f32(np.random.default_rng(16).normal(size=(7, obs_size)))

    def mlp(net, x):
        L = net["MLP_0"]
        h = np.tanh(x @ L["Dense_0"]["kernel"] + L["Dense_0"]["bias"])
        h = np.tanh(h @ L["Dense_1"]["kernel"] + L["Dense_1"]["bias"])
        return h @ L["Dense_2"]["kernel"] + L["Dense_2"]["bias"]

    mean, log_std = nets.policy(params, jnp.asarray(obs))
    close(mean, mlp(a, obs.astype(np.float64)), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(log_std), np.zeros((7, D)))
    assert np.abs(np.asarray(mean)).max() < 0.01 * 8 + 1e-6  # |h| ≤ 1 in 64 dims ⇒ ‖h‖ ≤ 8
    value = nets.value(params, jnp.asarray(obs))
    assert value.shape == (7,)
    close(value, mlp(c, obs.astype(np.float64))[:, 0], atol=1e-5)


@pytest.mark.parametrize("activation,np_act", [("swish", lambda x: x / (1.0 + np.exp(-x))), ("relu", lambda x: np.maximum(x, 0.0))])
def test_separate_critic_widths_and_activation_match_numpy(activation, np_act):
    """preset=fast's networks (Brax's PPO): actor 4 × 32 and critic 5 × 256 hidden layers, swish; forward
    passes against a NumPy MLP of any depth on the same parameters."""
    D, obs_size = 2, 6
    nets = make_networks(D, (32,) * 4, critic_hidden=(256,) * 5, activation=activation)
    params = nets.init(jax.random.PRNGKey(1), obs_size)
    a = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), params["actor"]["params"]["MLP_0"])
    c = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), params["critic"]["params"]["MLP_0"])
    assert [a[f"Dense_{i}"]["kernel"].shape for i in range(5)] == [(6, 32)] + [(32, 32)] * 3 + [(32, D)]
    assert [c[f"Dense_{i}"]["kernel"].shape for i in range(6)] == [(6, 256)] + [(256, 256)] * 4 + [(256, 1)]

    def mlp(layers, x):
        n = len(layers)
        for i in range(n - 1):
            x = np_act(x @ layers[f"Dense_{i}"]["kernel"] + layers[f"Dense_{i}"]["bias"])
        return x @ layers[f"Dense_{n - 1}"]["kernel"] + layers[f"Dense_{n - 1}"]["bias"]

    obs = np.random.default_rng(17).normal(size=(9, obs_size))
    mean, _ = nets.policy(params, jnp.asarray(obs, jnp.float32))
    close(mean, mlp(a, obs), atol=1e-6)
    close(nets.value(params, jnp.asarray(obs, jnp.float32)), mlp(c, obs)[:, 0], atol=1e-4)
    # not tanh: a tanh MLP on the same parameters gives other values
    assert np.abs(np.asarray(nets.value(params, jnp.asarray(obs, jnp.float32)))
                  - _tanh_mlp(c, obs)[:, 0]).max() > 1e-3


def _tanh_mlp(layers, x):
    n = len(layers)
    for i in range(n - 1):
        x = np.tanh(x @ layers[f"Dense_{i}"]["kernel"] + layers[f"Dense_{i}"]["bias"])
    return x @ layers[f"Dense_{n - 1}"]["kernel"] + layers[f"Dense_{n - 1}"]["bias"]
