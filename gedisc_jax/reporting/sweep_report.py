"""A sweep directory's own tables and figure: sweep.csv and sweep.md (per point: final and whole-training
eval return, mean ± std and 95 % bootstrap CI over seeds), curves.png (one line per point, from the points'
run directories) and returns.png (a heatmap for two grid axes, a line plot for one). The points' run
directories are ``results``'; ``host.sweep_directory.write_sweep`` writes both."""
from __future__ import annotations

import csv
from pathlib import Path

from .report import load_run, plot_curves
from .stats import FINAL_RETURN_TEXT, bootstrap_ci

SWEEP_CSV = "sweep.csv"  # a sweep directory with it has finished (resume=, experiments.campaign)
SWEEP_MD = "sweep.md"


def point_row(i: int, point: dict, seeds: int, final, mean) -> dict:
    """sweep.csv's row of point ``i``: its grid values, and of the final and whole-training return per seed
    (``final``, ``mean``: [seeds]) the mean, std and 95 % bootstrap CI of the mean over seeds."""
    row = dict(point=i, **point, seeds=seeds)
    for name, per_seed in (("final", final), ("mean", mean)):
        low, high = bootstrap_ci(per_seed, n_boot=10_000, ci=0.95, seed=0)
        row.update({f"{name}_mean": float(per_seed.mean()), f"{name}_std": float(per_seed.std()),
                    f"{name}_ci_low": low, f"{name}_ci_high": high})
    return row


def write_sweep_report(sweep_dir: Path, result, rows: list[dict], point_dirs: list[Path], labels: list[str]) -> None:
    """sweep.csv, curves.png (the points' run directories ``point_dirs``, named ``labels``), returns.png and
    sweep.md of a finished sweep (``result``: a ``host.sweep.SweepResult``; ``rows``: ``point_row``'s)."""
    with open(sweep_dir / SWEEP_CSV, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot_curves(sweep_dir / "curves.png", [load_run(d, label=label) for d, label in zip(point_dirs, labels)])
    plot_returns(sweep_dir / "returns.png", result, rows)
    (sweep_dir / SWEEP_MD).write_text(sweep_markdown(result, rows))


def sweep_markdown(result, rows) -> str:
    """sweep.md: what was swept and how long it took, then a row per point (also printed at the end)."""
    keys = list(result.points[0])
    lines = [f"# Sweep of {', '.join(keys)}: {result.cfg.algo} on {result.cfg.env}", "",
             f"{len(rows)} points × {result.seeds} seeds × {result.cfg.env_steps:,} env steps, one compiled program "
             f"({result.plan.programs} call(s)); wall {result.wall_s:.0f} s, compile {result.compile_s:.0f} s. "
             f"Eval return: **final** = {FINAL_RETURN_TEXT}, **mean** = mean over all "
             "evaluations; mean ± std over seeds and the 95 % bootstrap CI of the mean.", "",
             "| " + " | ".join(keys) + " | final return | final 95% CI | mean return | mean 95% CI |",
             "|" + "---|" * (len(keys) + 4)]
    for r in rows:
        cells = [f"{r[k]:g}" for k in keys]
        for name in ("final", "mean"):
            cells += [f"{r[f'{name}_mean']:.1f} ± {r[f'{name}_std']:.1f}",
                      f"[{r[f'{name}_ci_low']:.1f}, {r[f'{name}_ci_high']:.1f}]"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_returns(path, result, rows) -> None:
    """Final and whole-training return per point: a heatmap over two grid axes, error bars over one
    (or over the point index for three or more)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    keys = list(result.points[0])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, name in zip(axes, ("final", "mean")):
        means = np.array([r[f"{name}_mean"] for r in rows])
        if len(keys) == 2:
            xs = list(dict.fromkeys(r[keys[1]] for r in rows))
            ys = list(dict.fromkeys(r[keys[0]] for r in rows))
            img = means.reshape(len(ys), len(xs))
            im = ax.imshow(img, cmap="viridis", aspect="auto")
            ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
            ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
            ax.set_xlabel(keys[1])
            ax.set_ylabel(keys[0])
            for (yi, xi), v in np.ndenumerate(img):
                ax.text(xi, yi, f"{v:.0f}", ha="center", va="center", color="w")
            fig.colorbar(im, ax=ax)
        else:
            x = [r[keys[0]] for r in rows] if len(keys) == 1 else list(range(len(rows)))
            low = means - np.array([r[f"{name}_ci_low"] for r in rows])
            high = np.array([r[f"{name}_ci_high"] for r in rows]) - means
            ax.errorbar(range(len(x)), means, yerr=[low, high], marker="o", capsize=3)
            ax.set_xticks(range(len(x)), [f"{v:g}" for v in x])
            ax.set_xlabel(keys[0] if len(keys) == 1 else "point")
            ax.set_ylabel("eval return")
            ax.grid(alpha=0.3)
        ax.set_title(f"{name} return (mean over {result.seeds} seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
