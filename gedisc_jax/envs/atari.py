"""Atari (ALE) from pixels, stepped by ale-py's C++ vector engine from inside the compiled loop.

``env=atari/<Game>`` (e.g. ``atari/Breakout``). The standard DeepMind preprocessing is done by the
engine: 30 no-op resets, frame skip 4 with a max over the last two frames, 84×84 grey frames, a stack of
4, fire on reset, sticky actions off, episodes cut at 108,000 frames. For training, a lost life is a
termination (the baselines ``EpisodicLife`` semantics: the game goes on) and rewards are clipped to
{−1, 0, 1}; reported episode returns are the raw scores of whole games. Evaluation runs on separate
instances with whole games and raw rewards. ROMs come with the ale-py wheel (no download at run time).

Design (as ``host``): reset and step are ``jax.pure_callback`` calls with
``vmap_method="broadcast_all"`` so that under the runner's vmap over seeds the engine sees the whole
seeds × envs batch at once; the instances live on the host, one ``AtariVectorEnv`` per (game, role,
batch size); a per-instance tick threads through the calls so XLA can neither reorder nor merge steps.
ale-py also offers an XLA FFI step, but only with next-step auto-reset (the step after an episode end
is a reset that ignores the action): ``atari_engine=ffi`` (atari_ffi.py) uses it, with those steps masked
out of training; this host call (the default) keeps the same-step contract of every other adapter.
Observations stay uint8 ([84, 84, 4], channels last), so the replay buffer holds 1 byte per pixel.
"""
from __future__ import annotations

import functools
import math
import re
import threading

import jax
import jax.numpy as jnp
import numpy as np

from .base import EnvState, StepResult, record_step
from .gymnasium import HostEnv, HostPhysics, flat_instances, instance_keys, seeds_from_keys

ATARI_PREFIX = "atari/"  # ALE games from pixels, stepped by ale-py on the host
# The 49 games of the Nature DQN paper (the paper's Table I suite), in ale-py's CamelCase names.
ATARI49 = ("Alien", "Amidar", "Assault", "Asterix", "Asteroids", "Atlantis", "BankHeist", "BattleZone", "BeamRider",
           "Bowling", "Boxing", "Breakout", "Centipede", "ChopperCommand", "CrazyClimber", "DemonAttack",
           "DoubleDunk", "Enduro", "FishingDerby", "Freeway", "Frostbite", "Gopher", "Gravitar", "Hero",
           "IceHockey", "Jamesbond", "Kangaroo", "Krull", "KungFuMaster", "MontezumaRevenge", "MsPacman",
           "NameThisGame", "Pong", "PrivateEye", "Qbert", "Riverraid", "RoadRunner", "Robotank", "Seaquest",
           "SpaceInvaders", "StarGunner", "Tennis", "TimePilot", "Tutankham", "UpNDown", "Venture", "VideoPinball",
           "WizardOfWor", "Zaxxon")
MAX_FRAMES = 108_000  # per episode (30 minutes of play)
FRAME_SKIP = 4
OBS_SHAPE = (84, 84, 4)


def rom_name(game: str) -> str:
    """``SpaceInvaders`` → ``space_invaders`` (ale-py's ROM id)."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", game).lower()


def ale_vector_env(game: str, n: int, train: bool, autoreset_mode: str):
    """ale-py's vector engine with the DeepMind preprocessing of this module's docstring, for both engines
    (``AtariSet``: same-step auto-reset; atari_ffi: next-step, the only mode of its FFI targets). ``train``:
    a lost life is reported as a termination (the game goes on); rewards are always raw here. The frame cap
    is read at call time (tests lower MAX_FRAMES)."""
    from ale_py.vector_env import AtariVectorEnv

    return AtariVectorEnv(rom_name(game), n, autoreset_mode=autoreset_mode, episodic_life=False,
                          life_loss_info=train, reward_clipping=False, repeat_action_probability=0.0, noop_max=30,
                          frameskip=FRAME_SKIP, maxpool=True, stack_num=4, img_height=84, img_width=84,
                          grayscale=True, use_fire_reset=True, max_num_frames_per_episode=MAX_FRAMES)


class AtariSet:
    """``n`` instances of one game for one role, stepped together. ``train``: life loss terminates and
    rewards are clipped; otherwise whole games and raw rewards."""

    def __init__(self, game: str, n: int, train: bool):
        self.n, self.train = n, train
        self.lock = threading.Lock()
        self.vec = ale_vector_env(game, n, train, "SameStep")
        self.game_return = np.zeros(n, np.float64)
        self.episode_frame = np.zeros(n, np.int64)

    @staticmethod
    def _channels_last(obs) -> np.ndarray:
        return np.ascontiguousarray(np.moveaxis(np.asarray(obs, np.uint8), 1, -1))

    def reset(self, key_data: np.ndarray) -> np.ndarray:
        with self.lock:
            seeds = np.asarray([s % (2 ** 31) for s in seeds_from_keys(key_data)], np.int64)
            obs, info = self.vec.reset(seed=seeds)
            self.game_return[:] = 0.0
            self.episode_frame = np.asarray(info["episode_frame_number"], np.int64)
            return self._channels_last(obs)

    def step(self, actions: np.ndarray):
        """(obs, final obs, reward, terminated, truncated, game over, raw return of the finished game)."""
        with self.lock:
            obs, reward, terminated, truncated, info = self.vec.step(np.asarray(actions, np.int64))
            obs = self._channels_last(obs)
            frame = np.asarray(info["episode_frame_number"], np.int64)
            # same-step auto-reset: a new game started where the episode frame counter went back
            game_over = frame < self.episode_frame
            self.episode_frame = frame
            final_obs = obs.copy()  # a lost life: the game goes on, the next obs is the true s_{t+1}
            if game_over.any():
                # a finished game was reset in this step: info["final_obs"] holds its true last frame (ale-py
                # 0.12 reports it as an array over all envs, valid only where an episode ended, with no
                # "_final_obs" mask; the old check for that mask never fired, so final_obs was the reset frame)
                last = info["final_obs"]
                final_obs[game_over] = self._channels_last(np.stack([last[i] for i in np.flatnonzero(game_over)]))
            raw = np.asarray(reward, np.float64)
            self.game_return += raw
            finished = np.where(game_over, self.game_return, 0.0)
            self.game_return[game_over] = 0.0
            reward_out = np.sign(raw) if self.train else raw
            return (obs, final_obs, reward_out.astype(np.float32), np.asarray(terminated, bool),
                    np.asarray(truncated, bool) & ~np.asarray(terminated, bool), game_over,
                    finished.astype(np.float32))


_SETS: dict[tuple, AtariSet] = {}
_SETS_LOCK = threading.Lock()


def atari_set(game: str, role: str, n: int) -> AtariSet:
    key = (game, role, n)
    with _SETS_LOCK:
        if key not in _SETS:
            _SETS[key] = AtariSet(game, n, train=(role == "train"))
        return _SETS[key]


class AtariEnv:
    """An ALE game behind the ``base.Env`` interface (discrete actions, uint8 frames)."""

    discrete = True
    host_stepped = True  # emulators live on the CPU: the runner evaluates one chunk's points per call
    obs_shape = OBS_SHAPE
    obs_size = math.prod(OBS_SHAPE)

    def __init__(self, name: str, episode_length: int | None = None):
        if not name.startswith(ATARI_PREFIX) or name[len(ATARI_PREFIX):] not in ATARI49:
            raise ValueError(f"unknown Atari env {name!r}; valid: atari/<Game> for Game in {', '.join(ATARI49)}")
        from ale_py.vector_env import AtariVectorEnv

        self.name, self.game = name, name[len(ATARI_PREFIX):]
        self.episode_length = episode_length or MAX_FRAMES // FRAME_SKIP  # agent steps
        probe = AtariVectorEnv(rom_name(self.game), 1)
        self.action_size = int(probe.single_action_space.n)
        probe.close()

    _role = staticmethod(HostEnv._role)  # train instances (with_pool) or separate eval instances

    def _host_reset(self, role: str, key_data):
        flat, lead = flat_instances(np.asarray(key_data), 1)
        obs = atari_set(self.game, role, flat.shape[0]).reset(flat)
        return obs.reshape(lead + OBS_SHAPE), np.zeros(lead, np.int32)

    def _host_step(self, role: str, tick, actions):
        flat_tick, lead = flat_instances(np.asarray(tick), 0)
        out = atari_set(self.game, role, flat_tick.shape[0]).step(np.asarray(actions).reshape(-1))
        obs, final_obs, reward, term, trunc, game_over, finished = out
        shaped = lambda x, tail=(): x.reshape(lead + tail)
        return (shaped(obs, OBS_SHAPE), shaped(final_obs, OBS_SHAPE), shaped(reward), shaped(term), shaped(trunc),
                shaped(game_over), shaped(finished), (flat_tick + 1).reshape(lead).astype(np.int32))

    def reset(self, key: jax.Array, num_envs: int, with_pool: bool = True) -> EnvState:
        role = self._role(with_pool)
        shapes = (jax.ShapeDtypeStruct((num_envs,) + OBS_SHAPE, jnp.uint8), jax.ShapeDtypeStruct((num_envs,), jnp.int32))
        obs, tick = jax.pure_callback(functools.partial(self._host_reset, role), shapes, instance_keys(key, num_envs),
                                      vmap_method="broadcast_all")
        return EnvState(physics=HostPhysics(obs, tick, role), reset_pool=None,
                        step_count=jnp.zeros((num_envs,), jnp.int32), episode_return=jnp.zeros((num_envs,), jnp.float32))

    def refresh_reset_pool(self, state: EnvState, key: jax.Array) -> EnvState:
        return state  # the engine resets finished games itself (same step)

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        phys = state.physics
        n = phys.tick.shape[0]
        per_env = lambda dtype: jax.ShapeDtypeStruct((n,), dtype)
        frames = jax.ShapeDtypeStruct((n,) + OBS_SHAPE, jnp.uint8)
        shapes = (frames, frames, per_env(jnp.float32), per_env(jnp.bool_), per_env(jnp.bool_), per_env(jnp.bool_),
                  per_env(jnp.float32), per_env(jnp.int32))
        obs, final_obs, reward, term, trunc, game_over, finished, tick = jax.pure_callback(
            functools.partial(self._host_step, phys.role), shapes, phys.tick, action.astype(jnp.int32),
            vmap_method="broadcast_all")
        # the engine reports whole games (a lost life ends only the training episode) and their raw returns
        return record_step(state, phys.replace(obs=obs, tick=tick), final_obs, reward, term, trunc,
                           episode_end=game_over, finished_return=finished)
