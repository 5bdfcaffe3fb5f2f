"""Sweep traced hyperparameters over a grid × seeds as one compiled program and write one directory.

    python -m experiments.sweep env=inverted_double_pendulum eps1=[0.2,0.4,0.8] eps2=[0.4,0.8] seeds=5
    python -m experiments.sweep env=hopper algo=gedisc eps_b=[0,0.2,0.4,0.45,0.5] seeds=5 memory_gb=40

Every key given a list is a grid axis; it must be a traced hyperparameter (eps1, eps2, eps_b, j_target,
lr_scale, gamma, lam, ...); every other key=value is as in experiments.run (its --help lists the envs,
algorithms, presets and keys). Before compiling, the device
memory the vmapped program needs is estimated (buffer size × points × seeds) and the grid split into
equal groups if it does not fit (``memory_gb=`` overrides the device's memory). Writes
<out>/sweep_<env>_<algo>_<timestamp>/: config.yaml, sweep.csv and sweep.md (per point: final and
whole-training eval return, mean ± std and 95 % bootstrap CI over seeds), curves.png (one line per point),
returns.png (a heatmap for two axes, a line plot for one), and one run directory per point (point_<i>/:
eval.csv, metrics.csv, summary.json, curve.png), readable by experiments.plot.
"""
from __future__ import annotations

import sys

from gedisc_jax.cli.sweep import sweep_main
from gedisc_jax.cli.process import run_command

USAGE = "usage: python -m experiments.sweep KEY=[v1,v2,...] [KEY=[...]] [key=value ...]   (e.g. eps1=[0.2,0.4] seeds=5)"


def main(argv: list[str] | None = None) -> list[dict]:
    return sweep_main(sys.argv[1:] if argv is None else list(argv), __doc__, USAGE)


if __name__ == "__main__":
    run_command(main)
