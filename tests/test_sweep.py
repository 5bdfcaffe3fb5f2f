"""Sweeps: a grid of traced hyperparameters × seeds as one compiled program, its memory plan, the CLI."""
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from gedisc_jax.config import ConfigError
from gedisc_jax.core.train import estimate_run_bytes
from gedisc_jax.host.sweep import grid_points, plan_sweep, sweep
from helpers import CARTPOLE_TINY, GEDISC_SMALL, config_from_overrides

# tiny CartPole's policy moves little per iteration (ratios within about 1 ± 0.02): ε₁ = 0.01 binds in several
# iterations, 0.4 never does, so the points differ in their inner clip and not only in their value clip
GRID = {"eps1": [0.01, 0.4]}


def test_grid_points_are_the_row_major_product_and_only_traced_keys_sweep():
    pts = grid_points({"eps1": [0.2, 0.4], "eps2": [0.4, 0.8, 1.6]})
    assert pts[:4] == [{"eps1": 0.2, "eps2": 0.4}, {"eps1": 0.2, "eps2": 0.8}, {"eps1": 0.2, "eps2": 1.6},
                       {"eps1": 0.4, "eps2": 0.4}]
    assert len(pts) == 6
    with pytest.raises(ConfigError, match="'num_envs' cannot be swept"):
        grid_points({"num_envs": [8, 16]})
    with pytest.raises(ConfigError, match="non-empty list"):
        grid_points({"eps1": []})


def test_memory_plan_uses_equal_groups_that_fit():
    gib = 1024 ** 3
    # 12 points × 5 seeds at 1 GiB per run: a 30 GiB budget fits 6 points, a divisor of 12 → 2 calls
    plan = plan_sweep(12, 5, gib, 30 * gib)
    assert (plan.points_per_program, plan.programs) == (6, 2)
    # 7 points is prime: 3 fit, the largest divisor of 7 not above 3 is 1 → 7 calls of one point
    assert plan_sweep(7, 5, gib, 15 * gib).points_per_program == 1
    assert plan_sweep(4, 2, gib, 100 * gib).programs == 1  # everything fits: one call
    assert plan_sweep(4, 2, 10 * gib, gib).points_per_program == 1  # never less than one point
    assert "4 points × 2 seeds" in plan_sweep(4, 2, gib, 100 * gib).describe()
    # sharded over 2 devices, each holding half the runs: the same 30 GiB per device fits all 12 points
    two = plan_sweep(12, 5, gib, 30 * gib, devices=2)
    assert (two.points_per_program, two.programs) == (12, 1) and "× 2 devices" in two.describe()
    # the estimate is dominated by the buffer: it grows linearly in M·N and in the observation size
    cfg, _, _ = config_from_overrides(GEDISC_SMALL)
    one = estimate_run_bytes(cfg, obs_size=100, action_size=4)
    assert estimate_run_bytes(cfg, obs_size=200, action_size=4) > 1.9 * one * 0.9
    rows = cfg.num_batches * cfg.batch_size
    assert one > rows * 100 * 4 * 5  # stored obs + next obs + three float32 copies


# 2 points × 1 seed: one run per host device (the smallest sweep that is sharded).
SEEDS = 1


@pytest.fixture(scope="module")
def small_sweep():
    """Tiny CartPole, 2 points × 1 seed in 2 chunks: the program of the sweep notebook's test (both of its
    sweeps), of this module's CLI test and of the split half of the lr/γ/λ sweep."""
    from gedisc_jax import preset

    cfg, hp = preset("gedisc", **CARTPOLE_TINY)
    return cfg, hp, sweep(cfg, hp, GRID, seeds=SEEDS, chunks=2, on_plan=None, value_clip_follows_eps1=True)


def test_sweep_point_equals_a_separate_run(small_sweep):
    """Point g, seed i of the sweep is the same computation as a plain run with that point's values (to
    float32 rounding: the programs differ in their run axis), and the two points differ."""
    from gedisc_jax.host.runner import run

    cfg, hp, result = small_sweep
    assert result.eval_returns.shape == (2, SEEDS, cfg.num_evals + 1)
    assert result.plan.programs == 1
    for g, eps1 in enumerate(GRID["eps1"]):
        # a 1-seed run in 2 chunks is test_sharding's single-seed program (hyperparameters are traced)
        alone = run(cfg, hp.replace(eps1=eps1, value_clip=eps1), seeds=SEEDS, chunks=2)
        # seen: eval returns equal, value loss to 6e-8, policy loss to 1.3e-7
        np.testing.assert_allclose(result.eval_returns[g], alone.eval_returns, rtol=1e-5, atol=1e-4)
        for k in ("value_loss", "policy_loss", "inner_clip_frac"):
            np.testing.assert_allclose(result.metrics[k][g], alone.metrics[k], rtol=1e-4, atol=1e-6, err_msg=k)
    clip = result.metrics["inner_clip_frac"][:, 0]
    assert clip[0].max() > 0.05 and not clip[1].any()  # each point's own ε₁ reached its policy clip


def _check_sweep_csv(sweep_dir, grid) -> list[tuple[np.ndarray, np.ndarray]]:
    """sweep.csv's columns from each point's eval.csv, as documented: final = mean of each seed's last 5
    evaluations, mean = mean over all of them; over seeds their mean and std; with one seed every resample
    of the bootstrap is that seed, so the CI is the point. Returns each point's (eval steps, eval returns)."""
    rows = list(csv.DictReader(open(sweep_dir / "sweep.csv")))
    assert [float(r["eps1"]) for r in rows] == grid["eps1"]
    curves = []
    for i, row in enumerate(rows):
        summary = json.loads((sweep_dir / f"point_{i}" / "summary.json").read_text())
        assert summary["point"] == {"eps1": grid["eps1"][i]} and len(summary["per_seed"]) == SEEDS
        evals = list(csv.DictReader(open(sweep_dir / f"point_{i}" / "eval.csv")))
        returns = np.array([float(r["return"]) for r in evals])
        final, whole = returns[-5:].mean(), returns.mean()
        assert int(row["seeds"]) == SEEDS and int(row["point"]) == i
        for name, value in (("final", final), ("mean", whole)):
            np.testing.assert_allclose([float(row[f"{name}_{c}"]) for c in ("mean", "ci_low", "ci_high")],
                                       [value] * 3, rtol=1e-6, err_msg=name)
            assert float(row[f"{name}_std"]) == 0.0
        curves.append((np.array([int(r["env_steps"]) for r in evals]), returns))
    return curves


def test_sweep_cli_writes_one_directory_and_rejects_bad_grids(tmp_path, small_sweep, capsys):
    """``experiments.sweep`` in this process (its bad-input lines as the process prints them: one line, exit 2;
    ``test_cli`` runs the CLI as a process). The fixture's config and chunks: the same program, from the
    runner's cache."""
    import dataclasses

    from experiments.sweep import main
    from gedisc_jax.host.sweep_directory import write_sweep

    for argv, message in ((["num_envs=[8,16]"], "cannot be swept"), (["eps1=[0.2,-1]"], "eps1=-1.0 is out of range"),
                          (["epss1=[0.2,0.4]"], "'epss1' is not a known config key; did you mean eps1?"),
                          (["eps1=[0.2,0.4"], "'eps1=[0.2,0.4' has 1 '[' but 0 ']'; a list is written key=[a,b]"),
                          (["--eps1=[0.2,0.4]"], "arguments are key=value without dashes; write eps1=[0.2,0.4]")):
        with pytest.raises(SystemExit) as e:
            main(argv + [f"out={tmp_path}"])
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.count("\n") == 1 and message in err, err
    assert not any(tmp_path.iterdir()), "nothing may be written for bad input"
    overrides = [*(f"{k}={v}" for k, v in CARTPOLE_TINY.items()), "algo=gedisc", f"seeds={SEEDS}", "chunks=2"]
    assert config_from_overrides(overrides)[0] == small_sweep[0]  # the fixture's config: its program
    main([*overrides, f"eps1=[{','.join(map(str, GRID['eps1']))}]", f"out={tmp_path / 'cli'}"])
    out = capsys.readouterr()
    assert "memory estimate:" in out.out
    (sweep_dir,) = (tmp_path / "cli").iterdir()
    for name in ("config.yaml", "sweep.csv", "sweep.md", "curves.png", "returns.png"):
        assert (sweep_dir / name).exists(), name
    _, _, in_process = small_sweep  # the same program in this process: the CLI must write its numbers
    written = _check_sweep_csv(sweep_dir, GRID)
    for i, (steps, returns) in enumerate(written):
        np.testing.assert_array_equal(steps, 1024 * np.arange(3))  # step 0, then every eval_every
        np.testing.assert_allclose(returns, in_process.eval_returns[i, 0], rtol=1e-6)
    assert written[0][1][-1] != written[1][1][-1]  # the points' curves differ: a real check (seen: 358 vs 76.5)

    # Tiny CartPole has 3 evaluations, where "the last 5" are all of them: the CLI's writer on the same
    # result with 7 evaluations whose last 5, last 4 and all have different means
    curves = np.array([[[0.0, 1, 4, 9, 16, 25, 36]], [[50.0, 3, 8, 2, 9, 1, 7]]])
    assert len({c[-5:].mean() for c in curves[:, 0]} | {c[-4:].mean() for c in curves[:, 0]}
               | {c.mean() for c in curves[:, 0]}) == 6
    longer = dataclasses.replace(in_process, eval_steps=1024 * np.arange(7), eval_returns=curves)
    (tmp_path / "longer").mkdir()
    write_sweep(tmp_path / "longer", longer, {"seed": 0}, {})
    written = _check_sweep_csv(tmp_path / "longer", GRID)
    for (steps, returns), curve in zip(written, curves[:, 0]):
        np.testing.assert_array_equal(steps, 1024 * np.arange(7))
        np.testing.assert_array_equal(returns, curve)


def test_sweep_over_lr_scale_gamma_lam_equals_separate_runs_and_a_split_sweep():
    """Keys other than ε: each point of a 2 × 2 × 1 grid over lr_scale, γ, λ (every key away from its default)
    must be a plain run with those values, and the sweep split into two programs (a memory budget that
    fits two points) must equal the one-program sweep value for value. Tiny CartPole: three small compiles."""
    from gedisc_jax import preset
    from gedisc_jax.host.runner import run
    from gedisc_jax.host.sweep import MEMORY_FRACTION
    from helpers import CARTPOLE_TINY

    cfg, hp = preset("gedisc", **CARTPOLE_TINY)
    grid = {"lr_scale": [0.5, 3.0], "gamma": [0.9, 0.97], "lam": [0.8]}
    whole = sweep(cfg, hp, grid, seeds=1, chunks=2, on_plan=None)
    assert whole.plan.programs == 1
    run_bytes = estimate_run_bytes(cfg, obs_size=4, action_size=2)
    # a budget for 2 of the 4 points (per device: 2 devices share the run axis)
    split = sweep(cfg, hp, grid, seeds=1, chunks=2, on_plan=None,
                  memory_bytes=int(2 * run_bytes / 2 / MEMORY_FRACTION) + 1)
    assert (split.plan.points_per_program, split.plan.programs) == (2, 2)
    np.testing.assert_array_equal(split.eval_returns, whole.eval_returns)
    for k in whole.metrics:  # 2 vs 4 runs per call: XLA's float32 sums may round differently (seen: 6e-6)
        np.testing.assert_allclose(split.metrics[k], whole.metrics[k], rtol=1e-4, atol=1e-6, err_msg=k)
    for g, point in enumerate(grid_points(grid)):
        assert whole.hps[g] == hp.replace(**point)
        alone = run(cfg, hp.replace(**point), seeds=1, chunks=2)
        # to float32 rounding (the programs differ in their run axis)
        np.testing.assert_allclose(whole.eval_returns[g], alone.eval_returns, rtol=1e-3, atol=1e-2)
        for k in ("value_loss", "policy_loss", "lr", "explained_variance"):
            np.testing.assert_allclose(whole.metrics[k][g], alone.metrics[k], rtol=2e-3, atol=1e-5, err_msg=k)
    # the points differ where their keys act: lr (lr_scale), the value targets (γ)
    lr = whole.metrics["lr"][:, 0, 0]
    np.testing.assert_allclose(lr, hp.lr_init * np.array([0.5, 0.5, 3.0, 3.0]), rtol=1e-6)  # iteration 1: lr_init
    assert not np.allclose(whole.metrics["value_loss"][0], whole.metrics["value_loss"][1])
