"""Host-side cost of building a run's programs, before XLA compiles anything: the env's construction and
the tracing + lowering of the init, chunk and evaluate programs (the runner's own calls, one seed axis of
``--seeds``). Runs on any backend; the numbers are CPU time of the Python process (single-threaded).

    python benchmarks/build_time.py --env humanoid --seeds 5 --out build_time.json

Run it from another tree (e.g. an export of an older commit) to compare: it imports the package of the
tree it sits in."""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
t_start = time.perf_counter()
import experiments  # noqa: F401,E402  (sets the XLA:CPU flag before jax is imported)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from gedisc_jax import preset  # noqa: E402
from gedisc_jax.config import HYPERPARAM_KEYS, Hyperparams  # noqa: E402
from gedisc_jax.envs.registry import make_env  # noqa: E402
from gedisc_jax.core.train import Trainer  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="humanoid")
    p.add_argument("--algo", default="gedisc")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--blocks", type=int, default=4, help="eval blocks per chunk (the 1M run's: 4)")
    p.add_argument("--out", default="build_time.json")
    a = p.parse_args()
    row = {"date": time.strftime("%Y-%m-%d %H:%M"), "backend": jax.default_backend(), "python": platform.python_version(),
           "jax": jax.__version__, "tree": str(Path(__file__).resolve().parents[1]), "env": a.env, "algo": a.algo,
           "seeds": a.seeds, "imports_s": round(time.perf_counter() - t_start, 2)}
    cfg, _ = preset(a.algo, env=a.env)
    t = time.perf_counter()
    env = make_env(cfg.env, cfg.episode_length)
    row["make_env_s"] = round(time.perf_counter() - t, 2)
    trainer = Trainer(cfg, env)
    keys = jax.random.split(jax.random.PRNGKey(0), a.seeds)
    hp = Hyperparams(**{k: jax.ShapeDtypeStruct((), jnp.float32) for k in HYPERPARAM_KEYS})
    t = time.perf_counter()
    init = jax.jit(jax.vmap(trainer.init, in_axes=(0, None))).lower(keys, hp)
    row["trace_init_s"] = round(time.perf_counter() - t, 2)
    state = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), init.out_info)
    t = time.perf_counter()
    jax.jit(jax.vmap(lambda s, h: trainer.run_chunk(s, h, a.blocks), in_axes=(0, None))).lower(state, hp)
    row["trace_chunk_s"] = round(time.perf_counter() - t, 2)
    point = jax.eval_shape(jax.vmap(trainer.eval_point), state)
    points = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((x.shape[0], a.blocks) + x.shape[1:], x.dtype), point)
    t = time.perf_counter()
    jax.jit(jax.vmap(trainer.evaluate_points)).lower(points)
    row["trace_evaluate_s"] = round(time.perf_counter() - t, 2)
    row["total_s"] = round(time.perf_counter() - t_start, 2)
    print(json.dumps(row), flush=True)
    Path(a.out).write_text(json.dumps(row, indent=2) + "\n")


if __name__ == "__main__":
    main()
