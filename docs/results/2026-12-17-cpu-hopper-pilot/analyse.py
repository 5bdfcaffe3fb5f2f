"""The pilot's table from its run directories (eval.csv of every sweep point and of the PPO run):
    python docs/results/2026-12-17-cpu-hopper-pilot/analyse.py
Per row: final = mean of each seed's last 5 evaluations (the sweep's and compare's definition), at 196,608 =
the last evaluation, mean = whole-training mean; mean ± std over seeds (ddof 0, as the project's tables), 95 % percentile-bootstrap CI, and
Welch's t-test against PPO (gedisc_jax.reporting.stats)."""
import csv
import json
from pathlib import Path

import numpy as np

from gedisc_jax.reporting.report import load_run
from gedisc_jax.reporting.stats import bootstrap_ci, final_return, mean_return, welch_t_test

HERE = Path(__file__).resolve().parent


def curve(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """[seeds, evaluations] returns and their env steps, read as experiments.plot reads a run directory."""
    run = load_run(run_dir)
    return run.eval_returns, run.eval_steps


def runs():
    (ppo,) = HERE.glob("hopper_ppo_*")
    yield ("PPO (preset, seeds 0–2)", *curve(ppo))
    for sweep in sorted(HERE.glob("sweep_hopper_gedisc_*")):
        if not (sweep / "sweep.csv").is_file():  # not finished
            continue
        command = json.load(open(sweep / "sweep.json"))["command"]
        first = int(next((a.split("=", 1)[1] for a in command if a.startswith("seed=")), 0))
        reader = csv.DictReader(open(sweep / "sweep.csv"))
        axes = reader.fieldnames[1:reader.fieldnames.index("seeds")]  # point, <grid axes>, seeds, ...
        for row in reader:
            label = "GeDISC " + ", ".join(f"{k}={row[k]}" for k in row if k in axes)
            yield f"{label} (seeds {first}–{first + int(row['seeds']) - 1})", *curve(sweep / f"point_{row['point']}")


def main():
    table = list(runs())
    plot(table)
    ppo_final = final_return(table[0][1])
    print("| run | seeds | final (last 5 evals) | 95% CI | last eval | whole-training mean | Welch t, p vs PPO (final) |")
    print("|---|---|---|---|---|---|---|")
    for label, r, _ in table:
        f, last, m = final_return(r), r[:, -1], mean_return(r)
        lo, hi = bootstrap_ci(f)
        t, _, p = welch_t_test(f, ppo_final)
        vs = "—" if label.startswith("PPO") else f"{t:.2f}, {p:.3f}"
        print(f"| {label} | {len(r)} | {f.mean():.1f} ± {f.std():.1f} | [{lo:.1f}, {hi:.1f}] | "
              f"{last.mean():.1f} ± {last.std():.1f} | {m.mean():.1f} ± {m.std():.1f} | {vs} |")


def plot(table) -> None:
    """curves.png: mean eval return over seeds against env steps, one line per row (PPO in black)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    for label, r, x in table:
        kw = dict(color="black", linewidth=2.5) if label.startswith("PPO") else dict(linewidth=1.2)
        ax.plot(x, r.mean(axis=0), label=label, **kw)
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return (mean over 3 seeds)")
    ax.set_title("hopper, 196,608 steps with the 1M run's lr schedule (CPU pilot)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(HERE / "curves.png", dpi=110)


if __name__ == "__main__":
    main()
