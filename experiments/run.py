"""Train one (env, algo) on S seeds as one compiled program and write a run directory.

    python -m experiments.run preset=quick                 # a small CPU budget (≈ 4 min on 2 cores)
    python -m experiments.run env=humanoid seeds=5
    python -m experiments.run env=hopper algo=ppo total_steps=2000000 num_envs=32
    python -m experiments.run resume=runs/humanoid_gedisc_<timestamp>

Arguments are key=value (no dashes; a list is key=[a,b]); every key has a default: a train key's in
gedisc_jax/core/config.py, the run keys' in gedisc_jax/conf/config.yaml, and the presets of gedisc_jax/conf
(algo/<algo>.yaml, preset/<preset>.yaml) change them. Writes a new directory <out>/<env>_<algo>_<timestamp>/
(config.yaml, eval.csv, metrics.csv, summary.json, curve.png, tb/); experiments.plot draws it again later.
"""
from __future__ import annotations

import sys

from gedisc_jax.cli.run import run_main
from gedisc_jax.cli.process import run_command

USAGE = "usage: python -m experiments.run [key=value ...]   (e.g. env=humanoid seeds=5 algo=ppo)"


def main(argv: list[str] | None = None) -> dict:
    return run_main(sys.argv[1:] if argv is None else list(argv), __doc__, USAGE)


if __name__ == "__main__":
    run_command(main)
