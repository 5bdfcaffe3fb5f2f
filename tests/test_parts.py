"""core/parts.py: ``parts_of`` hands each algorithm preset the registry entries its docstring's table names."""
from __future__ import annotations

import pytest

from gedisc_jax.config import preset
from gedisc_jax.core import adaptation, batch_filter, objectives, pre_update, sampling
from gedisc_jax.core.parts import parts_of

TABLE = {  # part: (registry, GeDISC, PPO, DISC, GePPO), as core/parts.py's table
    "centre": (pre_update.CENTERS, "behaviour", "one", "behaviour", "behaviour"),
    "batch_filter": (batch_filter.BATCH_FILTERS, "joint", "none", "per_dim", "none"),
    "sampler": (sampling.SAMPLERS, "replacement", "shuffle", "replacement", "shuffle"),
    "objective": (objectives.OBJECTIVES, "clip", "clip", "disc", "clip"),
    "adv_norm": (objectives.ADV_NORMS, "truncated", "truncated", "truncated", "untruncated"),
    "lr_rule": (adaptation.LR_RULES, "anneal", "anneal", "anneal", "tv"),
    "alpha_rule": (adaptation.ALPHA_RULES, "code", "code", "code", "code"),
}


@pytest.mark.parametrize("column,algo", enumerate(["gedisc", "ppo", "disc", "geppo"], start=1))
def test_parts_of_each_preset_are_the_tables_entries(column, algo):
    cfg, _ = preset(algo)
    got = parts_of(cfg)._asdict()
    for part, row in TABLE.items():
        assert got[part] is row[0][row[column]], (algo, part)
