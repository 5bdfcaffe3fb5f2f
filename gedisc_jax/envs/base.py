"""What every environment adapter shares: the batched state, the step result, the ``Env``
protocol, and one episode bookkeeping (step count, running return, finished returns, staggered starts).

GeDISC's V-trace needs the true final observation s_{t+1} and separate termination/truncation flags
(docs/ALGORITHMS.md, "V-trace GAE"), so the adapters report both and never fold time limits into one
``done``. Two kinds of adapter use the bookkeeping: the jitted ones (Brax, gymnax; ``PooledEnv``) reset ended
envs themselves from a per-rollout pool (``auto_reset``); the host-stepped ones (gymnasium, Atari) get
envs already reset by their engine and only book the step (``record_step``).
"""
from __future__ import annotations

import abc
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct


class EnvState(struct.PyTreeNode):
    """State of E environments (leading axis E on every leaf)."""

    physics: Any  # the adapter's physics state (brax.envs.State, gymnax state, host tokens), batched over envs
    reset_pool: Any  # fresh initial states used to auto-reset envs that end during a rollout (None: host envs)
    step_count: jax.Array  # [E] int32, steps in the current episode
    episode_return: jax.Array  # [E] float32, raw return of the current episode
    # [E] bool, only with staggered starts (``stagger_starts``): the current episode is the first one, begun at
    # a step-count offset, so it is cut short and left out of the training-episode statistics. None: no stagger
    uncounted: jax.Array | None = None

    @property
    def obs(self) -> jax.Array:
        return self.physics.obs


class StepResult(struct.PyTreeNode):
    """What one vectorised env step reports (all [E, ...])."""

    obs: jax.Array  # observation the agent sees next (a reset observation where the episode ended)
    final_obs: jax.Array  # the true s_{t+1}, also at episode ends
    reward: jax.Array
    termination: jax.Array  # bool: the MDP terminated (no bootstrap)
    truncation: jax.Array  # bool: the time limit cut the episode
    finished_return: jax.Array  # raw return of the episode that just ended (0 where none ended)
    # where a whole episode ended, for the episode statistics, if that differs from termination |
    # truncation (Atari: a lost life terminates for training, the game goes on); None = the same
    episode_end: jax.Array | None = None
    # False where the step is not a transition of the MDP and must be masked out of training (ale-py's FFI
    # engine: the step after a game ends is a reset that ignores the action; atari_ffi); None = all valid
    valid: jax.Array | None = None


class Env(Protocol):
    """The pure, batched interface the pipeline (rollout, evaluation, trainer) sees."""

    name: str
    obs_shape: tuple
    obs_size: int
    action_size: int  # action dimensions (continuous) or number of actions (discrete)
    discrete: bool
    episode_length: int  # the time limit L

    def reset(self, key: jax.Array, num_envs: int, with_pool: bool = True) -> EnvState: ...

    def refresh_reset_pool(self, state: EnvState, key: jax.Array) -> EnvState: ...

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]: ...


def select(mask, on_true, on_false):
    """Per-env select between two batched pytrees (mask shape [E])."""

    def pick(a, b):
        m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree_util.tree_map(pick, on_true, on_false)


def start_offsets(num_envs: int, episode_length: int) -> jax.Array:
    """Staggered starts: env i begins with step count ⌊i·L/E⌋, so its first episode is cut by the time limit
    after L − ⌊i·L/E⌋ steps and the E envs' time limits fall on different steps from then on."""
    return jnp.asarray([i * episode_length // num_envs for i in range(num_envs)], jnp.int32)


def stagger_starts(env, state: EnvState) -> EnvState:
    """``state`` (E envs just reset) with staggered step counts (``start_offsets``) and the shortened first
    episodes marked ``uncounted``. Envs without a time-limit counter to offset (Atari: the ALE engine
    keeps its own) are returned unchanged."""
    if not hasattr(env, "offset_step_counts"):
        return state
    offsets = start_offsets(state.step_count.shape[-1], env.episode_length)
    return env.offset_step_counts(state, offsets).replace(uncounted=offsets > 0)


def count_episodes(state: EnvState, result: StepResult, done) -> tuple[StepResult, jax.Array | None]:
    """Leave the episodes that staggered starts cut short (``state.uncounted``) out of the episode statistics:
    their finished return is zeroed and they are not reported as ended episodes. Returns the result and the
    new ``uncounted`` (cleared where an episode ended); without stagger both pass through unchanged."""
    if state.uncounted is None:
        return result, None
    ended = done if result.episode_end is None else result.episode_end
    result = result.replace(finished_return=jnp.where(state.uncounted, 0.0, result.finished_return),
                            episode_end=ended & ~state.uncounted)
    return result, state.uncounted & ~done


def record_step(state: EnvState, physics, final_obs, reward, termination, truncation, *, episode_end=None,
                finished_return=None) -> tuple[EnvState, StepResult]:
    """The episode bookkeeping of one step, shared by every adapter. ``physics`` is the state after the step
    with ended envs already restarted; the step count restarts where a whole episode ended (``episode_end``,
    default termination | truncation), the running return wherever the training episode ended, and the
    finished return is that running return (unless the engine reports whole-game returns itself:
    ``finished_return``, Atari). Episodes cut short by staggered starts are left out (``count_episodes``)."""
    done = termination | truncation
    episode_return = state.episode_return + reward
    if finished_return is None:
        finished_return = jnp.where(done, episode_return, 0.0)
    result = StepResult(obs=physics.obs, final_obs=final_obs, reward=reward, termination=termination,
                        truncation=truncation, finished_return=finished_return, episode_end=episode_end)
    result, uncounted = count_episodes(state, result, done)
    restart = done if episode_end is None else episode_end
    new_state = state.replace(physics=physics, step_count=jnp.where(restart, 0, state.step_count + 1),
                              episode_return=jnp.where(done, 0.0, episode_return), uncounted=uncounted)
    return new_state, result


def auto_reset(state: EnvState, next_physics, final_obs, reward, termination, episode_length: int):
    """Auto-reset of the jitted adapters: flag truncation at the episode limit, restart ended envs from the
    reset pool, then book the step (``record_step``); ``final_obs`` is the true last observation."""
    truncation = (state.step_count + 1 >= episode_length) & ~termination
    physics = select(termination | truncation, state.reset_pool, next_physics)
    return record_step(state, physics, final_obs, reward, termination, truncation)


class PooledEnv(abc.ABC):
    """Reset and reset pool of the jitted adapters (``BraxEnv``, ``GymnaxEnv``): a subclass provides
    ``_reset_many(key, n)``, n fresh physics states from one batched reset.

    Auto-reset draws from a pool of fresh initial states that is refreshed at every rollout
    (``refresh_reset_pool``): one reset per env per rollout instead of a reset computed at every step,
    which would cost a physics forward pass per step."""

    @abc.abstractmethod
    def _reset_many(self, key: jax.Array, num_envs: int):
        """n fresh physics states from one batched reset (the adapter's own reset, vmapped)."""

    def reset(self, key: jax.Array, num_envs: int, with_pool: bool = True) -> EnvState:
        """E fresh envs and (``with_pool``) a reset pool of E more, from one batched reset: one copy of the
        physics reset in the compiled program, not two. Without a pool (evaluation: one episode per env)
        the pool is the initial state itself."""
        n = 2 * num_envs if with_pool else num_envs
        states = self._reset_many(key, n)
        physics = jax.tree_util.tree_map(lambda x: x[:num_envs], states)
        pool = jax.tree_util.tree_map(lambda x: x[num_envs:], states) if with_pool else physics
        return EnvState(physics=physics, reset_pool=pool, step_count=jnp.zeros((num_envs,), jnp.int32),
                        episode_return=jnp.zeros((num_envs,), jnp.float32))

    def refresh_reset_pool(self, state: EnvState, key: jax.Array) -> EnvState:
        return state.replace(reset_pool=self._reset_many(key, state.step_count.shape[0]))

    @staticmethod
    def offset_step_counts(state: EnvState, offsets: jax.Array) -> EnvState:
        """Start the current episodes at step ``offsets`` [E] (the time limit is this adapter's counter)."""
        return state.replace(step_count=offsets)
