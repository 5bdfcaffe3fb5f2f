"""Shared tiny configurations (the in-process learning tests and the CLI test use the very same overrides, so
their programs are identical and compile once) and the tolerances of the unit tests' NumPy comparisons."""
from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np

RTOL = 1e-5
ATOL = 1e-6


def f32(x):
    return np.asarray(x, dtype=np.float32)


def close(actual, desired, rtol=RTOL, atol=ATOL):
    np.testing.assert_allclose(np.asarray(actual, np.float64), np.asarray(desired, np.float64),
                               rtol=rtol, atol=atol)


# inverted_pendulum (MJX), N = 16 envs × 32 steps = 512, eval every 2048 steps.
SMALL = ["env=inverted_pendulum", "num_envs=16", "batch_size=512", "eval_every=2048", "chunks=2"]
GEDISC_SMALL = SMALL + ["algo=gedisc", "total_steps=16384"]
PPO_SMALL = SMALL + ["algo=ppo", "total_steps=16384"]
DISC_SMALL = SMALL + ["algo=disc", "total_steps=16384"]
GEPPO_SMALL = SMALL + ["algo=geppo", "total_steps=16384"]
# gymnax CartPole, N = 8 envs × 32 steps, M = 4: compiles in seconds (sharding and NaN tests).
CARTPOLE_TINY = dict(env="cartpole", num_envs=8, batch_size=256, num_batches=4, epochs=2, minibatches=4,
                     total_steps=2048, eval_every=1024, eval_episodes=2)
# CARTPOLE_TINY: 8 chunks of 16 iterations, a checkpoint after each chunk (the resume tests' reference run)
CHECKPOINT_CONFIG = {**CARTPOLE_TINY, "total_steps": 32768, "eval_every": 4096}
CHECKPOINT_ARGS = [f"{k}={v}" for k, v in CHECKPOINT_CONFIG.items()] + [
    "algo=gedisc", "chunks=8", "seeds=2", "checkpoint_every=16", "progress=false"]


def config_from_overrides(overrides):
    """(TrainConfig, Hyperparams, run options) exactly as the CLI resolves them."""
    from gedisc_jax.config import RUN_KEYS, compose, split_config

    flat = compose(list(overrides))
    run_opts = {k: flat.pop(k) for k in RUN_KEYS}
    cfg, hp = split_config(flat)
    return cfg, hp, run_opts


def final_checkpoint(run_dir) -> dict:
    """Every array of the newest checkpoint under ``run_dir`` (the whole train state)."""
    import orbax.checkpoint as ocp

    steps = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
    with ocp.CheckpointManager(run_dir / "checkpoints") as manager:
        restored = manager.restore(steps[-1], args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                                      logs=ocp.args.StandardRestore()))
    return {k: np.asarray(v) for k, v in restored["state"].items()}


def cnn_rollout(env, num_envs: int, steps: int, reward_scale: bool = False):
    """A Nature-CNN policy (fixed random weights) acting ``steps`` steps in ``num_envs`` envs of an Atari
    adapter through the rollout stage: (batch, stats, EpisodeLog of the rollout, normaliser after it)."""
    import jax

    from gedisc_jax.core.networks import make_networks
    from gedisc_jax.core.normalization import Normalizer
    from gedisc_jax.core.rollout import EpisodeLog, collect_rollout

    nets = make_networks(env.action_size, discrete=True, obs_ndim=3, network="nature_cnn")
    params = nets.init(jax.random.PRNGKey(0), env.obs_shape)

    @jax.jit
    def go(key):
        state = env.reset(key, num_envs)
        norm = Normalizer.create(env.obs_shape, num_envs, obs_norm=False, reward_scale=reward_scale)
        _, norm, batch, stats = collect_rollout(env, nets, params, state, norm, key, steps, 0.99)
        return batch, stats, EpisodeLog.create().record(stats), norm

    return go(jax.random.PRNGKey(1))


def fail_writes(monkeypatch, spec: str) -> None:
    """Make writes fail with ENOSPC, as a full disk does: ``spec`` is "site[:n],..." (the n-th write of each site
    fails; n = 1 if left out). Sites: a file name written whole or appended to (``eval.csv``, ``metrics.csv``,
    ``summary.json``, ``curve.png``, ``comparison.json``, …), ``tb`` (TensorBoard's event files: made, then
    flushed) and ``checkpoint`` (a save). Each write raises before it writes anything, as the OS would."""
    from gedisc_jax import faults
    from gedisc_jax.host.checkpoint import Checkpoints
    from gedisc_jax.reporting import results

    due = {name: int(n or 1) for name, _, n in (item.strip().partition(":") for item in spec.split(","))}
    count: dict[str, int] = {}

    def check(site, path):
        count[site] = count.get(site, 0) + 1
        if count[site] == due.get(site):
            error = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
            raise faults.WriteFailed(path, error) from error

    def wrap(owner, name, site_and_path):
        original = getattr(owner, name)

        def failing(*args, **kwargs):
            check(*site_and_path(*args, **kwargs))
            return original(*args, **kwargs)

        monkeypatch.setattr(owner, name, failing)

    wrap(faults, "atomic_write", lambda path, data, site=None: (site or Path(path).name, Path(path)))
    wrap(faults, "save_figure", lambda fig, path, site=None, **kw: (site or Path(path).name, Path(path)))
    wrap(faults.AppendFile, "append", lambda self, text: (self.site, self.path))
    wrap(results._EventFile, "__init__", lambda self, logdir: ("tb", Path(logdir)))
    wrap(results._EventFile, "flush", lambda self: ("tb", self._writer._file_name))
    wrap(Checkpoints, "save", lambda self, chunk, *a: ("checkpoint", self.step_dir(chunk)))
