"""Comparison figures and tables from saved run directories (no training, no JAX).

One implementation for ``experiments.compare`` (right after training) and ``experiments.plot`` (later,
from the same files): both call ``load_runs`` on directories and ``write_report`` on what it returns.

    runs, info = load_runs(["runs/compare_20250101-120000"])
    markdown = write_report("runs/compare_20250101-120000", runs, **info)

writes ``curves.png`` (eval return, mean ± std over seeds, one panel per env, as the paper's Fig 4),
``reuse.png`` (reused batches n_act per iteration, mean over seeds, for runs that filter batches for
reuse: GeDISC, DISC; as Fig 2), ``diagnostics.png`` (Fig 3: max and min IS weight, inner and outer clip
fractions, mean ρ′ per iteration, mean ± std over seeds; a row per metric, a column per env),
``results.csv`` and ``results.md`` (with Table I's training-episode returns and games-won counts when the
runs recorded them).
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import warnings
from pathlib import Path

import numpy as np

from gedisc_jax import faults

from .results import (CONFIG_FILE, EVAL_COLUMNS, EVAL_FILE, METRICS_COLUMNS, METRICS_FILE, SUMMARY_FILE,
                      eval_axis_label, is_run_dir)
from .stats import FINAL_RETURN_TEXT, bootstrap_ci, final_return, mean_return, welch_t_test

MANIFEST = "comparison.json"  # written by experiments.compare into the comparison directory
N_BOOT, CI = 10_000, 0.95

RESULT_COLUMNS = [
    "env", "label", "algo", "seeds", "evals", "env_steps",
    "final_mean", "final_std", "final_ci_low", "final_ci_high",
    "mean_mean", "mean_std", "mean_ci_low", "mean_ci_high",
    "vs", "final_t", "final_dof", "final_p", "mean_t", "mean_dof", "mean_p",
    "wall_s", "compile_s", "run_dir",
]


# Fig 3's per-iteration diagnostics (metrics.csv columns) -> the y-axis label of their row in diagnostics.png
DIAGNOSTICS = {
    "max_is_weight": "max IS weight π_θ/μ (Fig 3a)",
    "min_is_weight": "min IS weight π_θ/μ (Fig 3a)",
    "inner_clip_frac": "inner clip fraction (Fig 3c)",
    "outer_clip_frac": "outer clip fraction (Fig 3c)",
    "mean_rho_prime": "mean ρ′ of the used batches (Fig 3d)",
}


class ReportError(ValueError):
    """A path that is not a run or comparison directory (one-line message)."""


@dataclasses.dataclass
class RunData:
    """What a run directory holds, as arrays."""

    dir: Path
    env: str
    algo: str
    label: str
    config: dict
    eval_steps: np.ndarray  # [n]
    eval_returns: np.ndarray  # [seeds, n]
    metric_steps: np.ndarray | None  # [iterations]
    n_act: np.ndarray | None  # [seeds, iterations]
    summary: dict | None
    # metrics.csv columns read for the figures (n_act and the DIAGNOSTICS present): name -> [seeds, iterations]
    metrics: dict = dataclasses.field(default_factory=dict)

    @property
    def seeds(self) -> int:
        return self.eval_returns.shape[0]

    @property
    def reuses_data(self) -> bool:
        """Decides per iteration how many old batches to reuse (GeDISC, DISC: M > 1 and a batch filter),
        so n_act is worth a figure; PPO (M = 1) and GePPO (always its M batches) are left out."""
        return (self.n_act is not None and int(self.config.get("num_batches", 1)) > 1
                and str(self.config.get("batch_filter", "none")) != "none")


# --- loading -------------------------------------------------------------------------------------

def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return [], []
    return rows[0], rows[1:]


def _pivot(seed_col, step_col, value_col) -> tuple[np.ndarray, np.ndarray]:
    """(steps [n], values [seeds, n]) from long-format columns; keeps steps every seed has."""
    seeds = sorted(set(seed_col))
    by_seed = {s: {} for s in seeds}
    for s, t, v in zip(seed_col, step_col, value_col):
        by_seed[s][t] = v
    steps = sorted(set.intersection(*(set(d) for d in by_seed.values()))) if seeds else []
    values = np.array([[by_seed[s][t] for t in steps] for s in seeds], dtype=np.float64)
    return np.array(steps, dtype=np.int64), values.reshape(len(seeds), len(steps))


def load_run(run_dir: str | os.PathLike, label: str | None = None) -> RunData:
    """Read config.yaml, eval.csv, metrics.csv (n_act and the DIAGNOSTICS) and summary.json of a run
    directory (the format of ``results``: its file names and columns)."""
    from omegaconf import OmegaConf

    d = Path(run_dir)
    if not is_run_dir(d):
        raise ReportError(f"{d} is not a run directory (no {CONFIG_FILE} and {EVAL_FILE} in it)")
    config = OmegaConf.to_container(OmegaConf.load(d / CONFIG_FILE), resolve=True)
    header, rows = _read_csv(d / EVAL_FILE)
    if header[:len(EVAL_COLUMNS)] != list(EVAL_COLUMNS):
        raise ReportError(f"{d / EVAL_FILE} does not start with the columns {', '.join(EVAL_COLUMNS)}")
    if not rows:
        raise ReportError(f"{d / EVAL_FILE} has no evaluations yet")
    eval_steps, eval_returns = _pivot([int(r[0]) for r in rows], [int(r[1]) for r in rows],
                                      [float(r[2]) for r in rows])
    metric_steps = n_act = None
    metrics = {}
    if (d / METRICS_FILE).is_file():
        header, rows = _read_csv(d / METRICS_FILE)
        seed, _, env_steps = METRICS_COLUMNS
        if rows and seed in header and env_steps in header:
            seed_col = [int(r[header.index(seed)]) for r in rows]
            step_col = [int(r[header.index(env_steps)]) for r in rows]
            for name in ("n_act", *DIAGNOSTICS):
                if name in header:
                    i = header.index(name)
                    metric_steps, metrics[name] = _pivot(seed_col, step_col, [float(r[i]) for r in rows])
            n_act = metrics.get("n_act")
    summary = json.loads((d / SUMMARY_FILE).read_text()) if (d / SUMMARY_FILE).is_file() else None
    algo = str(config.get("algo", "?"))
    label = label or (summary or {}).get("label") or algo
    return RunData(dir=d, env=str(config.get("env", "?")), algo=algo, label=str(label), config=config,
                   eval_steps=eval_steps, eval_returns=eval_returns, metric_steps=metric_steps, n_act=n_act,
                   summary=summary, metrics=metrics)


def load_runs(paths) -> tuple[list[RunData], dict]:
    """Runs of comparison directories (in their manifest's order) and of individual run directories.

    Returns (runs, info) where info = {reference, row_name, title} for ``write_report``: the reference
    of the t-tests is the comparison's (gedisc, or the ablation's default variant); for individual run
    directories it is gedisc when one of them is."""
    paths = [Path(p) for p in paths]
    runs: list[RunData] = []
    manifests = []
    for p in paths:
        if not p.is_dir():
            raise ReportError(f"{p} is not a directory")
        if is_run_dir(p):
            runs.append(load_run(p))
        elif (p / MANIFEST).is_file():
            m = json.loads((p / MANIFEST).read_text())
            manifests.append(m)
            done = [r for r in m.get("runs", []) if r.get("dir") and is_run_dir(p / r["dir"])]
            if not done:
                raise ReportError(f"{p} is a comparison directory with no finished run in it yet")
            runs.extend(load_run(p / r["dir"], label=r.get("label")) for r in done)
        else:
            subs = sorted(s for s in p.iterdir() if s.is_dir() and is_run_dir(s))
            if not subs:
                raise ReportError(f"{p} is neither a run directory nor a directory of runs "
                                  f"(no {CONFIG_FILE} + {EVAL_FILE} in it or in its sub-directories)")
            runs.extend(load_run(s) for s in subs)
    disambiguate_labels(runs)
    labels = {r.label for r in runs}
    if len(paths) == 1 and len(manifests) == 1:  # one comparison directory: its own reference and names
        m = manifests[0]
        reference = m.get("reference") if m.get("reference") in labels else None
        info = {"reference": reference, "row_name": m.get("row_name", "algorithm"), "title": m.get("title")}
    else:
        info = {"reference": "gedisc" if "gedisc" in labels else None, "row_name": "algorithm", "title": None}
    return runs, info


def disambiguate_labels(runs: list[RunData]) -> None:
    """Two runs of one env with the same label (e.g. the preset and a variant with j_target=0.003, each
    an ``experiments.compare`` of one algorithm) are told apart by the config keys they differ in. The run
    whose values of those keys are its algorithm's defaults (the preset) keeps its label, so it stays the
    reference of the Welch tests (``result_rows``); each other run gets the keys where it leaves the
    defaults (``gedisc (j_target=0.003)``). A key absent from an older run's config.yaml (added to the code
    after it ran, with a default that keeps results unchanged) counts as its default, not as a difference.
    Runs whose configs are the same get their directories' names."""
    from gedisc_jax.config import RUN_KEYS

    seen: dict = {}
    for r in runs:
        seen.setdefault((r.env, r.label), []).append(r)
    for group in seen.values():
        if len(group) < 2:
            continue
        defaults = _algo_defaults(group[0].algo, group[0].env)
        keys = sorted({k for r in group for k in r.config} - set(RUN_KEYS))

        def value(r, k):
            return repr(r.config.get(k, defaults.get(k)))

        differ = [k for k in keys if len({value(r, k) for r in group}) > 1]
        off_default = {id(r): [k for k in differ if k not in defaults or value(r, k) != repr(defaults[k])]
                       for r in group}
        presets = [r for r in group if differ and not off_default[id(r)]]
        preset = presets[0] if len(presets) == 1 else None  # several or none: every run named in full
        for r in group:
            if r is preset:
                continue
            shown = off_default[id(r)] if preset is not None else differ
            tags = ", ".join(f"{k}={r.config.get(k, defaults.get(k))}" for k in shown)
            r.label = f"{r.label} ({tags or r.dir.name})"


def _algo_defaults(algo: str, env: str) -> dict:
    """``algo``'s default config on ``env`` (config.load_defaults), or {} where it cannot be composed (an
    algorithm or env this version does not know): then every differing key is shown."""
    from gedisc_jax.config import load_defaults

    try:
        return load_defaults(algo, env)
    except Exception:  # noqa: BLE001 - an old run's names must not stop a report
        return {}


# --- tables --------------------------------------------------------------------------------------

def _ordered(values):
    return list(dict.fromkeys(values))


def result_rows(runs: list[RunData], reference: str | None = "gedisc") -> list[dict]:
    """One row per (env, label): final and whole-training mean eval return over seeds (mean, std,
    95% bootstrap CI of the mean) and Welch t-tests of ``reference`` against the row, on both."""
    rows = []
    for env in _ordered(r.env for r in runs):
        in_env = [r for r in runs if r.env == env]
        ref = next((r for r in in_env if r.label == reference), None)
        for r in in_env:
            per_seed = {"final": final_return(r.eval_returns), "mean": mean_return(r.eval_returns)}
            row = {"env": env, "label": r.label, "algo": r.algo, "seeds": r.seeds,
                   "evals": r.eval_returns.shape[1], "env_steps": int(r.eval_steps[-1])}
            for name, v in per_seed.items():
                low, high = bootstrap_ci(v, n_boot=N_BOOT, ci=CI, seed=0)
                row.update({f"{name}_mean": float(v.mean()), f"{name}_std": float(v.std()),
                            f"{name}_ci_low": low, f"{name}_ci_high": high})
            if ref is not None and r is not ref:
                row["vs"] = ref.label
                for name, fn in (("final", final_return), ("mean", mean_return)):
                    t, dof, p = welch_t_test(fn(ref.eval_returns), fn(r.eval_returns))
                    row.update({f"{name}_t": t, f"{name}_dof": dof, f"{name}_p": p})
            s = r.summary or {}
            row.update({"wall_s": s.get("wall_s"), "compile_s": s.get("compile_s"), "run_dir": str(r.dir)})
            rows.append({k: row.get(k) for k in RESULT_COLUMNS})
    return rows


def write_results_csv(path: str | os.PathLike, rows: list[dict]) -> None:
    f = io.StringIO()
    w = csv.DictWriter(f, fieldnames=RESULT_COLUMNS)
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if v is None else (f"{v:.6g}" if isinstance(v, float) else v))
                    for k, v in row.items()})
    faults.atomic_write(path, f.getvalue(), site="report")  # whole or not at all


def _num(x, fmt=".1f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def results_markdown(rows: list[dict], reference: str | None = "gedisc", row_name: str = "algorithm",
                     title: str | None = None) -> str:
    """results.md: the table of ``result_rows`` with a line saying what every number is."""
    envs = _ordered(r["env"] for r in rows)
    seeds = sorted({r["seeds"] for r in rows})
    title = title or f"Comparison on {', '.join(envs)}"
    lines = [f"# {title}", "",
             f"Eval return over {'/'.join(map(str, seeds))} seeds: **final** = {FINAL_RETURN_TEXT}, **mean** = mean of all evaluations of each seed (whole training); "
             f"mean ± std (ddof 0) over seeds, and the {CI:.0%} percentile-bootstrap CI of the mean "
             f"({N_BOOT:,} resamples of the seeds)."]
    has_t = reference is not None and any(r["vs"] for r in rows)
    if has_t:
        lines[-1] += (f" Welch t-test of {reference} against each row: t (two-sided p), "
                      f"t > 0 when {reference} is higher.")
    lines.append("")
    header = ["env", row_name, "seeds", "env steps", "final return", f"final {CI:.0%} CI", "mean return",
              f"mean {CI:.0%} CI"]
    if has_t:
        header += [f"final: t (p) vs {reference}", f"mean: t (p) vs {reference}"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        cells = [r["env"], r["label"], str(r["seeds"]), f"{r['env_steps']:,}"]
        for name in ("final", "mean"):
            cells += [f"{_num(r[f'{name}_mean'])} ± {_num(r[f'{name}_std'])}",
                      f"[{_num(r[f'{name}_ci_low'])}, {_num(r[f'{name}_ci_high'])}]"]
        if has_t:
            for name in ("final", "mean"):
                cells.append("—" if not r["vs"] else f"{_num(r[f'{name}_t'], '.2f')} ({_num(r[f'{name}_p'], '.3g')})")
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


TABLE1_METRICS = {"train_return_all": "average training-episode return over the whole run",
                  "train_return_last100": "average over the last 100 training episodes"}


def training_episode_means(run: RunData) -> dict[str, float | None]:
    """Mean over seeds of each Table I metric (from summary.json; None where a seed finished no episode)."""
    per_seed = (run.summary or {}).get("per_seed", [])
    out = {}
    for key in TABLE1_METRICS:
        values = [s.get(key) for s in per_seed]
        out[key] = float(np.mean(values)) if values and all(v is not None for v in values) else None
    return out


def games_won(runs: list[RunData]) -> tuple[list[dict], dict[str, dict[str, int]]]:
    """Table I: per env and label the metric means, and per metric how many envs (games) each label
    wins (highest mean over seeds; a tie counts for every label that reaches the maximum)."""
    labels = _ordered(r.label for r in runs)
    rows, wins = [], {m: {label: 0 for label in labels} for m in TABLE1_METRICS}
    for env in _ordered(r.env for r in runs):
        means = {r.label: training_episode_means(r) for r in runs if r.env == env}
        for label, m in means.items():
            rows.append({"env": env, "label": label, **m})
        for metric in TABLE1_METRICS:
            scored = {label: m[metric] for label, m in means.items() if m[metric] is not None}
            if len(scored) == len(means) and scored:
                best = max(scored.values())
                for label, v in scored.items():
                    wins[metric][label] += v == best
    return rows, wins


def table1_markdown(runs: list[RunData]) -> str:
    rows, wins = games_won(runs)
    envs = _ordered(r["env"] for r in rows)
    lines = ["## Training-episode returns and games won (Table I)", "",
             "Raw returns of finished training episodes, mean over seeds: **all** = " + TABLE1_METRICS["train_return_all"]
             + ", **last 100** = " + TABLE1_METRICS["train_return_last100"] + f". Games won: of {len(envs)} env(s), "
             "how many each row has the highest mean on (ties count for each).", "",
             "| env | algorithm | all | last 100 |", "|---|---|---|---|"]
    lines += [f"| {r['env']} | {r['label']} | {_num(r['train_return_all'])} | {_num(r['train_return_last100'])} |"
              for r in rows]
    lines += ["", "| algorithm | games won (all) | games won (last 100) |", "|---|---|---|"]
    lines += [f"| {label} | {wins['train_return_all'][label]} | {wins['train_return_last100'][label]} |"
              for label in wins["train_return_all"]]
    return "\n".join(lines) + "\n"


# --- figures -------------------------------------------------------------------------------------

def _grid(n: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncols = min(3, n)
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 3.8 * nrows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return plt, fig, list(axes.flat[:n])


def _colors(runs: list[RunData]) -> dict:
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return {label: cmap(i % 10) for i, label in enumerate(_ordered(r.label for r in runs))}


def _finish(plt, fig, axes, envs, ylabel, title: str, path) -> None:
    """Label every env panel (``ylabel``: one string, or one per env), then save and close the figure."""
    ylabels = [ylabel] * len(envs) if isinstance(ylabel, str) else ylabel
    for ax, env, label in zip(axes, envs, ylabels):
        ax.set_title(env)
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    fig.suptitle(title)
    fig.tight_layout()
    try:
        faults.save_figure(fig, path, site="report", dpi=120)
    finally:
        plt.close(fig)


def plot_curves(path: str | os.PathLike, runs: list[RunData]) -> None:
    """Fig 4 style: one panel per env, one line per algorithm (or variant), mean ± std over seeds."""
    envs = _ordered(r.env for r in runs)
    colors = _colors(runs)
    plt, fig, axes = _grid(len(envs))
    for ax, env in zip(axes, envs):
        for r in (r for r in runs if r.env == env):
            mean, std = r.eval_returns.mean(axis=0), r.eval_returns.std(axis=0)
            ax.plot(r.eval_steps, mean, color=colors[r.label], label=f"{r.label} ({r.seeds} seeds)")
            ax.fill_between(r.eval_steps, mean - std, mean + std, color=colors[r.label], alpha=0.2, linewidth=0)
    _finish(plt, fig, axes, envs, [_eval_label([r for r in runs if r.env == env]) for env in envs],
            "eval return, mean ± std over seeds", path)


def _eval_label(runs: list[RunData]) -> str:
    """The eval protocol of an env's runs (episodes, policy) from their configs; run directories written
    before ``eval_policy`` existed evaluated the mode."""
    labels = {eval_axis_label(int(r.config.get("eval_episodes", 5)), str(r.config.get("eval_policy", "mode")))
              for r in runs}
    return labels.pop() if len(labels) == 1 else "eval return (protocols differ: see configs)"


def plot_reuse(path: str | os.PathLike, runs: list[RunData]) -> bool:
    """Fig 2 style: reused batches n_act per iteration, mean over seeds, for every run that reuses data
    (``RunData.reuses_data``); one panel per env. Returns False (and writes nothing) if there is none."""
    reuse = [r for r in runs if r.reuses_data]
    if not reuse:
        return False
    envs = _ordered(r.env for r in reuse)
    colors = _colors(runs)
    plt, fig, axes = _grid(len(envs))
    for ax, env in zip(axes, envs):
        for r in (r for r in reuse if r.env == env):
            ax.plot(r.metric_steps, r.n_act.mean(axis=0), color=colors[r.label],
                    label=f"{r.label} (M = {r.config.get('num_batches')})")
    _finish(plt, fig, axes, envs, "reused batches n_act", "batches reused per iteration, mean over seeds", path)
    return True


def diagnostic_series(runs: list[RunData]) -> dict:
    """Fig 3's series: {(metric, env, label): (env steps, mean over seeds, std over seeds)} for every
    DIAGNOSTICS metric a run logged (NaN entries, e.g. an iteration with no valid sample, are skipped)."""
    out = {}
    for metric in DIAGNOSTICS:
        for r in runs:
            values = r.metrics.get(metric)
            if values is None or r.metric_steps is None:
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN column gives NaN, quietly
                mean, std = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
            out[(metric, r.env, r.label)] = (r.metric_steps, mean, std)
    return out


def plot_diagnostics(path: str | os.PathLike, runs: list[RunData]) -> dict:
    """Fig 3 style: one row per DIAGNOSTICS metric, one column per env, one line per algorithm (mean over
    seeds, ± std shaded), from metrics.csv. Returns what was drawn, read back from the axes:
    {(metric, env, label): (x, y)} (empty, and nothing written, if no run logged these metrics)."""
    series = diagnostic_series(runs)
    if not series:
        return {}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [m for m in DIAGNOSTICS if any(k[0] == m for k in series)]
    envs = _ordered(r.env for r in runs if any(k[1] == r.env for k in series))
    colors = _colors(runs)
    fig, axes = plt.subplots(len(metrics), len(envs), figsize=(4.6 * len(envs), 2.6 * len(metrics)),
                             squeeze=False, sharex="col")
    drawn = {}
    for i, metric in enumerate(metrics):
        for j, env in enumerate(envs):
            ax = axes[i, j]
            for (m, e, label), (steps, mean, std) in series.items():
                if (m, e) != (metric, env):
                    continue
                (line,) = ax.plot(steps, mean, color=colors[label], label=label, linewidth=1.2)
                ax.fill_between(steps, mean - std, mean + std, color=colors[label], alpha=0.2, linewidth=0)
                drawn[(metric, env, label)] = (np.asarray(line.get_xdata()), np.asarray(line.get_ydata()))
            if metric in ("max_is_weight", "min_is_weight", "mean_rho_prime"):
                ax.axhline(1.0, color="grey", linewidth=0.6, linestyle=":")
            if i == 0:
                ax.set_title(env)
            if i == len(metrics) - 1:
                ax.set_xlabel("env steps")
            if j == 0:
                ax.set_ylabel(DIAGNOSTICS[metric], fontsize="small")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize="small")
    fit_suptitle(fig, "IS-weight diagnostics per iteration (each the mean over its gradient steps), "
                      "mean ± std over seeds (Fig 3)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return drawn


def fit_suptitle(fig, title: str) -> None:
    """``title`` above every panel and inside the figure: wrapped onto as many lines as the width needs, the
    panels laid out below it."""
    import textwrap

    text = fig.suptitle(title)
    fig.canvas.draw()
    width = text.get_window_extent().width
    if width > 0.95 * fig.bbox.width:
        chars = max(20, int(len(title) * 0.95 * fig.bbox.width / width))
        text.set_text(textwrap.fill(title, chars))
    fig.tight_layout()  # tight_layout leaves room for a suptitle


def write_report(out_dir: str | os.PathLike, runs: list[RunData], reference: str | None = "gedisc",
                 row_name: str = "algorithm", title: str | None = None) -> str:
    """Write curves.png, reuse.png (if any run reuses data), diagnostics.png (if the runs logged Fig 3's
    metrics), results.csv and results.md into ``out_dir``; return results.md's text."""
    out = Path(out_dir)
    if not runs:
        raise ReportError("no runs to report on")
    plot_curves(out / "curves.png", runs)
    plot_reuse(out / "reuse.png", runs)
    plot_diagnostics(out / "diagnostics.png", runs)
    rows = result_rows(runs, reference)
    write_results_csv(out / "results.csv", rows)
    markdown = results_markdown(rows, reference, row_name, title)
    if any(training_episode_means(r)["train_return_all"] is not None for r in runs):
        markdown += "\n" + table1_markdown(runs)
    faults.atomic_write(out / "results.md", markdown, site="report")
    return markdown
