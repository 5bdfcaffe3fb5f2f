"""Run directories: a new folder per run (never overwritten) with config, CSV logs, TensorBoard
events, a learning curve and a summary. The directory's format (its file names and CSV columns) is
defined once, below; ``report.load_run`` reads what is written here with the same names."""
from __future__ import annotations

import csv
import datetime as _dt
import json
import io
import logging
import math
import os
import time
from pathlib import Path

import numpy as np

from gedisc_jax import faults

from .stats import FINAL_EVALS, final_return, last_eval_return, mean_return

# --- the run directory's format: written here (and by host.training.train_and_write), read by report.load_run ---
CONFIG_FILE = "config.yaml"  # the flat train config and the run keys
EVAL_FILE = "eval.csv"  # one row per seed and evaluation (env step 0 first)
EVAL_COLUMNS = ("seed", "env_steps", "return")
METRICS_FILE = "metrics.csv"  # one row per seed and iteration: these columns, then the metrics' names, sorted
METRICS_COLUMNS = ("seed", "iteration", "env_steps")
SUMMARY_FILE = "summary.json"  # ``summarize``'s content; written last: it marks the run as finished
CURVE_FILE = "curve.png"
TB_DIR = "tb"  # TensorBoard events, one folder per seed: tb/seed_<s>/


def is_run_dir(d: Path) -> bool:
    """Whether ``d`` holds a run (its config and eval log; the other files may not be written yet)."""
    return (d / CONFIG_FILE).is_file() and (d / EVAL_FILE).is_file()


def new_run_dir(base: str | os.PathLike, name: str) -> Path:
    """Create ``base/name_<timestamp>`` (``_1``, ``_2``… appended if taken) atomically. A ``/`` in
    ``name`` (env names such as ``atari/Breakout``, ``gym/Hopper-v5``) becomes ``-``: one directory level."""
    base = Path(base)
    name = name.replace("/", "-").replace(os.sep, "-")
    base.mkdir(parents=True, exist_ok=True)
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    for i in range(10_000):
        path = base / (f"{name}_{stamp}" + (f"_{i}" if i else ""))
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    raise RuntimeError(f"could not create a new run directory under {base}")


class _EventFile:
    """TensorBoard scalars written synchronously (tensorboardX's SummaryWriter writes from a background
    thread, whose failure on a full disk is a traceback the run never hears of); same event-file format."""

    def __init__(self, logdir: Path):
        from tensorboardX.event_file_writer import EventsWriter

        # a NaN scalar is a value of the run (train_return before the first finished episode; a diverged loss,
        # which the run reports itself): written as NaN, without tensorboardX's "NaN or Inf found" warning
        logging.getLogger("tensorboardX.x2num").setLevel(logging.ERROR)
        self.dir = Path(logdir)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._writer = EventsWriter(str(self.dir / "events"))
        except OSError as e:
            raise faults.WriteFailed(self.dir, e) from e

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        from tensorboardX.proto import event_pb2
        from tensorboardX.summary import scalar

        event = event_pb2.Event(summary=scalar(tag, value), step=step, wall_time=time.time())
        try:
            self._writer.write_event(event)
        except OSError as e:
            raise faults.WriteFailed(self._writer._file_name, e) from e

    def flush(self) -> None:
        try:
            self._writer.flush()
        except OSError as e:
            raise faults.WriteFailed(self._writer._file_name, e) from e

    def close(self) -> None:
        try:
            self._writer.close()
        except OSError:
            pass


class RunWriter:
    """Streams eval.csv, metrics.csv and TensorBoard scalars while a run progresses. Each chunk's rows are
    written whole or not at all (a failed write cuts the file back and raises ``faults.WriteFailed``)."""

    def __init__(self, run_dir: Path, seeds: int, batch_size: int, tensorboard: bool = True):
        self.dir, self.seeds, self.batch_size = Path(run_dir), seeds, batch_size
        self._eval = faults.AppendFile(self.dir / EVAL_FILE)
        self._eval.append(_rows([list(EVAL_COLUMNS)]))
        self._metrics = None
        self._metric_names: list[str] = []
        self._iteration = 0
        self._tb = [_EventFile(self.dir / TB_DIR / f"seed_{s}") for s in range(seeds)] if tensorboard else None

    def write_chunk(self, eval_steps, eval_returns, metrics: dict) -> None:
        rows = []
        for j, step in enumerate(eval_steps):
            for s in range(self.seeds):
                rows.append([s, int(step), float(eval_returns[s, j])])
                if self._tb:
                    self._tb[s].add_scalar("eval/return", float(eval_returns[s, j]), int(step))
        if rows:  # a call brings metrics (one per chunk) or evaluations (a group of chunks), or both
            self._eval.append(_rows(rows))
        if metrics:
            if self._metrics is None:
                self._metric_names = sorted(metrics)
                self._metrics = faults.AppendFile(self.dir / METRICS_FILE)
                self._metrics.append(_rows([list(METRICS_COLUMNS) + self._metric_names]))
            n = next(iter(metrics.values())).shape[1]
            rows = []
            for i in range(n):
                it = self._iteration + i + 1
                for s in range(self.seeds):
                    row = [float(metrics[k][s, i]) for k in self._metric_names]
                    rows.append([s, it, it * self.batch_size] + row)
                    if self._tb:
                        for k, v in zip(self._metric_names, row):
                            self._tb[s].add_scalar(f"train/{k}", v, it * self.batch_size)
            self._metrics.append(_rows(rows))
            self._iteration += n
        for w in self._tb or []:
            w.flush()

    def close(self) -> None:
        self._eval.close()
        if self._metrics:
            self._metrics.close()
        for w in self._tb or []:
            w.close()


def _rows(rows) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


def summarize(result, env: str, algo: str) -> dict:
    """summary.json's content (``SUMMARY_FILE``): per seed the final return (``stats.final_return``: the
    mean of the last ``FINAL_EVALS`` evaluations), the last evaluation and the whole-training mean eval
    return, plus run facts."""
    ret = result.eval_returns
    final, last, whole = final_return(ret), last_eval_return(ret), mean_return(ret)
    return {
        "env": env,
        "algo": algo,
        "seeds": result.seeds,
        "seed": result.seed,
        "total_steps": result.cfg.total_steps,
        "env_steps_trained": result.cfg.env_steps,
        "eval_policy": result.cfg.eval_policy,
        "wall_s": round(result.wall_s, 2),
        "compile_s": round(result.compile_s, 2),
        "env_steps_per_s": round(result.sps, 1),
        "final_evals": FINAL_EVALS,  # final_return = mean of this many last evaluations
        "per_seed": [
            {"seed": s, "final_return": float(final[s]), "last_eval_return": float(last[s]),
             "mean_eval_return": float(whole[s]), **{k: _finite(v[s]) for k, v in result.train_episodes.items()}}
            for s in range(result.seeds)
        ],
        "final_return_mean": float(final.mean()),
        "final_return_std": float(final.std()),
        "last_eval_return_mean": float(last.mean()),
        "last_eval_return_std": float(last.std()),
        "mean_eval_return_mean": float(whole.mean()),
        # Table I metrics (training episodes, raw returns), mean over seeds
        **{f"{k}_mean": _finite(np.nanmean(v)) if np.isfinite(v).any() else None
           for k, v in result.train_episodes.items() if k != "train_episodes"},
    }


# summary.json written before the final return had one definition: its "final_eval_return*" keys held the
# last evaluation (what "last_eval_return*" holds now) and it had no final_return
_OLD_SUMMARY_KEYS = {"last_eval_return": "final_eval_return", "last_eval_return_mean": "final_eval_return_mean",
                     "last_eval_return_std": "final_eval_return_std"}


def summary_value(summary: dict, key: str):
    """``summary[key]`` of a summary.json (or of one of its ``per_seed`` entries), reading an older file's
    key under its old name; None when neither is there."""
    if key in summary:
        return summary[key]
    return summary.get(_OLD_SUMMARY_KEYS.get(key, key))


def _finite(x):
    """JSON has no NaN: a metric with no finished episode is null."""
    x = float(x)
    return x if math.isfinite(x) else None


EVAL_POLICY_WORDS = {"mode": "deterministic", "sample": "sampled actions"}


def eval_axis_label(episodes: int, policy: str) -> str:
    """The y-axis of an eval curve: how many episodes and which policy (``eval_policy``) it averages."""
    return f"eval return ({episodes} episodes, {EVAL_POLICY_WORDS[policy]})"


def plot_curve(path: Path, steps, returns, label: str, title: str, ylabel: str) -> None:
    """Mean ± std over seeds of the eval return, as the paper's Fig 4."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mean, std = returns.mean(axis=0), returns.std(axis=0)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, mean, label=label)
    ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("env steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    try:
        faults.save_figure(fig, path, dpi=120)
    finally:
        plt.close(fig)


def write_summary(path: Path, summary: dict) -> None:
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return str(x)
        return x

    faults.atomic_write(path, json.dumps(json.loads(json.dumps(summary, default=clean)), indent=2) + "\n")
