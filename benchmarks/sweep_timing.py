"""GPU benchmark (issue 6): a grid × seeds sweep as one compiled program vs its points one after another.

    python benchmarks/sweep_timing.py --env humanoid --eps1 0.2,0.4,0.8 --eps2 0.4,0.8 --seeds 5 \
        --total-steps 40960 --out sweep_timing.json

Three ways to train the same 6 points × 5 seeds at the paper preset:
  sweep       one program for all 30 runs (``gedisc_jax.host.sweep.sweep``): one compile, one vmap;
  sequential  the 6 points one after another in one process, 5 seeds each (``runner.run``): the first
              compiles, the other 5 reuse the programs (hyperparameters are traced arguments);
  processes   6 separate ``experiments.run`` invocations: estimated as 6 × (compile + execution) of
              one point, i.e. what a plain shell loop costs (each process compiles again).
Every point of the sweep uses the same seed keys as its sequential run, so the returns are compared too
(max |difference| of the eval curves). Not part of the test suite.

Scaling over devices (issue 7): the sweep shards its run axis over every local device, so the same
command on 1, 2, 4, 8 devices (``--no-sequential --returns-out R.npz`` each) and then

    python benchmarks/sweep_timing.py --scaling one.json two.json ...

prints wall time, env steps/s, speed-up and efficiency (speed-up ÷ device count) against the first
file, and whether each run's eval curve equals the first's bit for bit.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import experiments  # noqa: F401,E402  (sets the XLA:CPU flag before jax is imported)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from gedisc_jax import preset  # noqa: E402
from gedisc_jax.config import load_defaults  # noqa: E402
from gedisc_jax.envs.registry import make_env  # noqa: E402
from gedisc_jax.host.runner import run  # noqa: E402
from gedisc_jax.host.sweep import grid_points, sweep  # noqa: E402


def floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="humanoid")
    p.add_argument("--algo", default="gedisc")
    p.add_argument("--eps1", type=floats, default=[0.2, 0.4, 0.8])
    p.add_argument("--eps2", type=floats, default=[0.4, 0.8])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--total-steps", type=int, default=40960)
    p.add_argument("--eval-every", type=int, default=None, help="default: total steps (one evaluation at the end)")
    p.add_argument("--chunks", type=int, default=4)
    p.add_argument("--out", default=None)
    p.add_argument("--no-sequential", action="store_true", help="time the sweep program only")
    p.add_argument("--returns-out", default=None, help="save the sweep's eval returns [points, seeds, n] (.npz)")
    p.add_argument("--scaling", nargs="+", metavar="JSON", help="compare earlier --out files; trains nothing")
    a = p.parse_args()
    if a.scaling:
        return scaling(a.scaling)
    eval_every = a.eval_every or a.total_steps
    cfg, hp = preset(a.algo, env=a.env, total_steps=a.total_steps, eval_every=eval_every)
    grid = {"eps1": a.eps1, "eps2": a.eps2}
    points = grid_points(grid)
    print(f"{a.env} {a.algo}: {len(points)} points x {a.seeds} seeds, {cfg.env_steps} env steps per run, "
          f"backend {jax.default_backend()} ({jax.devices()[0].device_kind})", flush=True)

    # as experiments.sweep: where the preset's value clip follows ε₁ (GeDISC), each point's does
    follows = load_defaults(a.algo, a.env).get("value_clip") is None
    # The process's one-time costs (the first env construction: imports, device start-up and the
    # op-by-op compiles of the physics model; 41 s of a first humanoid make_env on the CPU, 1.2 s the
    # second time) come before both timed modes, which would otherwise charge them to the first.
    t0 = time.perf_counter()
    make_env(cfg.env, cfg.episode_length)
    warmup_s = time.perf_counter() - t0
    print(f"process warm-up (first env construction): {warmup_s:.1f} s, not timed below", flush=True)
    t0 = time.perf_counter()
    sw = sweep(cfg, hp, grid, seeds=a.seeds, chunks=a.chunks, value_clip_follows_eps1=follows)
    sweep_wall = time.perf_counter() - t0
    print(f"sweep: wall {sweep_wall:.1f} s (compile {sw.compile_s:.1f} s, execution {sw.train_s:.1f} s)", flush=True)
    runs_steps = len(points) * a.seeds * cfg.env_steps
    result = {
        "env": a.env, "algo": a.algo, "grid": grid, "seeds": a.seeds, "env_steps_per_run": cfg.env_steps,
        "eval_every": eval_every, "devices": jax.device_count(), "process_warmup_s": warmup_s,
        "sweep": {"plan": sw.plan.describe(), "wall_s": sweep_wall, "compile_s": sw.compile_s,
                  "execution_s": sw.train_s, "sps": runs_steps / sw.train_s},
        "device": jax.devices()[0].device_kind, "jax": jax.__version__, "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d"),
    }
    if a.returns_out:
        np.savez(a.returns_out, eval_returns=sw.eval_returns)
        result["returns_file"] = str(Path(a.returns_out).resolve())
    if not a.no_sequential:
        result.update(sequential_points(cfg, sw, sweep_wall, a))
    print(json.dumps(result, indent=2), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(result, indent=2))


def sequential_points(cfg, sw, sweep_wall: float, a) -> dict:
    """The sweep's points (its own hyperparameter sets) one after another in this process: one compile,
    then cached programs."""
    seq, t0 = [], time.perf_counter()
    for point, point_hp in zip(sw.points, sw.hps):
        r = run(cfg, point_hp, seeds=a.seeds, chunks=a.chunks)
        seq.append(r)
        print(f"  {point}: wall {r.wall_s:.1f} s (compile {r.compile_s:.1f} s, execution {r.train_s:.1f} s)",
              flush=True)
    seq_wall = time.perf_counter() - t0
    seq_exec = sum(r.train_s for r in seq)
    processes_wall = len(seq) * (seq[0].compile_s + seq_exec / len(seq))
    diff = max(float(np.abs(sw.eval_returns[i] - r.eval_returns).max()) for i, r in enumerate(seq))
    return {
        "sequential": {"wall_s": seq_wall, "compile_s": seq[0].compile_s, "execution_s": seq_exec,
                       "sps": len(seq) * a.seeds * cfg.env_steps / seq_exec},
        "processes_estimate": {"wall_s": processes_wall},
        "ratio_wall_sequential_over_sweep": seq_wall / sweep_wall,
        "ratio_wall_processes_over_sweep": processes_wall / sweep_wall,
        "ratio_execution_sequential_over_sweep": seq_exec / sw.train_s,
        "max_abs_eval_difference_sweep_vs_sequential": diff,
    }


def _returns_path(run: dict, json_file: str) -> Path:
    """The run's --returns-out file: where it was written, else next to its JSON (results moved together)."""
    path = Path(run["returns_file"])
    return path if path.exists() else Path(json_file).parent / path.name


def scaling(files: list[str]) -> None:
    """Speed-up and efficiency of each sweep against the first, and bit-for-bit agreement of the curves."""
    runs = [json.loads(Path(f).read_text()) for f in files]
    for r, f in zip(runs, files):
        if "returns_file" in r:
            r["returns_file"] = _returns_path(r, f)
    base = runs[0]
    base_returns = np.load(base["returns_file"])["eval_returns"] if "returns_file" in base else None
    print("| devices | wall s | compile s | execution s | env steps/s | speed-up | efficiency | curves vs first |")
    print("|---|---|---|---|---|---|---|---|")
    for r in runs:
        speedup = base["sweep"]["execution_s"] / r["sweep"]["execution_s"]
        same = "n/a"
        if base_returns is not None and "returns_file" in r:
            other = np.load(r["returns_file"])["eval_returns"]
            d = float(np.abs(other - base_returns).max())
            same = "bit-identical" if np.array_equal(other, base_returns) else f"max abs diff {d:.3g}"
        s = r["sweep"]
        print(f"| {r['devices']} | {s['wall_s']:.1f} | {s['compile_s']:.1f} | {s['execution_s']:.1f} | "
              f"{s['sps']:,.0f} | {speedup:.2f} | {speedup * base['devices'] / r['devices']:.2f} | {same} |")


if __name__ == "__main__":
    main()
