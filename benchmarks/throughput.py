"""GPU benchmark: raw physics SPS vs trainer SPS at the same env count, compile time, and 5 seeds vs 1.

    python benchmarks/throughput.py --envs humanoid,ant --num-envs 64 --steps 131072 --out bench.json

Raw physics = jit(lax.scan(vmap(brax env.step))) with uniform random actions in [-1, 1], as in
shared/BENCHMARKS-ANCHORS.md. Trainer SPS = env steps trained ÷ execution time of the compiled run
(rollouts, updates and the in-program evaluations; compile excluded). Not part of the test suite.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import experiments  # noqa: F401,E402  (sets the XLA:CPU flag before jax is imported)
import jax  # noqa: E402
import yaml  # noqa: E402

from gedisc_jax import preset  # noqa: E402
from gedisc_jax.envs.registry import make_env  # noqa: E402
from gedisc_jax.host.runner import run  # noqa: E402


def raw_physics_sps(env_name: str, num_envs: int, steps: int = 200, repeats: int = 3) -> dict:
    brax_env = make_env(env_name)._env
    reset = jax.jit(jax.vmap(brax_env.reset))
    state = reset(jax.random.split(jax.random.PRNGKey(0), num_envs))

    @jax.jit
    def rollout(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (num_envs, brax_env.action_size), minval=-1.0, maxval=1.0)
            return jax.vmap(brax_env.step)(s, a), ()
        s, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return s

    t0 = time.perf_counter()
    jax.block_until_ready(rollout(state, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(rollout(state, jax.random.PRNGKey(2 + r)))
        best = min(best, time.perf_counter() - t0)
    return {"num_envs": num_envs, "sps": num_envs * steps / best, "compile_s": compile_s}


def trainer_sps(env_name: str, algo: str, num_envs: int, total_steps: int, seeds: int, eval_every: int,
                overrides: dict | None = None) -> dict:
    """One run at the paper preset (plus ``overrides``, e.g. atari_engine=ffi); eval_every = total_steps leaves
    a single evaluation at the end, which isolates the training loop from the (latency-bound, up to 1000
    sequential steps) evaluations."""
    cfg, hp = preset(algo, env=env_name, num_envs=num_envs, total_steps=total_steps, eval_every=eval_every,
                     **(overrides or {}))
    r = run(cfg, hp, seeds=seeds, chunks=4)
    rows = r.metrics.get("minibatch_rows")  # the update's static width (rows per gradient step), newer code only
    return {"algo": algo, "seeds": seeds, "num_envs": num_envs, "env_steps": cfg.env_steps, "eval_every": eval_every,
            **({"overrides": overrides} if overrides else {}),
            **({"minibatch_rows_mean": float(rows.mean()), "n_act_mean": float(r.metrics["n_act"].mean())}
               if rows is not None else {}),
            "sps": r.sps, "train_s": r.train_s, "compile_s": r.compile_s, "wall_s": r.wall_s,
            "compile_by_program": {k: round(v, 1) for k, v in r.compile_times.items()},
            "final_eval_mean": float(r.eval_returns[:, -1].mean())}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--raw", default="humanoid:64,humanoid:320,ant:64,ant:320", help="env:num_envs,...")
    p.add_argument("--trainers", default="humanoid:gedisc:1,humanoid:ppo:1,ant:gedisc:1,ant:ppo:1,humanoid:gedisc:5",
                   help="env:algo:seeds[:noeval][:envs=E][:key=value...],... (paper preset, --num-envs envs "
                        "unless envs=E; noeval: one evaluation at the end; other key=value: config overrides), "
                        "e.g. atari/Pong:ppo:1:noeval:envs=8:atari_engine=ffi")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=131072, help="env steps per seed per trainer measurement")
    p.add_argument("--out", default="bench.json")
    a = p.parse_args()
    import brax
    import flax
    import mujoco
    import optax

    info = {"date": time.strftime("%Y-%m-%d %H:%M"), "device": str(jax.devices()[0].device_kind),
            "backend": jax.default_backend(), "python": platform.python_version(),
            "versions": {"jax": jax.__version__, "flax": flax.__version__, "optax": optax.__version__,
                         "brax": brax.__version__, "mujoco": mujoco.__version__},
            "command": " ".join(sys.argv), "xla_flags": os.environ.get("XLA_FLAGS", ""), "results": []}
    print(json.dumps({k: v for k, v in info.items() if k != "results"}), flush=True)

    def emit(row):
        info["results"].append(row)
        print(json.dumps(row), flush=True)
        Path(a.out).write_text(json.dumps(info, indent=2))

    for item in filter(None, a.raw.split(",")):
        env_name, n = item.split(":")
        emit({"kind": "raw", "env": env_name, **raw_physics_sps(env_name, int(n))})
    for item in filter(None, a.trainers.split(",")):
        env_name, algo, seeds, *flags = item.split(":")
        eval_every = a.steps if "noeval" in flags else 4096
        num_envs = next((int(f.removeprefix("envs=")) for f in flags if f.startswith("envs=")), a.num_envs)
        overrides = {k: yaml.safe_load(v) for k, v in (f.split("=", 1) for f in flags
                                                        if "=" in f and not f.startswith("envs="))}
        emit({"kind": "trainer", "env": env_name,
              **trainer_sps(env_name, algo, num_envs, a.steps, int(seeds), eval_every, overrides)})


if __name__ == "__main__":
    main()
