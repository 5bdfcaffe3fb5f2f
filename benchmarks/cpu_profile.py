"""Where one steady-state iteration's time goes on the CPU: env stepping (the rollout), the pre-update pass
over the stored batches, the epochs of minibatch steps, and one evaluation, each a separately compiled
program over the run's seeds (vmapped), timed after a warm-up call (median of --reps).

    python benchmarks/cpu_profile.py --env gym/Hopper-v5 --seeds 5 --stored 33 --out bench_cpu_profile.json
    python benchmarks/cpu_profile.py --algos gedisc --widths-ab even:8     # also minibatch_spacing=even, 8 buckets

``--stored`` sets how many of the M slots hold a batch (n_act late in a 1M GeDISC run on Hopper-v5 is ≈ 33 of
M = 64; metrics.csv's n_act); every stored batch is a copy of one rollout, so the batch filter keeps them all
and the epochs see ``stored`` × N rows, as at that point of a run. The epochs are vmapped over the seeds with
the runner's axis name, so that (as in training) one minibatch width serves every seed and the width's
``lax.switch`` runs one branch (vmapped without it the switch is batched and runs every width). The evaluation
is timed with the initial (random) policy, whose Hopper episodes are short; a trained policy's reach the
1,000-step limit, so the evaluation line also reports its cost per evaluated env step, scaled to 1,000-step
episodes. Prints one JSON line per algorithm; nothing here changes training."""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2 "
                                   "--xla_cpu_enable_concurrency_optimized_scheduler=false")


def _timed(fn, *args, reps: int):
    import jax

    jax.block_until_ready(fn(*args))  # compile and warm up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def compare_widths(epochs_a, epochs_b, state, pre, reps: int, steps: int) -> dict:
    """The epochs at two width settings on the same samples, their calls alternating (a shared machine's load
    moves both alike): median seconds of each, ms per gradient step, and how far the trained parameters and the
    logged means of b lie from a's (largest absolute difference; relative, over entries ≥ 1e-3 in size)."""
    import jax
    import numpy as np

    out_a, out_b = jax.block_until_ready(epochs_a(state, pre)), jax.block_until_ready(epochs_b(state, pre))
    times = {"a": [], "b": []}
    for _ in range(reps):
        for name, fn in (("a", epochs_a), ("b", epochs_b)):
            t = time.perf_counter()
            jax.block_until_ready(fn(state, pre))
            times[name].append(time.perf_counter() - t)
    a = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(out_a[0])])
    b = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(out_b[0])])
    keys = [k for k in out_a[2] if k != "minibatch_rows"]
    ma, mb = (np.asarray([np.asarray(o[2][k]) for k in keys], np.float64) for o in (out_a, out_b))
    big = np.abs(a) >= 1e-3
    return {"ab_epochs_s": statistics.median(times["a"]), "ab_epochs_s_other": statistics.median(times["b"]),
            "ab_ms_per_gradient_step": 1e3 * statistics.median(times["a"]) / steps,
            "ab_ms_per_gradient_step_other": 1e3 * statistics.median(times["b"]) / steps,
            "ab_minibatch_rows": int(np.asarray(out_a[2]["minibatch_rows"]).max()),
            "ab_minibatch_rows_other": int(np.asarray(out_b[2]["minibatch_rows"]).max()),
            "ab_params_max_abs_diff": float(np.max(np.abs(a - b))),
            "ab_params_max_rel_diff": float(np.max(np.abs(a - b)[big] / np.abs(a[big]))),
            "ab_params_differing": float(np.mean(a != b)),
            "ab_metrics_max_rel_diff": float(np.max(np.abs(ma - mb) / np.maximum(np.abs(ma), 1e-12)))}


def profile(env: str, algo: str, seeds: int, stored: int, reps: int, overrides: list[str],
            widths_ab: str | None = None) -> dict:
    import jax
    import jax.numpy as jnp

    from gedisc_jax.config import RUN_KEYS, compose, split_config
    from gedisc_jax.core.algorithms import make_train
    from gedisc_jax.core.buffer import add_batch
    from gedisc_jax.core.rollout import collect_rollout
    from gedisc_jax.core.update import StepCoefficients, minibatch_widths, run_epochs
    from gedisc_jax.host.runner import RUN_AXIS

    flat = compose([f"env={env}", f"algo={algo}", *overrides])
    for k in RUN_KEYS:
        flat.pop(k, None)
    cfg, hp = split_config(flat)
    trainer = make_train(cfg, run_axis=RUN_AXIS)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    state = jax.jit(jax.vmap(lambda k: trainer.init(k, hp)))(keys)
    m = cfg.num_batches
    fill = min(stored, m)

    def rollout(state):
        k = jax.random.fold_in(state.key, 1)
        return collect_rollout(trainer.env, trainer.networks, state.params, state.env_state, state.normalizer, k,
                               cfg.num_steps, hp.gamma)

    roll = jax.jit(jax.vmap(rollout))
    env_state, normalizer, batch, _ = roll(state)

    def filled(state, batch):
        buffer = state.buffer
        for _ in range(fill):
            buffer = add_batch(buffer, batch)
        return buffer

    buffer = jax.jit(jax.vmap(filled))(state, batch)
    pre_fn = jax.jit(jax.vmap(lambda s, n, b: trainer.pre_update(s.params, n, b, hp)))
    pre = pre_fn(state, normalizer, buffer)

    def epochs_program(cfg):
        def epochs(state, pre):
            lr, critic_lr = trainer._learning_rates(state, hp, state.iteration + 1)
            return run_epochs(jax.random.fold_in(state.key, 2), state.params, state.opt_state, pre.samples,
                              pre.included, trainer.networks, StepCoefficients(hp, state.alpha, lr, critic_lr), cfg,
                              RUN_AXIS, trainer.parts)

        return jax.jit(jax.vmap(epochs, axis_name=RUN_AXIS))

    epochs_fn = epochs_program(cfg)
    eval_fn = jax.jit(jax.vmap(trainer.evaluate))
    width = min(w for w in minibatch_widths(m, cfg.minibatch_buckets, spacing=cfg.minibatch_spacing) if w >= fill)
    out = {"env": env, "algo": algo, "seeds": seeds, "num_batches": m, "stored": fill,
           "included": float(jnp.mean(jnp.sum(pre.included, axis=-1))),
           "rows_per_epoch": int(fill * cfg.batch_size), "epochs": cfg.epochs, "minibatches": cfg.minibatches,
           "minibatch_rows": width * (cfg.batch_size // cfg.minibatches)}
    # host instances step once per tick: each timed rollout continues from the envs the previous one left
    times, s = [], state.replace(env_state=env_state, normalizer=normalizer)
    for _ in range(reps + 1):
        t = time.perf_counter()
        env_state, normalizer, _, _ = jax.block_until_ready(roll(s))
        times.append(time.perf_counter() - t)
        s = s.replace(env_state=env_state, normalizer=normalizer)
    out["rollout_s"] = statistics.median(times[1:])
    out["pre_update_s"] = _timed(pre_fn, state, normalizer, buffer, reps=reps)
    out["epochs_s"] = _timed(epochs_fn, state, pre, reps=reps)
    out["ms_per_gradient_step"] = 1e3 * out["epochs_s"] / (cfg.epochs * cfg.minibatches)
    if widths_ab:
        spacing, buckets = widths_ab.split(":")
        other = dataclasses.replace(cfg, minibatch_spacing=spacing, minibatch_buckets=int(buckets))
        out.update(compare_widths(epochs_fn, epochs_program(other), state, pre, reps, cfg.epochs * cfg.minibatches))
    out["eval_s_initial_policy"] = _timed(eval_fn, state, reps=max(1, reps // 2))
    iteration = out["rollout_s"] + out["pre_update_s"] + out["epochs_s"]
    out["iteration_s"] = iteration
    out["env_steps_per_s"] = seeds * cfg.batch_size / iteration
    for k in ("rollout", "pre_update", "epochs"):
        out[f"{k}_share"] = round(out[f"{k}_s"] / iteration, 3)
    # an evaluation every eval_every steps: its share at 1,000-step episodes, from the rollout's cost per step
    per_env_step = out["rollout_s"] / (cfg.num_steps * cfg.num_envs)
    eval_1000 = 1000 * per_env_step * cfg.eval_episodes  # eval episodes run side by side: ≈ 1,000 sequential steps
    out["eval_s_at_1000_step_episodes_estimate"] = 1000 * out["rollout_s"] / cfg.num_steps * (
        cfg.eval_episodes / cfg.num_envs) if cfg.eval_episodes < cfg.num_envs else eval_1000
    iters_per_eval = cfg.eval_every // cfg.batch_size
    out["eval_share_estimate"] = round(out["eval_s_at_1000_step_episodes_estimate"] / (
        iters_per_eval * iteration + out["eval_s_at_1000_step_episodes_estimate"]), 3)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="gym/Hopper-v5")
    ap.add_argument("--algos", default="gedisc,ppo")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--stored", type=int, default=33, help="batches in the buffer (n_act); PPO keeps 1")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--widths-ab", default=None, metavar="SPACING:BUCKETS",
                    help="also the epochs at these minibatch widths (e.g. even:8), calls alternating with the "
                         "config's, and how far their trained parameters lie apart")
    ap.add_argument("--out", default=None)
    ap.add_argument("overrides", nargs="*", help="key=value config overrides for every algorithm")
    args = ap.parse_args()
    rows = []
    for algo in args.algos.split(","):
        record_row(rows, profile(args.env, algo, args.seeds, args.stored, args.reps, args.overrides, args.widths_ab),
                   args.out)


def record_row(rows: list, row: dict, out: str | None, hidden: tuple = ()) -> None:
    """Print ``row`` as one JSON line (floats to 4 decimals, ``hidden`` keys left out), append it to ``rows`` and
    rewrite ``out`` with all rows so far (a benchmark cut short keeps what it measured)."""
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items() if k not in hidden}),
          flush=True)
    rows.append(row)
    if out:
        with open(out, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
