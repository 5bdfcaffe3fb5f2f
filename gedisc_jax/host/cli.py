"""The command line's glue, shared by every entry point (experiments.run, .sweep, .compare, .campaign, .plot)
and the tests: composing and checking a config from ``key=value`` overrides (one-line errors, exit 2),
loading a run to resume, and training one config into a run directory with its faults reported.

Nothing heavy is imported until the input is known to be good."""
from __future__ import annotations

import os
import sys
from typing import NoReturn

from gedisc_jax import config, faults
from gedisc_jax.config import RUN_KEYS, ConfigError, check_positive_int, split_config, validate, validate_run_options
from gedisc_jax.host.startup import join_processes, share_path
from gedisc_jax.reporting.console import Progress, print_table, run_header
from gedisc_jax.reporting.results import CONFIG_FILE, CURVE_FILE, SUMMARY_FILE


def fail(message: str) -> NoReturn:
    """A bad input: one line on stderr, exit code 2."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


HELP_HINT = "python -m experiments.run --help lists"  # the command that lists envs, algorithms, presets and keys


def closest(value, choices) -> str | None:
    """The valid choice nearest to ``value`` (difflib, case-insensitive), or None if none is near."""
    import difflib

    if not isinstance(value, str):
        return None
    by_lower = {str(c).lower(): str(c) for c in choices}
    match = difflib.get_close_matches(value.lower(), list(by_lower), n=1, cutoff=0.6)
    return by_lower[match[0]] if match else None


def unknown_value(what: str, shown: str, value, choices, listed: str) -> str:
    """The one line for a value that is not among ``choices``: ``shown`` (e.g. ``env='humanoidd'``), the
    closest choice, and either every choice (a few) or the command that lists them (``listed``: its noun)."""
    near = closest(value, choices)
    line = f"{shown} is not a known {what}"
    if near is not None:
        line += f"; did you mean {near}?"
    if len(choices) <= 12:
        return line + f" (choose one of: {', '.join(map(str, choices))})"
    return line + f" ({HELP_HINT} the {listed})"


def known_keys() -> list[str]:
    """Every key a ``key=value`` override may set: conf/config.yaml's, ``preset`` and any algorithm's own."""
    from omegaconf import OmegaConf

    keys = set(OmegaConf.load(config.CONF_DIR / "config.yaml").keys()) | {"preset"}
    for path in (config.CONF_DIR / "algo").glob("*.yaml"):
        keys |= set(OmegaConf.load(path).keys())
    return sorted(keys - {"defaults"})


def parse_argument(arg: str):
    """One ``key=value`` argument parsed as Hydra does, or a one-line error (exit 2) that says what is wrong:
    an option written ``--key=value``, an unclosed list or quote, something that is not key=value."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    if arg.startswith("-"):
        bare = arg.lstrip("-")
        fix = f"write {bare}" if "=" in bare else f"write {bare}=VALUE"
        fail(f"{arg!r}: arguments are key=value without dashes; {fix}")
    try:
        (o,) = OverridesParser.create().parse_overrides([arg])
        return o
    except Exception:  # Hydra's grammar errors are multi-line parser traces
        pass
    for opening, closing in ("[]", "{}", "()"):
        if arg.count(opening) != arg.count(closing):
            fail(f"{arg!r} has {arg.count(opening)} '{opening}' but {arg.count(closing)} '{closing}'; "
                 f"a list is written key=[a,b]")
    for quote in "'\"":
        if arg.count(quote) % 2:
            fail(f"{arg!r} has an unclosed {quote}; quote a value as key='a b' (inside your shell's quotes)")
    if "=" not in arg:
        fail(f"{arg!r} is not key=value ({HELP_HINT} the keys)")
    fail(f"cannot read {arg!r} as key=value (a list is key=[a,b], a string with spaces key='a b')")


def check_overrides(overrides: list[str], own: tuple = ()) -> list:
    """Every argument parsed (``parse_argument``), its key known (or in ``own``: a command's own keys) and an
    env, algo or preset value one that exists; else one line naming the value and the closest valid one."""
    from gedisc_jax.envs.registry import ENV_LISTS, ENV_NAMES

    keys = known_keys()
    parsed = []
    for arg in overrides:
        o = parse_argument(arg)
        key, value = o.key_or_group, o.value()
        if key not in keys and key not in own:
            fail(unknown_value("config key", repr(key), key, keys + list(own), "keys"))
        names = {"env": (ENV_NAMES, "env", "envs"), "algo": (config.ALGOS, "algorithm", "algorithms"),
                 "preset": (config.PRESETS, "preset", "presets")}
        if key in names and isinstance(value, str) and not o.is_sweep_override():
            choices, what, listed = names[key]
            if value not in choices and not (key == "env" and value in ENV_LISTS and "env" in own):
                fail(unknown_value(what, f"{key}={value!r}", value, choices, listed))
        parsed.append(o)
    return parsed


def compose(overrides: list[str]) -> dict:
    """``config.compose`` with its ConfigError as a one-line error (exit 2); names and keys checked first
    (``check_overrides``: the closest valid one suggested)."""
    check_overrides(overrides)
    try:
        return config.compose(overrides)
    except ConfigError as e:
        fail(str(e))


def choices_text() -> str:
    """What ``run --help`` lists: the envs, algorithms, presets and every config key."""
    import textwrap

    from gedisc_jax.envs.registry import ATARI_ENVS, ENV_NAMES

    def wrap(head, items, indent="  "):
        return f"{indent}{head}:\n" + textwrap.fill(", ".join(items), 100, initial_indent=indent + "  ",
                                                     subsequent_indent=indent + "  ")

    games = [e.split("/", 1)[1] for e in ATARI_ENVS]
    return "\n".join([
        "envs (env=NAME):",
        wrap("JAX physics (Brax/MJX) and gymnax", [e for e in ENV_NAMES if "/" not in e]),
        wrap("gymnasium, stepped on the host", [e for e in ENV_NAMES if e.startswith("gym/")]),
        wrap(f"Atari: atari/<Game>, {len(games)} games (envs=atari49 in experiments.compare)", games),
        wrap("algorithms (algo=NAME)", config.ALGOS, ""),
        wrap("presets (preset=NAME)", config.PRESETS, ""),
        wrap("keys (key=value; defaults and comments in gedisc_jax/conf/config.yaml, conf/algo/<algo>.yaml)",
             known_keys(), ""),
    ])


def positive_int(name: str, value) -> None:
    """``config.check_positive_int`` as a one-line error (exit 2)."""
    try:
        check_positive_int(name, value)
    except ConfigError as e:
        fail(str(e))


def check_run_keys(flat: dict) -> None:
    positive_int("seeds", flat["seeds"])
    positive_int("chunks", flat["chunks"])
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
    positive_int("keep_checkpoints", flat["keep_checkpoints"])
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
                 f"/{CONFIG_FILE})")
    if run_dir is None or not (run_dir / CONFIG_FILE).is_file():
        fail(f"resume={str(run_dir)!r} is not a run directory (no {CONFIG_FILE})")
    if (run_dir / SUMMARY_FILE).exists():
        fail(f"resume={str(run_dir)!r}: this run already finished ({SUMMARY_FILE} exists); nothing to resume")
    if not (run_dir / "checkpoints").is_dir():
        fail(f"resume={str(run_dir)!r} has no checkpoints/ (was it started with checkpoint_every > 0?)")
    flat = OmegaConf.to_container(OmegaConf.load(run_dir / CONFIG_FILE), resolve=True)
    defaults = OmegaConf.to_container(OmegaConf.load(config.CONF_DIR / "config.yaml"))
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


def run_follower(cfg, hp, run_opts: dict, checkpoints=None, resume: bool = False) -> dict:
    """A non-lead process of a distributed run: the same compiled program over its devices, no files of
    its own (it takes part in every checkpoint save and restore, which are collective)."""
    from gedisc_jax.host.runner import run
    from gedisc_jax.reporting.results import summarize

    try:
        result = run(cfg, hp, seeds=run_opts["seeds"], seed=run_opts["seed"], chunks=run_opts["chunks"],
                     checkpoints=checkpoints, resume=resume)
    finally:
        if checkpoints:
            checkpoints.close()
    return summarize(result, cfg.env, cfg.algo)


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

    from gedisc_jax.envs.host import HostEnvError
    from gedisc_jax.host.checkpoint import CheckpointError, Checkpoints, NoUsableCheckpoint
    from gedisc_jax.host.runner import NonFiniteError, blocks_per_chunk, run
    from gedisc_jax.reporting.results import (RunWriter, eval_axis_label, new_run_dir, plot_curve, summarize,
                                              write_summary)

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
                    faults.atomic_write(run_dir / CONFIG_FILE, OmegaConf.to_yaml(OmegaConf.create(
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
    print(run_header(cfg, seeds, run_dir), flush=True)
    import jax

    for note in (steps_note(cfg), autotune_note(cfg, jax.default_backend(), os.environ.get("XLA_FLAGS", "")),
                 resume_note(cfg) if resume_dir is not None else None):
        if note is not None:
            print(note, flush=True)
    devices = jax.devices()
    print(f"compiling for {jax.default_backend()} ({devices[0].device_kind} × {len(devices)}; one program for "
          f"all seeds)…", flush=True)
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
        plot_curve(run_dir / CURVE_FILE, result.eval_steps, result.eval_returns, shown,
                   f"{cfg.env}: {shown}, {seeds} seeds (mean ± std)",
                   eval_axis_label(cfg.eval_episodes, cfg.eval_policy))
        write_summary(run_dir / SUMMARY_FILE, summary)  # last: it marks the run as finished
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


def run_main(argv: list[str]) -> dict:
    """``python -m experiments.run``: a fresh run from overrides, or ``resume=RUN_DIR``."""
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
