"""A sweep directory (``experiments.sweep``'s work): traced hyperparameters over a grid × seeds as one compiled program
(``host.sweep.sweep``, split into equal groups by its memory plan), written into one sweep directory
<out>/sweep_<env>_<algo>_<timestamp>/: config.yaml, a run directory per point, sweep.csv, sweep.md,
curves.png and returns.png (``reporting.sweep_report``). sweep.json records the command, the groups and
those finished (each kept exactly in groups/group_<g>.npz), so that ``resume=SWEEP_DIR`` trains only the
unfinished groups."""
from __future__ import annotations

import io
import json
import types
from pathlib import Path

from gedisc_jax import faults
from gedisc_jax.faults import BadInput
from gedisc_jax.host.training import steps_note
from gedisc_jax.host.startup import join_processes
from gedisc_jax.reporting.console import (print_sweep, sweep_eval_line, sweep_header, sweep_progress_line,
                                          sweep_resumed_line)

MANIFEST = "sweep.json"  # the command, the groups and which of them finished (what resume= reads)
GROUPS_DIR = "groups"  # group_<g>.npz: a finished group's results, exact


def write_sweep(sweep_dir, result, run_opts: dict, flat: dict) -> list[dict]:
    """A run directory per point (point_<i>/: config.yaml, eval.csv, metrics.csv, summary.json, curve.png),
    then sweep.csv, curves.png, returns.png and sweep.md (``reporting.sweep_report``). Returns the rows."""
    from omegaconf import OmegaConf

    from gedisc_jax.reporting.results import (CONFIG_FILE, CURVE_FILE, SUMMARY_FILE, RunWriter, eval_axis_label,
                                              plot_curve, summarize, write_summary)
    from gedisc_jax.host.runner import RunResult
    from gedisc_jax.reporting.sweep_report import point_row, write_sweep_report
    from gedisc_jax.host.sweep import point_label

    rows, point_dirs = [], []
    for i, (point, hp) in enumerate(zip(result.points, result.hps)):
        d = sweep_dir / f"point_{i}"
        d.mkdir(exist_ok=True)  # rewritten whole on resume (a write failed here the first time)
        OmegaConf.save(OmegaConf.create({**flat, **run_opts, **point}), d / CONFIG_FILE)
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
        write_summary(d / SUMMARY_FILE, summary)
        plot_curve(d / CURVE_FILE, result.eval_steps, result.eval_returns[i], point_label(point),
                   f"{result.cfg.env}: {point_label(point)}",
                   eval_axis_label(result.cfg.eval_episodes, result.cfg.eval_policy))
        rows.append(point_row(i, point, result.seeds, result.final_return[i], result.mean_return[i]))
        point_dirs.append(d)
    write_sweep_report(sweep_dir, result, rows, point_dirs, [point_label(p) for p in result.points])
    return rows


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


def sweep_into_directory(argv, grid, memory_gb, cfg, hp, run_opts, flat, sweep_dir, manifest,
                         stop: faults.StopSignals | None = None) -> list[dict]:
    """Train the grid × seeds (``host.sweep.sweep``) into a new sweep directory, or into ``sweep_dir`` (resumed:
    its ``manifest``, sweep.json's content), recording each finished group; print the closing table. Returns the
    rows of sweep.csv."""
    from gedisc_jax.host.sweep import SweepResume, sweep

    check_points(cfg, hp, grid)
    memory_bytes = None if memory_gb is None else int(memory_gb * 1024 ** 3)
    follows = flat.get("value_clip") is None and "value_clip" not in grid
    sweep_args = dict(seeds=run_opts["seeds"], seed=run_opts["seed"], chunks=run_opts["chunks"],
                      memory_bytes=memory_bytes, value_clip_follows_eps1=follows, stop=stop)
    if not join_processes(run_opts):  # another host of a distributed sweep: its share; process 0 writes
        resumed = SweepResume() if manifest is None else SweepResume(
            manifest["points_per_program"], {g: load_group(sweep_dir, g) for g in manifest["done"]})
        sweep(cfg, hp, grid, on_plan=None, resume=resumed, checked=True, **sweep_args)  # the groups process 0 trains, no more
        return []
    sweep_dir, manifest, save_manifest = open_sweep_dir(argv, grid, cfg, run_opts, flat, sweep_dir, manifest)
    resume_cmd = f"python -m experiments.sweep resume={sweep_dir}"
    done = {g: load_group(sweep_dir, g) for g in manifest["done"]}
    if done:
        print(sweep_resumed_line(done), flush=True)

    def on_group(g, r):
        save_group(sweep_dir, g, r)
        manifest["done"].append(g)
        save_manifest()

    try:
        resume = SweepResume(manifest["points_per_program"], done, on_group=on_group,
                             on_start=lambda plan: _record_plan(manifest, plan, save_manifest))
        result = sweep(cfg, hp, grid, on_chunk=progress_printer(cfg, run_opts["progress"]),
                       on_plan=lambda text: print(text, flush=True), resume=resume, checked=True, **sweep_args)
        rows = write_sweep(sweep_dir, result, run_opts, flat)
    except faults.Interrupted as e:
        raise faults.Interrupted(e.signum, e.iteration, None, interrupted_message(e, manifest, resume_cmd)) from None
    except OSError as e:
        e = e if isinstance(e, faults.WriteFailed) else faults.WriteFailed(getattr(e, "filename", None) or sweep_dir, e)
        raise faults.Fault(f"{e}; {len(manifest['done'])} finished group(s) are kept; free some space, then "
                           f"continue with: {resume_cmd}") from None
    from gedisc_jax.reporting.sweep_report import sweep_markdown

    print_sweep(sweep_markdown(result, rows), sweep_dir)
    return rows


def check_points(cfg, hp, grid) -> None:
    """Every point's config checked before anything compiles (a ``BadInput`` naming the first bad one)."""
    from gedisc_jax.config import ConfigError, validate
    from gedisc_jax.host.sweep import grid_points

    try:
        for p in grid_points(grid):
            validate(cfg, hp.replace(**p))
    except ConfigError as e:
        raise BadInput(str(e)) from None


def open_sweep_dir(argv, grid, cfg, run_opts: dict, flat: dict, sweep_dir, manifest):
    """(sweep directory, its manifest, the function that saves it): a new directory with config.yaml and
    sweep.json, or the resumed one; then the sweep's header and notes are printed."""
    from omegaconf import OmegaConf

    from gedisc_jax.host.sweep import grid_points
    from gedisc_jax.reporting.results import CONFIG_FILE, new_run_dir

    resuming = sweep_dir is not None
    if not resuming:
        try:
            sweep_dir = new_run_dir(run_opts["out"], f"sweep_{cfg.env}_{cfg.algo}")
        except OSError as e:
            raise BadInput(f"cannot create a sweep directory under out={run_opts['out']!r}: {e.strerror or e}")
        manifest = {"command": list(argv), "points_per_program": None, "done": []}

    def save_manifest():
        faults.atomic_write(sweep_dir / MANIFEST, json.dumps(manifest, indent=2) + "\n", site="sweep.json")

    try:
        if not resuming:
            faults.atomic_write(sweep_dir / CONFIG_FILE,
                                OmegaConf.to_yaml(OmegaConf.create({**flat, **run_opts, "grid": grid})))
            save_manifest()
    except faults.WriteFailed as e:
        raise faults.Fault(f"{e}; nothing was trained: free some space and start the sweep again") from None
    print(sweep_header(grid, len(grid_points(grid)), run_opts["seeds"], cfg, sweep_dir), flush=True)
    if (note := steps_note(cfg)) is not None:
        print(note, flush=True)
    return sweep_dir, manifest, save_manifest


def progress_printer(cfg, progress: bool):
    """``sweep``'s on_chunk: a line per trained chunk and per evaluation (nothing with ``progress=false``)."""
    def on_chunk(group, done_evals, steps, evals, metrics):
        if not progress:
            return
        if metrics:  # a chunk trained
            print(sweep_progress_line(group, done_evals * cfg.eval_every, cfg.env_steps), flush=True)
        for step, mean in zip(steps, evals.mean(axis=0)):  # evaluations as they are written
            print(sweep_eval_line(group, int(step), float(mean)), flush=True)

    return on_chunk


def interrupted_message(e, manifest: dict, resume_cmd: str) -> str:
    """The line an interrupted sweep prints: where it stopped, the groups kept and how to continue."""
    g = getattr(e, "group", None)
    total = manifest.get("groups") or "?"
    at = f"at iteration {e.iteration} of group {g + 1} of {total}" if g is not None and e.iteration else (
        f"before group {g + 1} of {total}" if g is not None else "")
    return (f"interrupted {at}; {len(manifest['done'])} finished group(s) kept (a group in flight starts again: "
            f"sweeps save no checkpoints within a group); continue with: {resume_cmd}")


def _record_plan(manifest: dict, plan, save_manifest) -> None:
    manifest["points_per_program"], manifest["groups"] = plan.points_per_program, plan.programs
    save_manifest()
