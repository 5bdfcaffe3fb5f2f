"""GPU benchmark (issue 6): a grid × seeds sweep as one compiled program vs its points one after another.

    python benchmarks/sweep_timing.py --env humanoid --eps1 0.2,0.4,0.8 --eps2 0.4,0.8 --seeds 5 \
        --total-steps 40960 --out sweep_timing.json

Three ways to train the same 6 points × 5 seeds at the paper preset:
  sweep       one program for all 30 runs (``gedisc_jax.sweep.sweep``): one compile, one vmap;
  sequential  the 6 points one after another in one process, 5 seeds each (``runner.run``): the first
              compiles, the other 5 reuse the programs (hyperparameters are traced arguments);
  processes   6 separate ``experiments.run`` invocations: estimated as 6 × (compile + execution) of
              one point, i.e. what a plain shell loop costs (each process compiles again).
Every point of the sweep uses the same seed keys as its sequential run, so the returns are compared too
(max |difference| of the eval curves). Not part of the test suite.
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
from gedisc_jax.runner import run  # noqa: E402
from gedisc_jax.sweep import grid_points, sweep  # noqa: E402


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
    a = p.parse_args()
    eval_every = a.eval_every or a.total_steps
    cfg, hp = preset(a.algo, env=a.env, total_steps=a.total_steps, eval_every=eval_every)
    grid = {"eps1": a.eps1, "eps2": a.eps2}
    points = grid_points(grid)
    print(f"{a.env} {a.algo}: {len(points)} points x {a.seeds} seeds, {cfg.env_steps} env steps per run, "
          f"backend {jax.default_backend()} ({jax.devices()[0].device_kind})", flush=True)

    t0 = time.perf_counter()
    sw = sweep(cfg, hp, grid, seeds=a.seeds, chunks=a.chunks)
    sweep_wall = time.perf_counter() - t0
    print(f"sweep: wall {sweep_wall:.1f} s (compile {sw.compile_s:.1f} s, execution {sw.train_s:.1f} s)", flush=True)

    seq, t0 = [], time.perf_counter()
    for point in points:
        r = run(cfg, hp.replace(**point), seeds=a.seeds, chunks=a.chunks)
        seq.append(r)
        print(f"  {point}: wall {r.wall_s:.1f} s (compile {r.compile_s:.1f} s, execution {r.train_s:.1f} s)",
              flush=True)
    seq_wall = time.perf_counter() - t0
    first = seq[0]
    processes_wall = len(points) * (first.compile_s + float(np.mean([r.train_s for r in seq])))
    diff = max(float(np.abs(sw.eval_returns[i] - r.eval_returns).max()) for i, r in enumerate(seq))
    runs_steps = len(points) * a.seeds * cfg.env_steps
    result = {
        "env": a.env, "algo": a.algo, "grid": grid, "seeds": a.seeds, "env_steps_per_run": cfg.env_steps,
        "eval_every": eval_every, "sweep": {"plan": sw.plan.describe(), "wall_s": sweep_wall, "compile_s": sw.compile_s,
                                            "execution_s": sw.train_s,
                                            "sps": runs_steps / max(sw.train_s, 1e-9)},
        "sequential": {"wall_s": seq_wall, "compile_s": first.compile_s, "execution_s": sum(r.train_s for r in seq),
                       "sps": runs_steps / max(sum(r.train_s for r in seq), 1e-9)},
        "processes_estimate": {"wall_s": processes_wall},
        "ratio_wall_sequential_over_sweep": seq_wall / sweep_wall,
        "ratio_wall_processes_over_sweep": processes_wall / sweep_wall,
        "ratio_execution_sequential_over_sweep": sum(r.train_s for r in seq) / max(sw.train_s, 1e-9),
        "max_abs_eval_difference_sweep_vs_sequential": diff,
        "device": jax.devices()[0].device_kind, "jax": jax.__version__, "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d"),
    }
    print(json.dumps(result, indent=2), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
