"""Train one (env, algo) on S seeds as one compiled program and write a run directory.

    python -m experiments.run preset=quick                 # a small CPU budget (≈ 4 min on 2 cores)
    python -m experiments.run env=humanoid seeds=5
    python -m experiments.run env=hopper algo=ppo total_steps=2000000 num_envs=32
    python -m experiments.run resume=runs/humanoid_gedisc_<timestamp>

Overrides are Hydra-style ``key=value``; defaults live in gedisc_jax/conf (config.yaml, algo/*.yaml,
preset/*.yaml). The work is done by gedisc_jax.host.cli (shared with experiments.sweep and .compare).
"""
from __future__ import annotations

import sys

from gedisc_jax import faults
from gedisc_jax.host.cli import run_main

USAGE = "usage: python -m experiments.run [key=value ...]   (e.g. env=humanoid seeds=5 algo=ppo)"


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__ + "\n" + USAGE)
        raise SystemExit(0)
    return run_main(argv)


if __name__ == "__main__":
    faults.cli(main)
