"""Host environments: gymnasium tasks stepped on the host from inside the compiled program.

Some tasks have no JAX physics (Box2D's BipedalWalkerHardcore, the real MuJoCo C engine behind
gymnasium's ``-v5`` tasks). ``HostEnv`` gives them the same pure interface (``base.Env``) as the jitted adapters so that the
rest of the pipeline — buffer, V-trace, filter, epochs, evaluation, seeds — is unchanged and a run is
still one compiled program per stage.

Design:
- ``reset`` and ``step`` are ``jax.pure_callback`` calls with ``vmap_method="broadcast_all"``: under the
  runner's ``vmap`` over seeds (and the evaluation's extra ``vmap`` over eval points) the callback is
  called once with the whole batch (leading batch axes, then E), never once per seed. Under a seed
  sharding XLA runs it once, on the full logical value.
- The instances live on the host, in one set per (task, role, total batch size, vector mode), created
  lazily at the first reset: ``host_vector='async'`` spreads them over one slice per CPU core, each a
  gymnasium ``SyncVectorEnv`` (the first stepped in this process, the others in worker processes), so a
  step takes the time of one slice; ``'sync'`` steps them all in one ``SyncVectorEnv`` in this process;
  ``'auto'`` (default) is async when the process may use more than one core. Both give the same
  trajectories for the same seeds (every instance is seeded the same way, and each step waits for all
  workers). There are two roles, 'train' (``with_pool=True``) and 'eval' (``with_pool=False``), so
  evaluation runs on separate instances; an eval instance runs one episode after each reset and is not
  stepped once it has ended (``HostSet.one_episode``). The init program (which resets)
  and the chunk program (which steps) find the same instances through this registry.
- Call order is forced by data dependence: ``HostPhysics.tick`` counts each instance's host steps;
  every step consumes the ticks of the previous call and returns new ones, so XLA can neither reorder
  nor merge two steps. A call XLA runs again with the same ticks and actions (a ``pure_callback`` may be
  executed more than once; seen on a GPU) gets the answer it got the first time, without stepping
  (``HostSet.repeats``). The train role also checks the ticks against the host's own counters; any
  other mismatch (a step skipped, repeated with other actions or out of order) is recorded as the
  set's failure, answered with blanks, and raised by the runner after the chunk as one line.
- Termination, truncation (gymnasium's TimeLimit) and the true final observation come from
  gymnasium's same-step autoreset contract (``info['final_obs']``); ``refresh_reset_pool`` is a no-op
  since gymnasium resets ended instances itself.
- Seeding: each instance's integer seed is derived from the JAX key given to ``reset``, so the same
  run seed gives the same results.
- Staggered starts (``stagger_starts``): ``offset_step_counts`` sets each instance's gymnasium TimeLimit
  counter after the reset, on the host, consuming and returning the step tokens like a step.
"""
from __future__ import annotations

import collections
import functools
import math
import multiprocessing
import os
import threading
import traceback
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .base import EnvState, StepResult, record_step

GYM_PREFIX = "gym/"


class HostPhysics(struct.PyTreeNode):
    """What the device holds of E host instances: their observation and their step token."""

    obs: jax.Array  # [E, *obs_shape] float32
    tick: jax.Array  # [E] int32: host steps of each instance since its reset (the ordering token)
    role: str = struct.field(pytree_node=False, default="train")  # static: which host set steps it


def gym_id(name: str) -> str:
    """``gym/Hopper-v5`` -> ``Hopper-v5`` (a gymnasium id, namespaced ids included)."""
    if not name.startswith(GYM_PREFIX) or len(name) == len(GYM_PREFIX):
        raise ValueError(f"host env names look like 'gym/<gymnasium id>', got {name!r}")
    return name[len(GYM_PREFIX):]


_MUJOCO_SEEN: set[str] = set()


def _once_per_message(message: str) -> None:
    if message not in _MUJOCO_SEEN:
        _MUJOCO_SEEN.add(message)
        warnings.warn(f"MuJoCo: {message.strip()}", RuntimeWarning, stacklevel=2)


def _route_mujoco_warnings() -> None:
    """MuJoCo prints its warnings to stderr and appends them to MUJOCO_LOG.TXT in the working
    directory, once per model load: HalfCheetah-v5's XML gives one per instance, hundreds per run.
    Route them to Python warnings, each distinct message once (unless a handler is already set)."""
    try:
        import mujoco
    except ImportError:  # a Box2D-only install
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_once_per_message)


def _make_gym(env_id, max_steps: int | None):
    """One gymnasium env (``env_id``: an id or an ``EnvSpec``), with the episode limit as its TimeLimit
    (its registered one if None)."""
    import gymnasium as gym

    _route_mujoco_warnings()
    return gym.make(env_id, **({} if max_steps is None else {"max_episode_steps": max_steps}))


HOST_VECTOR_MODES = ("auto", "sync", "async")
# steps whose answers a set keeps for a call XLA runs again (HostSet.step); a repeat seen so far came
# right after the call it repeats
ANSWERS_KEPT = 4


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def vector_mode(mode: str) -> str:
    """'auto' → 'async' when more than one core is usable, else 'sync'."""
    if mode not in HOST_VECTOR_MODES:
        raise ValueError(f"host_vector={mode!r} is not valid; choose one of: {', '.join(HOST_VECTOR_MODES)}")
    return ("async" if usable_cores() > 1 else "sync") if mode == "auto" else mode


def _set_time_limit_counters(vec, offsets) -> None:
    """Set the TimeLimit step counter of each instance of a ``SyncVectorEnv`` (staggered starts)."""
    from gymnasium.wrappers import TimeLimit

    for env, offset in zip(vec.envs, offsets):
        e = env
        while not isinstance(e, TimeLimit):
            e = getattr(e, "env", None)
            if e is None:
                raise RuntimeError("staggered starts need a TimeLimit wrapper on every host instance")
        e._elapsed_steps = int(offset)


class _SyncVector:
    """``n`` instances in one gymnasium ``SyncVectorEnv`` (same-step autoreset), in this process."""

    def __init__(self, make, n: int):
        from gymnasium.vector import AutoresetMode, SyncVectorEnv

        self.vec = SyncVectorEnv([make] * n, copy=False, autoreset_mode=AutoresetMode.SAME_STEP)

    def reset(self, seeds: list[int]) -> np.ndarray:
        obs, _ = self.vec.reset(seed=seeds)
        return np.array(obs, np.float32)  # a copy: with copy=False the vector env reuses its buffer

    def step(self, actions: np.ndarray):
        """(obs, final_obs, reward, terminated, truncated): ``final_obs`` is the true s_{t+1}, also where
        gymnasium has already reset the instance (its ``info['final_obs']``)."""
        obs, reward, terminated, truncated, info = self.vec.step(actions)
        obs = np.array(obs, np.float32)  # a copy (see reset)
        final_obs = obs.copy()
        if "_final_obs" in info:
            ended = info["_final_obs"]
            final_obs[ended] = np.stack([np.asarray(o, np.float32) for o in info["final_obs"][ended]])
        return obs, final_obs, np.asarray(reward, np.float32), np.asarray(terminated, bool), np.asarray(truncated, bool)

    def step_active(self, actions: list) -> list:
        """Step only the instances whose action is not None, each on its own (no autoreset: an instance
        whose episode ends here stays at its final state until the next ``reset``); returns per instance
        None or (obs, reward, terminated, truncated), as ``step`` would have computed them."""
        out = []
        for env, action in zip(self.vec.envs, actions):
            if action is None:
                out.append(None)
                continue
            obs, reward, terminated, truncated, _ = env.step(action)
            out.append((np.asarray(obs, np.float32), np.float32(reward), bool(terminated), bool(truncated)))
        return out

    def set_time_limit_counters(self, offsets) -> None:
        _set_time_limit_counters(self.vec, offsets)

    def close(self) -> None:
        self.vec.close()


class HostEnvError(RuntimeError):
    """A host env's worker process died (killed by the kernel, a crashed simulator) or raised, or a train
    step's ticks did not match the host's counters (``HostSet._check``); one-line message. Never raised
    inside a callback (on several devices the others would wait at their next collective until XLA aborts
    the process): the set records it and answers blanks until the runner, after the chunk, raises it
    (``HostEnv.failure``)."""


def _exit_text(code: int | None) -> str:
    if code is None:
        return "stopped answering"
    if code < 0:
        import signal

        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def _pool_worker(conn, make, n: int) -> None:
    """A worker process of ``_PoolVector``: ``n`` instances in a ``_SyncVector``, driven by (command, arg)
    messages; answers ('ok', result) or ('error', traceback). It leaves the run's process group: a stop signal
    sent to the group (a scheduler's SIGTERM, ``kill -- -PGID``, Ctrl-C) is the run's to act on (SIGTERM: a
    checkpoint after the chunk in flight), and the worker ends when the run closes it or goes away."""
    os.setpgid(0, 0)
    try:
        vec = _SyncVector(make, n)
        conn.send(("ok", None))
    except BaseException:  # noqa: BLE001 - reported to the parent
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            cmd, arg = conn.recv()
        except (EOFError, OSError):  # the parent went away (exited, or was killed)
            break
        try:
            if cmd == "close":
                vec.close()
                conn.send(("ok", None))
                break
            try:
                reply = ("ok", getattr(vec, cmd)(arg))
            except Exception:  # noqa: BLE001 - reported to the parent
                reply = ("error", traceback.format_exc())
            conn.send(reply)
        except OSError:  # the parent went away while we answered
            break


class _PoolVector:
    """``n`` instances in ``workers`` contiguous slices, each in its own ``SyncVectorEnv``: the first slice in
    this process, the others in worker processes. Every call hands each worker its slice, steps the local
    slice meanwhile (this process would otherwise sit waiting), then waits for all, so results come back in
    instance order and equal ``_SyncVector``'s. Workers start from a fork server (never a fork of this
    multi-threaded process)."""

    def __init__(self, make, n: int, workers: int, env_id: str = "host env"):
        self.env_id = env_id
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["gedisc_jax.envs.gymnasium"])  # imported once in the server, not per worker
        workers = max(1, min(workers, n))
        self.bounds = [n * w // workers for w in range(workers + 1)]
        self.conns, self.procs = [], []
        for w in range(1, workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_pool_worker, args=(child, make, self.bounds[w + 1] - self.bounds[w]),
                               daemon=True, name=f"gedisc-host-env-{w}")
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
        self.local = _SyncVector(make, self.bounds[1])  # slice 0, built while the workers build theirs
        self._gather()  # every worker has built its instances (or the first error is raised)

    def _died(self, w: int) -> HostEnvError:
        proc = self.procs[w - 1]
        proc.join(timeout=2.0)
        return HostEnvError(f"{self.env_id}: its host worker process {w} of {len(self.procs)} (pid {proc.pid}) "
                            f"{_exit_text(proc.exitcode)}")

    def _gather(self) -> list:
        replies = []
        for w, conn in enumerate(self.conns, 1):
            try:
                replies.append(conn.recv())
            except (EOFError, OSError):
                raise self._died(w) from None
        for w, (status, value) in enumerate(replies, 1):
            if status != "ok":
                last = value.strip().splitlines()[-1] if value.strip() else "no traceback"
                raise HostEnvError(f"{self.env_id}: its host worker process {w} of {len(self.procs)} raised {last}")
        return [value for _, value in replies]

    def _call(self, cmd: str, per_instance) -> list:
        for w, conn in enumerate(self.conns, 1):
            try:
                conn.send((cmd, per_instance[self.bounds[w]:self.bounds[w + 1]]))
            except OSError:  # BrokenPipeError, ConnectionResetError: the worker is gone
                raise self._died(w) from None
        local = getattr(self.local, cmd)(per_instance[:self.bounds[1]])
        return [local] + self._gather()

    def reset(self, seeds: list[int]) -> np.ndarray:
        return np.concatenate(self._call("reset", list(seeds)))

    def step(self, actions: np.ndarray):
        parts = self._call("step", np.asarray(actions))
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(5))

    def step_active(self, actions: list) -> list:
        return [r for part in self._call("step_active", actions) for r in part]

    def set_time_limit_counters(self, offsets) -> None:
        self._call("set_time_limit_counters", list(offsets))

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(("close", None))
                conn.recv()
            except (OSError, EOFError):
                pass
        for proc in self.procs:
            proc.join(timeout=5)
        self.local.close()


def seeds_from_keys(key_data: np.ndarray) -> list[int]:
    """Integer seeds from raw key data [n, 2] uint32 (a 64-bit number per key): deterministic in the
    JAX key, so host envs follow the run's seeding."""
    k = np.asarray(key_data, np.uint64).reshape(-1, 2)
    return [int(s) for s in (k[:, 0] << np.uint64(32)) | k[:, 1]]


def instance_keys(key: jax.Array, num_envs: int) -> jax.Array:
    """Raw key data [E, 2] of the E instances reset with ``key`` (what the reset callback receives)."""
    keys = jax.random.split(key, num_envs)
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        keys = jax.random.key_data(keys)
    return keys.astype(jnp.uint32)


class HostSet:
    """The gymnasium instances behind one (task, episode limit, role, batch size, vector mode), stepped
    together: in this process (``mode='sync'``) or over a pool of worker processes (``'async'``).

    ``strict`` (train role) checks the ticks of every step against the host's counters. Evaluation
    is not strict: the ``vmap`` of its ``while_loop`` keeps stepping finished (seed, point) groups
    and then discards their results, so their device ticks legitimately fall behind.

    ``one_episode`` (eval role: each instance runs one episode after each reset, core/evaluation.py) steps
    an instance only until its episode ends; later steps leave it at its final observation and answer
    reward 0 and ``terminated``, which the evaluation discards, so a call costs the instance-steps of its
    episodes, not its width × its longest episode (a host step's cost grows with the instances it steps)."""

    def __init__(self, env_id: str, max_steps: int | None, n: int, strict: bool, mode: str = "sync",
                 workers: int | None = None, one_episode: bool = False):
        self.env_id, self.max_steps, self.n, self.strict = env_id, max_steps, n, strict
        self.one_episode = one_episode
        self.ended: np.ndarray | None = None  # one_episode: the instances whose episode has ended
        self._last_obs: np.ndarray | None = None
        self.instance_steps = 0  # instances stepped, summed over calls, for tests and benchmarks
        self.mode = vector_mode(mode)
        self.workers = workers or usable_cores()
        self.lock = threading.Lock()
        self.vec = None  # created at the first reset
        self.ticks: np.ndarray | None = None  # None until reset
        self.resets = 0  # calls, for tests and benchmarks
        self.steps = 0
        self.failure: HostEnvError | None = None  # set once a worker is lost; the set then answers blanks
        self._blank_obs: np.ndarray | None = None
        # the last few steps' (ticks, actions, answer), so that a call XLA repeats gets the same answer
        self._answers: collections.deque = collections.deque(maxlen=ANSWERS_KEPT)
        self.repeats = 0  # calls answered from ``_answers``, for tests and diagnosis

    def _vector_env(self):
        if self.vec is None:
            import gymnasium as gym

            # the spec, not the id, goes to the workers: an env registered in this process (not at import
            # of its module) is then made there too, as long as its entry point can be imported
            make = functools.partial(_make_gym, gym.spec(self.env_id), self.max_steps)
            self.vec = (_PoolVector(make, self.n, self.workers, f"env=gym/{self.env_id}") if self.mode == "async"
                        else _SyncVector(make, self.n))
        return self.vec

    def _check(self, ticks: np.ndarray) -> bool:
        """Whether the ticks handed over match the host's counters (always, for a set that is not strict);
        a mismatch is recorded as the set's failure (raising inside a callback would leave the other
        devices of a sharded run waiting at their next collective)."""
        if self.ticks is None:
            raise RuntimeError(f"host env {self.env_id}: stepped before any reset")
        if self.strict and not np.array_equal(ticks, self.ticks):
            bad = int(np.flatnonzero(ticks != self.ticks)[0])
            self._fail(HostEnvError(f"host env {self.env_id}: instance {bad} was handed tick {int(ticks[bad])} but "
                                    f"has taken {int(self.ticks[bad])} steps (a step was skipped, repeated with "
                                    f"other actions or reordered, or another run reset these instances)"))
            return False
        return True

    def _answered(self, ticks: np.ndarray, actions: np.ndarray):
        """The answer given earlier to this very call (same ticks, same actions), or None."""
        for old_ticks, old_actions, answer in self._answers:
            if np.array_equal(old_ticks, ticks) and np.array_equal(old_actions, actions):
                return answer
        return None

    def reset(self, key_data: np.ndarray) -> np.ndarray:
        """Reset every instance with its own seed; returns obs [n, ...] float32."""
        with self.lock:
            if self.failure is None:
                try:
                    obs = self._vector_env().reset(seeds_from_keys(key_data))
                    self._blank_obs = np.zeros_like(obs)
                except HostEnvError as e:
                    self._fail(e)
            if self.failure is not None:
                if self._blank_obs is None:  # lost before the first reset answered: nothing to shape blanks on
                    raise self.failure
                obs = self._blank_obs
            self.ticks = np.zeros(self.n, np.int64)
            self._answers.clear()  # ticks restart at 0: an old answer to tick 0 is not this episode's
            self.resets += 1
            self.ended, self._last_obs = np.zeros(self.n, bool), obs
            return obs

    def _step_one_episode(self, actions: np.ndarray):
        """``step`` for ``one_episode``: the instances whose episode goes on step; the others keep their
        final observation (as ``obs`` and ``final_obs``) with reward 0 and ``terminated``."""
        active = np.flatnonzero(~self.ended)
        results = self.vec.step_active([actions[i] if not self.ended[i] else None for i in range(self.n)])
        obs = self._last_obs.copy()
        reward, terminated, truncated = np.zeros(self.n, np.float32), self.ended.copy(), np.zeros(self.n, bool)
        for i in active:
            obs[i], reward[i], terminated[i], truncated[i] = results[i]
        self.instance_steps += active.size
        self.ended = self.ended | terminated | truncated
        self._last_obs = obs
        return obs, obs.copy(), reward, terminated, truncated

    def _fail(self, error: HostEnvError) -> None:
        self.failure = error  # the runner raises it after the chunk (HostEnv.failure)

    def set_time_limit_counters(self, ticks: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Start the current episodes at step ``offsets`` [n] of their TimeLimit (staggered starts); takes
        and returns the step tokens like a step, so it runs after the reset and before the first step."""
        with self.lock:
            if self.failure is None and self._check(ticks):
                try:
                    self.vec.set_time_limit_counters([int(o) for o in offsets])
                except HostEnvError as e:
                    self._fail(e)
                self._answers.clear()
            return self.ticks.astype(np.int32)

    def step(self, ticks: np.ndarray, actions: np.ndarray):
        """One step of every instance (same-step autoreset; the eval role: see ``one_episode``); returns
        (obs, final_obs, reward, terminated, truncated, new ticks). Once a worker is lost: blanks (zeros, every episode
        terminated), so the compiled chunk runs to its end and the runner stops there."""
        with self.lock:
            if self.failure is None and (answer := self._answered(ticks, actions)) is not None:
                self.repeats += 1
                return answer
            if self.failure is None and self._check(ticks):
                try:
                    if self.one_episode:
                        out = self._step_one_episode(actions)
                    else:
                        out = self.vec.step(actions)
                        self.instance_steps += self.n
                except HostEnvError as e:
                    self._fail(e)
            if self.failure is not None:
                zeros = np.zeros(self.n, bool)
                out = (self._blank_obs, self._blank_obs, np.zeros(self.n, np.float32), ~zeros, zeros)
            handed = ticks.copy()
            self.ticks = self.ticks + 1
            self.steps += 1
            answer = tuple(np.array(x) for x in (*out, self.ticks.astype(np.int32)))  # copies: vectors reuse buffers
            if self.failure is None:
                self._answers.append((handed, np.array(actions), answer))
            return answer


_SETS: dict[tuple, HostSet] = {}
_SETS_LOCK = threading.Lock()


def host_set(env_id: str, max_steps: int | None, role: str, n: int, mode: str = "sync") -> HostSet:
    """The registry: one set of instances per (task, limit, role, total batch size, vector mode) in this
    process. Programs of the same shape share them, so runs of one shape must not interleave (a strict set
    detects it)."""
    key = (env_id, max_steps, role, n, vector_mode(mode))
    with _SETS_LOCK:
        if key not in _SETS:
            _SETS[key] = HostSet(env_id, max_steps, n, strict=(role == "train"), mode=key[-1],
                                 one_episode=(role == "eval"))
        return _SETS[key]


def flat_instances(x: np.ndarray, trailing: int) -> tuple[np.ndarray, tuple]:
    """Merge the leading (vmap) axes and E into one instance axis; returns (flat, leading shape with E)."""
    lead = x.shape[: x.ndim - trailing]
    return x.reshape((math.prod(lead),) + x.shape[x.ndim - trailing:]), lead


class HostEnv:
    """A gymnasium task behind the ``base.Env`` interface; reset and step run on the host.

    Continuous actions are clipped to the action space's bounds (as SB3 and CleanRL do for the
    published PPO numbers); discrete action spaces give a categorical policy."""

    host_stepped = True  # instances live on the CPU: the runner evaluates one chunk's points per call

    def __init__(self, name: str, episode_length: int | None = None, host_vector: str = "auto"):
        import gymnasium as gym

        self.name = name
        self.env_id = gym_id(name)
        self.host_vector = vector_mode(host_vector)  # 'sync' or 'async' (see the module docstring)
        self._max_steps = episode_length  # None: the task's registered TimeLimit
        probe = _make_gym(self.env_id, episode_length)
        limit = episode_length or (probe.spec.max_episode_steps if probe.spec else None)
        if not limit:
            raise ValueError(f"{name!r} has no registered episode limit; set episode_length")
        self.episode_length = int(limit)
        obs_space, act_space = probe.observation_space, probe.action_space
        probe.close()
        self.obs_shape = tuple(int(d) for d in obs_space.shape)
        self.obs_size = int(math.prod(self.obs_shape))
        self.discrete = isinstance(act_space, gym.spaces.Discrete)
        if self.discrete:
            self.action_size = int(act_space.n)
            self._act_shape, self._low, self._high = (), None, None
        else:
            self.action_size = int(math.prod(act_space.shape))
            self._act_shape = (self.action_size,)
            self._low = np.asarray(act_space.low, np.float32).reshape(-1)
            self._high = np.asarray(act_space.high, np.float32).reshape(-1)

    def host_set(self, role: str, n: int) -> HostSet:
        return host_set(self.env_id, self._max_steps, role, n, self.host_vector)

    def failure(self) -> HostEnvError | None:
        """The first lost worker of this task's instance sets in this process (None: all well); what
        the runner raises after a chunk whose steps were answered with blanks."""
        with _SETS_LOCK:
            sets = [s for key, s in _SETS.items() if key[0] == self.env_id]
        return next((s.failure for s in sets if s.failure is not None), None)

    # -- host side (numpy; leading vmap axes, then E) ------------------------------------------
    # pure_callback hands over jax Arrays on the CPU: np.asarray views them without a copy, and keeps
    # every later reshape or comparison out of JAX's op-by-op dispatch (≈ 0.25 ms per step otherwise).
    def _host_reset(self, role: str, key_data):
        flat, lead = flat_instances(np.asarray(key_data), 1)
        obs = self.host_set(role, flat.shape[0]).reset(flat)
        return obs.reshape(lead + self.obs_shape), np.zeros(lead, np.int32)

    def _host_offsets(self, role: str, ticks, offsets):
        flat_ticks, lead = flat_instances(np.asarray(ticks), 0)
        flat_offsets = np.asarray(offsets).reshape(-1)
        return self.host_set(role, flat_ticks.shape[0]).set_time_limit_counters(flat_ticks, flat_offsets).reshape(lead)

    def _host_step(self, role: str, ticks, actions):
        flat_ticks, lead = flat_instances(np.asarray(ticks), 0)
        flat_act = np.asarray(actions).reshape((flat_ticks.shape[0],) + self._act_shape)
        out = self.host_set(role, flat_ticks.shape[0]).step(flat_ticks, flat_act)
        obs, final_obs, reward, term, trunc, new_ticks = out
        shaped = lambda x, tail=(): x.reshape(lead + tail)
        return (shaped(obs, self.obs_shape), shaped(final_obs, self.obs_shape), shaped(reward), shaped(term),
                shaped(trunc), shaped(new_ticks))

    # -- device side (the base.Env interface) ---------------------------------------------------
    @staticmethod
    def _role(with_pool: bool) -> str:
        return "train" if with_pool else "eval"

    def reset(self, key: jax.Array, num_envs: int, with_pool: bool = True) -> EnvState:
        """Reset ``num_envs`` instances of the train role (``with_pool``) or of the eval role."""
        shapes = (jax.ShapeDtypeStruct((num_envs,) + self.obs_shape, jnp.float32),
                  jax.ShapeDtypeStruct((num_envs,), jnp.int32))
        obs, tick = jax.pure_callback(functools.partial(self._host_reset, self._role(with_pool)), shapes,
                                      instance_keys(key, num_envs), vmap_method="broadcast_all")
        # the role is static (part of the state's tree structure), so step knows which set to call
        return EnvState(physics=HostPhysics(obs, tick, self._role(with_pool)), reset_pool=None,
                        step_count=jnp.zeros((num_envs,), jnp.int32),
                        episode_return=jnp.zeros((num_envs,), jnp.float32))

    def refresh_reset_pool(self, state: EnvState, key: jax.Array) -> EnvState:
        """No-op: gymnasium resets ended instances itself (same-step autoreset)."""
        return state

    def offset_step_counts(self, state: EnvState, offsets: jax.Array) -> EnvState:
        """Start the current episodes at step ``offsets`` [E]: the host sets each instance's TimeLimit
        counter (gymnasium's TimeLimit decides truncation here), the device's step count follows."""
        phys = state.physics
        tick = jax.pure_callback(functools.partial(self._host_offsets, phys.role),
                                 jax.ShapeDtypeStruct(phys.tick.shape, jnp.int32), phys.tick, offsets,
                                 vmap_method="broadcast_all")
        return state.replace(physics=phys.replace(tick=tick), step_count=offsets)

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        """Step every instance on the host with ``action`` clipped to the action bounds; the episode
        bookkeeping (step count, return) follows gymnasium's flags."""
        phys = state.physics
        num_envs = phys.tick.shape[0]
        if self.discrete:
            action = action.astype(jnp.int32)
        else:
            action = jnp.clip(action.astype(jnp.float32), self._low, self._high)
        obs_shape = jax.ShapeDtypeStruct((num_envs,) + self.obs_shape, jnp.float32)
        per_env = lambda dtype: jax.ShapeDtypeStruct((num_envs,), dtype)
        shapes = (obs_shape, obs_shape, per_env(jnp.float32), per_env(jnp.bool_), per_env(jnp.bool_),
                  per_env(jnp.int32))
        obs, final_obs, reward, term, trunc, tick = jax.pure_callback(
            functools.partial(self._host_step, phys.role), shapes, phys.tick, action, vmap_method="broadcast_all")
        return record_step(state, phys.replace(obs=obs, tick=tick), final_obs, reward, term, trunc & ~term)

