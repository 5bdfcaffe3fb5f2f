"""The pluggable parts an algorithm is built from, one registry per part, keyed by the config's names.

``parts_of(cfg)`` looks every part up once, when the trainer is built; the pipeline then calls the
entries it was handed and holds no ``if cfg.<part> == ...`` of its own. The config's valid choices are
these registries' keys (``config.validate``), and an algorithm preset (conf/algo/<name>.yaml) is a list
of parts: a new variant is an entry here (or a new part in a registry) plus a YAML file. Which equation
of the paper each part implements: docs/ALGORITHMS.md.

| part | registry | GeDISC | PPO | DISC | GePPO |
|---|---|---|---|---|---|
| centre of the inner clip (log ρ_k) | ``pre_update.CENTERS`` | behaviour | one | behaviour | behaviour |
| batch filter | ``batch_filter.BATCH_FILTERS`` | joint | none | per_dim | none |
| minibatch sampler | ``sampling.SAMPLERS`` | replacement | shuffle | replacement | shuffle |
| policy objective | ``objectives.OBJECTIVES`` | clip | clip | disc | clip |
| advantage-normalisation weight | ``objectives.ADV_NORMS`` | truncated | truncated | truncated | untruncated |
| learning-rate rule | ``adaptation.LR_RULES`` | anneal | anneal | anneal | tv |
| α_IS rule (with ``is_penalty``) | ``adaptation.ALPHA_RULES`` | code | — | code | — |
"""
from __future__ import annotations

from typing import Callable, NamedTuple

from .adaptation import ALPHA_RULES, LR_RULES
from .batch_filter import BATCH_FILTERS, BatchFilter
from .objectives import ADV_NORMS, OBJECTIVES, Objective
from .pre_update import CENTERS
from .sampling import SAMPLERS


class Parts(NamedTuple):
    """The parts of one config, looked up once (``parts_of``)."""

    centre: Callable
    batch_filter: BatchFilter
    sampler: Callable
    objective: Objective
    adv_norm: Callable
    lr_rule: type
    alpha_rule: Callable


def parts_of(cfg) -> Parts:
    return Parts(centre=CENTERS[cfg.center], batch_filter=BATCH_FILTERS[cfg.batch_filter],
                 sampler=SAMPLERS[cfg.sampler], objective=OBJECTIVES[cfg.objective],
                 adv_norm=ADV_NORMS[cfg.adv_norm], lr_rule=LR_RULES[cfg.lr_rule],
                 alpha_rule=ALPHA_RULES[cfg.alpha_rule])
