"""Start-up of a process that trains: the persistent compilation cache and, for a run over several hosts,
``jax.distributed``. Both must happen before anything touches a device. Also the filters that keep three
harmless third-party messages off the console (``quiet_known_noise``, ``filter_stderr``)."""
from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import os
import subprocess
import sys
import warnings

import jax

# --- harmless messages a user takes for errors: only these are dropped -----------------------------------
BRAX_UNMAINTAINED = r"Brax System, piplines and environments are not actively being maintained"
# mujoco.mjx.warp prints these (print, not logging) when the optional warp package is absent
WARP_PRINTS = ("Failed to import warp:", "Failed to import mujoco_warp:")
XLA_SLOW_COMPILE = b"Very slow compile? If you want to file a bug"  # XLA's C++ alarm after 2 min of compiling


class _QuietWarpImport(importlib.abc.MetaPathFinder):
    """Imports ``mujoco.mjx.warp`` with the WARP_PRINTS lines of its stdout dropped."""

    def find_spec(self, name, path, target=None):
        if name != "mujoco.mjx.warp":
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        run = spec.loader.exec_module

        def exec_module(module):
            out = io.StringIO()
            try:
                with contextlib.redirect_stdout(out):
                    run(module)
            finally:
                kept = [line for line in out.getvalue().splitlines(True) if not line.startswith(WARP_PRINTS)]
                sys.stdout.write("".join(kept))

        spec.loader.exec_module = exec_module
        return spec


def quiet_known_noise() -> None:
    """Drop Brax's "not actively being maintained" warning and mujoco's "Failed to import warp" lines (both
    harmless: this package uses neither Brax's pipelines nor warp). Call before brax or mujoco is imported."""
    warnings.filterwarnings("ignore", message=BRAX_UNMAINTAINED, category=UserWarning)
    if not any(isinstance(f, _QuietWarpImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietWarpImport())


# The child process that filters fd 2: it passes every byte on except XLA's slow-compile alarm (a log line
# naming slow_operation_alarm.cc, then the alarm text between two lines of asterisks). It ignores SIGINT and
# SIGTERM (the command handles them) and ends when every writer has closed the pipe, after the command exits.
_STDERR_FILTER = r"""
import os, signal
signal.signal(signal.SIGINT, signal.SIG_IGN); signal.signal(signal.SIGTERM, signal.SIG_IGN)
held, pending = [], b""
def out(b):
    while b:
        b = b[os.write(1, b):]
while True:
    data = os.read(0, 65536)
    if not data:
        out(b"".join(held) + pending); break
    lines = (pending + data).split(b"\n")
    pending = lines.pop()
    for line in (l + b"\n" for l in lines):
        if not held and b"slow_operation_alarm.cc" not in line:
            out(line); continue
        held.append(line)
        if ALARM in b"".join(held) and sum(l.strip() == b"*" * 32 for l in held) >= 2:
            held = []  # the whole alarm: dropped
        elif len(held) > 8:
            out(b"".join(held)); held = []  # not the alarm after all
    if pending and not held:
        out(pending); pending = b""
"""


def filter_stderr() -> None:
    """Route this process's fd 2 (C++ logs included) through ``_STDERR_FILTER``, which drops XLA's
    "Very slow compile? If you want to file a bug…" alarm (a compile of more than 2 minutes, normal on a
    2-core CPU) and passes everything else on. For a command's process only (``cli.process.run_command``)."""
    if getattr(filter_stderr, "child", None) is not None:
        return
    read_end, write_end = os.pipe()
    code = f"ALARM = {XLA_SLOW_COMPILE!r}\n" + _STDERR_FILTER
    try:
        child = subprocess.Popen([sys.executable, "-S", "-c", code], stdin=read_end, stdout=2, close_fds=True)
    except OSError:
        os.close(read_end)
        os.close(write_end)
        return
    os.close(read_end)
    sys.stderr.flush()
    filter_stderr.original = os.dup(2)
    os.dup2(write_end, 2)
    os.close(write_end)
    filter_stderr.child = child


def end_stderr_filter(timeout_s: float = 2.0) -> None:
    """Before the process exits: fd 2 back to the terminal, and the filter's last lines written out first."""
    child = getattr(filter_stderr, "child", None)
    if child is None:
        return
    try:
        sys.stderr.flush()
    except (OSError, ValueError):
        pass
    os.dup2(filter_stderr.original, 2)  # this process's write end closes: the filter sees the end of its input
    filter_stderr.child = None
    try:
        child.wait(timeout_s)  # worker processes that still hold the pipe keep it open: do not wait for them
    except subprocess.TimeoutExpired:
        pass

DEFAULT_COMPILE_CACHE = "~/.cache/gedisc_jax/xla"
_cache_dir_in_use: list = []  # set once per process


def initialize_distributed() -> None:
    """Join a multi-process run (one process per host, each driving its local GPUs). Coordinator,
    process count and id come from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID when
    set, else from the cluster (SLURM, Open MPI, …). Must run before anything touches a device."""
    if jax.distributed.is_initialized():
        return
    env = lambda name: int(os.environ[name]) if os.environ.get(name) else None
    jax.distributed.initialize(coordinator_address=os.environ.get("JAX_COORDINATOR_ADDRESS"),
                               num_processes=env("JAX_NUM_PROCESSES"), process_id=env("JAX_PROCESS_ID"))


def enable_compile_cache(path: str | None = DEFAULT_COMPILE_CACHE) -> str | None:
    """Turn on JAX's persistent compilation cache in ``path`` (None: off), so that a command run a second
    time loads its programs instead of compiling them. ``JAX_COMPILATION_CACHE_DIR``, when set, wins (jax
    reads it itself). Returns the directory in use, or None. Call before the first compile."""
    if _cache_dir_in_use:
        return _cache_dir_in_use[0]
    env_dir = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if env_dir:
        directory = env_dir
    elif path is None:
        return None
    else:
        directory = os.path.expanduser(str(path))
        os.makedirs(directory, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", directory)
    _cache_dir_in_use.append(directory)
    return directory


def join_processes(run_opts: dict) -> bool:
    """Start this process's part of a run (before anything touches a device): the persistent
    compilation cache (``compile_cache``; its directory printed once) and, when ``distributed=true``,
    the distributed run. Returns whether this process leads: process 0 of a distributed run, or the
    only process, writes results and prints progress, the others train their share."""
    first = not _cache_dir_in_use
    cache = enable_compile_cache(run_opts.get("compile_cache"))
    if run_opts.get("distributed"):
        initialize_distributed()
    lead = jax.process_index() == 0
    if lead and first and cache:
        print(f"compilation cache: {cache} (compile_cache=null turns it off)", flush=True)
    return lead


def share_path(path):
    """Process 0's ``path`` (a Path, or None if it could not make one) on every process of a distributed
    run; ``path`` itself in a single-process run."""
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
