"""Atari under the GPU backend: does ale-py's XLA FFI step run inside a GPU-jitted program, and what
does the project's host-call adapter (gedisc_jax.envs.atari) cost there?

    python benchmarks/atari_xla.py --games Breakout,Pong --num-envs 8,64 --steps 2000 --out atari.json

Rows (agent steps/s over all instances, compile excluded, best of 2 runs of --steps steps):
  python  ale-py AtariVectorEnv.step in a plain Python loop (same-step auto-reset; the ceiling)
  ffi     AtariVectorEnv.xla() step in jit(lax.scan) on the default backend (next-step auto-reset)
  host    gedisc_jax.envs.atari.AtariEnv.step (jax.pure_callback) in jit(lax.scan) on the default backend,
          random actions drawn on the device: what the training rollout pays per env step
An error in one row is recorded (type and first line) and the others still run. Not part of the suite.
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
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from gedisc_jax.envs.atari import AtariEnv, rom_name  # noqa: E402

ENGINE = dict(noop_max=30, frameskip=4, maxpool=True, stack_num=4, img_height=84, img_width=84, grayscale=True,
              repeat_action_probability=0.0, use_fire_reset=True)


def _best(fn, repeats: int = 2) -> tuple[float, float]:
    """(first call s, best later call s) of ``fn()``, each blocked until ready."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return first, best


def python_sps(game: str, n: int, steps: int) -> dict:
    from ale_py.vector_env import AtariVectorEnv

    env = AtariVectorEnv(rom_name(game), n, autoreset_mode="SameStep", **ENGINE)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, env.single_action_space.n, size=(steps, n))
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    s = time.perf_counter() - t0
    env.close()
    return {"sps": n * steps / s}


def scan_sps(step, state, n: int, n_actions: int, steps: int) -> dict:
    """Agent steps/s of ``step(state, actions) -> (state, reward)`` in jit(lax.scan) with random actions."""
    @jax.jit
    def rollout(state, key):
        def body(s, k):
            return step(s, jax.random.randint(k, (n,), 0, n_actions, dtype=jnp.int32))
        return jax.lax.scan(body, state, jax.random.split(key, steps))

    box = {"state": state}

    def once():
        box["state"], rewards = rollout(box["state"], jax.random.PRNGKey(1))
        return rewards

    first_s, best = _best(once)
    return {"sps": n * steps / best, "first_call_s": first_s, "state": box["state"]}


def ffi_sps(game: str, n: int, steps: int) -> dict:
    from ale_py.vector_env import AtariVectorEnv

    env = AtariVectorEnv(rom_name(game), n, autoreset_mode="NextStep", **ENGINE)
    handle, xla_reset, xla_step = env.xla()
    handle, _ = jax.jit(lambda h: xla_reset(h, seed=0))(handle)

    def step(h, a):
        h, (_, reward, *_) = xla_step(h, a)
        return h, reward.sum()

    row = scan_sps(step, handle, n, int(env.single_action_space.n), steps)
    row["handle_on"] = sorted({d.platform for d in row.pop("state").devices()})
    return row


def host_sps(game: str, n: int, steps: int) -> dict:
    env = AtariEnv(f"atari/{game}")

    def step(s, a):
        s, r = env.step(s, a)
        return s, r.reward.sum()

    row = scan_sps(step, jax.jit(lambda k: env.reset(k, n))(jax.random.PRNGKey(0)), n, env.action_size, steps)
    row.pop("state")
    return row


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--games", default="Breakout,Pong")
    p.add_argument("--num-envs", default="8,64")
    p.add_argument("--steps", type=int, default=2000, help="agent steps per instance per timed run")
    p.add_argument("--out", default="atari.json")
    a = p.parse_args()
    import ale_py

    info = {"date": time.strftime("%Y-%m-%d %H:%M"), "device": str(jax.devices()[0].device_kind),
            "backend": jax.default_backend(), "python": platform.python_version(),
            "versions": {"jax": jax.__version__, "ale_py": ale_py.__version__},
            "command": " ".join(sys.argv), "results": []}
    print(json.dumps({k: v for k, v in info.items() if k != "results"}), flush=True)
    for game in a.games.split(","):
        for n in map(int, a.num_envs.split(",")):
            for kind, fn in (("python", python_sps), ("ffi", ffi_sps), ("host", host_sps)):
                row = {"game": game, "num_envs": n, "kind": kind}
                try:
                    row.update(fn(game, n, a.steps))
                except Exception as e:  # noqa: BLE001  (the check records what fails and goes on)
                    row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"[:300]
                info["results"].append(row)
                print(json.dumps(row), flush=True)
                Path(a.out).write_text(json.dumps(info, indent=2))


if __name__ == "__main__":
    main()
