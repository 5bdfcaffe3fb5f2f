"""Comparison experiment: statistics over seeds vs independent NumPy/scipy references, experiments.compare
on a tiny budget (every file, the right rows), experiments.plot regenerating them, ablation presets, and
one-line errors with exit code 2 before anything compiles."""
import contextlib
import csv
import io
import itertools
import json
import math

import numpy as np
import pytest
import scipy.stats

from gedisc_jax.reporting.stats import bootstrap_ci, final_return, mean_return, welch_t_test

# --- statistics ----------------------------------------------------------------------------------


def test_final_and_mean_return_per_seed():
    r = np.array([[10.0, 20, 30, 40, 50, 60, 70],
                  [1.0, 2, 3, 4, 5, 6, 8]])
    np.testing.assert_allclose(final_return(r), [(30 + 40 + 50 + 60 + 70) / 5, (3 + 4 + 5 + 6 + 8) / 5])
    np.testing.assert_allclose(final_return(r, last=2), [65.0, 7.0])
    np.testing.assert_allclose(mean_return(r), [40.0, 29 / 7])
    # fewer evaluations than `last`: all of them
    np.testing.assert_allclose(final_return(r[:, :3]), [20.0, 2.0])
    with pytest.raises(ValueError):
        final_return(np.zeros(3))


def _normal_ci(v, ci):
    """The normal approximation a percentile bootstrap must not be mistaken for."""
    z = scipy.stats.norm.ppf((1 + ci) / 2)
    se = v.std() / math.sqrt(v.size)
    return v.mean() - z * se, v.mean() + z * se


def test_bootstrap_ci_matches_the_exact_bootstrap_distribution():
    # 6 seeds, one failed run: all 6^6 equally likely resamples enumerated, their means' 2.5% and 97.5%
    # quantiles. The distribution is skewed, so the normal approximation is off by ~30 and ~55.
    v = np.array([812.3, 954.1, 1000.0, 731.5, 905.2, 120.0])
    means = np.array([v[list(i)].mean() for i in itertools.product(range(6), repeat=6)])
    exact = np.quantile(means, [0.025, 0.975])
    low, high = bootstrap_ci(v, n_boot=200_000)
    # 200,000 resamples of a distribution with atoms: the quantiles land on the exact atoms
    assert low == pytest.approx(exact[0], abs=1.0) and high == pytest.approx(exact[1], abs=1.0)
    normal = _normal_ci(v, 0.95)
    assert abs(normal[0] - exact[0]) > 20 and abs(normal[1] - exact[1]) > 20  # the bar excludes it
    assert bootstrap_ci(v) == bootstrap_ci(v)  # deterministic for a seed
    narrow = bootstrap_ci(v, n_boot=200_000, ci=0.5)
    np.testing.assert_allclose(narrow, np.quantile(means, [0.25, 0.75]), atol=5.0)  # denser atoms here


def test_bootstrap_ci_matches_scipy_percentile_bootstrap():
    rng = np.random.default_rng(3)
    v = rng.lognormal(7.0, 0.8, size=12)  # skewed: the percentile CI is far from mean ± z·se
    ref = scipy.stats.bootstrap((v,), np.mean, method="percentile", n_resamples=200_000, confidence_level=0.9,
                                rng=np.random.default_rng(0)).confidence_interval
    low, high = bootstrap_ci(v, n_boot=200_000, ci=0.9, seed=1)
    se = v.std(ddof=1) / math.sqrt(v.size)  # ~ 1270; quantiles of 200,000 resamples agree to ~ 0.003 se
    assert low == pytest.approx(ref.low, abs=0.01 * se) and high == pytest.approx(ref.high, abs=0.01 * se)
    normal = _normal_ci(v, 0.9)
    assert abs(normal[0] - ref.low) > 0.1 * se and abs(normal[1] - ref.high) > 0.1 * se
    assert bootstrap_ci([7.0, 7.0, 7.0]) == (7.0, 7.0)
    assert bootstrap_ci([3.5]) == (3.5, 3.5)


def test_welch_t_test_by_hand_and_against_scipy():
    # by hand: means 2.5 and 6, s² 5/3 and 10 → t = −3.5/√(5/12 + 2), dof = (29/12)² / ((5/12)²/3 + 2²/4)
    t, dof, p = welch_t_test([1, 2, 3, 4], [2, 4, 6, 8, 10])
    assert t == pytest.approx(-3.5 / math.sqrt(5 / 12 + 2), rel=1e-12)
    assert dof == pytest.approx((29 / 12) ** 2 / ((5 / 12) ** 2 / 3 + 1), rel=1e-12)
    assert p == pytest.approx(2 * scipy.stats.t.cdf(t, dof), rel=1e-12)
    rng = np.random.default_rng(0)
    for na, nb, shift, scale in [(5, 5, 50.0, 1.0), (5, 9, -20.0, 4.0), (3, 12, 0.0, 0.3), (20, 4, 400.0, 10.0)]:
        a = rng.normal(1000.0, 100.0, na)
        b = rng.normal(1000.0 + shift, 100.0 * scale, nb)
        ref = scipy.stats.ttest_ind(a, b, equal_var=False)
        t, dof, p = welch_t_test(a, b)
        assert t == pytest.approx(ref.statistic, rel=1e-10)
        assert dof == pytest.approx(ref.df, rel=1e-10)
        assert p == pytest.approx(ref.pvalue, rel=1e-8, abs=1e-300)
        t2, dof2, p2 = welch_t_test(b, a)
        assert (t2, dof2, p2) == pytest.approx((-t, dof, p))
    assert all(math.isnan(x) for x in welch_t_test([1.0], [2.0, 3.0]))
    assert all(math.isnan(x) for x in welch_t_test([2.0, 2.0], [2.0, 2.0]))


# --- experiments.compare and experiments.plot ------------------------------------------------------

# The same sizes as tests/helpers.py's GEDISC_SMALL / PPO_SMALL, so that the session's programs of those
# (conftest: gedisc_small_run, ppo_small_run) are reused here.
TINY = ["envs=[inverted_pendulum]", "algos=[gedisc,ppo]", "seeds=2", "num_envs=16", "batch_size=512",
        "eval_every=2048", "total_steps=16384", "chunks=2", "progress=false"]
REPORT_FILES = ("curves.png", "reuse.png", "diagnostics.png", "results.csv", "results.md")


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _eval_matrix(run_dir):
    rows = _read_csv(run_dir / "eval.csv")
    seeds = sorted({int(r["seed"]) for r in rows})
    return np.array([[float(r["return"]) for r in rows if int(r["seed"]) == s] for s in seeds])


@pytest.fixture(scope="module")
def comparison(tmp_path_factory, gedisc_small_run, ppo_small_run):
    from experiments.compare import main

    out = tmp_path_factory.mktemp("compare_out")
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        result = main(TINY + [f"out={out}"])
    (cmp_dir,) = list(out.iterdir())
    return cmp_dir, result, stdout.getvalue()


def test_compare_writes_every_file_with_the_right_rows(comparison):
    cmp_dir, result, stdout = comparison
    assert cmp_dir.name.startswith("compare_") and str(cmp_dir) == result["dir"]
    for name in REPORT_FILES + ("comparison.json",):
        assert (cmp_dir / name).is_file(), name
    assert (cmp_dir / "curves.png").stat().st_size > 1000 and (cmp_dir / "reuse.png").stat().st_size > 1000
    manifest = json.loads((cmp_dir / "comparison.json").read_text())
    assert [(r["env"], r["label"]) for r in manifest["runs"]] == [("inverted_pendulum", "gedisc"),
                                                                 ("inverted_pendulum", "ppo")]
    runs = {r["label"]: cmp_dir / r["dir"] for r in manifest["runs"]}
    for label, d in runs.items():  # each program wrote a full experiments.run directory
        assert {"config.yaml", "eval.csv", "metrics.csv", "summary.json", "curve.png", "tb"} <= {p.name for p in d.iterdir()}
        summary = json.loads((d / "summary.json").read_text())
        assert summary["algo"] == label and summary["label"] == label and summary["seeds"] == 2

    rows = _read_csv(cmp_dir / "results.csv")
    assert [(r["env"], r["label"], r["seeds"], r["evals"], r["env_steps"]) for r in rows] == [
        ("inverted_pendulum", "gedisc", "2", "9", "16384"), ("inverted_pendulum", "ppo", "2", "9", "16384")]
    per_seed = {}
    for row in rows:  # the numbers, recomputed from eval.csv
        ret = _eval_matrix(runs[row["label"]])
        assert ret.shape == (2, 9)
        final, mean = ret[:, -5:].mean(axis=1), ret.mean(axis=1)
        per_seed[row["label"]] = final, mean
        for name, v in (("final", final), ("mean", mean)):
            assert float(row[f"{name}_mean"]) == pytest.approx(v.mean(), rel=1e-5)
            assert float(row[f"{name}_std"]) == pytest.approx(v.std(), rel=1e-5, abs=1e-4)
            assert v.min() - 1e-3 <= float(row[f"{name}_ci_low"]) <= float(row[f"{name}_ci_high"]) <= v.max() + 1e-3
        assert float(row["wall_s"]) > 0
    gedisc, ppo = rows
    assert gedisc["vs"] == "" and gedisc["final_t"] == "" and ppo["vs"] == "gedisc"
    for i, name in enumerate(("final", "mean")):
        ref = scipy.stats.ttest_ind(per_seed["gedisc"][i], per_seed["ppo"][i], equal_var=False)
        if np.isfinite(ref.statistic):
            assert float(ppo[f"{name}_t"]) == pytest.approx(ref.statistic, rel=1e-4)
            assert float(ppo[f"{name}_p"]) == pytest.approx(ref.pvalue, rel=1e-4)

    md = (cmp_dir / "results.md").read_text()
    main_part, table1 = md.split("## Training-episode returns and games won (Table I)")
    table = [l for l in main_part.splitlines() if l.startswith("|")]
    assert len(table) == 2 + 2 and "vs gedisc" in table[0]
    # Table I: the two algorithms' training-episode means, and one game won in total per metric
    assert table1.count("| inverted_pendulum | gedisc |") == 1 and table1.count("| inverted_pendulum | ppo |") == 1
    wins = [l for l in table1.splitlines() if l.startswith(("| gedisc |", "| ppo |"))]
    assert len(wins) == 2 and sum(int(l.split("|")[2]) for l in wins) >= 1
    assert table[2].startswith("| inverted_pendulum | gedisc |") and table[3].startswith("| inverted_pendulum | ppo |")
    assert md in stdout  # printed to the terminal
    assert "wall time per program" in stdout and stdout.count("(compile ") >= 4


def test_plot_regenerates_the_comparison(comparison, tmp_path, capsys):
    from experiments.plot import main

    cmp_dir, _, _ = comparison
    before = {n: (cmp_dir / n).read_text() for n in ("results.csv", "results.md")}
    for name in REPORT_FILES:
        (cmp_dir / name).unlink()
    main([str(cmp_dir)])
    for name in REPORT_FILES:
        assert (cmp_dir / name).is_file(), name
    assert {n: (cmp_dir / n).read_text() for n in before} == before
    assert before["results.md"] in capsys.readouterr().out

    # from the individual run directories (as experiments.run writes them), into another folder
    manifest = json.loads((cmp_dir / "comparison.json").read_text())
    main([str(cmp_dir / r["dir"]) for r in manifest["runs"]] + ["--out", str(tmp_path / "report")])
    again = _read_csv(tmp_path / "report" / "results.csv")
    assert again == _read_csv(cmp_dir / "results.csv")
    assert (tmp_path / "report" / "curves.png").is_file() and (tmp_path / "report" / "reuse.png").is_file()


def test_plot_rejects_a_directory_without_runs(tmp_path, capsys):
    from experiments.plot import main

    with pytest.raises(SystemExit) as e:
        main([str(tmp_path)])
    assert e.value.code == 2
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert len(lines) == 1 and "run directory" in lines[0]


# --- ablation presets and bad input (no training) ----------------------------------------------------


def test_ablation_presets_resolve_to_one_program_per_variant():
    from gedisc_jax.cli.compare import plan
    from gedisc_jax.host.compare import ABLATIONS

    base = ["env=inverted_pendulum", "seeds=2"]
    p = plan(["ablation=first_clip"] + base)
    assert [q.label for q in p.programs] == ["eps1=0.2", "eps1=0.4", "eps1=0.8", "eps1=inf"]
    assert [q.hp.eps1 for q in p.programs] == [0.2, 0.4, 0.8, math.inf]
    assert all(q.hp.eps2 == math.inf and q.cfg.algo == "gedisc" for q in p.programs) and p.reference is None
    p = plan(["ablation=second_clip"] + base)
    assert [q.hp.eps2 for q in p.programs] == [0.2, 0.4, 0.8, math.inf]
    assert all(q.hp.eps1 == math.inf for q in p.programs)
    p = plan(["ablation=eps_b", "envs=[inverted_pendulum,hopper]", "seeds=2"])
    assert [(q.env, q.hp.eps_b) for q in p.programs] == [
        (e, b) for e in ("inverted_pendulum", "hopper") for b in (0, 0.2, 0.4, 0.45, 0.5)]
    assert p.reference == "eps_b=0.45"  # the default config's variant: the t-tests' reference
    p = plan(["ablation=alpha"] + base)
    assert [(q.label, q.cfg.is_penalty) for q in p.programs] == [("alpha_IS=0", False), ("alpha_IS adaptive", True)]
    assert p.reference == "alpha_IS adaptive"
    assert set(ABLATIONS) == {"first_clip", "second_clip", "eps_b", "alpha"}


BAD = [
    (["envs=[nope]"], "'nope' in envs= is not a known env", "--help lists the envs"),
    (["envs=[inverted_pendlum]"], "'inverted_pendlum'", "did you mean inverted_pendulum?"),
    (["ablation=first_clp"], "ablation='first_clp'", "did you mean first_clip?"),
    (["algos=[gedisc,ppo]", "--env=hopper"], "'--env=hopper'", "write env=hopper"),
    (["envs=[inverted_pendulum]", "algos=[gedisc,trpo]"], "'trpo'", "gedisc, ppo"),
    (["ablation=nope"], "ablation='nope'", "first_clip, second_clip, eps_b, alpha"),
    (["ablation=first_clip", "eps1=0.3"], "eps1", "ablation=first_clip"),
    (["envs=[inverted_pendulum,hopper]", "num_envs=100"], "num_envs=100", "divisors of 2048"),
]


@pytest.mark.parametrize("args,names,choices", BAD, ids=[" ".join(b[0]) for b in BAD])
def test_bad_input_is_one_line_exit_2_before_compiling(tmp_path, capsys, args, names, choices):
    from experiments.compare import main

    with pytest.raises(SystemExit) as e:
        main(args + [f"out={tmp_path}"])
    assert e.value.code == 2
    captured = capsys.readouterr()
    lines = [l for l in captured.err.splitlines() if l.strip()]
    assert len(lines) == 1 and len(lines[0]) < 200, captured.err  # a suggestion, not every valid name
    assert names in lines[0] and choices in lines[0], lines[0]
    assert "compiling" not in captured.out
    assert not any(tmp_path.iterdir()), "nothing may be written for bad input"


def test_table1_games_won_counts_the_highest_mean_per_game(tmp_path):
    from gedisc_jax.reporting.report import RunData, games_won, table1_markdown

    def fake(env, label, all_returns, last_returns):
        per_seed = [{"seed": i, "train_return_all": a, "train_return_last100": b}
                    for i, (a, b) in enumerate(zip(all_returns, last_returns))]
        return RunData(tmp_path, env, label, label, {}, np.arange(2), np.zeros((len(per_seed), 2)), None, None,
                       {"per_seed": per_seed})

    runs = [fake("atari/Pong", "gedisc", [1.0, 3.0], [10.0, 12.0]), fake("atari/Pong", "ppo", [2.5, 2.5], [5.0, 5.0]),
            fake("atari/Breakout", "gedisc", [4.0, 4.0], [1.0, 1.0]), fake("atari/Breakout", "ppo", [5.0, 3.0], [2.0, 0.0])]
    rows, wins = games_won(runs)
    # Pong: all 2.0 vs 2.5 (ppo), last 11 vs 5 (gedisc); Breakout: all 4 vs 4 (tie), last 1 vs 1 (tie)
    assert wins == {"train_return_all": {"gedisc": 1, "ppo": 2}, "train_return_last100": {"gedisc": 2, "ppo": 1}}
    assert rows[0] == {"env": "atari/Pong", "label": "gedisc", "train_return_all": 2.0, "train_return_last100": 11.0}
    md = table1_markdown(runs)
    assert "| gedisc | 1 | 2 |" in md and "| ppo | 2 | 1 |" in md
    # a seed with no finished episode leaves the game out of the count
    runs[1].summary["per_seed"][0]["train_return_all"] = None
    assert games_won(runs)[1]["train_return_all"] == {"gedisc": 1, "ppo": 1}


def test_curve_axis_names_each_envs_eval_protocol(tmp_path):
    """The eval-curve y-axis comes from the runs' configs (episodes, eval_policy), per env panel."""
    from gedisc_jax.reporting.report import RunData, _eval_label

    def run(env, config):
        return RunData(tmp_path, env, "gedisc", "gedisc", config, np.arange(2), np.zeros((1, 2)), None, None, None)

    atari = [run("atari/Pong", {"eval_episodes": 5, "eval_policy": "sample"})] * 2
    assert _eval_label(atari) == "eval return (5 episodes, sampled actions)"
    # a run directory from before eval_policy existed evaluated the mode
    assert _eval_label([run("humanoid", {"eval_episodes": 10})]) == "eval return (10 episodes, deterministic)"
    mixed = [run("hopper", {"eval_episodes": 5, "eval_policy": "mode"}),
             run("hopper", {"eval_episodes": 5, "eval_policy": "sample"})]
    assert _eval_label(mixed) == "eval return (protocols differ: see configs)"


def test_runs_of_one_label_are_told_apart_by_the_config_keys_they_differ_in(tmp_path):
    """Two one-algorithm comparisons of gedisc on one env, the second with j_target=0.003 (how a campaign
    runs a variant beside the preset): the preset keeps the label 'gedisc' (so it stays the reference of the
    Welch tests), the variant is 'gedisc (j_target=0.003)'; a key missing from an older run's config.yaml
    counts as its default, not as a difference; runs whose configs are the same get their directory names."""
    from pathlib import Path

    from gedisc_jax.reporting.report import RunData, disambiguate_labels, result_rows

    def run(name, **config):
        base = {"env": "hopper", "algo": "gedisc", "j_target": 0.001, "minibatch_spacing": "halving",
                "seeds": 5, "out": str(tmp_path)}
        returns = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]]).T + np.arange(2)  # 5 seeds x 2 evals
        return RunData(dir=Path(tmp_path / name), env="hopper", algo="gedisc", label="gedisc",
                       config={k: v for k, v in {**base, **config}.items() if v is not None},
                       eval_steps=np.array([0, 4096]), eval_returns=returns,
                       metric_steps=None, n_act=None, summary=None)

    runs = [run("a"), run("b", j_target=0.003, out="/elsewhere", minibatch_spacing=None), run("c", algo="ppo")]
    runs[2].label = "ppo"
    disambiguate_labels(runs)
    assert [r.label for r in runs] == ["gedisc", "gedisc (j_target=0.003)", "ppo"]
    rows = {r["label"]: r for r in result_rows(runs)}
    assert rows["gedisc (j_target=0.003)"]["vs"] == "gedisc" and rows["ppo"]["vs"] == "gedisc"
    assert rows["ppo"]["final_p"] == pytest.approx(1.0)  # the same returns: Welch's t is 0
    # two variants and no preset: both named by every key they differ in
    two = [run("d", j_target=0.003), run("e", j_target=0.01, eps1=0.3)]
    disambiguate_labels(two)
    assert [r.label for r in two] == ["gedisc (eps1=0.4, j_target=0.003)", "gedisc (eps1=0.3, j_target=0.01)"]
    same = [run("x"), run("y")]
    disambiguate_labels(same)
    assert [r.label for r in same] == ["gedisc (x)", "gedisc (y)"]
