"""Sweep traced hyperparameters over a grid × seeds as one compiled program and write one directory.

    python -m experiments.sweep env=inverted_double_pendulum eps1=[0.2,0.4,0.8] eps2=[0.4,0.8] seeds=5
    python -m experiments.sweep env=hopper algo=gedisc eps_b=[0,0.2,0.4,0.45,0.5] seeds=5 memory_gb=40

Every key given a list is a grid axis; it must be a traced hyperparameter (eps1, eps2, eps_b, j_target,
lr_scale, gamma, lam, ...); every other key=value is as in experiments.run. Before compiling, the device
memory the vmapped program needs is estimated (buffer size × points × seeds) and the grid split into
equal groups if it does not fit (``memory_gb=`` overrides the device's memory). Writes
<out>/sweep_<env>_<algo>_<timestamp>/: config.yaml, sweep.csv and sweep.md (per point: final and
whole-training eval return, mean ± std and 95 % bootstrap CI over seeds), curves.png (one line per point),
returns.png (a heatmap for two axes, a line plot for one), and one run directory per point (point_<i>/:
eval.csv, metrics.csv, summary.json, curve.png), readable by experiments.plot.
"""
from __future__ import annotations

import csv
import io
import json
import sys
import types
from pathlib import Path

from gedisc_jax import faults
from gedisc_jax.config import HYPERPARAM_KEYS
from gedisc_jax.host.cli import fail, resolve, resume_dir_arg, steps_note
from gedisc_jax.host.startup import join_processes
from gedisc_jax.reporting.console import sweep_progress_line

MANIFEST = "sweep.json"  # the command, the groups and which of them finished (what resume= reads)
GROUPS_DIR = "groups"  # group_<g>.npz: a finished group's results, exact

USAGE = "usage: python -m experiments.sweep KEY=[v1,v2,...] [KEY=[...]] [key=value ...]   (e.g. eps1=[0.2,0.4] seeds=5)"
OWN_KEYS = ("memory_gb",)


def parse_grid(argv: list[str]) -> tuple[dict, list[str], float | None]:
    """Split the arguments into (grid {key: [values]}, overrides for experiments.run, memory_gb)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    grid, rest, memory_gb = {}, [], None
    for arg in argv:
        try:
            (o,) = OverridesParser.create().parse_overrides([arg])
        except Exception as e:
            fail(f"cannot parse {arg!r}: {str(e).splitlines()[0]}")
        key, value = o.key_or_group, o.value()
        if key == "memory_gb":
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
                fail(f"memory_gb={value!r} must be a positive number")
            memory_gb = float(value)
        elif isinstance(value, list):
            if key not in HYPERPARAM_KEYS:
                fail(f"{key!r} cannot be swept in one program (it is not a traced hyperparameter); "
                     f"sweepable: {', '.join(HYPERPARAM_KEYS)}")
            if not value or len(set(map(str, value))) != len(value):
                fail(f"{key}={value!r} must be a non-empty list of distinct values")
            grid[key] = [_number(key, v) for v in value]
        else:
            rest.append(arg)
    if not grid:
        fail("no grid given: name at least one hyperparameter with a list, e.g. eps1=[0.2,0.4]")
    return grid, rest, memory_gb


def _number(key, v):
    if isinstance(v, str) and v.strip().lower() in ("inf", ".inf", "+inf"):
        return float("inf")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        fail(f"{key}: {v!r} is not a number")
    return float(v)


def write_sweep(sweep_dir, result, run_opts: dict, flat: dict) -> list[dict]:
    """sweep.csv, sweep.md, curves.png, returns.png and a run directory per point. Returns the rows."""
    from omegaconf import OmegaConf

    from gedisc_jax.reporting.report import load_run, plot_curves
    from gedisc_jax.reporting.results import RunWriter, eval_axis_label, plot_curve, summarize, write_summary
    from gedisc_jax.host.runner import RunResult
    from gedisc_jax.reporting.stats import bootstrap_ci
    from gedisc_jax.host.sweep import point_label

    rows, point_dirs = [], []
    for i, (point, hp) in enumerate(zip(result.points, result.hps)):
        d = sweep_dir / f"point_{i}"
        d.mkdir(exist_ok=True)  # rewritten whole on resume (a write failed here the first time)
        OmegaConf.save(OmegaConf.create({**flat, **run_opts, **point}), d / "config.yaml")
        writer = RunWriter(d, result.seeds, result.cfg.batch_size, tensorboard=False)
        writer.write_chunk(result.eval_steps, result.eval_returns[i], {k: v[i] for k, v in result.metrics.items()})
        writer.close()
        one = RunResult(cfg=result.cfg, hp=hp, seeds=result.seeds, seed=run_opts["seed"],
                        eval_steps=result.eval_steps, eval_returns=result.eval_returns[i],
                        metrics={k: v[i] for k, v in result.metrics.items()}, final_state=None,
                        compile_s=result.compile_s, wall_s=result.wall_s, train_s=result.wall_s,
                        train_episodes={k: v[i] for k, v in result.train_episodes.items()})
        summary = dict(summarize(one, result.cfg.env, result.cfg.algo), label=point_label(point), point=point,
                       run_dir=str(d))
        write_summary(d / "summary.json", summary)
        plot_curve(d / "curve.png", result.eval_steps, result.eval_returns[i], point_label(point),
                   f"{result.cfg.env}: {point_label(point)}",
                   eval_axis_label(result.cfg.eval_episodes, result.cfg.eval_policy))
        row = dict(point=i, **point, seeds=result.seeds)
        for name, per_seed in (("final", result.final_return[i]), ("mean", result.mean_return[i])):
            low, high = bootstrap_ci(per_seed, n_boot=10_000, ci=0.95, seed=0)
            row.update({f"{name}_mean": float(per_seed.mean()), f"{name}_std": float(per_seed.std()),
                        f"{name}_ci_low": low, f"{name}_ci_high": high})
        rows.append(row)
        point_dirs.append(d)
    with open(sweep_dir / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot_curves(sweep_dir / "curves.png", [load_run(d, label=point_label(p)) for d, p in zip(point_dirs, result.points)])
    plot_returns(sweep_dir / "returns.png", result, rows)
    (sweep_dir / "sweep.md").write_text(sweep_markdown(result, rows))
    return rows


def sweep_markdown(result, rows) -> str:
    keys = list(result.points[0])
    lines = [f"# Sweep of {', '.join(keys)}: {result.cfg.algo} on {result.cfg.env}", "",
             f"{len(rows)} points × {result.seeds} seeds × {result.cfg.env_steps:,} env steps, one compiled program "
             f"({result.plan.programs} call(s)); wall {result.wall_s:.0f} s, compile {result.compile_s:.0f} s. "
             "Eval return: **final** = mean of the last 5 evaluations of each seed, **mean** = mean over all "
             "evaluations; mean ± std over seeds and the 95 % bootstrap CI of the mean.", "",
             "| " + " | ".join(keys) + " | final return | final 95% CI | mean return | mean 95% CI |",
             "|" + "---|" * (len(keys) + 4)]
    for r in rows:
        cells = [f"{r[k]:g}" for k in keys]
        for name in ("final", "mean"):
            cells += [f"{r[f'{name}_mean']:.1f} ± {r[f'{name}_std']:.1f}",
                      f"[{r[f'{name}_ci_low']:.1f}, {r[f'{name}_ci_high']:.1f}]"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_returns(path, result, rows) -> None:
    """Final and whole-training return per point: a heatmap over two grid axes, error bars over one
    (or over the point index for three or more)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    keys = list(result.points[0])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, name in zip(axes, ("final", "mean")):
        means = np.array([r[f"{name}_mean"] for r in rows])
        if len(keys) == 2:
            xs = list(dict.fromkeys(r[keys[1]] for r in rows))
            ys = list(dict.fromkeys(r[keys[0]] for r in rows))
            img = means.reshape(len(ys), len(xs))
            im = ax.imshow(img, cmap="viridis", aspect="auto")
            ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
            ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
            ax.set_xlabel(keys[1])
            ax.set_ylabel(keys[0])
            for (yi, xi), v in np.ndenumerate(img):
                ax.text(xi, yi, f"{v:.0f}", ha="center", va="center", color="w")
            fig.colorbar(im, ax=ax)
        else:
            x = [r[keys[0]] for r in rows] if len(keys) == 1 else list(range(len(rows)))
            low = means - np.array([r[f"{name}_ci_low"] for r in rows])
            high = np.array([r[f"{name}_ci_high"] for r in rows]) - means
            ax.errorbar(range(len(x)), means, yerr=[low, high], marker="o", capsize=3)
            ax.set_xticks(range(len(x)), [f"{v:g}" for v in x])
            ax.set_xlabel(keys[0] if len(keys) == 1 else "point")
            ax.set_ylabel("eval return")
            ax.grid(alpha=0.3)
        ax.set_title(f"{name} return (mean over {result.seeds} seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def save_group(sweep_dir: Path, g: int, r) -> None:
    """A finished group's results, exactly (``load_group`` reads them back)."""
    import numpy as np

    arrays = {"eval_steps": r.eval_steps, "eval_returns": r.eval_returns,
              "times": np.array([r.compile_s, r.train_s, r.wall_s]),
              **{f"metrics/{k}": v for k, v in r.metrics.items()},
              **{f"episodes/{k}": v for k, v in r.train_episodes.items()}}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    (sweep_dir / GROUPS_DIR).mkdir(exist_ok=True)
    faults.atomic_write(sweep_dir / GROUPS_DIR / f"group_{g}.npz", buf.getvalue(), site="sweep")


def load_group(sweep_dir: Path, g: int):
    import numpy as np

    with np.load(sweep_dir / GROUPS_DIR / f"group_{g}.npz") as z:
        compile_s, train_s, wall_s = z["times"]
        return types.SimpleNamespace(
            eval_steps=z["eval_steps"], eval_returns=z["eval_returns"], compile_s=float(compile_s),
            train_s=float(train_s), wall_s=float(wall_s),
            metrics={k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("metrics/")},
            train_episodes={k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("episodes/")})


def _resume_args(argv: list[str]) -> tuple[Path, dict, list[str]]:
    """``resume=SWEEP_DIR`` (alone, or with progress=): the directory, its sweep.json and the original
    arguments. One-line error, exit 2, otherwise."""
    sweep_dir, progress = resume_dir_arg(argv, "sweep", MANIFEST)
    if sweep_dir is None or not (sweep_dir / MANIFEST).is_file():
        fail(f"resume={str(sweep_dir)!r} is not a sweep directory (no {MANIFEST})")
    if (sweep_dir / "sweep.csv").is_file():
        fail(f"resume={str(sweep_dir)!r}: this sweep already finished (sweep.csv exists); nothing to resume")
    try:
        manifest = json.loads((sweep_dir / MANIFEST).read_text())
        command = [a for a in manifest["command"] if not a.startswith("progress=")] + progress
        int(manifest["points_per_program"])
    except (ValueError, KeyError, TypeError) as e:
        fail(f"resume={str(sweep_dir)!r}: {sweep_dir / MANIFEST} is damaged ({e}); the sweep cannot be resumed")
    return sweep_dir, manifest, command


def main(argv: list[str] | None = None) -> list[dict]:
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__ + "\n" + USAGE)
        raise SystemExit(0)
    with faults.reporting():
        sweep_dir = manifest = None
        if any(a.startswith("resume=") for a in argv):
            sweep_dir, manifest, argv = _resume_args(argv)
        grid, rest, memory_gb = parse_grid(argv)
        cfg, hp, run_opts, flat = resolve(rest)
        with faults.StopSignals(run_opts["preempt_checkpoint"]):
            return _sweep(argv, grid, rest, memory_gb, cfg, hp, run_opts, flat, sweep_dir, manifest)


def _sweep(argv, grid, rest, memory_gb, cfg, hp, run_opts, flat, sweep_dir, manifest) -> list[dict]:
    follows = flat.get("value_clip") is None and "value_clip" not in grid
    from gedisc_jax.config import ConfigError, validate
    from gedisc_jax.host.sweep import grid_points

    try:
        for p in grid_points(grid):  # every point is checked before anything compiles
            validate(cfg, hp.replace(**p))
    except ConfigError as e:
        fail(str(e))
    from omegaconf import OmegaConf

    from gedisc_jax.reporting.results import new_run_dir
    from gedisc_jax.host.sweep import sweep

    memory_bytes = None if memory_gb is None else int(memory_gb * 1024 ** 3)
    sweep_args = dict(seeds=run_opts["seeds"], seed=run_opts["seed"], chunks=run_opts["chunks"],
                      memory_bytes=memory_bytes, value_clip_follows_eps1=follows)
    if not join_processes(run_opts):  # another host of a distributed sweep: its share; process 0 writes
        resumed = {} if manifest is None else dict(points_per_program=manifest["points_per_program"],
                                                   done_groups={g: load_group(sweep_dir, g) for g in manifest["done"]})
        sweep(cfg, hp, grid, on_plan=None, **resumed, **sweep_args)  # the groups process 0 trains, no more
        return []
    resuming = sweep_dir is not None
    if not resuming:
        try:
            sweep_dir = new_run_dir(run_opts["out"], f"sweep_{cfg.env}_{cfg.algo}")
        except OSError as e:
            fail(f"cannot create a sweep directory under out={run_opts['out']!r}: {e.strerror or e}")
        manifest = {"command": list(argv), "points_per_program": None, "done": []}
    resume_cmd = f"python -m experiments.sweep resume={sweep_dir}"

    def save_manifest():
        faults.atomic_write(sweep_dir / MANIFEST, json.dumps(manifest, indent=2) + "\n", site="sweep.json")

    n_points = len(grid_points(grid))
    try:
        if not resuming:
            faults.atomic_write(sweep_dir / "config.yaml",
                                OmegaConf.to_yaml(OmegaConf.create({**flat, **run_opts, "grid": grid})))
            save_manifest()
    except faults.WriteFailed as e:
        raise faults.Fault(f"{e}; nothing was trained: free some space and start the sweep again") from None
    print(f"sweep of {', '.join(grid)}: {n_points} points × {run_opts['seeds']} seeds of {cfg.algo} on {cfg.env}, "
          f"{cfg.env_steps:,} env steps each → {sweep_dir}", flush=True)
    if (note := steps_note(cfg)) is not None:
        print(note, flush=True)
    done = {g: load_group(sweep_dir, g) for g in manifest["done"]}
    if done:
        print(f"resuming: group(s) {', '.join(str(g + 1) for g in sorted(done))} finished earlier, kept", flush=True)

    latest_eval = {}  # group -> (env step, mean return) of its newest evaluation

    def on_chunk(group, done_evals, steps, evals, metrics):
        if len(steps):
            latest_eval[group] = (int(steps[-1]), float(evals[:, -1].mean()))
        if run_opts["progress"] and metrics:  # one line per chunk trained
            step, value = latest_eval.get(group, (0, float("nan")))
            print(sweep_progress_line(group, done_evals * cfg.eval_every, cfg.env_steps, step, value), flush=True)

    def on_plan(text):
        print(text, flush=True)

    def on_group(g, r):
        save_group(sweep_dir, g, r)
        manifest["done"].append(g)
        save_manifest()

    try:
        result = sweep(cfg, hp, grid, on_chunk=on_chunk, on_plan=on_plan, done_groups=done, on_group=on_group,
                       points_per_program=manifest["points_per_program"],
                       on_start=lambda plan: _record_plan(manifest, plan, save_manifest), **sweep_args)
        rows = write_sweep(sweep_dir, result, run_opts, flat)
    except faults.Interrupted as e:
        g = getattr(e, "group", None)
        total = manifest.get("groups") or "?"
        kept = len(manifest["done"])
        at = f"at iteration {e.iteration} of group {g + 1} of {total}" if g is not None and e.iteration else (
            f"before group {g + 1} of {total}" if g is not None else "")
        raise faults.Interrupted(e.signum, e.iteration, None,
                                 f"interrupted {at}; {kept} finished group(s) kept (a group in flight starts again: "
                                 f"sweeps save no checkpoints within a group); continue with: {resume_cmd}") from None
    except OSError as e:
        e = e if isinstance(e, faults.WriteFailed) else faults.WriteFailed(getattr(e, "filename", None) or sweep_dir, e)
        raise faults.Fault(f"{e}; {len(manifest['done'])} finished group(s) are kept; free some space, then "
                           f"continue with: {resume_cmd}") from None
    print(sweep_markdown(result, rows))
    print(f"sweep directory: {sweep_dir}")
    return rows


def _record_plan(manifest: dict, plan, save_manifest) -> None:
    manifest["points_per_program"], manifest["groups"] = plan.points_per_program, plan.programs
    save_manifest()


if __name__ == "__main__":
    faults.cli(main)
