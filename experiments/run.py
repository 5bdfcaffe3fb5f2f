"""Train one (env, algo) on S seeds as one compiled program and write a run directory.

    python -m experiments.run preset=quick                 # a small CPU budget (≈ 4 min on 2 cores)
    python -m experiments.run env=humanoid seeds=5
    python -m experiments.run env=hopper algo=ppo total_steps=2000000 num_envs=32
    python -m experiments.run resume=runs/humanoid_gedisc_<timestamp>

Arguments are key=value (no dashes; a list is key=[a,b]); every key has a default in gedisc_jax/conf
(config.yaml, algo/<algo>.yaml, preset/<preset>.yaml). Writes a new directory <out>/<env>_<algo>_<timestamp>/
(config.yaml, eval.csv, metrics.csv, summary.json, curve.png, tb/); experiments.plot draws it again later.
"""
from __future__ import annotations

import sys

from gedisc_jax import faults
from gedisc_jax.host.cli import run_main

USAGE = "usage: python -m experiments.run [key=value ...]   (e.g. env=humanoid seeds=5 algo=ppo)"


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        from gedisc_jax.host.cli import choices_text

        print(__doc__ + "\n" + choices_text() + "\n\n" + USAGE)
        raise SystemExit(0)
    return run_main(argv)


if __name__ == "__main__":
    faults.cli(main)
