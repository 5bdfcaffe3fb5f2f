"""gedisc-jax: GeDISC and its PPO-family baselines as pure, jitted JAX functions.

Layers, in the order data flows (README, "Package layout"; imports go one way):
  envs/       environments behind one pure, batched interface (jitted physics or host callbacks)
  core/       the jitted pipeline, one file per stage in data-flow order: rollout → buffer → pre_update
              (normalization, advantage, batch_filter) → sampling → update (objectives) → adaptation, conducted by
              train.Trainer; parts holds the registries of pluggable pieces, algorithms the algo= names, config the
              structures a run is built from
  host/       compiled runs, checkpoints, sweeps, process start-up, the command line's glue
  reporting/  run directories, comparison tables and figures, statistics, console output
config composes and validates the knobs (docs/ALGORITHMS.md: the equations each one switches).
"""
from .config import ConfigError, Hyperparams, TrainConfig, preset, split_config, validate
from .core.algorithms import make_train
from .core.train import Trainer, TrainState

__all__ = ["ConfigError", "Hyperparams", "TrainConfig", "Trainer", "TrainState", "make_train", "preset",
           "split_config", "validate"]
__version__ = "0.1.0"
