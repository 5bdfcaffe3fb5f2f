"""Train one (env, algo) on S seeds as one compiled program and write a run directory.

    python -m experiments.run env=humanoid seeds=5
    python -m experiments.run env=hopper algo=ppo total_steps=2000000 num_envs=32

Overrides are Hydra-style ``key=value``; defaults live in gedisc_jax/conf (config.yaml and algo/*.yaml).
"""
from __future__ import annotations

import os
import sys
import time
from typing import NoReturn

from gedisc_jax import faults
from gedisc_jax.config import (ALGOS, CONF_DIR, RUN_KEYS, ConfigError, split_config, suite_overlay,
                               validate, validate_run_options)

USAGE = "usage: python -m experiments.run [key=value ...]   (e.g. env=humanoid seeds=5 algo=ppo)"


def fail(message: str) -> NoReturn:
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def compose(overrides: list[str]) -> dict:
    """Resolve the config with Hydra, checking every override key first (one-line errors)."""
    from hydra import compose as hydra_compose, initialize_config_dir
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as e:  # Hydra's grammar errors are multi-line
        fail(f"cannot parse overrides {' '.join(overrides)!r}: {str(e).splitlines()[0]}")
    base = OmegaConf.load(CONF_DIR / "config.yaml")
    known = set(base.keys()) - {"defaults"}
    for path in sorted((CONF_DIR / "algo").glob("*.yaml")):  # keys of one algorithm only (e.g. acer's) too
        known |= set(OmegaConf.load(path).keys())
    for o in parsed:
        key = o.key_or_group
        if o.package or key.startswith(("+", "~")) or o.is_add() or o.is_delete():
            fail(f"override {o.input_line!r} adds or deletes keys; only key=value of existing keys is allowed")
        if key not in known:
            fail(f"unknown config key {key!r}; valid keys: {', '.join(sorted(known))}")
        if key == "algo" and o.value() not in ALGOS:
            fail(f"algo={o.value()!r} is not valid; choose one of: {', '.join(ALGOS)}")
        if o.is_sweep_override():
            fail(f"{o.input_line!r} is a sweep; use python -m experiments.sweep for grids")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        try:
            cfg = hydra_compose(config_name="config", overrides=overrides)
        except Exception as e:
            fail(str(e).splitlines()[0])
    flat = OmegaConf.to_container(cfg, resolve=True)
    # a suite preset (Table III for atari/<Game>) replaces the algo's defaults, not the user's overrides
    given = {o.key_or_group for o in parsed}
    flat.update({k: v for k, v in suite_overlay(flat["algo"], flat["env"]).items() if k not in given})
    return flat


def check_run_keys(flat: dict) -> None:
    for k in ("seeds", "chunks"):
        v = flat[k]
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            fail(f"{k}={v!r} must be a positive integer")
    if flat["compile_cache"] is not None and not isinstance(flat["compile_cache"], str):
        fail(f"compile_cache={flat['compile_cache']!r} must be a directory or null (no persistent compilation cache)")
    if isinstance(flat["seed"], bool) or not isinstance(flat["seed"], int) or flat["seed"] < 0:
        fail(f"seed={flat['seed']!r} must be a non-negative integer")
    for k in ("progress", "distributed"):
        if not isinstance(flat[k], bool):
            fail(f"{k}={flat[k]!r} must be true or false")
    v = flat["checkpoint_every"]
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        fail(f"checkpoint_every={v!r} must be a non-negative integer (iterations; 0 = no checkpoints)")
    v = flat["keep_checkpoints"]
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        fail(f"keep_checkpoints={v!r} must be a positive integer")
    try:
        validate_run_options(flat)
    except ConfigError as e:
        fail(str(e))


def resume_dir_arg(argv: list[str], what: str, keeps: str) -> tuple:
    """``resume=DIR`` (alone, or with progress=) of a run, comparison or sweep: (DIR or None, the
    progress= arguments). Any other argument is a one-line error, exit 2: a resumed ``what`` keeps its
    own arguments (``keeps``, a file inside DIR)."""
    from pathlib import Path

    directory, progress = None, []
    for a in argv:
        key, _, value = a.partition("=")
        if key == "resume":
            directory = Path(value)
        elif key == "progress":
            progress = [a]
        else:
            fail(f"{a!r} cannot be combined with resume=: a resumed {what} keeps its own arguments "
                 f"({directory or what.upper() + '_DIR'}/{keeps})")
    return directory, progress


def load_for_resume(argv: list[str]) -> tuple:
    """``resume=RUN_DIR`` (alone, or with progress=): the run's own saved config, validated."""
    from pathlib import Path

    from omegaconf import OmegaConf

    run_dir = None
    for a in argv:
        key, _, value = a.partition("=")
        if key == "resume":
            run_dir = Path(value)
        elif key != "progress":
            fail(f"{a!r} cannot be combined with resume=: a resumed run keeps its own config ({run_dir or 'RUN_DIR'}"
                 f"/config.yaml)")
    if run_dir is None or not (run_dir / "config.yaml").is_file():
        fail(f"resume={str(run_dir)!r} is not a run directory (no config.yaml)")
    if (run_dir / "summary.json").exists():
        fail(f"resume={str(run_dir)!r}: this run already finished (summary.json exists); nothing to resume")
    if not (run_dir / "checkpoints").is_dir():
        fail(f"resume={str(run_dir)!r} has no checkpoints/ (was it started with checkpoint_every > 0?)")
    flat = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"), resolve=True)
    defaults = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "config.yaml"))
    for k in RUN_KEYS:  # a run key added after that run was started: its default
        flat.setdefault(k, defaults[k])
    for a in argv:
        if a.startswith("progress="):
            flat["progress"] = a.partition("=")[2].lower() == "true"
    return (*split_run(flat), run_dir)


def split_run(flat: dict) -> tuple:
    """(cfg, hp, run_opts, train config) of a flat config, validated; a one-line error otherwise."""
    run_opts = {k: flat.pop(k) for k in RUN_KEYS}
    try:
        cfg, hp = split_config(flat)
        validate(cfg, hp)
    except ConfigError as e:
        fail(str(e))
    return cfg, hp, run_opts, flat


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


def print_table(summary: dict) -> None:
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


def resolve(overrides: list[str]) -> tuple:
    """Compose and validate one run's config: (cfg, hp, run_opts, flat_config), or a one-line error
    and exit code 2. Nothing heavy is imported and nothing is written."""
    flat = compose(overrides)
    check_run_keys(flat)
    return split_run(flat)


def steps_note(cfg) -> str | None:
    """The line that says total_steps is rounded down to whole eval periods (never done silently)."""
    if cfg.env_steps == cfg.total_steps:
        return None
    periods = f"{cfg.num_evals} eval period" + ("s" if cfg.num_evals != 1 else "")
    return (f"note: total_steps={cfg.total_steps} is not a multiple of eval_every={cfg.eval_every}: training "
            f"{cfg.env_steps:,} env steps ({periods}); choose a multiple of eval_every to train exactly total_steps")


def autotune_note(cfg, backend: str, xla_flags: str) -> str | None:
    """The line that says XLA's GPU autotuning is off for a network with convolutions: with
    ``--xla_gpu_autotune_level=0`` XLA takes cuDNN's first-listed conv algorithms, and GeDISC's Atari
    training ran 28× slower on an H100 (docs/BENCHMARKS.md, session 7). The network is the one training
    will choose (``networks.choose_network``); the env is built only when the flag is there."""
    import re

    if backend != "gpu" or not re.search(r"--xla_gpu_autotune_level=0(?!\d)", xla_flags):
        return None
    from gedisc_jax.envs import make_env
    from gedisc_jax.networks import TRUNKS, choose_network

    if choose_network(make_env(cfg.env).obs_shape, cfg.network) not in TRUNKS:  # TRUNKS: the conv trunks
        return None
    return ("note: XLA_FLAGS has --xla_gpu_autotune_level=0 and this network has convolutions: GeDISC on Atari "
            "trained 28x slower with it on an H100 (docs/BENCHMARKS.md); drop the flag to let XLA time cuDNN's algorithms")


def join_processes(run_opts: dict) -> bool:
    """Start this process's part of a run (before anything touches a device): the persistent
    compilation cache (``compile_cache``; its directory printed once) and, when ``distributed=true``,
    the distributed run. Returns whether this process leads: process 0 of a distributed run, or the
    only process, writes results and prints progress, the others train their share."""
    import jax

    from gedisc_jax.runner import _cache_dir_in_use, enable_compile_cache, initialize_distributed

    first = not _cache_dir_in_use
    cache = enable_compile_cache(run_opts.get("compile_cache"))
    if run_opts.get("distributed"):
        initialize_distributed()
    lead = jax.process_index() == 0
    if lead and first and cache:
        print(f"compilation cache: {cache} (compile_cache=null turns it off)", flush=True)
    return lead


def run_follower(cfg, hp, run_opts: dict, checkpoints=None, resume: bool = False) -> dict:
    """A non-lead process of a distributed run: the same compiled program over its devices, no files of
    its own (it takes part in every checkpoint save and restore, which are collective)."""
    from gedisc_jax.results import summarize
    from gedisc_jax.runner import run

    try:
        result = run(cfg, hp, seeds=run_opts["seeds"], seed=run_opts["seed"], chunks=run_opts["chunks"],
                     checkpoints=checkpoints, resume=resume)
    finally:
        if checkpoints:
            checkpoints.close()
    return summarize(result, cfg.env, cfg.algo)


def share_path(path):
    """Process 0's ``path`` (a Path, or None if it could not make one) on every process of a distributed
    run; ``path`` itself in a single-process run."""
    import jax

    if jax.process_count() == 1:
        return path
    from pathlib import Path

    import numpy as np
    from jax.experimental import multihost_utils

    data = np.zeros(4096, np.uint8)  # PATH_MAX: every process sends the same shape
    raw = np.frombuffer(str(path or "").encode(), np.uint8)
    data[:len(raw)] = raw
    shared = bytes(np.asarray(multihost_utils.broadcast_one_to_all(data))).rstrip(b"\0").decode()
    return Path(shared) if shared else None


def train_and_write(cfg, hp, run_opts: dict, flat_config: dict, *, name: str | None = None,
                    label: str | None = None, resume_dir=None, on_run_dir=None, continue_with: str | None = None) -> dict:
    """Train a validated config on ``run_opts['seeds']`` seeds as one compiled program and write a run
    directory under ``run_opts['out']`` (config.yaml, eval.csv, metrics.csv, tb/, summary.json,
    curve.png); print progress and the closing table. Returns the summary (summary.json's content).

    ``name`` is the run directory's prefix (default ``<env>_<algo>``); ``label`` names the run in
    plots and tables (default the algorithm; stored in summary.json when given). ``resume_dir``:
    continue that run from its newest usable checkpoint, in its own directory. ``on_run_dir(path)`` is
    called once the directory exists. Faults raise ``faults.Fault`` with the line to print: a write that
    fails (``WriteFailed``: the path, the OS error, the last good checkpoint), SIGINT/SIGTERM
    (``Interrupted``) — each saying how to continue (``continue_with``, default this command's
    ``resume=RUN_DIR``); no usable checkpoint to resume from (``NoUsableCheckpoint``, exit code 2)."""
    # Heavy imports only once the input is known to be good.
    from omegaconf import OmegaConf

    from gedisc_jax.checkpoint import CheckpointError, Checkpoints, NoUsableCheckpoint
    from gedisc_jax.results import RunWriter, eval_axis_label, new_run_dir, plot_curve, summarize, write_summary
    from gedisc_jax.runner import NonFiniteError, blocks_per_chunk, run

    lead = join_processes(run_opts)
    if resume_dir is None:
        run_dir, error = None, None
        if lead:
            try:
                run_dir = new_run_dir(run_opts["out"], name or f"{cfg.env}_{cfg.algo}")
            except OSError as e:
                run_dir, error = None, f"cannot create a run directory under out={run_opts['out']!r}: {e.strerror or e}"
            else:
                try:
                    faults.atomic_write(run_dir / "config.yaml", OmegaConf.to_yaml(OmegaConf.create(
                        {**flat_config, **run_opts})), site="config.yaml")
                except faults.WriteFailed as e:
                    error = f"{e}; nothing was trained"
                    run_dir = None
        run_dir = share_path(run_dir)  # the other processes need it for the (collective) checkpoints
        if run_dir is None:
            fail(error or "process 0 could not create the run directory (see its output)")
    else:
        run_dir = resume_dir
        if lead:
            print(f"resuming {run_dir} from its newest usable checkpoint", flush=True)
    if on_run_dir is not None and lead:
        on_run_dir(run_dir)
    resume_cmd = continue_with or f"python -m experiments.run resume={run_dir}"
    per_chunk = blocks_per_chunk(cfg.num_evals, run_opts["chunks"]) * cfg.iters_per_eval
    keep = run_opts["keep_checkpoints"]
    checkpoints = None
    if run_opts["checkpoint_every"] > 0 or resume_dir is not None:
        try:
            quiet = {} if lead else {"warn": lambda message: None}  # process 0 tells
            checkpoints = Checkpoints(run_dir, run_opts["checkpoint_every"], per_chunk, keep, **quiet)
        except CheckpointError as e:
            fail(str(e))
        if resume_dir is not None and not checkpoints.usable_steps():  # checksums, before anything compiles
            checkpoints.close()
            raise checkpoints._none_usable()
    stop = faults.active()
    if stop is not None and checkpoints is None:  # SIGTERM with checkpoint_every=0: a preemption checkpoint
        stop.checkpoint_factory = lambda: Checkpoints(run_dir, 0, per_chunk, keep)
    if not lead:
        return run_follower(cfg, hp, run_opts, checkpoints, resume=resume_dir is not None)
    seeds = run_opts["seeds"]
    print(f"{cfg.algo} on {cfg.env}: {seeds} seeds × {cfg.env_steps:,} env steps "
          f"(N = {cfg.num_envs} envs × {cfg.num_steps} steps, " + (f"replay {cfg.replay_size // cfg.num_steps} segments"
          if cfg.algo == "acer" else f"M = {cfg.num_batches}") + f") → {run_dir}", flush=True)
    import jax

    for note in (steps_note(cfg), autotune_note(cfg, jax.default_backend(), os.environ.get("XLA_FLAGS", ""))):
        if note is not None:
            print(note, flush=True)
    devices = jax.devices()
    print(f"compiling for {jax.default_backend()} ({devices[0].device_kind} × {len(devices)}; one program for "
          f"all seeds)…", flush=True)
    progress = None
    writer = None

    latest_eval = [0, float("nan")]  # (env step, mean return over seeds) of the newest evaluation

    def on_chunk(done_evals, steps, evals, metrics):
        nonlocal progress
        if progress is None:
            progress = Progress(cfg.env_steps, seeds, run_opts["progress"])
        writer.write_chunk(steps, evals, metrics)
        if len(steps):
            latest_eval[:] = [int(steps[-1]), float(evals[:, -1].mean())]
        progress.update(done_evals * cfg.eval_every, *latest_eval)

    try:
        try:
            writer = RunWriter(run_dir, seeds, cfg.batch_size)
            result = run(cfg, hp, seeds=seeds, seed=run_opts["seed"], chunks=run_opts["chunks"], on_chunk=on_chunk,
                         checkpoints=checkpoints, resume=resume_dir is not None)
        finally:
            if progress:
                progress.close()
            if writer:
                writer.close()
            if checkpoints:
                checkpoints.close()
        summary = summarize(result, cfg.env, cfg.algo)
        if label is not None:
            summary["label"] = label
        summary["run_dir"] = str(run_dir)
        shown = cfg.algo if label is None else label
        plot_curve(run_dir / "curve.png", result.eval_steps, result.eval_returns, shown,
                   f"{cfg.env}: {shown}, {seeds} seeds (mean ± std)",
                   eval_axis_label(cfg.eval_episodes, cfg.eval_policy))
        write_summary(run_dir / "summary.json", summary)  # last: it marks the run as finished
    except faults.Interrupted as e:
        raise faults.Interrupted(e.signum, e.iteration, e.checkpoint,
                                 interrupted_message(e, run_dir, resume_cmd, run_opts)) from None
    except OSError as e:  # a failed write (WriteFailed names its path; any other under the run directory)
        e = e if isinstance(e, faults.WriteFailed) else faults.WriteFailed(getattr(e, "filename", None) or run_dir, e)
        raise faults.Fault(f"{e}; {kept_message(run_dir, per_chunk, resume_cmd, e)}") from None
    except NoUsableCheckpoint:
        raise
    except (NonFiniteError, CheckpointError) as e:
        raise faults.Fault(str(e)) from None
    print_table(summary)
    return summary


def interrupted_message(e, run_dir, resume_cmd: str, run_opts: dict) -> str:
    """The one line an interrupted run prints: where it stopped and how to continue."""
    import signal

    if e.checkpoint is not None:
        return f"interrupted at iteration {e.iteration}; continue with: {resume_cmd}"
    why = "checkpoint_every=0" + (", preempt_checkpoint=false" if e.signum == signal.SIGTERM else "")
    return (f"interrupted at iteration {e.iteration}; no checkpoint was saved ({why}), so the run cannot be resumed: "
            f"its logs up to iteration {e.iteration} are in {run_dir}; start it again (with checkpoint_every > 0 "
            f"to be able to resume)")


def kept_message(run_dir, per_chunk: int, resume_cmd: str, error) -> str:
    """After a failed write: the last good checkpoint (left as it was) and how to continue."""
    import errno

    from gedisc_jax.checkpoint import CHECKPOINT_DIR, MANIFEST

    ckpt_dir = run_dir / CHECKPOINT_DIR
    good = sorted((int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit() and (p / MANIFEST).is_file()),
                  reverse=True) if ckpt_dir.is_dir() else []
    if not good:
        return f"no checkpoint was saved, so the run cannot be resumed: its logs so far are in {run_dir}; start it again"
    fix = "free some space" if error.errno in (errno.ENOSPC, errno.EDQUOT) else "fix the cause"
    return (f"the last good checkpoint is {ckpt_dir / str(good[0])} (iteration {(good[0] + 1) * per_chunk}), "
            f"left intact; {fix}, then continue with: {resume_cmd}")


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__ + "\n" + USAGE)
        raise SystemExit(0)
    with faults.reporting():
        if any(a.startswith("resume=") for a in argv):
            cfg, hp, run_opts, flat, run_dir = load_for_resume(argv)
            with faults.StopSignals(run_opts["preempt_checkpoint"]):
                return train_and_write(cfg, hp, run_opts, flat, resume_dir=run_dir)
        cfg, hp, run_opts, flat = resolve(argv)
        if run_opts["resume"] is not None:
            fail("resume= must be given on the command line")
        with faults.StopSignals(run_opts["preempt_checkpoint"]):
            return train_and_write(cfg, hp, run_opts, flat)


if __name__ == "__main__":
    faults.cli(main)
