"""Host environments: gymnasium tasks stepped on the host from inside the compiled program.

Some tasks have no JAX physics (Box2D's BipedalWalkerHardcore, the real MuJoCo C engine behind
gymnasium's ``-v5`` tasks). ``HostEnv`` gives them the same pure interface as ``BraxEnv`` so that the
rest of the pipeline — buffer, V-trace, filter, epochs, evaluation, seeds — is unchanged and a run is
still one compiled program per stage.

Design:
- ``reset`` and ``step`` are ``jax.pure_callback`` calls with ``vmap_method="broadcast_all"``: under the
  runner's ``vmap`` over seeds (and the evaluation's extra ``vmap`` over eval points) the callback is
  called once with the whole batch (leading batch axes, then E), never once per seed. Under a seed
  sharding XLA runs it once, on the full logical value.
- The instances live on the host, in one gymnasium ``SyncVectorEnv`` per (task, role, total batch
  size), created lazily at the first reset: role 'train' (``with_pool=True``) and role 'eval'
  (``with_pool=False``), so evaluation runs on separate instances. The init program (which resets)
  and the chunk program (which steps) find the same instances through this registry.
- Call order is forced by data dependence: ``HostPhysics.tick`` counts each instance's host steps;
  every step consumes the ticks of the previous call and returns new ones, so XLA can neither reorder
  nor merge two steps. The train role also checks the ticks against the host's own counters and
  raises on any mismatch (a step skipped, repeated or out of order).
- Termination, truncation (gymnasium's TimeLimit) and the true final observation come from
  gymnasium's same-step autoreset contract (``info['final_obs']``); ``refresh_reset_pool`` is a no-op
  since gymnasium resets ended instances itself.
- Seeding: each instance's integer seed is derived from the JAX key given to ``reset``, so the same
  run seed gives the same results.
"""
from __future__ import annotations

import functools
import math
import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .envs import EnvState, StepResult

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


def _make_gym(env_id: str, max_steps: int | None):
    """One gymnasium env, with the episode limit as its TimeLimit (its registered one if None)."""
    import gymnasium as gym

    _route_mujoco_warnings()
    return gym.make(env_id, **({} if max_steps is None else {"max_episode_steps": max_steps}))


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
    """The gymnasium instances behind one (task, episode limit, role, batch size), stepped together.

    ``strict`` (train role) checks the ticks of every step against the host's counters. Evaluation
    is not strict: the ``vmap`` of its ``while_loop`` keeps stepping finished (seed, point) groups
    and then discards their results, so their device ticks legitimately fall behind."""

    def __init__(self, env_id: str, max_steps: int | None, n: int, strict: bool):
        self.env_id, self.max_steps, self.n, self.strict = env_id, max_steps, n, strict
        self.lock = threading.Lock()
        self.vec = None  # created at the first reset
        self.ticks: np.ndarray | None = None  # None until reset
        self.resets = 0  # calls, for tests and benchmarks
        self.steps = 0

    def _vector_env(self):
        if self.vec is None:
            from gymnasium.vector import AutoresetMode, SyncVectorEnv

            make = functools.partial(_make_gym, self.env_id, self.max_steps)
            self.vec = SyncVectorEnv([make] * self.n, copy=False, autoreset_mode=AutoresetMode.SAME_STEP)
        return self.vec

    def reset(self, key_data: np.ndarray) -> np.ndarray:
        """Reset every instance with its own seed; returns obs [n, ...] float32."""
        with self.lock:
            obs, _ = self._vector_env().reset(seed=seeds_from_keys(key_data))
            self.ticks = np.zeros(self.n, np.int64)
            self.resets += 1
            return np.array(obs, np.float32)  # a copy: with copy=False the vector env reuses its buffer

    def step(self, ticks: np.ndarray, actions: np.ndarray):
        """One step of every instance (same-step autoreset); returns (obs, final_obs, reward,
        terminated, truncated, new ticks)."""
        with self.lock:
            if self.ticks is None:
                raise RuntimeError(f"host env {self.env_id}: stepped before any reset")
            if self.strict and not np.array_equal(ticks, self.ticks):
                bad = int(np.flatnonzero(ticks != self.ticks)[0])
                raise RuntimeError(f"host env {self.env_id}: instance {bad} was handed tick {int(ticks[bad])} but "
                                   f"has taken {int(self.ticks[bad])} steps (a step was skipped, repeated or "
                                   f"reordered, or another run reset these instances)")
            obs, reward, terminated, truncated, info = self.vec.step(actions)
            obs = np.array(obs, np.float32)  # a copy (see reset)
            final_obs = obs.copy()
            if "_final_obs" in info:
                ended = info["_final_obs"]
                final_obs[ended] = np.stack([np.asarray(o, np.float32) for o in info["final_obs"][ended]])
            self.ticks = self.ticks + 1
            self.steps += 1
            return (obs, final_obs, np.asarray(reward, np.float32), np.asarray(terminated, bool),
                    np.asarray(truncated, bool), self.ticks.astype(np.int32))


_SETS: dict[tuple, HostSet] = {}
_SETS_LOCK = threading.Lock()


def host_set(env_id: str, max_steps: int | None, role: str, n: int) -> HostSet:
    """The registry: one set of instances per (task, limit, role, total batch size) in this process.
    Programs of the same shape share them, so runs of one shape must not interleave (a strict set
    detects it)."""
    key = (env_id, max_steps, role, n)
    with _SETS_LOCK:
        if key not in _SETS:
            _SETS[key] = HostSet(env_id, max_steps, n, strict=(role == "train"))
        return _SETS[key]


def _flat(x: np.ndarray, trailing: int) -> tuple[np.ndarray, tuple]:
    """Merge the leading (vmap) axes and E into one instance axis; returns (flat, leading shape with E)."""
    lead = x.shape[: x.ndim - trailing]
    return x.reshape((math.prod(lead),) + x.shape[x.ndim - trailing:]), lead


class HostEnv:
    """A gymnasium task behind the ``BraxEnv`` interface; reset and step run on the host.

    Continuous actions are clipped to the action space's bounds (as SB3 and CleanRL do for the
    published PPO numbers); discrete action spaces give a categorical policy."""

    host_stepped = True  # instances live on the CPU: the runner evaluates one chunk's points per call

    def __init__(self, name: str, episode_length: int | None = None):
        import gymnasium as gym

        self.name = name
        self.env_id = gym_id(name)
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
        return host_set(self.env_id, self._max_steps, role, n)

    # -- host side (numpy; leading vmap axes, then E) ------------------------------------------
    # pure_callback hands over jax Arrays on the CPU: np.asarray views them without a copy, and keeps
    # every later reshape or comparison out of JAX's op-by-op dispatch (≈ 0.25 ms per step otherwise).
    def _host_reset(self, role: str, key_data):
        flat, lead = _flat(np.asarray(key_data), 1)
        obs = self.host_set(role, flat.shape[0]).reset(flat)
        return obs.reshape(lead + self.obs_shape), np.zeros(lead, np.int32)

    def _host_step(self, role: str, ticks, actions):
        flat_ticks, lead = _flat(np.asarray(ticks), 0)
        flat_act = np.asarray(actions).reshape((flat_ticks.shape[0],) + self._act_shape)
        out = self.host_set(role, flat_ticks.shape[0]).step(flat_ticks, flat_act)
        obs, final_obs, reward, term, trunc, new_ticks = out
        shaped = lambda x, tail=(): x.reshape(lead + tail)
        return (shaped(obs, self.obs_shape), shaped(final_obs, self.obs_shape), shaped(reward), shaped(term),
                shaped(trunc), shaped(new_ticks))

    # -- device side (the BraxEnv interface) ---------------------------------------------------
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
        return _account(state, phys.replace(obs=obs, tick=tick), final_obs, reward, term, trunc & ~term)


def _account(state: EnvState, physics: HostPhysics, final_obs, reward, termination, truncation):
    """Episode bookkeeping on the device from the host's flags (the host has already reset ended
    instances): step count, running return, and the return of each episode that just ended."""
    done = termination | truncation
    episode_return = state.episode_return + reward
    result = StepResult(obs=physics.obs, final_obs=final_obs, reward=reward, termination=termination,
                        truncation=truncation, finished_return=jnp.where(done, episode_return, 0.0))
    new_state = state.replace(physics=physics, step_count=jnp.where(done, 0, state.step_count + 1),
                              episode_return=jnp.where(done, 0.0, episode_return))
    return new_state, result
