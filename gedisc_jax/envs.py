"""Stage 0 — environments: a vectorised Brax/MJX adapter with auto-reset.

Brax's own AutoResetWrapper hands back the *reset* observation at an episode end, and folds
time limits into ``done``. GeDISC's V-trace needs the true final observation s_{t+1} and separate
termination/truncation flags, so this adapter does the auto-reset itself.
"""
from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

# Every Brax task takes actions in [-1, 1] (those with other actuator ranges rescale inside step).
ACTION_LOW, ACTION_HIGH = -1.0, 1.0

# env name -> physics backend. MJX wherever brax 0.14.2 supports it; swimmer has only 'generalized'.
BRAX_ENVS = {
    "ant": "mjx",
    "halfcheetah": "mjx",
    "hopper": "mjx",
    "humanoid": "mjx",
    "humanoidstandup": "mjx",
    "inverted_pendulum": "mjx",
    "inverted_double_pendulum": "mjx",
    "walker2d": "mjx",
    "reacher": "mjx",
    "pusher": "mjx",
    "swimmer": "generalized",
}


class EnvState(struct.PyTreeNode):
    """State of E environments (leading axis E on every leaf)."""

    physics: Any  # brax.envs.State, batched over envs
    reset_pool: Any  # fresh initial states used to auto-reset envs that end during a rollout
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


def _select(mask, on_true, on_false):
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


def count_episodes(state: EnvState, result: "StepResult", done) -> tuple["StepResult", jax.Array | None]:
    """Leave the episodes that staggered starts cut short (``state.uncounted``) out of the episode statistics:
    their finished return is zeroed and they are not reported as ended episodes. Returns the result and the
    new ``uncounted`` (cleared where an episode ended); without stagger both pass through unchanged."""
    if state.uncounted is None:
        return result, None
    ended = done if result.episode_end is None else result.episode_end
    result = result.replace(finished_return=jnp.where(state.uncounted, 0.0, result.finished_return),
                            episode_end=ended & ~state.uncounted)
    return result, state.uncounted & ~done


def _auto_reset(state: EnvState, next_physics, final_obs, reward, termination, episode_length: int):
    """Shared by every adapter: count the step, flag truncation at the episode limit, restart ended envs
    from the reset pool, and report the true final observation."""
    step_count = state.step_count + 1
    episode_return = state.episode_return + reward
    truncation = (step_count >= episode_length) & ~termination
    done = termination | truncation
    physics = _select(done, state.reset_pool, next_physics)
    result = StepResult(obs=physics.obs, final_obs=final_obs, reward=reward, termination=termination,
                        truncation=truncation, finished_return=jnp.where(done, episode_return, 0.0))
    result, uncounted = count_episodes(state, result, done)
    new_state = state.replace(physics=physics, step_count=jnp.where(done, 0, step_count),
                              episode_return=jnp.where(done, 0.0, episode_return), uncounted=uncounted)
    return new_state, result


def _reset_state(reset_many, key, num_envs: int, with_pool: bool) -> EnvState:
    """E fresh envs and (``with_pool``) a reset pool of E more, from one batched reset: one copy of the
    physics reset in the compiled program, not two. Without a pool (evaluation: one episode per env)
    the pool is the initial state itself."""
    n = 2 * num_envs if with_pool else num_envs
    states = reset_many(key, n)
    physics = jax.tree_util.tree_map(lambda x: x[:num_envs], states)
    pool = jax.tree_util.tree_map(lambda x: x[num_envs:], states) if with_pool else physics
    return EnvState(physics=physics, reset_pool=pool, step_count=jnp.zeros((num_envs,), jnp.int32),
                    episode_return=jnp.zeros((num_envs,), jnp.float32))


@functools.lru_cache(maxsize=None)
def _load_brax(name: str):
    from brax import envs as brax_envs  # imported lazily: brax's import is slow

    return brax_envs.get_environment(name, backend=BRAX_ENVS[name])


class BraxEnv:
    """A Brax task as pure functions over batched ``EnvState``.

    Auto-reset draws from a pool of fresh initial states that is refreshed at every rollout
    (``refresh_reset_pool``): one reset per env per rollout instead of a reset computed at
    every step, which would cost a physics forward pass per step.
    """

    def __init__(self, name: str, episode_length: int = 1000):
        if name not in BRAX_ENVS:
            raise ValueError(f"unknown env {name!r}; valid: {', '.join(sorted(BRAX_ENVS) + sorted(GYMNAX_ENVS))}")
        self.name = name
        self.episode_length = episode_length
        self.backend = BRAX_ENVS[name]
        self._env = _load_brax(name)
        # brax's ``observation_size`` runs ``reset`` eagerly, op by op (≈ 1,300 small XLA compiles for
        # humanoid: 100 s on a 2-core CPU, 41 s on the GPU machine's); the shape alone needs only a trace
        self.obs_size = int(jax.eval_shape(self._env.reset, jax.random.PRNGKey(0)).obs.shape[-1])
        self.obs_shape = (self.obs_size,)
        self.action_size = int(self._env.action_size)
        self.discrete = False
        # jitted pieces are traced once per shape and reused by every program that calls them at that
        # shape (the init program's warm-up rollout and the chunk's rollouts step the same E envs), so
        # tracing the physics, the slowest part of building the programs, is not repeated
        self._physics_step = jax.jit(jax.vmap(self._env.step))
        self._reset_keys = jax.jit(jax.vmap(self._env.reset))

    def _reset_many(self, key: jax.Array, num_envs: int):
        return self._reset_keys(jax.random.split(key, num_envs))

    def reset(self, key: jax.Array, num_envs: int, with_pool: bool = True) -> EnvState:
        return _reset_state(self._reset_many, key, num_envs, with_pool)

    def refresh_reset_pool(self, state: EnvState, key: jax.Array) -> EnvState:
        return state.replace(reset_pool=self._reset_many(key, state.step_count.shape[0]))

    @staticmethod
    def offset_step_counts(state: EnvState, offsets: jax.Array) -> EnvState:
        """Start the current episodes at step ``offsets`` [E] (the time limit is this adapter's counter)."""
        return state.replace(step_count=offsets)

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        """Step every env with ``action`` clipped to the action bounds, then auto-reset ended ones."""
        action = jnp.clip(action, ACTION_LOW, ACTION_HIGH)
        nxt = self._physics_step(state.physics, action)
        return _auto_reset(state, nxt, nxt.obs, nxt.reward, nxt.done > 0.5, self.episode_length)


# env name -> (gymnax id, default episode limit). JAX-native discrete tasks.
GYMNAX_ENVS = {
    "cartpole": ("CartPole-v1", 500),
    "acrobot": ("Acrobot-v1", 500),
    "breakout_minatar": ("Breakout-MinAtar", 1000),
    "spaceinvaders_minatar": ("SpaceInvaders-MinAtar", 1000),
    "asterix_minatar": ("Asterix-MinAtar", 1000),
    "freeway_minatar": ("Freeway-MinAtar", 2500),
}
# gymnasium tasks without JAX physics, stepped on the host (host_envs.HostEnv); any gym/<id> works
# through make_env, these are the ones the CLI accepts.
GYM_ENVS = tuple("gym/" + i for i in (
    "BipedalWalkerHardcore-v3", "Humanoid-v5", "Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5",
    "Swimmer-v5", "InvertedPendulum-v5", "InvertedDoublePendulum-v5", "HumanoidStandup-v5"))
ATARI_PREFIX = "atari/"  # ALE games from pixels, stepped by ale-py on the host (atari.AtariEnv)
# The 49 games of the Nature DQN paper (the paper's Table I suite), in ale-py's CamelCase names.
ATARI49 = ("Alien", "Amidar", "Assault", "Asterix", "Asteroids", "Atlantis", "BankHeist", "BattleZone", "BeamRider",
           "Bowling", "Boxing", "Breakout", "Centipede", "ChopperCommand", "CrazyClimber", "DemonAttack",
           "DoubleDunk", "Enduro", "FishingDerby", "Freeway", "Frostbite", "Gopher", "Gravitar", "Hero",
           "IceHockey", "Jamesbond", "Kangaroo", "Krull", "KungFuMaster", "MontezumaRevenge", "MsPacman",
           "NameThisGame", "Pong", "PrivateEye", "Qbert", "Riverraid", "RoadRunner", "Robotank", "Seaquest",
           "SpaceInvaders", "StarGunner", "Tennis", "TimePilot", "Tutankham", "UpNDown", "Venture", "VideoPinball",
           "WizardOfWor", "Zaxxon")
ATARI_ENVS = tuple(ATARI_PREFIX + g for g in ATARI49)
ENV_NAMES = tuple(sorted(BRAX_ENVS)) + tuple(sorted(GYMNAX_ENVS)) + GYM_ENVS + ATARI_ENVS
ENV_LISTS = {"atari49": ATARI_ENVS}  # names that stand for a list of envs (experiments.compare envs=atari49)


class GymnaxPhysics(struct.PyTreeNode):
    state: Any  # the gymnax env state
    obs: jax.Array  # float32 observation
    key: jax.Array  # per-env key for stochastic transitions


class GymnaxEnv:
    """A gymnax task with the same pure interface as ``BraxEnv`` (discrete actions).

    gymnax's own ``step`` resets at every step and folds its time limit in; here ``step_env`` is
    called directly, the episode limit is this adapter's, and resets come from the per-rollout pool."""

    def __init__(self, name: str, episode_length: int | None = None):
        if name not in GYMNAX_ENVS:
            raise ValueError(f"unknown env {name!r}; valid: {', '.join(ENV_NAMES)}")
        import gymnax

        gym_id, default_len = GYMNAX_ENVS[name]
        self.name = name
        self.episode_length = episode_length or default_len
        self._env, params = gymnax.make(gym_id)
        # the adapter enforces the time limit; gymnax's own limit must never fire first
        self._params = params.replace(max_steps_in_episode=self.episode_length + 1)
        obs_shape = self._env.observation_space(self._params).shape
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.obs_size = int(math.prod(self.obs_shape))
        self.action_size = int(self._env.action_space(self._params).n)
        self.discrete = True

    def _reset_many(self, key, num_envs):
        k_reset, k_next = jax.random.split(key)
        obs, st = jax.vmap(self._env.reset_env, in_axes=(0, None))(jax.random.split(k_reset, num_envs), self._params)
        return GymnaxPhysics(st, obs.astype(jnp.float32), jax.random.split(k_next, num_envs))

    def reset(self, key: jax.Array, num_envs: int, with_pool: bool = True) -> EnvState:
        return _reset_state(self._reset_many, key, num_envs, with_pool)

    def refresh_reset_pool(self, state: EnvState, key: jax.Array) -> EnvState:
        return state.replace(reset_pool=self._reset_many(key, state.step_count.shape[0]))

    offset_step_counts = staticmethod(BraxEnv.offset_step_counts)

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        phys = state.physics
        keys = jax.vmap(jax.random.split)(phys.key)
        obs, st, reward, terminated, _ = jax.vmap(self._env.step_env, in_axes=(0, 0, 0, None))(
            keys[:, 0], phys.state, action.astype(jnp.int32), self._params)
        obs = obs.astype(jnp.float32)
        return _auto_reset(state, GymnaxPhysics(st, obs, keys[:, 1]), obs, reward.astype(jnp.float32),
                           terminated.astype(bool), self.episode_length)


def make_env(name: str, episode_length: int | None = None, host_vector: str = "auto"):
    """The adapter for ``name``: Brax/MJX (continuous), gymnax (discrete), a host env (gym/<id>; stepped in
    worker processes or in this one, as ``host_vector`` says) or an Atari game (atari/<Game>)."""
    if name.startswith("gym/"):
        from .host_envs import HostEnv  # imported lazily: it imports this module

        return HostEnv(name, episode_length, host_vector)
    if name.startswith(ATARI_PREFIX):
        from .atari import AtariEnv

        return AtariEnv(name, episode_length)
    if name in GYMNAX_ENVS:
        return GymnaxEnv(name, episode_length)
    return BraxEnv(name, episode_length or 1000)
