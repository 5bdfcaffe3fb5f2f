"""Cost of the host round trip: env steps/s of a host env (gymnasium through ``jax.pure_callback``)
inside compiled programs, against the same gymnasium vector env stepped in a plain Python loop; and the
speed-up of stepping the instances on every core (``host_vector=async``) over one core (``sync``).

    python benchmarks/host_env.py --envs gym/Hopper-v5:16,gym/Hopper-v5:64 --steps 1000 --out bench.json
    python benchmarks/host_env.py --envs gym/Hopper-v5:64 --modes sync,async --out bench.json

With ``--modes`` every row is measured once per mode (``sync``: one SyncVectorEnv in this process;
``async``: the worker pool, one process per usable core) and ``async_over_sync`` gives the ratios.

Rows, all with E × seeds instances and gymnasium's same-step autoreset:
- ``python``: ``SyncVectorEnv.step`` in a Python loop with precomputed random actions (the floor the
  host env cannot beat: it runs the same vector env);
- ``scan``: a compiled ``lax.scan`` of ``HostEnv.step`` under ``vmap`` over seeds, random actions
  drawn on the device (the adapter alone);
- ``rollout``: the pipeline's own ``collect_rollout`` (policy network, sampling, normaliser updates)
  under ``vmap`` over seeds, as the training programs run it.
and, for a MuJoCo task, the split of one instance's step on one core (``--physics``): microseconds of
MuJoCo's own stepping (``do_simulation``: ``mj_step`` × frame_skip, the C engine), of the unwrapped env's
step (that plus observation, reward and termination in Python) and of the ``gym.make`` env's step (plus its
wrappers), along one random-action trajectory with resets: the floor of any host path is the first.
"""
from __future__ import annotations

import argparse
import json
import platform
import time

import jax


def python_loop_sps(env_id: str, n: int, steps: int, seed: int = 0, mode: str = "sync") -> float:
    """Env steps/s of the host env's own vector env (``mode``: sync, or the async worker pool) stepped from
    Python with precomputed random actions (no JAX involved)."""
    import functools

    import gymnasium as gym
    import numpy as np

    from gedisc_jax.envs.gymnasium import _PoolVector, _SyncVector, _make_gym, usable_cores

    make = functools.partial(_make_gym, gym.spec(env_id), None)
    vec = _PoolVector(make, n, usable_cores()) if mode == "async" else _SyncVector(make, n)
    vec.reset(list(range(seed, seed + n)))
    probe = make()
    probe.action_space.seed(seed)
    actions = [np.stack([probe.action_space.sample() for _ in range(n)]) for _ in range(steps)]
    probe.close()
    t = time.perf_counter()
    for a in actions:
        vec.step(a)
    dt = time.perf_counter() - t
    vec.close()
    return n * steps / dt


def physics_split(env_id: str, steps: int, seed: int = 0, reps: int = 3) -> dict | None:
    """µs a step of one ``env_id`` instance on this core: MuJoCo's stepping alone, the unwrapped env's step,
    the ``gym.make`` env's step (random actions, reset when an episode ends). None for a non-MuJoCo env."""
    import gymnasium as gym

    env = gym.make(env_id)
    raw = env.unwrapped
    if not hasattr(raw, "do_simulation"):
        env.close()
        return None
    physics = [0.0]
    simulate = raw.do_simulation

    def timed_simulation(*a, **k):  # the engine's share of the same steps
        t0 = time.perf_counter()
        simulate(*a, **k)
        physics[0] += time.perf_counter() - t0

    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    out = {}
    for _ in range(reps):  # alternating passes over the same trajectory; the least of each (a shared machine)
        for name, stepper in (("gym_make", env), ("unwrapped", raw)):
            stepper.reset(seed=seed)
            raw.do_simulation = timed_simulation
            physics[0] = 0.0
            t = time.perf_counter()
            for a in actions:
                _, _, terminated, truncated, _ = stepper.step(a)
                if terminated or truncated:
                    stepper.reset()
            step_us, physics_us = 1e6 * (time.perf_counter() - t) / steps, 1e6 * physics[0] / steps
            raw.do_simulation = simulate
            if step_us < out.get(f"{name}_step_us", float("inf")):
                out.update({f"{name}_step_us": step_us, f"{name}_physics_us": physics_us,
                            f"{name}_physics_share": physics_us / step_us})
    env.close()
    return out


def _timed(fn, *args) -> float:
    """Seconds of one execution of a compiled ``fn`` (compiled and run once before)."""
    jax.block_until_ready(fn(*args))
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t


def scan_sps(env, num_envs: int, seeds: int, steps: int) -> float:
    """Env steps/s of ``HostEnv.step`` in a compiled scan, vmapped over seeds."""

    def one_seed(key):
        k_reset, k_act = jax.random.split(key)
        state = env.reset(k_reset, num_envs)

        def step(s, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            s, res = env.step(s, a)
            return s, res.reward.sum()

        return jax.lax.scan(step, state, jax.random.split(k_act, steps))[1].sum()

    fn = jax.jit(jax.vmap(one_seed))
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    return seeds * num_envs * steps / _timed(fn, keys)


def rollout_sps(env_name: str, num_envs: int, seeds: int, steps: int, mode: str = "auto") -> float:
    """Env steps/s of the pipeline's ``collect_rollout`` (policy, sampling, normaliser) on the host env."""
    from gedisc_jax.config import preset
    from gedisc_jax.core.rollout import collect_rollout
    from gedisc_jax.core.algorithms import make_train

    cfg, hp = preset("ppo", env=env_name, num_envs=num_envs, batch_size=num_envs * steps, total_steps=num_envs * steps,
                     eval_every=num_envs * steps, minibatches=1, host_vector=mode)
    trainer = make_train(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    states = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)))(keys, hp.as_arrays())

    def one_seed(state, key):
        out = collect_rollout(trainer.env, trainer.networks, state.params, state.env_state, state.normalizer, key,
                              steps, 0.99)
        return out[0], out[2].reward.sum()

    fn = jax.jit(jax.vmap(one_seed))
    jax.block_until_ready(fn(states, keys))  # compile; advances the host envs (the state is then stale)
    states = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)))(keys, hp.as_arrays())  # re-seed the host envs
    t = time.perf_counter()
    jax.block_until_ready(fn(states, keys))
    return seeds * num_envs * steps / (time.perf_counter() - t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", default="gym/Hopper-v5:16,gym/Hopper-v5:64",
                        help="comma-separated name:E (instances per seed)")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=500, help="steps per instance per timed call")
    parser.add_argument("--modes", default="sync", help="comma-separated host_vector modes: sync, async")
    parser.add_argument("--physics", action="store_true",
                        help="only the per-step split (MuJoCo's stepping / unwrapped env / gym.make) of each env")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()

    import gymnasium
    import mujoco

    from gedisc_jax.envs.gymnasium import HostEnv, gym_id, usable_cores

    rows = []
    modes = args.modes.split(",")
    if args.physics:
        for name in dict.fromkeys(spec.rsplit(":", 1)[0] for spec in args.envs.split(",")):
            split = physics_split(gym_id(name), args.steps)
            rows.append({"env": name, "steps": args.steps, **(split or {"physics": "not a MuJoCo env"})})
            print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in rows[-1].items()}), flush=True)
        modes = []
    for spec in args.envs.split(",") if modes else []:
        name, e = spec.rsplit(":", 1)
        num_envs = int(e)
        n = num_envs * args.seeds
        by_mode = {}
        for mode in modes:
            env = HostEnv(name, host_vector=mode)
            row = {"env": name, "mode": mode, "envs_per_seed": num_envs, "seeds": args.seeds, "instances": n,
                   "steps": args.steps,
                   "python_sps": python_loop_sps(gym_id(name), n, args.steps, mode=mode),
                   "scan_sps": scan_sps(env, num_envs, args.seeds, args.steps),
                   "rollout_sps": rollout_sps(name, num_envs, args.seeds, args.steps, mode)}
            row["scan_over_python"] = row["scan_sps"] / row["python_sps"]
            row["rollout_over_python"] = row["rollout_sps"] / row["python_sps"]
            by_mode[mode] = row
            rows.append(row)
            print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
        if "sync" in by_mode and "async" in by_mode:
            ratio = {k: by_mode["async"][k] / by_mode["sync"][k] for k in ("python_sps", "scan_sps", "rollout_sps")}
            by_mode["async"]["async_over_sync"] = ratio
            print(json.dumps({"env": name, "instances": n, "async_over_sync": {k: round(v, 3) for k, v in ratio.items()}}),
                  flush=True)
    meta = {"python": platform.python_version(), "jax": jax.__version__, "gymnasium": gymnasium.__version__,
            "mujoco": mujoco.__version__, "backend": jax.default_backend(), "devices": len(jax.devices()),
            "cpu": platform.processor() or platform.machine(), "usable_cores": usable_cores()}
    print(json.dumps(meta))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
