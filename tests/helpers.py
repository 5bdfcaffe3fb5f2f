"""Shared tiny configurations: the in-process learning tests and the CLI test use the very same
overrides, so their programs are identical and compile once (persistent compilation cache)."""
from __future__ import annotations

# inverted_pendulum (MJX), N = 16 envs × 32 steps = 512, eval every 2048 steps.
SMALL = ["env=inverted_pendulum", "num_envs=16", "batch_size=512", "eval_every=2048", "chunks=2"]
GEDISC_SMALL = SMALL + ["algo=gedisc", "total_steps=16384"]
PPO_SMALL = SMALL + ["algo=ppo", "total_steps=16384"]
# gymnax CartPole, N = 8 envs × 32 steps, M = 4: compiles in seconds (sharding and NaN tests).
CARTPOLE_TINY = dict(env="cartpole", num_envs=8, batch_size=256, num_batches=4, epochs=2, minibatches=4,
                     total_steps=2048, eval_every=1024, eval_episodes=2)


def config_from_overrides(overrides):
    """(TrainConfig, Hyperparams, run options) exactly as the CLI resolves them."""
    from gedisc_jax.config import RUN_KEYS, compose, split_config

    flat = compose(list(overrides))
    run_opts = {k: flat.pop(k) for k in RUN_KEYS}
    cfg, hp = split_config(flat)
    return cfg, hp, run_opts
DISC_SMALL = SMALL + ["algo=disc", "total_steps=16384"]
GEPPO_SMALL = SMALL + ["algo=geppo", "total_steps=16384"]
