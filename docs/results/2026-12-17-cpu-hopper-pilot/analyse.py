"""The pilot's table from its run directories (eval.csv and config.yaml of every sweep point and PPO run):
    python docs/results/2026-12-17-cpu-hopper-pilot/analyse.py
Runs with the same config (all keys but seed, output and progress settings) are one row, their seeds pooled.
A seed is (base, i): run i of a command with seed=base has the key fold_in(PRNGKey(base), i) (runner.seed_keys),
so every command of the pilot runs 3 seeds of base 0 or of base 3, written 0:0–2 and 3:0–2. A row's label is
its algorithm and the keys where it differs from that algorithm's preset. Per row: final = mean of each
seed's last 5 evaluations (the sweep's and compare's definition), last eval = at 196,608 steps, mean =
whole-training mean; "final > 1,500" counts the seeds that learned to hop by then (the final returns are
skewed: most seeds end at 400-1,300, a few at 1,450-3,400); mean ± std over seeds (ddof 0, as the project's tables), 95 % percentile-bootstrap CI,
and Welch's t-test against PPO's row (gedisc_jax.reporting.stats)."""
import dataclasses
from pathlib import Path

import numpy as np

from gedisc_jax import Hyperparams, TrainConfig, preset
from gedisc_jax.config import RUN_KEYS, split_config
from gedisc_jax.reporting.report import load_run
from gedisc_jax.reporting.stats import bootstrap_ci, final_return, mean_return, welch_t_test

HERE = Path(__file__).resolve().parent
BUDGET = dict(env="hopper", total_steps=196608, lr_horizon_steps=1000000)
HOPS = 1500.0  # a seed's final return above this: it learned to hop (descriptive; the final returns are right-skewed here)
SWEEP_KEYS = ("grid",)  # what a sweep point's config.yaml holds beyond a run's
SAME_RUN = dict(eval_batch=64, host_vector="auto")  # when evaluations run and how host envs step: not what is computed


def run_config(config: dict) -> tuple[TrainConfig, Hyperparams]:
    """A run directory's config.yaml as the (TrainConfig, Hyperparams) it trained with (config.split_config:
    value_clip = null resolved to eps1), without the CLI's keys (seed, output, progress)."""
    flat = {k: v for k, v in config.items() if k not in RUN_KEYS + SWEEP_KEYS}
    cfg, hp = split_config(flat)
    return dataclasses.replace(cfg, **SAME_RUN), hp


def run_dirs():
    yield from sorted(d for d in HERE.glob("hopper_*_2*") if (d / "summary.json").is_file())  # finished
    for sweep in sorted(HERE.glob("sweep_hopper_*")):
        if (sweep / "sweep.csv").is_file():  # finished
            yield from sorted(sweep.glob("point_*"))


def text(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v).lower()


def label_of(cfg: TrainConfig, hp: Hyperparams) -> str:
    """The algorithm and the keys where the run differs from that algorithm's preset at the pilot's budget."""
    base_cfg, base_hp = preset(cfg.algo, **BUDGET)
    base_cfg = dataclasses.replace(base_cfg, **SAME_RUN)
    diff = [f"{f.name}={text(getattr(run, f.name))}" for run, base in ((cfg, base_cfg), (hp, base_hp))
            for f in dataclasses.fields(run) if getattr(run, f.name) != getattr(base, f.name)]
    return {"ppo": "PPO", "gedisc": "GeDISC"}.get(cfg.algo, cfg.algo) + (" " + ", ".join(diff) if diff else " preset")


def rows():
    """[(label, seeds, returns [seeds, evals], steps)], PPO's preset first."""
    groups: dict = {}
    for d in run_dirs():
        run = load_run(d)
        key = run_config(run.config)
        first = int(run.config["seed"])
        g = groups.setdefault(key, {"seeds": [], "returns": [], "steps": run.eval_steps})
        assert np.array_equal(g["steps"], run.eval_steps), d
        g["seeds"] += [(first, i) for i in range(run.seeds)]
        g["returns"].append(run.eval_returns)
    out = []
    for key, g in groups.items():
        assert len(set(g["seeds"])) == len(g["seeds"]), g["seeds"]
        out.append((label_of(*key), g["seeds"], np.concatenate(g["returns"]), g["steps"]))
    return sorted(out, key=lambda r: (not r[0].startswith("PPO preset"), r[0]))


def seed_text(seeds) -> str:
    """'0:0–2 3:0–2' for bases 0 and 3 with indices 0..2 each."""
    parts = []
    for base in sorted({b for b, _ in seeds}):
        idx = sorted(i for b, i in seeds if b == base)
        run = idx == list(range(idx[0], idx[-1] + 1))
        parts.append(f"{base}:{idx[0]}–{idx[-1]}" if run and len(idx) > 1 else f"{base}:" + ",".join(map(str, idx)))
    return " ".join(parts)


def main():
    table = rows()
    plot(table)
    ppo_final = final_return(table[0][2])
    print("| run | seeds | final (last 5 evals) | 95% CI | final > 1,500 | last eval | whole-training mean | "
          "Welch t, p vs PPO (final) |")
    print("|---|---|---|---|---|---|---|---|")
    for label, seeds, r, _ in table:
        f, last, m = final_return(r), r[:, -1], mean_return(r)
        lo, hi = bootstrap_ci(f)
        t, _, p = welch_t_test(f, ppo_final)
        vs = "—" if label.startswith("PPO preset") else f"{t:.2f}, {p:.3f}"
        print(f"| {label} | {seed_text(seeds)} | {f.mean():.1f} ± {f.std():.1f} | [{lo:.1f}, {hi:.1f}] | "
              f"{(f > HOPS).sum()}/{len(f)} | {last.mean():.1f} ± {last.std():.1f} | {m.mean():.1f} ± {m.std():.1f} | {vs} |")


def plot(table) -> None:
    """curves.png: mean eval return over seeds against env steps, one line per row (PPO in black; GeDISC
    dashed with the J_IS penalty at J_targ = 1e-3, dotted at a looser j_target, solid without the penalty)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 6))
    colours = plt.get_cmap("tab20").colors
    for i, (label, seeds, r, x) in enumerate(table):
        if label.startswith("PPO preset"):
            kw = dict(color="black", linewidth=2.5)
        else:  # dashed: the J_IS penalty at the preset's target; dotted: a looser target; solid: no penalty
            style = "-" if "is_penalty=false" in label else ":" if "j_target" in label else "--"
            kw = dict(linewidth=1.3, linestyle=style, color=colours[i % len(colours)])
        ax.plot(x, r.mean(axis=0), label=f"{label} ({len(seeds)} seeds)", **kw)
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return (mean over seeds)")
    ax.set_title("hopper, 196,608 steps with the 1M run's lr schedule (CPU pilot)")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(HERE / "curves.png", dpi=110)


if __name__ == "__main__":
    main()
