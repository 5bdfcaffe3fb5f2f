"""Where defaults live (docs/ARCHITECTURE.md, "Where a change goes"): every train key's default is written once, in
the dataclasses of ``core/config.py``; ``config.compose`` builds conf/config.yaml's base from them. These tests pin
the composed configs to the values they had when the defaults were still written out in conf/config.yaml: the base
(key, value and type), the key set of every algorithm's config, and values of each algorithm with each preset and
on Atari."""
from __future__ import annotations

import dataclasses
import math

import pytest

from gedisc_jax import config
from gedisc_jax.core.config import Hyperparams, TrainConfig

inf = math.inf

# conf/config.yaml's train keys and values as they were written there (and minibatch_spacing, added since)
BASE = {
    'env': 'inverted_pendulum', 'num_envs': 64, 'batch_size': 2048, 'epochs': 10, 'minibatches': 32,
    'minibatch_buckets': 4, 'minibatch_spacing': 'halving', 'total_steps': 1000000, 'lr_horizon_steps': None,
    'eval_every': 4096, 'eval_episodes': 5, 'eval_batch': 64, 'eval_policy': 'mode', 'episode_length': None,
    'stagger_starts': True, 'host_vector': 'auto', 'atari_engine': 'host', 'truncation': 'bootstrap',
    'alpha_rule': 'code',
    'hidden': [64, 64], 'critic_hidden': None, 'activation': 'tanh', 'network': 'auto', 'policy_head_gain': 0.1,
    'obs_norm': True, 'reward_scale': True, 'gamma': 0.99, 'lam': 0.95, 'lr_init': 0.0003, 'lr_floor': 0.0001,
    'j_target': 0.001, 'alpha_init': 1.0, 'vf_coef': 0.5, 'ent_coef': 0.0, 'lr_critic': 0.0003, 'lr_scale': 1.0,
    'reward_multiplier': 1.0, 'batch_filter': 'joint', 'filter_inclusive': True, 'objective': 'clip',
    'adv_norm': 'truncated', 'optimizer': 'joint', 'lr_rule': 'anneal', 'sample_weights': 'uniform',
    'policy_weights': [0.1, 0.2, 0.3, 0.4], 'adam_eps': 1e-05,
}
RUN = {'seeds': 5, 'seed': 0, 'out': 'runs', 'progress': True, 'chunks': 20, 'checkpoint_every': 0,
       'keep_checkpoints': 2, 'resume': None, 'distributed': False, 'preempt_checkpoint': True}
CLIP_FAMILY = {'algo', 'num_batches', 'center', 'is_penalty', 'sampler', 'eps1', 'eps2', 'eps_b', 'value_clip',
               'max_grad_norm'}  # set by each of gedisc, ppo, disc, geppo's presets
ACER_OWN = {'algo', 'max_grad_norm', 'replay_size', 'replay_start', 'replay_max', 'replay_frames_once',
            'trust_region', 'rmsprop_decay', 'rmsprop_eps', 'q_coef', 'trunc_c', 'trust_delta', 'polyak',
            'replay_ratio'}  # set by algo/acer.yaml
COMPOSED = {  # overrides → values of the composed config (a few keys each, most of them the preset's)
    ('algo=gedisc',): {'algo': 'gedisc', 'num_batches': 64, 'eps1': 0.4, 'eps2': 0.8, 'eps_b': 0.45,
                       'value_clip': None, 'max_grad_norm': inf},
    ('algo=gedisc', 'preset=quick'): {'num_envs': 32, 'batch_size': 1024, 'total_steps': 24576, 'eval_every': 2048},
    ('algo=gedisc', 'preset=fast'): {'env': 'humanoid', 'num_envs': 2048, 'minibatch_buckets': 3,
                                     'eval_every': 1638400, 'eval_policy': 'sample', 'activation': 'swish',
                                     'gamma': 0.97, 'reward_multiplier': 0.1, 'num_batches': 4},
    ('algo=gedisc', 'env=atari/Breakout'): {'env': 'atari/Breakout', 'batch_size': 1024, 'minibatch_buckets': 1,
                                            'eval_every': 102400, 'obs_norm': False, 'lr_floor': 3e-05,
                                            'num_batches': 16, 'eps_b': 0.1},
    ('algo=gedisc', 'env=CartPole-v1'): {'env': 'CartPole-v1', 'num_batches': 64},
    ('algo=ppo',): {'batch_filter': 'none', 'algo': 'ppo', 'num_batches': 1, 'is_penalty': False,
                    'sampler': 'shuffle', 'eps1': 0.2, 'eps_b': inf, 'value_clip': 0.2},
    ('algo=ppo', 'preset=quick'): {'num_envs': 32, 'batch_size': 1024, 'eval_every': 2048, 'algo': 'ppo',
                                   'center': 'one', 'sampler': 'shuffle', 'eps2': inf, 'value_clip': 0.2},
    ('algo=ppo', 'preset=fast'): {'env': 'humanoid', 'batch_size': 327680, 'eval_episodes': 128,
                                  'hidden': [32, 32, 32, 32], 'gamma': 0.97, 'batch_filter': 'none',
                                  'num_batches': 1, 'eps1': 0.3, 'value_clip': inf, 'max_grad_norm': inf},
    ('algo=ppo', 'env=atari/Breakout'): {'env': 'atari/Breakout', 'epochs': 4, 'eval_every': 102400,
                                         'obs_norm': False, 'lr_floor': 0.0, 'algo': 'ppo', 'is_penalty': False,
                                         'eps2': inf},
    ('algo=ppo', 'env=CartPole-v1'): {'env': 'CartPole-v1', 'batch_filter': 'none', 'num_batches': 1,
                                      'center': 'one', 'sampler': 'shuffle', 'eps1': 0.2, 'eps_b': inf,
                                      'value_clip': 0.2},
    ('algo=disc',): {'batch_filter': 'per_dim', 'objective': 'disc', 'algo': 'disc', 'eps2': inf, 'eps_b': 0.1,
                     'value_clip': 0.4},
    ('algo=disc', 'preset=quick'): {'num_envs': 32, 'batch_size': 1024, 'total_steps': 24576, 'eval_every': 2048,
                                    'objective': 'disc', 'algo': 'disc', 'eps2': inf, 'eps_b': 0.1},
    ('algo=disc', 'env=atari/Breakout'): {'env': 'atari/Breakout', 'batch_filter': 'per_dim', 'objective': 'disc',
                                          'algo': 'disc', 'eps2': inf, 'eps_b': 0.1, 'value_clip': 0.4},
    ('algo=geppo',): {'num_envs': 32, 'vf_coef': 1.0, 'adv_norm': 'untruncated', 'lr_rule': 'tv', 'algo': 'geppo',
                      'is_penalty': False, 'eps1': 0.1, 'eps_b': inf},
    ('algo=geppo', 'preset=quick'): {'num_envs': 32, 'total_steps': 24576, 'batch_filter': 'none',
                                     'optimizer': 'split', 'adam_eps': 1e-08, 'num_batches': 4, 'eps1': 0.1,
                                     'eps_b': inf},
    ('algo=geppo', 'env=atari/Breakout'): {'env': 'atari/Breakout', 'batch_size': 1024, 'batch_filter': 'none',
                                           'lr_rule': 'tv', 'adam_eps': 1e-08, 'num_batches': 4, 'eps1': 0.1,
                                           'eps_b': inf},
    ('algo=acer',): {'num_envs': 8, 'eval_every': 8000, 'reward_scale': False, 'ent_coef': 0.01, 'q_coef': 0.5,
                     'trust_delta': 1.0, 'replay_max': 12, 'replay_frames_once': False, 'replay_size': 5000},
    ('algo=acer', 'preset=quick'): {'num_envs': 32, 'eval_every': 2048, 'reward_scale': False, 'ent_coef': 0.01,
                                    'q_coef': 0.5, 'trust_delta': 1.0, 'replay_max': 12, 'replay_frames_once': False},
    ('algo=acer', 'env=atari/Breakout'): {'env': 'atari/Breakout', 'total_steps': 10000000, 'network': 'nature_cnn',
                                          'reward_scale': False, 'algo': 'acer', 'trunc_c': 10.0,
                                          'replay_ratio': 4.0, 'replay_start': 10000},
    ('algo=acer', 'env=CartPole-v1'): {'env': 'CartPole-v1', 'eval_every': 8000, 'reward_scale': False,
                                       'ent_coef': 0.01, 'q_coef': 0.5, 'trust_delta': 1.0, 'replay_max': 12},
}


def typed(d: dict) -> dict:
    """Values with their types, so that 1 and 1.0 (and True) differ."""
    return {k: (type(v).__name__, v) for k, v in d.items()}


def test_the_base_is_the_dataclasses_and_holds_what_config_yaml_held():
    assert typed(config.train_defaults()) == typed(BASE)
    fields = {f.name: f.default for f in dataclasses.fields(TrainConfig) + dataclasses.fields(Hyperparams)}
    assert all(fields[k] == (tuple(v) if isinstance(v, list) else v) for k, v in BASE.items())


def test_the_gedisc_config_is_the_base_the_run_keys_and_its_preset():
    flat = config.compose([])
    assert typed({k: flat[k] for k in BASE}) == typed(BASE)
    assert {k: flat[k] for k in RUN} == RUN and flat["compile_cache"].endswith("gedisc_jax/xla")
    assert set(flat) == set(BASE) | set(RUN) | {"compile_cache"} | CLIP_FAMILY


@pytest.mark.parametrize("overrides", list(COMPOSED), ids=" ".join)
def test_each_algorithm_preset_and_suite_composes_as_before(overrides):
    flat = config.compose(list(overrides))
    algo = overrides[0].split("=")[1]
    own = ACER_OWN if algo == "acer" else CLIP_FAMILY
    assert set(flat) == set(BASE) | set(RUN) | {"compile_cache"} | own
    assert typed({k: flat[k] for k in COMPOSED[overrides]}) == typed(COMPOSED[overrides])


def test_composed_keys_are_in_the_dataclasses_order_then_the_run_keys():
    flat = config.compose(["algo=ppo"])
    train = [k for k in flat if k not in config.RUN_KEYS]
    assert train == [k for k in config.TRAIN_KEYS if k in flat]
    assert train[:4] == ["env", "algo", "num_envs", "batch_size"]
    assert list(flat)[len(train):] == ["seeds", "seed", "out", "progress", "chunks", "checkpoint_every",
                                       "keep_checkpoints", "resume", "compile_cache", "preempt_checkpoint",
                                       "distributed"]


def test_every_key_may_be_overridden_and_an_unknown_one_is_refused():
    keys = config.known_keys()
    assert set(BASE) | set(RUN) | CLIP_FAMILY | ACER_OWN | {"compile_cache", "preset"} == set(keys)
    assert config.compose(["replay_size=100", "algo=acer"])["replay_size"] == 100
    with pytest.raises(config.ConfigError, match="^unknown config key 'total_step'; valid keys: "):
        config.compose(["total_step=1000"])
