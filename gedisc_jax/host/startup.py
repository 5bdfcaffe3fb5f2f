"""Start-up of a process that trains: the persistent compilation cache and, for a run over several hosts,
``jax.distributed``. Both must happen before anything touches a device."""
from __future__ import annotations

import os

import jax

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
