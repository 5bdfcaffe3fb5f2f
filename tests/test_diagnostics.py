"""Fig 3 panels (diagnostics.png): max/min IS weight, inner/outer clip fractions and mean ρ′ per iteration,
mean ± std over seeds, a row per metric, a column per env, a line per algorithm, from metrics.csv."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

METRICS = ("max_is_weight", "min_is_weight", "inner_clip_frac", "outer_clip_frac", "mean_rho_prime")
ITERS, N = 6, 512


def _write_run(d, env, algo, seeds, rng):
    """A run directory as experiments.run writes it; returns {metric: {seed: [values per iteration]}}."""
    d.mkdir(parents=True)
    (d / "config.yaml").write_text(f"env: {env}\nalgo: {algo}\nnum_batches: 8\nbatch_filter: joint\n")
    with open(d / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "env_steps", "return"])
        for s in range(seeds):
            for step in (0, 1024, 2048, 3072):
                w.writerow([s, step, float(rng.normal())])
    written = {m: {} for m in METRICS}
    names = ["n_act", "policy_loss", *METRICS]
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["seed", "iteration", "env_steps"] + names)
        for s in range(seeds):
            for it in range(1, ITERS + 1):
                row = {n: round(float(rng.uniform(0.0, 3.0)), 6) for n in names}
                for m in METRICS:
                    written[m].setdefault(s, []).append(row[m])
                w.writerow([s, it, it * N] + [row[n] for n in names])
    return written


def _mean_std(per_seed):
    """Mean and population std over seeds at each iteration, by loops."""
    seeds = sorted(per_seed)
    means, stds = [], []
    for i in range(ITERS):
        col = [per_seed[s][i] for s in seeds]
        m = sum(col) / len(col)
        means.append(m)
        stds.append(math.sqrt(sum((c - m) ** 2 for c in col) / len(col)))
    return np.array(means), np.array(stds)


def test_diagnostics_png_plots_the_per_iteration_mean_and_std_over_seeds(tmp_path, capsys):
    from experiments.plot import main
    from gedisc_jax.reporting.report import diagnostic_series, load_runs, plot_diagnostics

    rng = np.random.default_rng(0)
    written = {}
    for env in ("hopper", "ant"):
        for algo, seeds in (("gedisc", 3), ("ppo", 2)):
            written[(env, algo)] = _write_run(tmp_path / "runs" / f"{env}_{algo}", env, algo, seeds, rng)
    main([str(tmp_path / "runs"), "--out", str(tmp_path / "report")])
    png = tmp_path / "report" / "diagnostics.png"
    assert png.is_file() and png.stat().st_size > 10_000
    assert "report directory" in capsys.readouterr().out

    runs, _ = load_runs([tmp_path / "runs"])
    drawn = plot_diagnostics(tmp_path / "again.png", runs)
    series = diagnostic_series(runs)
    assert set(drawn) == {(m, env, algo) for m in METRICS for env in ("hopper", "ant") for algo in ("gedisc", "ppo")}
    for (m, env, algo), (x, y) in drawn.items():
        mean, std = _mean_std(written[(env, algo)][m])
        np.testing.assert_array_equal(x, N * np.arange(1, ITERS + 1))
        np.testing.assert_allclose(y, mean, rtol=1e-12)  # the line drawn is the mean over seeds
        np.testing.assert_allclose(series[(m, env, algo)][2], std, rtol=1e-12, atol=1e-15)  # the band's half-width


def test_compare_report_writes_diagnostics_only_when_metrics_exist(tmp_path):
    from gedisc_jax.reporting.report import load_runs, write_report

    rng = np.random.default_rng(1)
    _write_run(tmp_path / "runs" / "hopper_gedisc", "hopper", "gedisc", 2, rng)
    (tmp_path / "cmp").mkdir()
    (tmp_path / "cmp" / "comparison.json").write_text(json.dumps({"runs": []}))
    write_report(tmp_path / "cmp", load_runs([tmp_path / "runs"])[0])
    assert (tmp_path / "cmp" / "diagnostics.png").is_file()
    # a run directory without metrics.csv: no diagnostics figure, the rest of the report as before
    old = tmp_path / "old" / "hopper_ppo"
    _write_run(old, "hopper", "ppo", 2, rng)
    (old / "metrics.csv").unlink()
    (tmp_path / "out").mkdir()
    write_report(tmp_path / "out", load_runs([old])[0])
    assert (tmp_path / "out" / "curves.png").is_file() and not (tmp_path / "out" / "diagnostics.png").exists()


def test_diagnostics_title_fits_the_figure(tmp_path, monkeypatch):
    """One env is one 4.6-inch column: the figure's title is wrapped to lie inside the figure, above the panels."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from gedisc_jax.reporting.report import load_runs, plot_diagnostics

    _write_run(tmp_path / "runs" / "hopper_gedisc", "hopper", "gedisc", 2, np.random.default_rng(2))
    saved = []
    monkeypatch.setattr(Figure, "savefig", lambda self, *a, **k: saved.append(self))
    plot_diagnostics(tmp_path / "d.png", load_runs([tmp_path / "runs"])[0])
    (fig,) = saved
    canvas = FigureCanvasAgg(fig)  # the figure was closed after saving
    canvas.draw()
    renderer = canvas.get_renderer()
    title = fig._suptitle.get_window_extent(renderer)
    assert "Fig 3" in fig._suptitle.get_text()
    assert 0 <= title.x0 and title.x1 <= fig.bbox.width and title.y1 <= fig.bbox.height, (title, fig.bbox)
    top = max(ax.get_tightbbox(renderer).y1 for ax in fig.axes)
    assert title.y0 >= top, (title.y0, top)  # above every panel and its title
