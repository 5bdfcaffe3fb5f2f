"""Hyperparameter sweeps as one compiled program: a grid of traced hyperparameters × seeds is a ``vmap``.

    from gedisc_jax import preset
    from gedisc_jax.host.sweep import sweep
    cfg, hp = preset("gedisc", env="inverted_double_pendulum")
    result = sweep(cfg, hp, {"eps1": [0.2, 0.4, 0.8], "eps2": [0.4, 0.8]}, seeds=5)
    result.final_return  # [points, seeds]

Every grid point shares the same seed keys (common random numbers), so points differ only in their
hyperparameters. If the whole grid × seeds does not fit the device memory, the points are split into
equal groups (one compile serves every group); ``plan_sweep`` says how, before anything compiles.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import os
from typing import Callable, Mapping, Sequence

import numpy as np

from gedisc_jax import faults
from gedisc_jax.config import HYPERPARAM_KEYS, ConfigError, Hyperparams, TrainConfig, validate

MEMORY_FRACTION = 0.7  # of the device's memory that a sweep's programs may plan to use


def grid_points(grid: Mapping[str, Sequence[float]]) -> list[dict[str, float]]:
    """The Cartesian product of ``grid`` in row-major order (the last key varies fastest)."""
    for key, values in grid.items():
        if key not in HYPERPARAM_KEYS:
            raise ConfigError(f"{key!r} cannot be swept (it is not a traced hyperparameter); "
                              f"sweepable: {', '.join(HYPERPARAM_KEYS)}")
        if not isinstance(values, (list, tuple)) or not values:
            raise ConfigError(f"{key}={values!r} must be a non-empty list of values")
    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def device_memory_bytes() -> int:
    """The first local device's memory (GPU: XLA's limit); the host's physical memory on the CPU."""
    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"])
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


@dataclasses.dataclass(frozen=True)
class SweepPlan:
    points: int
    seeds: int
    run_bytes: int
    budget_bytes: int  # per device
    points_per_program: int
    devices: int = 1  # the run axis is sharded over them, so a program may use devices × budget_bytes

    @property
    def programs(self) -> int:
        return self.points // self.points_per_program

    def describe(self) -> str:
        gb = 1024 ** 3
        need = self.run_bytes * self.points * self.seeds
        over = f" × {self.devices} devices" if self.devices > 1 else ""
        return (f"memory estimate: {self.run_bytes / 2**20:,.0f} MiB per run × {self.points} points × {self.seeds} "
                f"seeds = {need / gb:,.2f} GiB; budget {self.budget_bytes / gb:,.1f} GiB{over} "
                f"({MEMORY_FRACTION:.0%} of device memory) → {self.programs} call(s) of {self.points_per_program} "
                f"point(s) × {self.seeds} seeds, one compile")


def plan_sweep(points: int, seeds: int, run_bytes: int, budget_bytes: int, devices: int = 1) -> SweepPlan:
    """Points per program: as many as fit the budget (per device, ``devices`` sharing the run axis),
    rounded down to a divisor of ``points`` so that every group has the same shape and the program
    compiles once (at least one point per program)."""
    fit = max(1, devices * budget_bytes // max(run_bytes * seeds, 1))
    per_program = max(d for d in range(1, min(points, fit) + 1) if points % d == 0)
    return SweepPlan(points, seeds, run_bytes, budget_bytes, per_program, devices)


@dataclasses.dataclass
class SweepResult:
    cfg: TrainConfig
    points: list[dict[str, float]]  # the grid values of each point
    hps: list[Hyperparams]
    seeds: int
    eval_steps: np.ndarray  # [n]
    eval_returns: np.ndarray  # [points, seeds, n]
    metrics: dict  # name -> [points, seeds, iterations]
    train_episodes: dict  # name -> [points, seeds]
    plan: SweepPlan
    compile_s: float
    wall_s: float
    train_s: float  # compiled execution only, all program calls

    @property
    def final_return(self) -> np.ndarray:
        """[points, seeds]: the final return (``reporting.stats.final_return``, as every table)."""
        from gedisc_jax.reporting.stats import final_return

        return final_return(self.eval_returns)

    @property
    def mean_return(self) -> np.ndarray:
        """[points, seeds]: mean over all evaluations (whole training)."""
        from gedisc_jax.reporting.stats import mean_return

        return mean_return(self.eval_returns)


def memory_plan(cfg: TrainConfig, points: int, seeds: int, memory_bytes: int | None,
                points_per_program: int | None) -> SweepPlan:
    """The groups of ``points`` × ``seeds`` runs that fit the device memory (``memory_bytes`` overrides it), or
    the groups of an earlier attempt (``points_per_program``)."""
    from gedisc_jax.core.algorithms import ALGORITHMS
    from gedisc_jax.envs.registry import make_env

    from .runner import usable_devices

    env = make_env(cfg.env, cfg.episode_length, cfg.host_vector, cfg.atari_engine)
    # the algorithm's trainer says what one run holds (train.estimate_run_bytes: M batches; ACER: its replay)
    trainer = ALGORITHMS[cfg.algo].trainer
    run_bytes = trainer.run_bytes(cfg, env, 1 if cfg.network == "nature_cnn" else 4)
    budget = int(MEMORY_FRACTION * (memory_bytes or device_memory_bytes()))
    # atari_engine=ffi keeps every run on one device
    plan = plan_sweep(points, seeds, run_bytes, budget, usable_devices(getattr(env, "single_device", False)))
    if points_per_program is not None:
        if points_per_program <= 0 or points % points_per_program:
            raise ConfigError(f"points_per_program={points_per_program} must divide the {points} points")
        plan = dataclasses.replace(plan, points_per_program=points_per_program)
    return plan


@dataclasses.dataclass(frozen=True)
class SweepResume:
    """What a resumable sweep keeps of its groups: ``points_per_program`` fixes them (the plan of the first
    attempt), ``done_groups`` {group: its earlier result} are not trained again, ``on_start(plan)`` is called
    before the first group and ``on_group(group, result)`` as each finishes (to keep it)."""

    points_per_program: int | None = None
    done_groups: Mapping[int, object] = dataclasses.field(default_factory=dict)
    on_start: Callable | None = None
    on_group: Callable | None = None


def sweep(cfg: TrainConfig, base: Hyperparams, grid: Mapping[str, Sequence[float]], seeds: int = 1, seed: int = 0,
          chunks: int = 20, memory_bytes: int | None = None, on_chunk: Callable | None = None,
          on_plan: Callable | None = print, value_clip_follows_eps1: bool = False,
          resume: SweepResume = SweepResume(), stop: faults.StopSignals | None = None,
          checked: bool = False) -> SweepResult:
    """Train every point of ``grid`` (on top of ``base``) on ``seeds`` seeds; see the module docstring.

    ``on_chunk(group, done_evals, eval_steps, eval_returns [points_in_group·seeds, n], metrics)`` is
    called after each chunk of each program call; ``on_plan`` receives the memory plan's one-line text.
    ``value_clip_follows_eps1``: each point's value clip is its ε₁ (the GeDISC code's rule, what
    ``value_clip: null`` means in the config). ``resume``: the groups of an earlier attempt and the hooks that
    keep each new one (``SweepResume``). A SIGINT/SIGTERM (``stop``, the command's ``faults.StopSignals``)
    stops after the chunk in flight. Every point is validated before anything compiles, unless ``checked``: the
    caller has done so (the sweep command, before its directory is made)."""
    import time

    points = grid_points(grid)
    hps = [base.replace(**p) for p in points]
    if value_clip_follows_eps1:
        hps = [hp.replace(value_clip=hp.eps1) for hp in hps]
    if not checked:
        for hp in hps:
            validate(cfg, hp)
    plan = memory_plan(cfg, len(points), seeds, memory_bytes, resume.points_per_program)
    if on_plan:
        on_plan(plan.describe())
    if resume.on_start:
        resume.on_start(plan)
    t0 = time.perf_counter()
    parts = _train_groups(cfg, hps, plan, resume, on_chunk, stop, seeds=seeds, seed=seed, chunks=chunks)
    compile_s = sum(r.compile_s for g, r in enumerate(parts) if g not in resume.done_groups)
    shape = lambda x: x.reshape((len(points), seeds) + x.shape[1:])
    cat = lambda xs: shape(np.concatenate(xs, axis=0))
    return SweepResult(
        cfg=cfg, points=points, hps=hps, seeds=seeds, eval_steps=parts[0].eval_steps,
        eval_returns=cat([r.eval_returns for r in parts]),
        metrics={name: cat([r.metrics[name] for r in parts]) for name in parts[0].metrics},
        train_episodes={name: cat([r.train_episodes[name] for r in parts]) for name in parts[0].train_episodes},
        plan=plan, compile_s=compile_s, wall_s=time.perf_counter() - t0,
        train_s=sum(r.train_s for r in parts))


def _train_groups(cfg: TrainConfig, hps: list[Hyperparams], plan, resume: SweepResume, on_chunk, stop,
                  **run_args) -> list:
    """Each group of ``plan.points_per_program`` points as one program (``runner.run_sweep``), in order; an earlier
    attempt's groups (``resume.done_groups``) are taken as they are. The stop flag is asked before each group."""
    from .runner import run_sweep

    parts, k = [], plan.points_per_program
    for g in range(plan.programs):
        if resume.done_groups and g in resume.done_groups:
            parts.append(resume.done_groups[g])
            continue
        if (signum := faults.stop_requested(stop)) is not None:
            interrupted = faults.Interrupted(signum, 0, None, f"interrupted before group {g + 1} of {plan.programs}")
            interrupted.group = g
            raise interrupted
        callback = None if on_chunk is None else (lambda *a, g=g: on_chunk(g, *a))
        try:
            r = run_sweep(cfg, hps[g * k:(g + 1) * k], on_chunk=callback, stop=stop, checked=True, **run_args)
        except faults.Interrupted as e:
            e.group = g  # which group was in flight
            raise
        parts.append(r)
        if resume.on_group is not None:
            resume.on_group(g, r)
    return parts


def point_label(point: Mapping[str, float]) -> str:
    return ", ".join(f"{k}={_fmt(v)}" for k, v in point.items())


def _fmt(v) -> str:
    return "inf" if isinstance(v, float) and math.isinf(v) else f"{v:g}"
