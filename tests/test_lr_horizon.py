"""The learning-rate horizon (``lr_horizon_steps``): a run cut short anneals its lr over the full run's
horizon, so a 98k-step run is the first tenth of a 1M-step run, not a compressed copy of it."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax import ConfigError, preset
from gedisc_jax.config import Hyperparams
from gedisc_jax.core.adaptation import learning_rate
from helpers import CHECKPOINT_ARGS, config_from_overrides


def numpy_lr(lr_init, lr_floor, iterations, horizon):
    """The schedule written as a loop: lr_k = max(floor, init·(1 − (k−1)/K_h)), k = 1..iterations."""
    out = []
    for k in range(1, iterations + 1):
        out.append(max(lr_floor, lr_init * (1.0 - (k - 1) / horizon)))
    return np.array(out)


def test_horizon_iterations_default_and_explicit():
    cfg, _ = preset("gedisc", env="hopper")  # Table II: 1M steps, N = 2048, eval every 4096
    assert cfg.lr_horizon_steps is None
    assert cfg.num_iterations == 488 and cfg.lr_iterations == 488
    cut, _ = preset("gedisc", env="hopper", total_steps=98304, lr_horizon_steps=1_000_000)
    assert cut.num_iterations == 48 and cut.lr_iterations == 488
    # a horizon equal to total_steps is the default schedule, whatever the rounding to eval periods
    odd, _ = preset("gedisc", env="hopper", total_steps=10_000, lr_horizon_steps=10_000)
    assert odd.num_iterations == odd.lr_iterations == 4  # 2 eval periods × 2 iterations
    # the horizon counts iterations as a run of lr_horizon_steps would: whole eval periods
    atari, _ = preset("gedisc", env="atari/Pong", total_steps=1_024_000, lr_horizon_steps=10_000_000)
    assert atari.lr_iterations == (10_000_000 // 102_400) * 100 == 9700


def test_cut_schedule_matches_numpy_loop_and_the_full_runs_first_iterations():
    hp = Hyperparams()
    full, _ = preset("gedisc", env="hopper")
    cut, _ = preset("gedisc", env="hopper", total_steps=98304, lr_horizon_steps=1_000_000)
    ks = jnp.arange(1, cut.num_iterations + 1, dtype=jnp.float32)
    lr_cut = np.asarray(learning_rate(hp, ks, cut.lr_iterations))
    ref = numpy_lr(3e-4, 1e-4, cut.num_iterations, 488)
    np.testing.assert_allclose(lr_cut, ref, rtol=1e-6)
    np.testing.assert_allclose(lr_cut[[0, 1, 47]], [3e-4, 3e-4 * (1 - 1 / 488), 3e-4 * (1 - 47 / 488)], rtol=1e-6)
    lr_full = np.asarray(learning_rate(hp, jnp.arange(1, full.num_iterations + 1, dtype=jnp.float32),
                                       full.lr_iterations))
    np.testing.assert_array_equal(lr_cut, lr_full[:cut.num_iterations])
    # without the horizon the cut run anneals over its own 48 iterations (to the floor by iteration 33)
    own = np.asarray(learning_rate(hp, ks, cut.num_iterations))
    np.testing.assert_allclose(own, numpy_lr(3e-4, 1e-4, 48, 48), rtol=1e-6)
    assert own[-1] == pytest.approx(1e-4) and lr_cut[-1] == pytest.approx(3e-4 * (1 - 47 / 488))
    # a horizon shorter than the run: the floor is reached sooner and held
    short = numpy_lr(3e-4, 1e-4, 10, 4)
    np.testing.assert_allclose(np.asarray(learning_rate(hp, jnp.arange(1, 11, dtype=jnp.float32), 4)), short,
                               rtol=1e-6)
    assert (short[3:] == 1e-4).all()


def test_a_cut_run_trains_exactly_like_the_start_of_the_full_run(checkpoint_reference):
    """A run of 16384 steps with lr_horizon_steps=32768 logs the lr, every other metric and the evaluations of
    the first 64 iterations of the 32768-step run (same seeds). The full run is the checkpoint reference's
    (CHECKPOINT_ARGS: GeDISC, lr annealed; its program from this process's cache); the cut run's 4 chunks are of
    one block too, so its init and chunk programs are the same (from the persistent cache) and only its evaluate
    program is new."""
    from gedisc_jax.host.runner import run

    cfg_full, hp, opts = config_from_overrides(CHECKPOINT_ARGS)
    assert (cfg_full.algo, cfg_full.lr_rule, cfg_full.lr_horizon_steps) == ("gedisc", "anneal", None)
    assert (hp.lr_init, hp.lr_floor) == (3e-4, 1e-4)
    cfg_cut = dataclasses.replace(cfg_full, total_steps=16384, lr_horizon_steps=32768)
    full = run(cfg_full, hp, seeds=opts["seeds"], seed=opts["seed"], chunks=opts["chunks"])
    cut = run(cfg_cut, hp, seeds=opts["seeds"], seed=opts["seed"], chunks=4)
    k = cfg_cut.num_iterations
    assert (k, cfg_full.num_iterations, cfg_cut.lr_iterations) == (64, 128, 128)
    lr = numpy_lr(3e-4, 1e-4, 64, 128)
    for seed in range(2):
        np.testing.assert_allclose(cut.metrics["lr"][seed], lr, rtol=1e-6)
    # (over its own 64 iterations the lr would fall 2x as fast and reach the floor by iteration 44)
    assert full.metrics.keys() == cut.metrics.keys() and {"policy_loss", "value_loss", "n_act"} <= cut.metrics.keys()
    for name in full.metrics:
        np.testing.assert_array_equal(cut.metrics[name], full.metrics[name][:, :k], err_msg=name)
    assert cut.eval_returns.shape == (2, 5)
    np.testing.assert_array_equal(cut.eval_returns, full.eval_returns[:, :5])
    assert len(np.unique(cut.eval_returns)) > 2  # the returns vary, so equal ones mean something


@pytest.mark.parametrize("value,message", [
    (0, "lr_horizon_steps=0 must be a positive integer"),
    (-2048, "lr_horizon_steps=-2048 must be a positive integer"),
    (1e6, "lr_horizon_steps=1000000.0 must be a positive integer"),
    (True, "lr_horizon_steps=True must be a positive integer"),
    (2048, "lr_horizon_steps=2048 must be null (= total_steps) or at least eval_every=4096"),
])
def test_bad_horizon_is_rejected(value, message):
    with pytest.raises(ConfigError) as e:
        preset("gedisc", lr_horizon_steps=value)
    assert str(e.value).startswith(message)


def test_cli_bad_horizon_is_one_line_exit_2(capsys):
    from experiments.run import main

    with pytest.raises(SystemExit) as e:
        main(["lr_horizon_steps=100"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: lr_horizon_steps=100 must be null")


def test_compare_passes_the_horizon_to_every_program():
    from gedisc_jax.cli.compare import plan

    p = plan(["envs=[hopper,ant]", "algos=[gedisc,ppo]", "total_steps=102400", "lr_horizon_steps=1000000"])
    assert [(q.env, q.cfg.num_iterations, q.cfg.lr_iterations) for q in p.programs] == [
        ("hopper", 50, 488), ("hopper", 50, 488), ("ant", 50, 488), ("ant", 50, 488)]
    assert all(q.flat["lr_horizon_steps"] == 1_000_000 for q in p.programs)  # saved in each config.yaml
