"""Env names and ``make_env``: which adapter runs a name. The adapters own their tables (``BRAX_ENVS``,
``GYMNAX_ENVS``, ``ATARI49``); this module joins them into the names the CLI accepts."""
from __future__ import annotations

from .atari import ATARI49, ATARI_PREFIX, AtariEnv
from .atari_ffi import AtariFfiEnv
from .brax import BRAX_ENVS, BraxEnv
from .gymnax import GYMNAX_ENVS, GymnaxEnv
from .gymnasium import GYM_PREFIX, HostEnv

# gymnasium tasks without JAX physics, stepped on the host (host.HostEnv); any gym/<id> works
# through make_env, these are the ones the CLI accepts.
GYM_ENVS = tuple(GYM_PREFIX + i for i in (
    "BipedalWalkerHardcore-v3", "Humanoid-v5", "Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5",
    "Swimmer-v5", "InvertedPendulum-v5", "InvertedDoublePendulum-v5", "HumanoidStandup-v5"))
ATARI_ENVS = tuple(ATARI_PREFIX + g for g in ATARI49)
ENV_NAMES = tuple(sorted(BRAX_ENVS)) + tuple(sorted(GYMNAX_ENVS)) + GYM_ENVS + ATARI_ENVS
ENV_LISTS = {"atari49": ATARI_ENVS}  # names that stand for a list of envs (experiments.compare envs=atari49)


def adapter_class(name: str, atari_engine: str = "host") -> type:
    """The adapter class that runs ``name`` (nothing is built): Brax/MJX, gymnax, a host env (gym/<id>) or an
    Atari game (atari/<Game>, by a host call or by ale-py's XLA FFI targets, as ``atari_engine`` says)."""
    if name.startswith(GYM_PREFIX):
        return HostEnv
    if name.startswith(ATARI_PREFIX):
        return AtariFfiEnv if atari_engine == "ffi" else AtariEnv
    if name in GYMNAX_ENVS:
        return GymnaxEnv
    if name not in BRAX_ENVS:
        raise ValueError(f"unknown env {name!r}; valid: {', '.join(ENV_NAMES)}")
    return BraxEnv


def host_stepped(name: str, atari_engine: str = "host") -> bool:
    """Whether ``make_env(name)`` is stepped outside JAX, its engine state kept in this process (the adapter's
    ``host_stepped``), so a checkpoint cannot hold it."""
    return getattr(adapter_class(name, atari_engine), "host_stepped", False)


def make_env(name: str, episode_length: int | None = None, host_vector: str = "auto", atari_engine: str = "host"):
    """The adapter for ``name`` (``adapter_class``); a host env is stepped in worker processes or in this one,
    as ``host_vector`` says."""
    cls = adapter_class(name, atari_engine)
    if cls is HostEnv:
        return HostEnv(name, episode_length, host_vector)
    if cls is BraxEnv:
        return BraxEnv(name, episode_length or 1000)
    return cls(name, episode_length)
