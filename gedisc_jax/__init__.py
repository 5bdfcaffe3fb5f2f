"""gedisc-jax: GeDISC and its PPO-family baselines as pure, jitted JAX functions.

Pipeline, in the order data flows (one module per stage):
  envs → normalization → networks → rollout → buffer → advantage → batch_filter →
  objectives → update → evaluation;  train composes them; config holds the knobs.
"""
from .config import ConfigError, Hyperparams, TrainConfig, preset, split_config, validate
from gedisc_jax.core.train import Trainer, TrainState, make_train

__all__ = ["ConfigError", "Hyperparams", "TrainConfig", "Trainer", "TrainState", "make_train", "preset",
           "split_config", "validate"]
__version__ = "0.1.0"
