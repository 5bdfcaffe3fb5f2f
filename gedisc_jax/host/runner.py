"""Host side of a run: compile once for all seeds, then call the compiled chunk repeatedly,
reporting progress and streaming logs between chunks (the only host round-trips)."""
from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gedisc_jax import faults
from gedisc_jax.config import FFI_ONE_PROCESS, HYPERPARAM_KEYS, ConfigError, Hyperparams, TrainConfig, validate
from gedisc_jax.core.algorithms import make_train
from gedisc_jax.core.train import Trainer
from gedisc_jax.host.chunks import blocks_per_chunk


def seed_keys(seed: int, seeds: int) -> jax.Array:
    """Seed i's key is fold_in(PRNGKey(seed), i): it does not depend on how many seeds run."""
    base = jax.random.PRNGKey(seed)
    return jnp.stack([jax.random.fold_in(base, i) for i in range(seeds)])


def usable_devices(one_device: bool = False) -> int:
    """The devices a run axis may use: all of them, or 1 where the env's engine is a side-effecting custom
    call that XLA cannot split over devices (``one_device``: atari_ffi.AtariFfiEnv.single_device; one
    process only)."""
    if not one_device:
        return jax.device_count()
    if jax.process_count() > 1:  # config.validate_run_options says so before anything starts
        raise ConfigError(FFI_ONE_PROCESS)
    return 1


def run_devices(runs: int, one_device: bool = False) -> int:
    """How many devices the run axis spreads over: every device of every process in a distributed run
    (each process must drive its own); in one process, all usable devices but never more than ``runs``."""
    n = usable_devices(one_device)
    return n if jax.process_count() > 1 else min(n, runs)


def padded_runs(runs: int, one_device: bool = False) -> int:
    """The run axis rounded up to a multiple of ``run_devices(runs)``: the extra rows are copies of
    real runs, computed and then dropped, so that any number of seeds × points splits evenly (runs are
    independent, so a padded run's results equal the unpadded run's)."""
    d = run_devices(runs, one_device)
    return -(-runs // d) * d


def seed_sharding(runs: int, one_device: bool = False):
    """Shard the (padded) run axis over ``run_devices(runs)`` devices (of every process, after
    ``jax.distributed.initialize``)."""
    devices = jax.devices()[:run_devices(runs, one_device)]
    return NamedSharding(Mesh(np.array(devices), ("seeds",)), PartitionSpec("seeds"))


def put(tree, sharding):
    """Host values (the same on every process) → arrays laid out by ``sharding``, which may span the
    devices of several processes (``jax.device_put`` needs every device addressable)."""
    def one(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])
    return jax.tree_util.tree_map(one, tree)


def to_host(tree):
    """Arrays → NumPy, gathered from every process when they span several (every process gets all)."""
    def one(x):
        if getattr(x, "is_fully_addressable", True):
            return np.asarray(x)
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return jax.tree_util.tree_map(one, tree)


@dataclasses.dataclass
class RunResult:
    cfg: TrainConfig
    hp: Hyperparams
    seeds: int
    seed: int
    eval_steps: np.ndarray  # [num_evals + 1] env steps of each evaluation (0 first)
    eval_returns: np.ndarray  # [seeds, num_evals + 1]
    metrics: dict  # name -> [seeds, num_iterations]
    final_state: object  # run axis padded to a multiple of the device count: its first `seeds` rows are the runs
    compile_s: float
    wall_s: float  # whole run, compile included
    train_s: float  # compiled execution only
    compile_times: dict = dataclasses.field(default_factory=dict)  # per program, seconds (empty if cached)
    # Table I: per seed, mean raw return of all finished training episodes and of the last 100
    train_episodes: dict = dataclasses.field(default_factory=dict)  # name -> [seeds]

    @property
    def env_steps(self) -> int:
        return self.cfg.env_steps

    @property
    def sps(self) -> float:
        """Env steps per second over all seeds, compile excluded."""
        return self.seeds * self.cfg.env_steps / max(self.train_s, 1e-9)


EVAL_CALLS_MIN = 4  # a run evaluates in at least this many calls after step 0, so its progress line follows


def eval_group_chunks(cfg: TrainConfig, blocks: int, num_chunks: int, host_stepped: bool,
                      eval_calls_min: int = EVAL_CALLS_MIN) -> int:
    """How many chunks' eval points one evaluation call takes: ⌈eval_batch / blocks⌉, but no more than
    ⌈num_chunks / eval_calls_min⌉, so that even a short run reports its returns as it goes (and at least
    one chunk). Evaluating many points side by side costs about as much as one (a call lasts as long as
    its longest episode), so fewer, wider calls take most of the evaluation time away. Host-stepped
    envs (gym/, atari/) keep one chunk per call: their eval instances live on the CPU, one per env."""
    if host_stepped:
        return 1
    return max(1, min(-(-num_chunks // eval_calls_min), -(-cfg.eval_batch // blocks)))


@contextlib.contextmanager
def no_persistent_cache(active: bool):
    """JAX's persistent compilation cache off while compiling (``active``): atari_ffi's programs hold the
    engine's address as a constant, so no other process could reuse them, and with address randomisation off
    one might be handed another engine's address. Global, not thread-local, as XLA compiles in threads."""
    if not active:
        yield
        return
    before = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        yield
    finally:
        jax.config.update("jax_enable_compilation_cache", before)


class CompiledRun:
    """AOT-compiled programs for one (config, seeds, seed, chunks): ``init`` (train state and the
    step-0 eval points), ``chunk`` (``blocks`` blocks of iterations → metrics and eval points) and
    ``evaluate`` (``eval_group`` stacks of [seeds, blocks] eval points → returns [seeds, eval_group·blocks]).

    Hyperparameters are arguments, not constants, so one CompiledRun serves any values of them."""

    def __init__(self, trainer: Trainer, seeds: int, seed: int, chunks: int, points: int = 0,
                 eval_calls_min: int = EVAL_CALLS_MIN):
        """``points = 0``: one hyperparameter set shared by the seeds; ``points = G``: a sweep of G sets,
        ``G × seeds`` runs ordered point-major (run g·seeds + i is point g, seed i), hyperparameters
        batched along the same run axis. Either way one compiled program. ``eval_calls_min``: see
        ``eval_group_chunks``."""
        cfg = trainer.cfg
        self.trainer, self.seeds, self.seed, self.points = trainer, seeds, seed, points
        self.runs = runs = seeds * max(points, 1)
        # the state's run axis is padded to a multiple of the device count (results keep the first `runs`)
        one_device = getattr(trainer.env, "single_device", False)
        self.padded_runs = padded_runs(runs, one_device)
        self.blocks = blocks = blocks_per_chunk(cfg.num_evals, chunks)
        self.num_chunks = cfg.num_evals // blocks
        # gym/, atari/: the engine's state lives in this process, outside the train state (see fresh_envs)
        self.host_stepped = getattr(trainer.env, "host_stepped", False)
        self.eval_group = eval_group_chunks(cfg, blocks, self.num_chunks, self.host_stepped, eval_calls_min)
        self.sharding = sharding = seed_sharding(runs, one_device)  # every leaf of the vmapped state: run axis first
        self.replicated = replicated = NamedSharding(sharding.mesh, PartitionSpec())
        # the same seed keys at every grid point: points differ only in their hyperparameters
        keys = np.tile(np.asarray(seed_keys(seed, seeds)), (max(points, 1), 1))
        self.keys = put(self.pad(keys), sharding)
        self.hp_axis = 0 if points else None
        self.hp_sharding = sharding if points else replicated
        t0 = time.perf_counter()
        self.compile_times: dict[str, float] = {}
        # Tracing is single-threaded Python and XLA compiles outside the GIL: each program starts compiling as
        # soon as it is lowered, while the next one is traced, and the programs (each with its own copy of the
        # physics) compile in parallel, so compile time is about the first tracing and the longest compile.
        with no_persistent_cache(one_device), concurrent.futures.ThreadPoolExecutor(3) as pool:
            compiling = self._lower(lambda name, lowered: pool.submit(self._compile, name, lowered))
            self.init, self._evaluate, self.chunk = (compiling[k].result() for k in ("init", "evaluate", "chunk"))
        self.one_device = one_device
        self.compile_s = time.perf_counter() - t0
        self._fresh_envs = None  # compiled at the first resume that needs it (host-stepped envs only)

    def _lower(self, start) -> dict:
        """The init, chunk and evaluate programs traced and lowered for this layout, in that order (the chunk, the
        slowest to compile, as early as it can be: it needs the state's shape from init's lowering); ``start(name,
        lowered)`` is called as soon as each is lowered. Returns what each call returned, by name."""
        trainer, blocks, sharding, hp_sharding = self.trainer, self.blocks, self.sharding, self.hp_sharding
        leaf = jax.ShapeDtypeStruct((self.padded_runs,) if self.points else (), jnp.float32, sharding=hp_sharding)
        hp_shape = Hyperparams(**{k: leaf for k in HYPERPARAM_KEYS})

        def init_fn(key, hp):
            # the step-0 point is repeated to the chunk's stack shape, so one evaluate program serves
            # every evaluation (the copies run side by side and end together)
            state = trainer.init(key, hp)
            point = trainer.eval_point(state)
            return state, jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (blocks,) + x.shape), point)

        def evaluate_fn(stacks):  # eval_group stacks [runs, blocks, ...] → returns [runs, eval_group·blocks]
            points = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=1), *stacks)
            return jax.vmap(trainer.evaluate_points)(points)

        init = jax.jit(jax.vmap(init_fn, in_axes=(0, self.hp_axis)), in_shardings=(sharding, hp_sharding),
                       out_shardings=sharding)
        lowered_init = init.lower(self.keys, hp_shape)
        started = {"init": start("init", lowered_init)}
        state_shape, points_shape = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), lowered_init.out_info)
        self.state_shape = state_shape  # what a checkpoint restores into
        # axis_name: the update picks one minibatch width for all runs (update.run_epochs)
        chunk = jax.jit(jax.vmap(lambda s, h: trainer.run_chunk(s, h, blocks), in_axes=(0, self.hp_axis),
                                 axis_name=trainer.run_axis),
                        in_shardings=(sharding, hp_sharding), out_shardings=sharding, donate_argnums=0)
        started["chunk"] = start("chunk", chunk.lower(state_shape, hp_shape))
        evaluate = jax.jit(evaluate_fn, in_shardings=(sharding,), out_shardings=sharding)
        started["evaluate"] = start("evaluate", evaluate.lower((points_shape,) * self.eval_group))
        return started

    def _compile(self, name: str, lowered):
        t = time.perf_counter()
        program = lowered.compile()
        self.compile_times[name] = time.perf_counter() - t
        return program

    def fresh_envs(self, state):
        """A restored state with its training envs reset afresh (``Trainer.fresh_envs``, vmapped over the run
        axis like ``init``), for host-stepped envs resumed in a new process: their engine instances hold no
        state of the checkpoint (they were never reset there), so the episodes in flight restart and the
        resumed run is not bit-identical to an uninterrupted one. Donates ``state``. Compiled on first use."""
        if self._fresh_envs is None:
            t = time.perf_counter()
            fresh = jax.jit(jax.vmap(self.trainer.fresh_envs), in_shardings=(self.sharding,),
                            out_shardings=self.sharding, donate_argnums=0)
            with no_persistent_cache(self.one_device):
                self._fresh_envs = fresh.lower(self.state_shape).compile()
            self.compile_times["fresh_envs"] = time.perf_counter() - t
        return self._fresh_envs(state)

    def evaluate(self, stacks: list):
        """Returns of up to ``eval_group`` point stacks, [padded runs, eval_group·blocks] on device, the
        first len(stacks)·blocks columns theirs (fewer stacks are padded with copies of the last)."""
        stacks = list(stacks)
        if not 1 <= len(stacks) <= self.eval_group:
            raise ValueError(f"{len(stacks)} point stacks for an evaluate program of {self.eval_group}")
        return self._evaluate(tuple(stacks + [stacks[-1]] * (self.eval_group - len(stacks))))

    def put_hyperparams(self, hp: Hyperparams | Sequence[Hyperparams]) -> Hyperparams:
        """One set (``points = 0``) or ``points`` sets, each repeated for its seeds along the run axis."""
        if not self.points:
            return put(hp.as_arrays(), self.replicated)
        if len(hp) != self.points:
            raise ValueError(f"{len(hp)} hyperparameter sets for a program compiled for {self.points}")
        stacked = jax.tree_util.tree_map(lambda *xs: self.pad(np.repeat(np.stack(xs), self.seeds)),
                                         *[h.as_arrays() for h in hp])
        return put(stacked, self.hp_sharding)

    def pad(self, x: np.ndarray) -> np.ndarray:
        """[runs, ...] → [padded_runs, ...]: the padding rows repeat the first runs (cyclically)."""
        return x[np.arange(self.padded_runs) % self.runs]


RUN_AXIS = "runs"  # the name of the vmap axis over seeds × grid points
_COMPILED: dict = {}


def compiled_run(cfg: TrainConfig, seeds: int, seed: int, chunks: int, points: int = 0,
                 eval_calls_min: int = EVAL_CALLS_MIN) -> tuple[CompiledRun, bool]:
    """Compile once per process for each (config, seeds, seed, chunks, points, eval_calls_min: it shapes the
    evaluate program); later runs reuse the programs. Returns (programs, whether they came from this cache)."""
    key = (cfg, seeds, seed, chunks, points, eval_calls_min)
    if key in _COMPILED:
        _COMPILED[key] = _COMPILED.pop(key)  # most recently used last
        return _COMPILED[key], True
    if len(_COMPILED) >= 32:  # the least recently used goes; programs are small next to the device memory
        _COMPILED.pop(next(iter(_COMPILED)))
    _COMPILED[key] = CompiledRun(make_train(cfg, run_axis=RUN_AXIS), seeds, seed, chunks, points, eval_calls_min)
    return _COMPILED[key], False


class NonFiniteError(RuntimeError):
    """NaN or Inf in the params, losses or gradients; names the first iteration and seed."""


def run(cfg: TrainConfig, hp: Hyperparams, seeds: int = 1, seed: int = 0, chunks: int = 20,
        on_chunk: Callable | None = None, checkpoints=None, resume: bool = False,
        eval_calls_min: int = EVAL_CALLS_MIN, stop: faults.StopSignals | None = None,
        checked: bool = False) -> RunResult:
    """Train ``seeds`` seeds of ``cfg`` as one compiled program.

    ``on_chunk(done_evals, eval_steps, eval_returns [seeds, n], metrics {name: [seeds, iters]})``
    is called on the host after each chunk with the new rows only (for progress bars and logs).
    ``checkpoints`` (a ``checkpoint.Checkpoints``) saves the whole state when due; with ``resume`` the
    run continues from its latest checkpoint (``on_chunk`` first receives the restored rows at once); a
    host-stepped env's training envs are then reset afresh (``CompiledRun.fresh_envs``), so only JAX-native
    envs resume bit-identically. A NaN/Inf raises ``NonFiniteError`` after the chunk it appears in; the last
    checkpoint stays. ``eval_calls_min``: see ``eval_group_chunks``. ``stop``: the command's SIGINT/SIGTERM
    flag, asked after each chunk (None: the run never stops early). The config is validated before anything
    compiles, unless ``checked``: the caller has done so (the commands, before anything is written)."""
    if not checked:
        validate(cfg, hp)
    return _train(cfg, hp, seeds, seed, chunks, on_chunk, points=0, checkpoints=checkpoints, resume=resume,
                  eval_calls_min=eval_calls_min, stop=stop)


def run_sweep(cfg: TrainConfig, hps: Sequence[Hyperparams], seeds: int = 1, seed: int = 0, chunks: int = 20,
              on_chunk: Callable | None = None, stop: faults.StopSignals | None = None,
              checked: bool = False) -> RunResult:
    """Train every hyperparameter set of ``hps`` on ``seeds`` seeds as one compiled program (one
    compile for the whole grid). The result's run axis is point-major: ``len(hps) × seeds`` rows. Each set is
    validated first, unless ``checked`` (``sweep.sweep`` checks every point before the first group)."""
    if not checked:
        for hp in hps:
            validate(cfg, hp)
    return _train(cfg, list(hps), seeds, seed, chunks, on_chunk, points=len(hps), stop=stop)


def _train(cfg, hp, seeds, seed, chunks, on_chunk, points: int, checkpoints=None, resume: bool = False,
           eval_calls_min: int = EVAL_CALLS_MIN, stop: faults.StopSignals | None = None) -> RunResult:
    """Compile (or reuse) the programs, start or restore the state, run every chunk, gather the result."""
    t_start = time.perf_counter()
    compiled, cached = compiled_run(cfg, seeds, seed, chunks, points, eval_calls_min)
    hp_dev = compiled.put_hyperparams(hp)
    t_run = time.perf_counter()
    logs = _RunLogs(compiled, points, on_chunk, checkpoints)
    if resume:
        start, state = logs.restore(checkpoints)
    else:
        start, state = 0, logs.start(hp_dev)
    state = _run_chunks(compiled, logs, state, hp_dev, start, checkpoints, stop)
    jax.block_until_ready(state)
    t_end = time.perf_counter()
    return RunResult(cfg=cfg, hp=hp, seeds=compiled.runs, seed=seed,
                     eval_steps=logs.per_block * np.arange(cfg.num_evals + 1),
                     eval_returns=np.concatenate(logs.evals, axis=1), metrics=logs.all_metrics(),
                     final_state=state, compile_s=0.0 if cached else compiled.compile_s,
                     wall_s=t_end - t_start, train_s=t_end - t_run,
                     compile_times={} if cached else dict(compiled.compile_times),
                     train_episodes=_train_episodes(state, compiled.runs))


def _train_episodes(state, runs: int) -> dict:
    """Table I's per-run statistics of the finished training episodes, the padding rows dropped."""
    train_episodes = to_host(jax.vmap(lambda e: e.summary())(state.episodes))
    train_episodes["train_episodes"] = to_host(state.episodes.count)
    return {k: v[:runs] for k, v in train_episodes.items()}


class _RunLogs:
    """The host's copy of a run's logs, read chunk by chunk: evaluations as [runs, n] pieces in step order
    (step 0 first) and each chunk's metrics, handed to ``on_chunk`` as they arrive. Reading a chunk is where
    a NaN/Inf or a lost host-env worker is noticed."""

    def __init__(self, compiled: CompiledRun, points: int, on_chunk: Callable | None, checkpoints):
        cfg = compiled.trainer.cfg
        self.compiled, self.points, self.on_chunk, self.checkpoints = compiled, points, on_chunk, checkpoints
        self.runs, self.blocks, self.iters_per_eval = compiled.runs, compiled.blocks, cfg.iters_per_eval
        self.per_block = cfg.iters_per_eval * cfg.batch_size
        self.per_chunk_iters = compiled.blocks * cfg.iters_per_eval
        self.evals: list[np.ndarray] = []
        self.metrics: list[dict] = []
        self.trained = 0  # eval periods trained so far (for on_chunk's progress)
        self.clean_blocks = None  # after a NaN/Inf: the eval blocks wholly before it (only their evaluations are kept)
        trainer_env = compiled.trainer.env
        self.host_failure = getattr(trainer_env, "failure", None) if compiled.host_stepped else None

    def start(self, hp_dev):
        """A fresh state and its step-0 evaluation."""
        state, points0 = self.compiled.init(self.compiled.keys, hp_dev)
        self.evals.append(to_host(self.compiled.evaluate([points0]))[:self.runs, :1])
        if self.on_chunk:
            self.on_chunk(0, np.zeros(1, np.int64), self.evals[0], {})
        return state

    def restore(self, checkpoints) -> tuple[int, object]:
        """(the first chunk still to run, the state) of the latest checkpoint, its logs handed to ``on_chunk``
        at once so that writers can rebuild their files."""
        compiled, blocks, per_block = self.compiled, self.blocks, self.per_block
        last, state, old_evals, old_metrics = checkpoints.restore(compiled.state_shape)
        if compiled.host_stepped:  # the engine instances of this process were never reset: new episodes
            state = compiled.fresh_envs(state)
        start = last + 1
        self.trained = start * blocks
        self.evals.append(old_evals)
        self.metrics.append(old_metrics)
        if self.on_chunk:
            self.on_chunk(0, np.zeros(1, np.int64), old_evals[:, :1], {})
            if old_evals.shape[1] > 1:
                self.on_chunk(start * blocks, per_block * np.arange(1, old_evals.shape[1]), old_evals[:, 1:],
                              old_metrics)
        return start, state

    def check_host(self):
        """A host env's lost worker: its steps were answered with blanks, stop before using them."""
        if self.host_failure is not None and (error := self.host_failure()) is not None:
            raise error

    def read_metrics(self, c, m):
        """Chunk ``c``'s metrics (the chunk's host round-trip); NonFiniteError at the first NaN/Inf in them."""
        runs = self.runs
        m = {k: v[:runs].reshape(runs, -1) for k, v in to_host(m).items()}
        self.check_host()
        bad = np.argwhere(m["nonfinite"] > 0)
        if len(bad):
            run_i, it = bad[np.argmin(bad[:, 1])]
            seeds = self.compiled.seeds
            where = f"seed {run_i}" if not self.points else f"run {run_i} (point {run_i // seeds}, seed {run_i % seeds})"
            last = self.checkpoints.latest() if self.checkpoints else None
            self.clean_blocks = (c * self.per_chunk_iters + int(it)) // self.iters_per_eval
            raise NonFiniteError(f"NaN/Inf in params, loss or gradients at iteration {c * self.per_chunk_iters + it + 1} "
                                 f"of {where}; stopped" + (f" (last good checkpoint: chunk {last})" if last is not None
                                                           else ""))
        self.metrics.append(m)
        self.trained = (c + 1) * self.blocks
        if self.on_chunk:
            self.on_chunk(self.trained, np.zeros(0, np.int64), np.zeros((runs, 0), np.float32), m)

    def read_evals(self, first_block, n_blocks, ev):
        """The returns of ``n_blocks`` eval blocks from ``first_block`` on (at a NaN stop, those before it)."""
        if self.clean_blocks is not None:
            n_blocks = min(n_blocks, self.clean_blocks - first_block)
            if n_blocks <= 0:
                return
        ev = to_host(ev)[:self.runs, :n_blocks]
        self.check_host()
        self.evals.append(ev)
        if self.on_chunk:
            self.on_chunk(self.trained, self.per_block * np.arange(first_block + 1, first_block + n_blocks + 1), ev, {})

    def all_metrics(self) -> dict:
        return {k: np.concatenate([m[k] for m in self.metrics], axis=1) for k in self.metrics[0]}


class _ChunkPipeline:
    """Eval points wait on the device until ``eval_group`` chunks' worth have gathered (or the run ends, or a
    checkpoint needs the logs complete), then run side by side in one call. Host reads lag one chunk behind
    the dispatches, so the device always has the next chunk queued while the host reads."""

    def __init__(self, compiled: CompiledRun, logs: _RunLogs):
        self.compiled, self.logs = compiled, logs
        self.waiting: list = []  # (chunk, eval point stack) not yet evaluated
        self.in_flight: list = []  # (chunk dispatched at, reader, args) not yet read, in dispatch order

    def chunk_dispatched(self, c, m, eval_points):
        self.in_flight.append((c, self.logs.read_metrics, (c, m)))
        self.waiting.append((c, eval_points))

    def read_until(self, c):
        """Read everything dispatched before chunk ``c`` (all of it for ``c = None``)."""
        while self.in_flight and (c is None or self.in_flight[0][0] < c):
            _, reader, args = self.in_flight.pop(0)
            reader(*args)

    def dispatch_evals(self, c):
        """The waiting points, side by side in one evaluate call."""
        if self.waiting:
            blocks = self.compiled.blocks
            self.in_flight.append((c, self.logs.read_evals, (self.waiting[0][0] * blocks, len(self.waiting) * blocks,
                                                             self.compiled.evaluate([p for _, p in self.waiting]))))
            self.waiting.clear()

    def evaluate_before_nan(self, c):
        """At a NaN/Inf stop: evaluate the waiting points before it and read every evaluation in flight."""
        blocks, clean = self.compiled.blocks, self.logs.clean_blocks
        self.waiting[:] = [(ch, p) for ch, p in self.waiting if ch * blocks < clean]
        self.dispatch_evals(c)
        for _, reader, args in self.in_flight:
            if reader == self.logs.read_evals:
                reader(*args)
        self.in_flight.clear()


def _run_chunks(compiled: CompiledRun, logs: _RunLogs, state, hp_dev, start: int, checkpoints, stop):
    """Chunks ``start`` … the last: each dispatched, its evaluations grouped, a checkpoint saved when due, and
    the stop flag asked after it. Returns the final state."""
    pipeline = _ChunkPipeline(compiled, logs)
    last_chunk = compiled.num_chunks - 1
    c = start
    try:
        for c in range(start, compiled.num_chunks):
            state, (m, eval_points) = compiled.chunk(state, hp_dev)
            pipeline.chunk_dispatched(c, m, eval_points)
            save = checkpoints is not None and (checkpoints.due(c) or c == last_chunk)
            if len(pipeline.waiting) == compiled.eval_group or c == last_chunk or save:
                pipeline.dispatch_evals(c)
            pipeline.read_until(c)
            if save:
                # the next chunk donates this state's buffers, so save before dispatching it
                pipeline.read_until(None)
                checkpoints.save(c, state, logs.evals, logs.metrics)
            if c < last_chunk and faults.stop_requested(stop):  # SIGINT/SIGTERM after this chunk
                _stop_after_chunk(pipeline, c, state, checkpoints, stop)
        pipeline.read_until(None)
    except NonFiniteError:
        pipeline.evaluate_before_nan(c)
        raise
    return state


def _stop_after_chunk(pipeline: _ChunkPipeline, c: int, state, checkpoints, stop):
    """Evaluate what waits and read everything, so that the checkpoint holds the logs up to chunk ``c``, then
    raise the interruption."""
    pipeline.dispatch_evals(c)
    pipeline.read_until(None)
    logs = pipeline.logs
    raise faults.interrupt(c, (c + 1) * logs.per_chunk_iters, checkpoints, state, logs.evals, logs.metrics, stop)
