"""Console output of the commands: the training progress line (or bar), the closing tables of a run, a
comparison and a sweep's progress. Everything the CLI prints besides one-line errors comes from here."""
from __future__ import annotations

import sys
import time


class Progress:
    """A rich progress bar on a terminal; one plain line per chunk otherwise (logs, CI)."""

    def __init__(self, total_steps: int, seeds: int, enabled: bool):
        self.total, self.seeds, self.enabled = total_steps, seeds, enabled
        self.t0 = time.perf_counter()
        self.bar = None
        if enabled and sys.stdout.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, \
                TimeElapsedColumn

            self.bar = RichProgress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                                    TextColumn("{task.fields[info]}"), TimeElapsedColumn())
            self.task = self.bar.add_task("train", total=total_steps, info="")
            self.bar.start()

    def update(self, steps: int, eval_step: int, eval_mean: float) -> None:
        """``steps`` trained so far; the latest evaluation: its env step and mean return over seeds
        (evaluations run in groups of chunks, so it may lag the training)."""
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.t0
        sps = self.seeds * steps / max(elapsed, 1e-9)
        info = f"SPS {sps:,.0f} (all seeds) | eval return {eval_mean:,.1f} at {eval_step:,}"
        if self.bar:
            self.bar.update(self.task, completed=steps, info=info)
        else:
            print(f"steps {steps:,}/{self.total:,} | {info} | {elapsed:.0f}s", flush=True)

    def close(self) -> None:
        if self.bar:
            self.bar.stop()


def run_header(cfg, seeds: int, run_dir) -> str:
    """The line a run starts with: what trains, on what batch shape, into which directory."""
    memory = (f"replay {cfg.replay_size // cfg.num_steps} segments" if cfg.algo == "acer"
              else f"M = {cfg.num_batches}")
    return (f"{cfg.algo} on {cfg.env}: {seeds} seeds × {cfg.env_steps:,} env steps "
            f"(N = {cfg.num_envs} envs × {cfg.num_steps} steps, {memory}) → {run_dir}")


def print_table(summary: dict) -> None:
    """A finished run: final and whole-training mean eval return per seed, the Table I training-episode
    means, wall time and throughput."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{summary.get('label', summary['algo'])} on {summary['env']}: {summary['seeds']} seeds × "
                        f"{summary['env_steps_trained']:,} steps")
    for col in ("seed", "final eval return", "mean eval return"):
        table.add_column(col, justify="right")
    for row in summary["per_seed"]:
        table.add_row(str(row["seed"]), f"{row['final_eval_return']:.1f}", f"{row['mean_eval_return']:.1f}")
    table.add_row("mean ± std", f"{summary['final_eval_return_mean']:.1f} ± {summary['final_eval_return_std']:.1f}",
                  f"{summary['mean_eval_return_mean']:.1f}")
    console = Console(width=100)
    console.print(table)
    if summary.get("train_return_all_mean") is not None:
        console.print(f"training episodes (raw return, mean over seeds): all {summary['train_return_all_mean']:.1f} | "
                      f"last 100 {summary['train_return_last100_mean']:.1f}")
    console.print(f"wall {summary['wall_s']:.1f} s (compile {summary['compile_s']:.1f} s) | "
                  f"{summary['env_steps_per_s']:,.0f} env steps/s over all seeds")
    print(f"run directory: {summary['run_dir']}")


def print_comparison(markdown: str, runs: list[dict], cmp_dir) -> None:
    """A finished comparison: its results table (Markdown) and each program's wall time."""
    print()
    print(markdown)
    print("wall time per program (compile included):")
    for r in runs:
        print(f"  {r['env']:<24} {r['label']:<20} {r['wall_s']:8.1f} s (compile {r['compile_s']:.1f} s)")
    print(f"  {'total':<45} {sum(r['wall_s'] for r in runs):8.1f} s")
    print(f"comparison directory: {cmp_dir}")


def sweep_progress_line(group: int, steps: int, total_steps: int, eval_step: int, eval_mean: float) -> str:
    """One line per trained chunk of a sweep group."""
    return (f"group {group + 1}: steps {steps:,}/{total_steps:,} | "
            f"eval return (mean over the group's runs) {eval_mean:.1f} at {eval_step:,}")
