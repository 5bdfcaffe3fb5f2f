"""Where a config is checked (docs/ARCHITECTURE.md, "Defaults and checks"): ``config.validate`` once on each path,
before anything compiles. A command checks in ``cli.arguments`` before anything is written and the runner trusts
it; the library's own entry points (``preset``, ``runner.run``, ``runner.run_sweep``, ``sweep.sweep``) refuse a
bad config called from Python."""
from __future__ import annotations

import dataclasses

import pytest

from gedisc_jax.config import ConfigError, preset

NOT_DIVISIBLE = "^batch_size=2048 is not divisible by num_envs=3; choose num_envs among the divisors of 2048$"


def test_the_library_entry_points_refuse_a_bad_config():
    from gedisc_jax.host import runner, sweep

    with pytest.raises(ConfigError, match=NOT_DIVISIBLE):
        preset("ppo", num_envs=3)
    cfg, hp = preset("ppo")
    bad = dataclasses.replace(cfg, num_envs=3)
    with pytest.raises(ConfigError, match=NOT_DIVISIBLE):
        runner.run(bad, hp)
    with pytest.raises(ConfigError, match=NOT_DIVISIBLE):
        runner.run_sweep(bad, [hp, hp])
    with pytest.raises(ConfigError, match=r"^eps1=-1.0 is out of range; valid: \(0.0, inf\]$"):
        sweep.sweep(cfg, hp, {"eps1": [0.2, -1.0]}, on_plan=None)


class Compiling(Exception):
    """Stands for the compile: the run got that far."""


def test_a_command_checks_its_config_once_and_the_runner_trusts_it(tmp_path, monkeypatch, capsys):
    from gedisc_jax.cli import arguments
    from gedisc_jax.host import runner, training

    checked = []
    validate = arguments.validate
    monkeypatch.setattr(arguments, "validate", lambda cfg, hp: checked.append((cfg.algo, hp.eps1)) or validate(cfg, hp))
    with pytest.raises(arguments.BadInput, match=NOT_DIVISIBLE):
        arguments.resolve(["algo=ppo", "num_envs=3"])
    cfg, hp, run_opts, flat = arguments.resolve(["algo=ppo", f"out={tmp_path}", "progress=false"])
    assert checked == [("ppo", 0.2), ("ppo", 0.2)]

    def checked_again(cfg, hp):
        raise AssertionError("the runner checked a config the command had checked")

    def compiling(*args, **kwargs):
        raise Compiling

    monkeypatch.setattr(runner, "validate", checked_again)
    monkeypatch.setattr(runner, "compiled_run", compiling)
    with pytest.raises(Compiling):
        training.train_and_write(cfg, hp, run_opts, flat)
    assert "compiling for" in capsys.readouterr().out
