"""Training one validated config into a run directory (``train_and_write``): the directory, its checkpoints,
progress and the closing table, and every fault of the run as one line that says how to continue; the notes a
run prints before it compiles. Shared by every command that trains (run, compare, sweep's notes). The config
has passed ``config.validate`` already (the commands check it before anything is written), so the runner is
told not to check it again (``checked=True``)."""
from __future__ import annotations

import os

from gedisc_jax import faults
from gedisc_jax.faults import BadInput
from gedisc_jax.host.startup import join_processes, share_path
from gedisc_jax.reporting.console import Progress, print_table, run_header
from gedisc_jax.reporting.results import CONFIG_FILE, CURVE_FILE, SUMMARY_FILE


def steps_note(cfg) -> str | None:
    """The line that says total_steps is rounded down to whole eval periods (never done silently)."""
    if cfg.env_steps == cfg.total_steps:
        return None
    periods = f"{cfg.num_evals} eval period" + ("s" if cfg.num_evals != 1 else "")
    return (f"note: total_steps={cfg.total_steps} is not a multiple of eval_every={cfg.eval_every}: training "
            f"{cfg.env_steps:,} env steps ({periods}); choose a multiple of eval_every to train exactly total_steps")


def resume_note(cfg) -> str | None:
    """The line a resumed run of a host-stepped env prints: its engines' state was not in the checkpoint, so
    the runner resets its envs afresh (``runner.CompiledRun.fresh_envs``) and the run is not exact."""
    from gedisc_jax.envs.registry import host_stepped

    if not host_stepped(cfg.env, cfg.atari_engine):
        return None
    return (f"note: env={cfg.env} is stepped outside JAX; its episodes in flight at the checkpoint are lost and "
            f"restart from new resets, so the resumed run is not bit-identical to an uninterrupted one")


def autotune_note(cfg, backend: str, xla_flags: str) -> str | None:
    """The line that says XLA's GPU autotuning is off for a network with convolutions: with
    ``--xla_gpu_autotune_level=0`` XLA takes cuDNN's first-listed conv algorithms, and GeDISC's Atari
    training ran 28× slower on an H100 (docs/BENCHMARKS.md, session 7). The network is the one training
    will choose (``networks.choose_network``); the env is built only when the flag is there."""
    import re

    if backend != "gpu" or not re.search(r"--xla_gpu_autotune_level=0(?!\d)", xla_flags):
        return None
    from gedisc_jax.core.networks import TRUNKS, choose_network
    from gedisc_jax.envs.registry import make_env

    if choose_network(make_env(cfg.env).obs_shape, cfg.network) not in TRUNKS:  # TRUNKS: the conv trunks
        return None
    return ("note: XLA_FLAGS has --xla_gpu_autotune_level=0 and this network has convolutions: GeDISC on Atari "
            "trained 28x slower with it on an H100 (docs/BENCHMARKS.md); drop the flag to let XLA time cuDNN's algorithms")


def run_follower(cfg, hp, run_opts: dict, checkpoints=None, resume: bool = False, stop=None) -> dict:
    """A non-lead process of a distributed run: the same compiled program over its devices, no files of
    its own (it takes part in every checkpoint save and restore, which are collective)."""
    from gedisc_jax.host.runner import run
    from gedisc_jax.reporting.results import summarize

    try:
        result = run(cfg, hp, seeds=run_opts["seeds"], seed=run_opts["seed"], chunks=run_opts["chunks"],
                     checkpoints=checkpoints, resume=resume, stop=stop, checked=True)
    finally:
        if checkpoints:
            checkpoints.close()
    return summarize(result, cfg.env, cfg.algo)


def train_and_write(cfg, hp, run_opts: dict, flat_config: dict, *, name: str | None = None,
                    label: str | None = None, resume_dir=None, on_run_dir=None, continue_with: str | None = None,
                    stop: faults.StopSignals | None = None) -> dict:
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
    from gedisc_jax.envs.gymnasium import HostEnvError
    from gedisc_jax.host.checkpoint import CheckpointError, NoUsableCheckpoint
    from gedisc_jax.host.chunks import blocks_per_chunk
    from gedisc_jax.host.runner import NonFiniteError

    lead = join_processes(run_opts)
    if resume_dir is None:
        run_dir = make_run_dir(cfg, run_opts, flat_config, name, lead)
    else:
        run_dir = resume_dir
        if lead:
            print(f"resuming {run_dir} from its newest usable checkpoint", flush=True)
    if on_run_dir is not None and lead:
        on_run_dir(run_dir)
    resume_cmd = continue_with or f"python -m experiments.run resume={run_dir}"
    per_chunk = blocks_per_chunk(cfg.num_evals, run_opts["chunks"]) * cfg.iters_per_eval
    checkpoints = open_checkpoints(run_dir, run_opts, per_chunk, resume_dir is not None, lead, stop)
    if not lead:
        return run_follower(cfg, hp, run_opts, checkpoints, resume=resume_dir is not None, stop=stop)
    print_preamble(cfg, run_opts["seeds"], run_dir, resume_dir is not None)
    try:
        summary = train_logged(cfg, hp, run_opts, run_dir, checkpoints, resume_dir is not None, label, stop)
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
    except HostEnvError as e:  # a host env's worker died: one line, how to continue
        raise faults.Fault(f"{e}; {kept_message(run_dir, per_chunk, resume_cmd, None)}") from None
    print_table(summary)
    return summary


def make_run_dir(cfg, run_opts: dict, flat_config: dict, name: str | None, lead: bool):
    """A new run directory with its config.yaml (process 0 makes it, the others are told where); a
    ``BadInput`` if it cannot be made or written."""
    from omegaconf import OmegaConf

    from gedisc_jax.reporting.results import new_run_dir

    run_dir, error = None, None
    if lead:
        try:
            run_dir = new_run_dir(run_opts["out"], name or f"{cfg.env}_{cfg.algo}")
        except OSError as e:
            run_dir, error = None, f"cannot create a run directory under out={run_opts['out']!r}: {e.strerror or e}"
        else:
            try:
                faults.atomic_write(run_dir / CONFIG_FILE, OmegaConf.to_yaml(OmegaConf.create(
                    {**flat_config, **run_opts})), site="config.yaml")
            except faults.WriteFailed as e:
                error = f"{e}; nothing was trained"
                run_dir = None
    run_dir = share_path(run_dir)  # the other processes need it for the (collective) checkpoints
    if run_dir is None:
        raise BadInput(error or "process 0 could not create the run directory (see its output)")
    return run_dir


def open_checkpoints(run_dir, run_opts: dict, per_chunk: int, resuming: bool, lead: bool, stop):
    """The run's checkpoints (None when off), checked before anything compiles when resuming; without them,
    ``stop`` gets a factory for a SIGTERM's preemption checkpoint."""
    from gedisc_jax.host.checkpoint import CheckpointError, Checkpoints

    keep = run_opts["keep_checkpoints"]
    checkpoints = None
    if run_opts["checkpoint_every"] > 0 or resuming:
        try:
            quiet = {} if lead else {"warn": lambda message: None}  # process 0 tells
            checkpoints = Checkpoints(run_dir, run_opts["checkpoint_every"], per_chunk, keep, **quiet)
        except CheckpointError as e:
            raise BadInput(str(e)) from None
        if resuming and not checkpoints.usable_steps():  # checksums, before anything compiles
            checkpoints.close()
            raise checkpoints._none_usable()
    if stop is not None and checkpoints is None:  # SIGTERM with checkpoint_every=0: a preemption checkpoint
        stop.checkpoint_factory = lambda: Checkpoints(run_dir, 0, per_chunk, keep)
    return checkpoints


def print_preamble(cfg, seeds: int, run_dir, resuming: bool) -> None:
    """The run header, the notes that apply and the line naming the backend compiled for."""
    import jax

    print(run_header(cfg, seeds, run_dir), flush=True)
    for note in (steps_note(cfg), autotune_note(cfg, jax.default_backend(), os.environ.get("XLA_FLAGS", "")),
                 resume_note(cfg) if resuming else None):
        if note is not None:
            print(note, flush=True)
    devices = jax.devices()
    print(f"compiling for {jax.default_backend()} ({devices[0].device_kind} × {len(devices)}; one program for "
          f"all seeds)…", flush=True)


def train_logged(cfg, hp, run_opts: dict, run_dir, checkpoints, resuming: bool, label: str | None, stop) -> dict:
    """The run itself, its logs streamed after each chunk (eval.csv, metrics.csv, tb/, the progress line), then
    curve.png and summary.json (last: it marks the run as finished). Returns the summary."""
    from gedisc_jax.host.runner import run
    from gedisc_jax.reporting.results import RunWriter, eval_axis_label, plot_curve, summarize, write_summary

    seeds = run_opts["seeds"]
    progress = None
    writer = None

    def on_chunk(done_evals, steps, evals, metrics):
        nonlocal progress
        if progress is None:
            progress = Progress(cfg.env_steps, seeds, run_opts["progress"])
        writer.write_chunk(steps, evals, metrics)
        if metrics:
            progress.trained(done_evals * cfg.eval_every)
        progress.evaluated(steps, evals.mean(axis=0))

    try:
        writer = RunWriter(run_dir, seeds, cfg.batch_size)
        result = run(cfg, hp, seeds=seeds, seed=run_opts["seed"], chunks=run_opts["chunks"], on_chunk=on_chunk,
                     checkpoints=checkpoints, resume=resuming, stop=stop, checked=True)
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
    plot_curve(run_dir / CURVE_FILE, result.eval_steps, result.eval_returns, shown,
               f"{cfg.env}: {shown}, {seeds} seeds (mean ± std)",
               eval_axis_label(cfg.eval_episodes, cfg.eval_policy))
    write_summary(run_dir / SUMMARY_FILE, summary)  # last: it marks the run as finished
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

    from gedisc_jax.host.checkpoint import CHECKPOINT_DIR, MANIFEST

    ckpt_dir = run_dir / CHECKPOINT_DIR
    good = sorted((int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit() and (p / MANIFEST).is_file()),
                  reverse=True) if ckpt_dir.is_dir() else []
    if not good:
        return f"no checkpoint was saved, so the run cannot be resumed: its logs so far are in {run_dir}; start it again"
    fix = "free some space" if getattr(error, "errno", None) in (errno.ENOSPC, errno.EDQUOT) else "fix the cause"
    return (f"the last good checkpoint is {ckpt_dir / str(good[0])} (iteration {(good[0] + 1) * per_chunk}), "
            f"left intact; {fix}, then continue with: {resume_cmd}")
