"""gedisc-jax: GeDISC and its PPO-family baselines as pure, jitted JAX functions.

Layers, in the order data flows (README, "Package layout"; imports go one way):
  envs/       environments behind one pure, batched interface (jitted physics or host callbacks)
  core/       the jitted pipeline: networks → normalization → rollout → buffer → advantage → batch_filter →
              objectives → update, joined by train.Trainer; parts holds each algorithm's pluggable pieces
  host/       compiled runs, checkpoints, sweeps, process start-up, the command line's glue
  reporting/  run directories, comparison tables and figures, statistics, console output
config holds the knobs (docs/ALGORITHMS.md: the equations each one switches).
"""
from .config import ConfigError, Hyperparams, TrainConfig, preset, split_config, validate
from .core.train import Trainer, TrainState, make_train

__all__ = ["ConfigError", "Hyperparams", "TrainConfig", "Trainer", "TrainState", "make_train", "preset",
           "split_config", "validate"]
__version__ = "0.1.0"
