"""Atari stepped by ale-py's XLA FFI targets inside the compiled program (``atari_engine=ffi``).

The same games, preprocessing, seeds and reward/life semantics as ``atari.AtariEnv`` (the host call), but
reset and step are XLA custom calls into ale-py's C++ vector engine (``AtariVectorEnv.xla()``'s targets)
instead of ``jax.pure_callback``s: no Python on the host per step, and on a GPU the frames cross to the
device without a callback (docs/BENCHMARKS.md, "ale-py's XLA FFI step vs the host call").

The engine only offers **next-step auto-reset**: the step after a game ends is a reset that ignores the
action and returns the new game's first frame (reward 0, no flags). This adapter models that step exactly
(docs/ALGORITHMS.md §1, "Masked transitions"):
- at the step where a game ends, ``obs`` *is* the true last frame, so ``final_obs = obs`` (the 108k-frame
  truncation bootstraps from it);
- the reset step is reported with ``valid = False``: the pipeline leaves it out of the loss, the advantage
  normalisation, the batch filter, J_IS, the explained variance and the normalisers, and it never feeds a
  valid row's V-trace (the row before it ended an episode, so the trace is cut there);
- the game's raw score is reported (``episode_end``, ``finished_return``) at the reset step, where the
  engine's episode frame counter goes back: the same rule as the host adapter, one step later.

The engine instances behind one (game, role, number of instances) are created when the program is traced
(the custom call needs their handle), and under ``vmap`` over seeds the calls are flattened into one call
over seeds × envs (``jax.custom_batching.custom_vmap``), as the host adapter's ``broadcast_all`` does.
The run axis stays on one device (``single_device``): a custom call with side effects cannot be split
by the SPMD partitioner.
"""
from __future__ import annotations

import functools
import threading

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .atari import AtariEnv, ale_vector_env
from .base import EnvState, StepResult, record_step
from .gymnasium import instance_keys

_STEP, _RESET = "atari_vector_xla_step", "atari_vector_xla_reset"
_REGISTERED = threading.Lock(), []


def _register_targets(vec) -> None:
    """ale-py registers its FFI targets (CPU, and CUDA where built) in ``xla()``; once per process."""
    lock, done = _REGISTERED
    with lock:
        if not done:
            vec.xla()
            done.append(True)


class FfiSet:
    """``n`` engine instances of one game for one role in next-step auto-reset mode, and their handle."""

    def __init__(self, game: str, n: int, train: bool):
        self.n = n
        self.vec = ale_vector_env(game, n, train, "NextStep")  # the only auto-reset mode of the FFI targets
        _register_targets(self.vec)
        self.handle = np.frombuffer(self.vec.ale.handle(), np.uint8).copy()


_SETS: dict[tuple, FfiSet] = {}
_SETS_LOCK = threading.Lock()
# every set ever built, never freed: a compiled program holds its handle as a constant, and jax's caches may
# run that program again after _SETS lost the set (tests replace _SETS), so the engine must outlive them
_KEEP_ALIVE: list[FfiSet] = []


def ffi_set(game: str, role: str, n: int) -> FfiSet:
    key = (game, role, n)
    with _SETS_LOCK:
        if key not in _SETS:
            _SETS[key] = FfiSet(game, n, train=(role == "train"))
            _KEEP_ALIVE.append(_SETS[key])
        return _SETS[key]


def flattened_under_vmap(fn):
    """``fn`` (arrays with the instance axis first → arrays with it first) as a ``custom_vmap``: under
    ``vmap`` the batch and instance axes are merged into one instance axis, so the engine sees every
    instance of the vmapped call in one custom call (nested vmaps merge one level at a time)."""
    wrapped = jax.custom_batching.custom_vmap(fn)

    @wrapped.def_vmap
    def rule(axis_size, in_batched, *args):
        args = [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched)]
        out = wrapped(*[a.reshape((-1,) + a.shape[2:]) for a in args])
        out = jax.tree_util.tree_map(lambda o: o.reshape((axis_size, -1) + o.shape[1:]), out)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return wrapped


class FfiPhysics(struct.PyTreeNode):
    """What the device holds of E engine instances."""

    obs: jax.Array  # [E, 84, 84, 4] uint8
    episode_frame: jax.Array  # [E] int32, the engine's frame counter of the current game (a reset sends it back)
    game_return: jax.Array  # [E] float32, raw score of the current game so far
    ended: jax.Array  # [E] bool, the last step ended an episode (only then may the engine reset at the next)
    role: str = struct.field(pytree_node=False, default="train")


class AtariFfiEnv(AtariEnv):
    """An ALE game behind the ``base.Env`` interface, stepped by ale-py's FFI targets (``atari_engine=ffi``)."""

    single_device = True  # runner.run_devices: the side-effecting custom calls stay on one device
    masks_transitions = True  # StepResult.valid marks the engine's reset steps

    def __init__(self, name: str, episode_length: int | None = None):
        super().__init__(name, episode_length)
        self._reset_call = {r: flattened_under_vmap(functools.partial(self._ffi_reset, r)) for r in ("train", "eval")}
        self._step_call = {r: flattened_under_vmap(functools.partial(self._ffi_step, r)) for r in ("train", "eval")}

    def _ffi_reset(self, role: str, key_data):
        n = key_data.shape[0]
        handle = jnp.asarray(ffi_set(self.game, role, n).handle)
        # the host adapter's seeds (host.seeds_from_keys(k) mod 2^31 = the key's low word mod 2^31)
        seeds = (key_data[:, 1] & jnp.uint32(0x7FFFFFFF)).astype(jnp.int32)
        per_env = jax.ShapeDtypeStruct((n,), jnp.int32)
        call = jax.ffi.ffi_call(_RESET, (jax.ShapeDtypeStruct((8,), jnp.uint8),
                                         jax.ShapeDtypeStruct((n, 4, 84, 84), jnp.uint8), per_env, per_env, per_env,
                                         per_env), has_side_effect=True)
        _, obs, _, _, _, episode_frame = call(handle, jnp.arange(n, dtype=jnp.int32), seeds)
        return jnp.moveaxis(obs, 1, -1), episode_frame

    def _ffi_step(self, role: str, actions):
        n = actions.shape[0]
        handle = jnp.asarray(ffi_set(self.game, role, n).handle)
        per_env = lambda dtype: jax.ShapeDtypeStruct((n,), dtype)
        call = jax.ffi.ffi_call(_STEP, (jax.ShapeDtypeStruct((8,), jnp.uint8),
                                        jax.ShapeDtypeStruct((n, 4, 84, 84), jnp.uint8), per_env(jnp.int32),
                                        per_env(jnp.bool_), per_env(jnp.bool_), per_env(jnp.int32),
                                        per_env(jnp.int32), per_env(jnp.int32), per_env(jnp.int32)),
                                has_side_effect=True)
        _, obs, reward, term, trunc, _, _, _, episode_frame = call(handle, actions.astype(jnp.int32),
                                                                   jnp.ones((n,), jnp.float32))
        return jnp.moveaxis(obs, 1, -1), reward, term, trunc, episode_frame

    def reset(self, key: jax.Array, num_envs: int, with_pool: bool = True) -> EnvState:
        role = self._role(with_pool)
        obs, episode_frame = self._reset_call[role](instance_keys(key, num_envs))
        physics = FfiPhysics(obs, episode_frame, jnp.zeros((num_envs,), jnp.float32), jnp.zeros((num_envs,), bool),
                             role)
        return EnvState(physics=physics, reset_pool=None, step_count=jnp.zeros((num_envs,), jnp.int32),
                        episode_return=jnp.zeros((num_envs,), jnp.float32))

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        phys = state.physics
        obs, raw_reward, term, trunc, episode_frame = self._step_call[phys.role](action)
        # the engine started a new game instead of acting: only right after an episode end, where its frame
        # counter goes back (so a reset row always follows a cut trace: docs/ALGORITHMS.md §1)
        reset_step = phys.ended & (episode_frame < phys.episode_frame)
        raw_reward = raw_reward.astype(jnp.float32)
        finished = jnp.where(reset_step, phys.game_return, 0.0)
        game_return = jnp.where(reset_step, 0.0, phys.game_return + raw_reward)
        reward = jnp.sign(raw_reward) if phys.role == "train" else raw_reward
        physics = phys.replace(obs=obs, episode_frame=episode_frame, game_return=game_return, ended=term | trunc)
        new_state, result = record_step(state, physics, obs, reward, term, trunc & ~term, episode_end=reset_step,
                                        finished_return=finished)
        return new_state, result.replace(valid=~reset_step)
