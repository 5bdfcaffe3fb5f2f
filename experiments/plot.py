"""Regenerate a comparison's figures and tables from saved run directories, without training.

    python -m experiments.plot runs/compare_20250101-120000
    python -m experiments.plot runs/humanoid_gedisc_20250101-120000 runs/humanoid_ppo_20250101-130000
    python -m experiments.plot RUN_DIR [RUN_DIR ...] out=report/      (or --out report/)

Each RUN_DIR is a comparison directory (experiments.compare) or a run directory (experiments.run); the
files read are config.yaml, eval.csv, metrics.csv and summary.json. curves.png, reuse.png, diagnostics.png
(Fig 3), results.csv and results.md (the same functions as experiments.compare: gedisc_jax.reporting.report) go into the comparison
directory when there is exactly one, else into out=, else into a new report_<timestamp>/ beside the first run directory (inside it if it is a folder of runs).
"""
from __future__ import annotations

import sys

from gedisc_jax.cli.plot import plot_main


def main(argv: list[str] | None = None) -> str:
    return plot_main(sys.argv[1:] if argv is None else list(argv), __doc__)


if __name__ == "__main__":
    main()
