"""Configuration above ``core``: composing a flat config from the dataclasses' defaults (``train_defaults``),
conf/*.yaml, presets and ``key=value`` overrides (``compose``), splitting it into the structures ``core`` runs
on (``split_config``; ``TrainConfig`` and ``Hyperparams`` are defined in ``core.config``), checking the whole
config once before anything compiles (``validate``), and the run keys of the command line (``RUN_KEYS``).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping

from gedisc_jax.core import parts
from gedisc_jax.core.algorithms import ALGORITHMS
from gedisc_jax.core.batch_filter import BATCH_FILTERS
from gedisc_jax.core.config import (HYPERPARAM_KEYS, ConfigError, Hyperparams, TrainConfig, check_choice,
                                    check_number, check_positive_int)
from gedisc_jax.core.networks import ACTIVATIONS as _ACTIVATIONS, TRUNKS, choose_network
from gedisc_jax.core.objectives import ADV_NORMS as _ADV_NORMS, OBJECTIVES as _OBJECTIVES
from gedisc_jax.core.update import MINIBATCH_SPACINGS
from gedisc_jax.envs.atari import ATARI_PREFIX, OBS_SHAPE as ATARI_OBS_SHAPE
from gedisc_jax.envs.gymnax import GYMNAX_ENVS
from gedisc_jax.envs.gymnasium import HOST_VECTOR_MODES
from gedisc_jax.envs.registry import ENV_NAMES

# Valid choices: the keys of the registries the trainer looks its algorithm and parts up in (core.algorithms,
# core.parts).
ALGOS = tuple(ALGORITHMS)
CENTERS = tuple(parts.CENTERS)
SAMPLERS = tuple(parts.SAMPLERS)
FILTERS = tuple(BATCH_FILTERS)
OBJECTIVES = tuple(_OBJECTIVES)
ADV_NORMS = tuple(_ADV_NORMS)
LR_RULES = tuple(parts.LR_RULES)
ALPHA_RULES = tuple(parts.ALPHA_RULES)
TRUNCATION_MODES = ("bootstrap", "terminal")
EVAL_POLICIES = ("mode", "sample")  # evaluation actions: most likely / mean, or drawn from the policy
OPTIMIZERS = ("joint", "split")
SAMPLE_WEIGHTS = ("uniform", "age")
NETWORKS = ("auto", "mlp", "nature_cnn", "minatar_cnn")  # see networks.choose_network
ACTIVATIONS = tuple(_ACTIVATIONS)
HOST_VECTORS = HOST_VECTOR_MODES
ATARI_ENGINES = ("host", "ffi")  # envs.registry.make_env: atari.AtariEnv, atari_ffi.AtariFfiEnv
FFI_ONE_PROCESS = ("atari_engine=ffi runs on one device of one process (XLA cannot split its custom calls); "
                   "use atari_engine=host with distributed=true")


def validate(cfg: TrainConfig, hp: Hyperparams) -> None:
    """Raise ConfigError (one line) on the first bad value. Runs before anything compiles. The topics are
    checked in this order (each number's range before anything divides by it), so that a config with several
    bad values always names the same one."""
    _check_names_and_sizes(cfg)
    _check_algorithm_fits_env(cfg, hp)
    _check_batching(cfg)
    _check_parts(cfg)
    _check_network_kind(cfg)
    _check_switches(cfg)
    _check_layers(cfg)
    _check_hyperparameters(hp)


def _check_names_and_sizes(cfg: TrainConfig) -> None:
    """The env and algorithm exist; every count is a positive integer."""
    check_choice("env", cfg.env, ENV_NAMES)
    check_choice("algo", cfg.algo, ALGOS)
    for name in ("num_envs", "batch_size", "num_batches", "epochs", "minibatches", "total_steps",
                 "eval_every", "eval_episodes", "minibatch_buckets", "eval_batch"):
        check_positive_int(name, getattr(cfg, name))
    if cfg.episode_length is not None:
        check_positive_int("episode_length", cfg.episode_length)


def _check_algorithm_fits_env(cfg: TrainConfig, hp: Hyperparams) -> None:
    """The algorithm's policy suits the env's actions (``core.algorithms.Algorithm``), then the algorithm's own
    checks (ACER's)."""
    if ALGORITHMS[cfg.algo].factorised_policy and cfg.env in GYMNAX_ENVS:
        others = [a for a in ALGOS if not ALGORITHMS[a].factorised_policy]
        raise ConfigError(f"algo={cfg.algo} needs a factorised (per-dimension) policy and cannot run on the discrete "
                          f"env={cfg.env!r}; choose {', '.join(others[:-1])} or {others[-1]}, or a continuous env")
    if ALGORITHMS[cfg.algo].discrete_only and not (cfg.env in GYMNAX_ENVS or cfg.env.startswith("atari/")):
        others = [a for a in ALGOS if not ALGORITHMS[a].discrete_only]
        raise ConfigError(f"algo={cfg.algo} needs discrete actions and cannot run on the continuous env={cfg.env!r}; "
                          f"choose a discrete env: {', '.join(sorted(GYMNAX_ENVS))} or atari/<Game>, "
                          f"or algo {', '.join(others)}")
    ALGORITHMS[cfg.algo].trainer.validate_config(cfg, hp)


def _check_batching(cfg: TrainConfig) -> None:
    """The sizes divide as the program's shapes need: envs × steps = batch = minibatches × rows, whole batches
    per eval period, at least one period, and an lr horizon of at least one period."""
    if cfg.batch_size % cfg.num_envs:
        raise ConfigError(f"batch_size={cfg.batch_size} is not divisible by num_envs={cfg.num_envs}; "
                          f"choose num_envs among the divisors of {cfg.batch_size}")
    if cfg.batch_size % cfg.minibatches:
        raise ConfigError(f"batch_size={cfg.batch_size} is not divisible by minibatches={cfg.minibatches}")
    if cfg.eval_every % cfg.batch_size:
        raise ConfigError(f"eval_every={cfg.eval_every} must be a multiple of batch_size={cfg.batch_size}")
    if cfg.total_steps < cfg.eval_every:
        raise ConfigError(f"total_steps={cfg.total_steps} must be at least eval_every={cfg.eval_every}")
    if cfg.lr_horizon_steps is not None:
        check_positive_int("lr_horizon_steps", cfg.lr_horizon_steps)
        if cfg.lr_horizon_steps < cfg.eval_every:  # a horizon stands for a run's total_steps: one eval period at least
            raise ConfigError(f"lr_horizon_steps={cfg.lr_horizon_steps} must be null (= total_steps) or at least "
                              f"eval_every={cfg.eval_every} (it is the total_steps of the run whose lr schedule to follow)")


def _check_parts(cfg: TrainConfig) -> None:
    """Each pluggable part names an entry of its registry; GePPO's age weights fit the buffer."""
    check_choice("eval_policy", cfg.eval_policy, EVAL_POLICIES)
    check_choice("minibatch_spacing", cfg.minibatch_spacing, MINIBATCH_SPACINGS)
    check_choice("truncation", cfg.truncation, TRUNCATION_MODES)
    check_choice("alpha_rule", cfg.alpha_rule, ALPHA_RULES)
    check_choice("center", cfg.center, CENTERS)
    check_choice("sampler", cfg.sampler, SAMPLERS)
    check_choice("batch_filter", cfg.batch_filter, FILTERS)
    check_choice("objective", cfg.objective, OBJECTIVES)
    check_choice("adv_norm", cfg.adv_norm, ADV_NORMS)
    check_choice("optimizer", cfg.optimizer, OPTIMIZERS)
    check_choice("lr_rule", cfg.lr_rule, LR_RULES)
    check_choice("sample_weights", cfg.sample_weights, SAMPLE_WEIGHTS)
    if cfg.sample_weights == "age" and (len(cfg.policy_weights) != cfg.num_batches
                                        or any(not isinstance(w, (int, float)) or w <= 0 for w in cfg.policy_weights)):
        raise ConfigError(f"policy_weights={list(cfg.policy_weights)!r} must be {cfg.num_batches} positive numbers "
                          f"(one per stored batch, num_batches={cfg.num_batches})")


def _check_network_kind(cfg: TrainConfig) -> None:
    """A shared-trunk network (categorical head) needs a discrete env and one optimiser for its trunk."""
    check_choice("network", cfg.network, NETWORKS)
    if cfg.network not in ("auto", "mlp"):
        if cfg.env not in GYMNAX_ENVS and not cfg.env.startswith("atari/"):
            raise ConfigError(f"network={cfg.network!r} has a categorical head and needs a discrete env, not "
                              f"env={cfg.env!r}; choose auto or mlp")
        if cfg.optimizer == "split":
            raise ConfigError(f"network={cfg.network!r} shares its trunk between policy and value, so "
                              f"optimizer='split' (separate actor/critic Adam) is not defined; use optimizer=joint")
    check_number("policy_head_gain", cfg.policy_head_gain, 0.0, math.inf, low_open=True, high_open=True)


def _check_switches(cfg: TrainConfig) -> None:
    """The env engines' choices, the on/off keys and Adam's ε."""
    check_choice("host_vector", cfg.host_vector, HOST_VECTORS)
    check_choice("atari_engine", cfg.atari_engine, ATARI_ENGINES)
    for flag in ("obs_norm", "reward_scale", "stagger_starts"):
        _check_bool(flag, getattr(cfg, flag))
    check_number("adam_eps", cfg.adam_eps, 0.0, math.inf, low_open=True, high_open=True)
    _check_bool("filter_inclusive", cfg.filter_inclusive)
    _check_bool("is_penalty", cfg.is_penalty)


def _check_bool(name: str, value) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"{name}={value!r} must be true or false")


def _check_layers(cfg: TrainConfig) -> None:
    """The MLPs' widths and activation, and the keys a fixed trunk or ACER's one network would ignore."""
    for name in ("hidden", "critic_hidden"):
        widths = getattr(cfg, name)
        if name == "critic_hidden" and widths is None:
            continue
        if not widths or any(not isinstance(h, int) or isinstance(h, bool) or h <= 0 for h in widths):
            raise ConfigError(f"{name}={list(widths)!r} must be a non-empty list of positive integers"
                              + (" or null (as hidden)" if name == "critic_hidden" else ""))
    check_choice("activation", cfg.activation, ACTIVATIONS)
    _check_mlp_keys_unused_by_conv_trunk(cfg)
    if ALGORITHMS[cfg.algo].one_network and (cfg.critic_hidden is not None or cfg.activation != "tanh"):
        raise ConfigError(f"algo={cfg.algo} has one network with policy and Q heads (a tanh MLP of hidden); "
                          f"critic_hidden={cfg.critic_hidden!r} and activation={cfg.activation!r} are not defined "
                          f"for it: use critic_hidden=null activation=tanh")


def _check_hyperparameters(hp: Hyperparams) -> None:
    """Each traced number of the clip family in its range (ACER's own: ``AcerTrainer.validate_config``)."""
    check_number("gamma", hp.gamma, 0.0, 1.0, low_open=True)
    check_number("lam", hp.lam, 0.0, 1.0)
    check_number("eps1", hp.eps1, 0.0, math.inf, low_open=True)
    check_number("eps2", hp.eps2, 0.0, math.inf, low_open=True)
    check_number("eps_b", hp.eps_b, 0.0, math.inf)
    check_number("lr_init", hp.lr_init, 0.0, math.inf, low_open=True, high_open=True)
    check_number("lr_floor", hp.lr_floor, 0.0, math.inf, high_open=True)
    check_number("j_target", hp.j_target, 0.0, math.inf, low_open=True, high_open=True)
    check_number("alpha_init", hp.alpha_init, 0.0, math.inf, high_open=True)
    check_number("vf_coef", hp.vf_coef, 0.0, math.inf, high_open=True)
    check_number("ent_coef", hp.ent_coef, 0.0, math.inf, high_open=True)
    check_number("value_clip", hp.value_clip, 0.0, math.inf, low_open=True)
    check_number("max_grad_norm", hp.max_grad_norm, 0.0, math.inf, low_open=True)
    check_number("lr_critic", hp.lr_critic, 0.0, math.inf, low_open=True, high_open=True)
    check_number("lr_scale", hp.lr_scale, 0.0, math.inf, low_open=True, high_open=True)
    check_number("reward_multiplier", hp.reward_multiplier, 0.0, math.inf, low_open=True, high_open=True)


def _check_mlp_keys_unused_by_conv_trunk(cfg: TrainConfig) -> None:
    """A conv trunk (the one ``networks.choose_network`` picks: ``network=nature_cnn | minatar_cnn``, or ``auto``
    on an Atari game's frames) is fixed (docs/ALGORITHMS.md §9): the MLP keys would be ignored."""
    obs_shape = ATARI_OBS_SHAPE if cfg.env.startswith(ATARI_PREFIX) else ()  # () stands for any vector/grid env
    trunk = choose_network(obs_shape, cfg.network)
    if trunk not in TRUNKS:
        return
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    unused = [f"{k}={list(v) if isinstance(v, tuple) else v!r}" for k in ("hidden", "critic_hidden", "activation")
              if (v := getattr(cfg, k)) != defaults[k]]
    if unused:
        raise ConfigError(f"{', '.join(unused)} {'is' if len(unused) == 1 else 'are'} not used by network={trunk} "
                          f"(a fixed ReLU conv trunk with policy and value heads); leave hidden, critic_hidden and "
                          f"activation at their defaults or choose network=mlp")


def split_config(flat: Mapping[str, Any]) -> tuple[TrainConfig, Hyperparams]:
    """Build (TrainConfig, Hyperparams) from one flat mapping (e.g. a resolved Hydra config)."""
    static_keys = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = set(flat) - static_keys - set(HYPERPARAM_KEYS)
    if unknown:
        valid = ", ".join(sorted(static_keys | set(HYPERPARAM_KEYS)))
        raise ConfigError(f"unknown config key(s) {', '.join(sorted(unknown))}; valid: {valid}")
    static = {k: v for k, v in flat.items() if k in static_keys}
    for k in ("hidden", "critic_hidden", "policy_weights"):
        if k in static and static[k] is not None:
            static[k] = tuple(static[k])
    hp = Hyperparams(**{k: _to_float(v) for k, v in flat.items() if k in HYPERPARAM_KEYS})
    if hp.value_clip is None:
        hp = hp.replace(value_clip=hp.eps1)
    return TrainConfig(**static), hp


def _to_float(v):
    if isinstance(v, str) and v.strip().lower() in ("inf", "+inf", "infinity", ".inf"):
        return math.inf
    return v


CONF_DIR = Path(__file__).parent / "conf"
TRAIN_KEYS = tuple(f.name for f in dataclasses.fields(TrainConfig)) + HYPERPARAM_KEYS
# The train keys that conf/config.yaml's base leaves to conf/algo/<name>.yaml: ``algo``, the keys each preset of
# the clip family sets itself, and ACER's own (only algo/acer.yaml sets them). A composed config holds the keys
# its algorithm's preset gives; ``split_config`` fills any other from its dataclass default.
ALGO_KEYS = ("algo", "num_batches", "center", "is_penalty", "sampler", "eps1", "eps2", "eps_b", "value_clip",
             "max_grad_norm",
             "replay_size", "replay_start", "replay_max", "replay_frames_once", "trust_region", "rmsprop_decay",
             "rmsprop_eps", "q_coef", "trunc_c", "trust_delta", "polyak", "replay_ratio")
TRAIN_DEFAULTS = "train_defaults"  # the name conf/config.yaml's defaults list gives the base built from the dataclasses


def train_defaults() -> dict[str, Any]:
    """The base of every composed config: each train key's default from its dataclass field (``TrainConfig``,
    ``Hyperparams``: the one place defaults are written), ``ALGO_KEYS`` left out, tuples as lists (YAML's)."""
    fields = dataclasses.fields(TrainConfig) + dataclasses.fields(Hyperparams)
    return {f.name: list(f.default) if isinstance(f.default, tuple) else f.default
            for f in fields if f.name not in ALGO_KEYS}


def register_train_defaults() -> None:
    """``train_defaults()`` as the Hydra config that conf/config.yaml's defaults list names (``TRAIN_DEFAULTS``),
    listed before ``_self_``: config.yaml's own keys (the run keys) and the presets go over it."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=TRAIN_DEFAULTS, node=train_defaults())


def known_keys() -> list[str]:
    """Every key a ``key=value`` override may set: the base's (``train_defaults``), conf/config.yaml's run keys,
    ``preset`` and any algorithm's own (conf/algo/*.yaml)."""
    from omegaconf import OmegaConf

    keys = set(train_defaults()) | set(OmegaConf.load(CONF_DIR / "config.yaml").keys()) | {"preset"}
    for path in sorted((CONF_DIR / "algo").glob("*.yaml")):
        keys |= set(OmegaConf.load(path).keys())
    return sorted(keys - {"defaults"})


PRESETS = tuple(sorted(p.stem for p in (CONF_DIR / "preset").glob("*.yaml")))  # named budgets: preset=quick
RUN_KEYS = ("seeds", "seed", "out", "progress", "chunks", "checkpoint_every", "keep_checkpoints",
            "resume", "distributed", "compile_cache", "preempt_checkpoint")  # keys of the CLI, not of the train config


def validate_run_options(run_opts: Mapping[str, Any]) -> None:
    """Raise ConfigError (one line) on a bad value of the fault-handling run keys."""
    v = run_opts.get("preempt_checkpoint", True)
    if not isinstance(v, bool):
        raise ConfigError(f"preempt_checkpoint={v!r} must be true or false (whether SIGTERM saves a checkpoint "
                          f"with checkpoint_every=0)")
    env = run_opts.get("env")
    if run_opts.get("distributed") is True and isinstance(env, str) and env.startswith("atari/") \
            and run_opts.get("atari_engine") == "ffi":
        raise ConfigError(FFI_ONE_PROCESS)


def suite_of(env: str) -> str | None:
    """The benchmark suite whose presets apply to ``env`` on top of the algorithm's (Table III for Atari)."""
    return "atari" if isinstance(env, str) and env.startswith("atari/") else None


def suite_overlay(algo: str, env: str) -> dict[str, Any]:
    """conf/<suite>/<algo>.yaml for ``env``'s suite, or {} (no suite, or no preset of ``algo`` there)."""
    from omegaconf import OmegaConf

    suite = suite_of(env)
    path = CONF_DIR / suite / f"{algo}.yaml" if suite else None
    return OmegaConf.to_container(OmegaConf.load(path)) if path and path.exists() else {}


def preset_overlay(preset: str | None, algo: str) -> dict[str, Any]:
    """conf/<preset>/<algo>.yaml: the part of a named preset that differs per algorithm (preset=fast's M for
    GeDISC; PPO's clip as Brax's), or {} for a preset without such a folder. A preset with the folder is defined
    only for the algorithms it has a file for: any other raises ConfigError naming them."""
    from omegaconf import OmegaConf

    folder = CONF_DIR / preset if preset else None
    if folder is None or not folder.is_dir():
        return {}
    path = folder / f"{algo}.yaml"
    if not path.exists():
        defined = ", ".join(sorted(p.stem for p in folder.glob("*.yaml")))
        raise ConfigError(f"preset={preset} is not defined for algo={algo}; choose algo among: {defined}")
    return OmegaConf.to_container(OmegaConf.load(path))


def compose(overrides: list[str]) -> dict[str, Any]:
    """The one place a flat config is composed: the train keys' defaults (``train_defaults``, from the dataclasses)
    and conf/config.yaml's run keys, the algorithm's preset (``algo=``, from
    conf/algo/), a named preset (``preset=``, from conf/preset/, with its per-algorithm part from
    conf/<preset>/<algo>.yaml where that folder exists), Hydra-style ``key=value`` overrides, and
    for an env of a suite such as Atari that suite's preset, which replaces the algorithm's defaults but
    never a key given in ``overrides``. Every override key is checked first; a bad one raises ConfigError
    (one line). Run keys (``RUN_KEYS``) are included, after the train keys, which are in the dataclasses' field
    order (``TRAIN_KEYS``), so that the config.yaml saved with a run lists its keys in one order."""
    from hydra import compose as hydra_compose, initialize_config_dir
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as e:  # Hydra's grammar errors are multi-line
        raise ConfigError(f"cannot parse overrides {' '.join(overrides)!r}: {str(e).splitlines()[0]}") from None
    known = set(known_keys())
    for o in parsed:
        key = o.key_or_group
        if o.package or key.startswith(("+", "~")) or o.is_add() or o.is_delete():
            raise ConfigError(f"override {o.input_line!r} adds or deletes keys; only key=value of existing keys "
                              f"is allowed")
        if key not in known:
            raise ConfigError(f"unknown config key {key!r}; valid keys: {', '.join(sorted(known))}")
        if key == "algo" and o.value() not in ALGOS:
            raise ConfigError(f"algo={o.value()!r} is not valid; choose one of: {', '.join(ALGOS)}")
        if key == "preset" and o.value() not in PRESETS:
            raise ConfigError(f"preset={o.value()!r} is not valid; choose one of: {', '.join(PRESETS)}")
        if o.is_sweep_override():
            raise ConfigError(f"{o.input_line!r} is a sweep; use python -m experiments.sweep for grids")
    register_train_defaults()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        try:
            cfg = hydra_compose(config_name="config", overrides=overrides)
        except Exception as e:
            raise ConfigError(str(e).splitlines()[0]) from None
    flat = OmegaConf.to_container(cfg, resolve=True)
    given = {o.key_or_group for o in parsed}
    # a preset's per-algorithm part ranks with the preset: over the algo's defaults, under the user's overrides
    preset = next((o.value() for o in parsed if o.key_or_group == "preset"), None)
    flat.update({k: v for k, v in preset_overlay(preset, flat["algo"]).items() if k not in given})
    # a suite preset (Table III for atari/<Game>) replaces the algo's defaults, not the user's overrides
    flat.update({k: v for k, v in suite_overlay(flat["algo"], flat["env"]).items() if k not in given})
    return {**{k: flat[k] for k in TRAIN_KEYS if k in flat}, **{k: v for k, v in flat.items() if k not in TRAIN_KEYS}}


def load_defaults(algo: str = "gedisc", env: str | None = None) -> dict[str, Any]:
    """The flat default config for ``algo`` (``compose``: the defaults, algo/<algo>.yaml and, for an env of
    a suite such as Atari, that suite's preset), run keys dropped."""
    check_choice("algo", algo, ALGOS)
    flat = compose([f"algo={algo}"] + ([f"env={env}"] if env is not None else []))
    return {k: v for k, v in flat.items() if k not in RUN_KEYS}


def preset(algo: str, **overrides) -> tuple[TrainConfig, Hyperparams]:
    """Config of ``algo``'s preset (Table II; Table III for Atari envs) with ``overrides``; validated."""
    flat = {**load_defaults(algo, overrides.get("env")), **overrides}
    cfg, hp = split_config(flat)
    validate(cfg, hp)
    return cfg, hp
