"""Compare algorithms (or ablation variants) over envs and seeds, then plot and tabulate them.

    python -m experiments.compare envs=[humanoid,ant] algos=[gedisc,ppo] seeds=5
    python -m experiments.compare ablation=first_clip env=humanoid seeds=5
    python -m experiments.compare envs=[inverted_pendulum] total_steps=16384 num_envs=16 batch_size=512
    python -m experiments.compare envs=atari49 algos=[gedisc,ppo] seeds=3    # Table I: games won

Every (env, algorithm) pair, or (env, variant) of an ablation, is one program over all seeds, trained by
experiments.run's code into a sub-directory of one new directory <out>/compare_<timestamp>/ (out=runs by
default). Then curves.png, reuse.png, diagnostics.png (Fig 3), results.csv and results.md are written there
(`python -m experiments.plot DIR` regenerates them). Any other key=value of experiments.run applies to
every program (`python -m experiments.run --help` lists the envs, algorithms, presets and keys). Every
program's config is checked before anything compiles.

Ablation presets (Fig 6), GeDISC variants (algo=NAME picks another algorithm to vary):
  first_clip   only the inner clip: eps2=inf, eps1 in {0.2, 0.4, 0.8, inf}
  second_clip  only the outer clip: eps1=inf, eps2 in {0.2, 0.4, 0.8, inf}
  eps_b        batch-filter threshold eps_b in {0, 0.2, 0.4, 0.45, 0.5}
  alpha        alpha_IS = 0 (is_penalty=false) vs the adaptive alpha_IS
"""
from __future__ import annotations

import sys

from gedisc_jax.cli.compare import compare_main
from gedisc_jax.cli.process import run_command

USAGE = ("usage: python -m experiments.compare [envs=[a,b]] [algos=[gedisc,ppo] | ablation=NAME] "
         "[key=value ...]")


def main(argv: list[str] | None = None) -> dict:
    return compare_main(sys.argv[1:] if argv is None else list(argv), __doc__, USAGE)


if __name__ == "__main__":
    run_command(main)
