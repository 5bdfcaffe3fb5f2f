"""Console output of the commands: the training progress line (or bar), the closing tables of a run, a
comparison's and a sweep's header, progress and closing lines. What the commands print besides one-line
errors and the lines that say how to continue comes from here."""
from __future__ import annotations

import sys
import time


class Progress:
    """A rich progress bar on a terminal; otherwise (logs, CI) one plain line per chunk trained and one per
    evaluation as it is written (evaluations run in groups of chunks, so they arrive after the training)."""

    def __init__(self, total_steps: int, seeds: int, enabled: bool):
        self.total, self.seeds, self.enabled = total_steps, seeds, enabled
        self.t0 = time.perf_counter()
        self.sps, self.latest_eval = "", ""  # the bar's info: throughput, newest evaluation
        self.bar = None
        if enabled and sys.stdout.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, \
                TimeElapsedColumn

            self.bar = RichProgress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                                    TextColumn("{task.fields[info]}"), TimeElapsedColumn())
            self.task = self.bar.add_task("train", total=total_steps, info="")
            self.bar.start()

    def trained(self, steps: int) -> None:
        """``steps`` env steps per seed trained so far (a chunk finished)."""
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.t0
        self.sps = f"SPS {self.seeds * steps / max(elapsed, 1e-9):,.0f} (all seeds)"
        if self.bar:
            self.bar.update(self.task, completed=steps, info=self.sps + self.latest_eval)
        else:
            print(f"steps {steps:,}/{self.total:,} | {self.sps} | {elapsed:.0f}s", flush=True)

    def evaluated(self, eval_steps, eval_means) -> None:
        """Evaluations just written: their env steps and mean returns over seeds, each shown once."""
        if not self.enabled or not len(eval_steps):
            return
        if self.bar:
            self.latest_eval = f" | eval return {float(eval_means[-1]):,.1f} at {int(eval_steps[-1]):,}"
            self.bar.update(self.task, info=self.sps + self.latest_eval)
            return
        for step, mean in zip(eval_steps, eval_means):
            print(f"eval return {float(mean):,.1f} at {int(step):,} steps (mean over {self.seeds} seeds)", flush=True)

    def close(self) -> None:
        if self.bar:
            self.bar.stop()


def run_header(cfg, seeds: int, run_dir) -> str:
    """The line a run starts with: what trains, on what batch shape, what it keeps (the algorithm's trainer
    says: M = <batches>, or ACER's replay segments), into which directory."""
    from gedisc_jax.core.algorithms import ALGORITHMS

    memory = ALGORITHMS[cfg.algo].trainer.memory_text(cfg)
    return (f"{cfg.algo} on {cfg.env}: {seeds} seeds × {cfg.env_steps:,} env steps "
            f"(N = {cfg.num_envs} envs × {cfg.num_steps} steps, {memory}) → {run_dir}")


def print_table(summary: dict) -> None:
    """A finished run: per seed the final return (mean of the last evaluations), the last evaluation and the
    whole-training mean eval return, the Table I training-episode means, wall time and throughput."""
    from rich.console import Console
    from rich.table import Table

    from gedisc_jax.reporting.results import summary_value
    from gedisc_jax.reporting.stats import FINAL_EVALS

    table = Table(title=f"{summary.get('label', summary['algo'])} on {summary['env']}: {summary['seeds']} seeds × "
                        f"{summary['env_steps_trained']:,} steps",
                  caption=f"final return = mean of the last {summary.get('final_evals', FINAL_EVALS)} evaluations")
    for col in ("seed", "final return", "last eval return", "mean eval return"):
        table.add_column(col, justify="right")
    for row in summary["per_seed"]:
        table.add_row(str(row["seed"]), f"{row['final_return']:.1f}", f"{summary_value(row, 'last_eval_return'):.1f}",
                      f"{row['mean_eval_return']:.1f}")
    table.add_row("mean ± std", f"{summary['final_return_mean']:.1f} ± {summary['final_return_std']:.1f}",
                  f"{summary_value(summary, 'last_eval_return_mean'):.1f} ± "
                  f"{summary_value(summary, 'last_eval_return_std'):.1f}",
                  f"{summary['mean_eval_return_mean']:.1f}")
    console = Console(width=100)
    console.print(table)
    if summary.get("train_return_all_mean") is not None:
        console.print(training_episodes_line(summary))
    console.print(f"wall {summary['wall_s']:.1f} s (compile {summary['compile_s']:.1f} s) | "
                  f"{summary['env_steps_per_s']:,.0f} env steps/s over all seeds")
    print(f"run directory: {summary['run_dir']}")


def training_episodes_line(summary: dict) -> str:
    """Table I's training-episode returns, and why they sit below the eval return: the training policy samples
    its actions (the evaluation takes the most likely one unless eval_policy=sample), and "all" averages from
    the first, untrained episodes (each env's staggered, cut-short first episode is left out)."""
    how = ("it samples its actions, where the eval takes the most likely one"
           if summary.get("eval_policy", "mode") == "mode" else "it samples its actions while it learns")
    return (f"training episodes (raw return, mean over seeds): all {summary['train_return_all_mean']:.1f} | "
            f"last 100 {summary['train_return_last100_mean']:.1f}\n"
            f"  (the training policy's own episodes: {how}, and 'all' averages them from step 0 on; each env's "
            f"staggered, cut-short first episode is left out)")


def comparison_header(title: str, programs: int, seeds: int, cmp_dir) -> str:
    """The line a comparison starts with."""
    return f"{title}: {programs} programs × {seeds} seeds → {cmp_dir}"


def program_kept_line(where: str, run_dir_name: str) -> str:
    """A resumed comparison's program that finished earlier (after a blank line)."""
    return f"\n{where}: finished earlier ({run_dir_name}), kept"


def program_wall_line(where: str, summary: dict) -> str:
    """A comparison's program that just finished: its wall and compile time."""
    return f"{where}: wall {summary['wall_s']:.1f} s (compile {summary['compile_s']:.1f} s)"


def print_comparison(markdown: str, runs: list[dict], cmp_dir) -> None:
    """A finished comparison: its results table (Markdown) and each program's wall time."""
    print()
    print(markdown)
    print("wall time per program (compile included):")
    for r in runs:
        print(f"  {r['env']:<24} {r['label']:<20} {r['wall_s']:8.1f} s (compile {r['compile_s']:.1f} s)")
    print(f"  {'total':<45} {sum(r['wall_s'] for r in runs):8.1f} s")
    print(f"comparison directory: {cmp_dir}")


def sweep_progress_line(group: int, steps: int, total_steps: int) -> str:
    """One line per trained chunk of a sweep group."""
    return f"group {group + 1}: steps {steps:,}/{total_steps:,}"


def sweep_eval_line(group: int, eval_step: int, eval_mean: float) -> str:
    """One line per evaluation of a sweep group, as it is written."""
    return f"group {group + 1}: eval return {eval_mean:.1f} at {eval_step:,} steps (mean over the group's runs)"


def sweep_header(grid: dict, points: int, seeds: int, cfg, sweep_dir) -> str:
    """The line a sweep starts with: the grid's keys, points × seeds, what trains, into which directory."""
    return (f"sweep of {', '.join(grid)}: {points} points × {seeds} seeds of {cfg.algo} on {cfg.env}, "
            f"{cfg.env_steps:,} env steps each → {sweep_dir}")


def sweep_resumed_line(done_groups) -> str:
    """A resumed sweep: the groups (0-based indices) kept from earlier."""
    return f"resuming: group(s) {', '.join(str(g + 1) for g in sorted(done_groups))} finished earlier, kept"


def print_sweep(markdown: str, sweep_dir) -> None:
    """A finished sweep: its table (sweep.md) and its directory."""
    print(markdown)
    print(f"sweep directory: {sweep_dir}")
