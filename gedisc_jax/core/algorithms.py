"""The algorithm registry: each ``algo=`` name, its trainer class and what it needs of the env.

An algorithm's parts are the keys of its preset, conf/algo/<name>.yaml (``parts.parts_of`` looks them up).
What else the host asks of an algorithm before anything is built (its own config checks, a run's memory, what
the run header says it keeps) its trainer class answers (``Trainer.validate_config``, ``run_bytes``,
``memory_text``), so no module outside the algorithm's own tests its name. A new algorithm with its own
iteration is a trainer class (a subclass of ``train.Trainer``) imported here and an entry of ``ALGORITHMS``.
"""
from __future__ import annotations

import dataclasses

from .acer import AcerTrainer
from .config import TrainConfig
from .train import Trainer


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """An ``algo=`` name: its trainer class (built by ``make_train``) and what it needs of the env."""

    trainer: type = Trainer
    factorised_policy: bool = False  # needs per-dimension policy ratios (DISC): continuous actions only
    discrete_only: bool = False  # a Q head over the actions (ACER): discrete actions only
    one_network: bool = False  # policy and Q heads on one tanh MLP of hidden (ACER): no critic_hidden, activation


ALGORITHMS = {
    "gedisc": Algorithm(),
    "ppo": Algorithm(),
    "disc": Algorithm(factorised_policy=True),
    "geppo": Algorithm(),
    "acer": Algorithm(trainer=AcerTrainer, discrete_only=True, one_network=True),  # its own iteration
}


def make_train(cfg: TrainConfig, run_axis: str | None = None) -> Trainer:
    """The trainer of ``cfg.algo``. Unlike PureJaxRL's ``make_train``, it returns the trainer, whose ``train``
    is the whole run as one pure function."""
    return ALGORITHMS[cfg.algo].trainer(cfg, run_axis=run_axis)
