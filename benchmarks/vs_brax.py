"""GPU benchmark (issue 20): Brax's own PPO trainer against this project's PPO and GeDISC with ``preset=fast``.

    python benchmarks/vs_brax.py --env humanoid --rows brax ppo gedisc --deadline-s 540 --out $OUT/vs_brax
    python benchmarks/vs_brax.py --env humanoid --rows gedisc:num_batches=1 gedisc:num_batches=2 gedisc \\
        gedisc:num_batches=8 --target 8487 --out $OUT/reuse      # the reuse-at-scale table (M = 1, 2, 4, 8)

Every row runs in a fresh process, alone on the card: ``brax`` is ``brax.training.agents.ppo.train`` with the
MJX-tutorial recipe of shared/BENCHMARKS-ANCHORS.md (2,048 envs, unroll 10, batch 1,024 × 32 minibatches, 8
epochs, γ 0.97, reward scaling 0.1, entropy 1e-3, lr 3e-4, observation normalisation, 30M steps); ``ppo`` and
``gedisc`` are ``python -m experiments.run preset=fast algo=…`` (gedisc_jax/conf/preset/fast.yaml), and
``ALGO:key=value,key=value`` adds overrides. Evaluation protocol, the same for all rows: the stochastic policy,
128 episodes of up to 1,000 steps, every ≈ 1.64M env steps (Brax: ``num_evals`` = ours + 1, i.e. its
``deterministic_eval=False``, ``num_eval_envs=128``). Wall clocks start just before the trainer is called
(compile included, process start and imports not).

A row stops at the first evaluation that reaches the target (``--target``; default: the final return of the
``brax`` row of this call, else the anchor's 8,487 for humanoid) unless ``--full``. Per row: wall time and env
steps to first reach 50 / 90 / 100 % of the target, the final (or stopping) return, env steps/s between the
first and last evaluations (evaluations included, as Brax's late-phase figure), and compile time.
Writes ``<out>.jsonl`` (every evaluation of every row, then one summary line per row) and ``<out>.md``.
Not part of the test suite.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ANCHOR_TARGETS = {"humanoid": 8487.0}  # Brax PPO's final eval return at 30M steps, H100 (BENCHMARKS-ANCHORS.md)
FRACTIONS = (0.5, 0.9, 1.0)


def emit(path: Path, **row) -> None:
    print(json.dumps(row), flush=True)
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


# -- one row, in its own process ------------------------------------------------------------------------
def brax_row(env_name: str, steps: int, num_evals: int, out: Path, target: float | None, label: str) -> None:
    import jax
    import jax.numpy as jnp
    from brax import envs
    from brax.training.agents.ppo import train as ppo

    if not hasattr(jax, "device_put_replicated"):  # brax 0.14.2 calls it; removed in jax 0.11
        jax.device_put_replicated = lambda x, devices: jax.tree.map(
            lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices))), x)
    env = envs.get_environment(env_name, backend="mjx")
    t0 = time.perf_counter()

    def progress(step, metrics):
        ret = float(metrics.get("eval/episode_reward", float("nan")))
        emit(out, kind="eval", row=label, step=int(step), wall_s=round(time.perf_counter() - t0, 2), ret=ret)
        if target is not None and ret >= target:
            os._exit(0)

    ppo.train(environment=env, num_timesteps=steps, num_evals=num_evals, reward_scaling=0.1, episode_length=1000,
              normalize_observations=True, action_repeat=1, unroll_length=10, num_minibatches=32,
              num_updates_per_batch=8, discounting=0.97, learning_rate=3e-4, entropy_cost=1e-3,
              num_envs=2048, batch_size=1024, seed=1, progress_fn=progress)


def ours_row(env_name: str, algo: str, overrides: list[str], out: Path, target: float | None, label: str) -> None:
    sys.path.insert(0, str(ROOT))
    import experiments  # noqa: F401  (XLA flags before jax)
    from gedisc_jax.cli.arguments import resolve
    from gedisc_jax.host.runner import compiled_run, run

    cfg, hp, run_opts, _ = resolve(["preset=fast", f"algo={algo}", f"env={env_name}", *overrides])
    chunks = cfg.num_evals  # one eval period per chunk: each point is evaluated (eval_batch=1) as it is reached
    t0 = time.perf_counter()
    programs, _ = compiled_run(cfg, run_opts["seeds"], run_opts["seed"], chunks)  # cached for run() below
    emit(out, kind="compile", row=label, compile_s=round(programs.compile_s, 2),
         wall_s=round(time.perf_counter() - t0, 2), num_batches=cfg.num_batches)

    def on_chunk(done, eval_steps, eval_returns, metrics):
        if "n_act" in metrics:
            emit(out, kind="metrics", row=label, done=int(done), n_act_mean=float(metrics["n_act"].mean()))
        for step, ret in zip(eval_steps, eval_returns.mean(0)):
            emit(out, kind="eval", row=label, step=int(step), wall_s=round(time.perf_counter() - t0, 2),
                 ret=float(ret))
            if target is not None and ret >= target:
                os._exit(0)

    run(cfg, hp, seeds=run_opts["seeds"], seed=run_opts["seed"], chunks=chunks, on_chunk=on_chunk)


# -- the parent: rows one after another, then the table ---------------------------------------------------
def summarise(label: str, lines: list[dict], target: float) -> dict:
    evals = [l for l in lines if l["kind"] == "eval" and l["row"] == label]
    compile_ = next((l for l in lines if l["kind"] == "compile" and l["row"] == label), {})
    n_act = [l["n_act_mean"] for l in lines if l["kind"] == "metrics" and l["row"] == label]
    s = {"kind": "summary", "row": label, "target": target, "evals": len(evals),
         "compile_s": compile_.get("compile_s"), "n_act_mean": sum(n_act) / len(n_act) if n_act else None}
    if not evals:
        return s
    for frac in FRACTIONS:
        hit = next((e for e in evals if e["ret"] >= frac * target), None)
        s[f"wall_s_{int(frac * 100)}"] = hit["wall_s"] if hit else None
        s[f"steps_{int(frac * 100)}"] = hit["step"] if hit else None
    s["last_return"], s["last_step"], s["last_wall_s"] = evals[-1]["ret"], evals[-1]["step"], evals[-1]["wall_s"]
    s["first_eval_wall_s"] = evals[0]["wall_s"]
    if len(evals) >= 3:
        (a, b) = evals[1], evals[-1]
        s["sps_after_first_eval"] = round((b["step"] - a["step"]) / max(b["wall_s"] - a["wall_s"], 1e-9))
    return s


def table(summaries: list[dict], env_name: str, target: float) -> str:
    fmt = lambda v, f="{:,.0f}": "—" if v is None else f.format(v)
    head = (f"{env_name}, target {target:,.0f} (stochastic policy, 128 episodes)\n\n"
            "| row | wall s to 50 % / 90 % / 100 % | env steps to 100 % | last return (step) | env steps/s | "
            "compile s | n_act |\n|---|---|---|---|---|---|---|\n")
    rows = []
    for s in summaries:
        walls = " / ".join(fmt(s.get(f"wall_s_{p}")) for p in (50, 90, 100))
        last = f"{fmt(s.get('last_return'))} ({fmt(s.get('last_step'))})"
        rows.append(f"| {s['row']} | {walls} | {fmt(s.get('steps_100'))} | {last} | {fmt(s.get('sps_after_first_eval'))} "
                    f"| {fmt(s.get('compile_s'), '{:.1f}')} | {fmt(s.get('n_act_mean'), '{:.2f}')} |")
    return head + "\n".join(rows) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="humanoid")
    p.add_argument("--rows", nargs="+", default=["brax", "ppo", "gedisc"],
                   help="brax | ppo | gedisc, optionally ALGO:key=value,key=value")
    p.add_argument("--target", type=float, default=None, help="stop a row at this eval return (default: brax's final)")
    p.add_argument("--full", action="store_true", help="run every row to its end, not to the target")
    p.add_argument("--steps", type=int, default=30_000_000, help="Brax's num_timesteps")
    p.add_argument("--deadline-s", type=float, default=540.0, help="wall budget of all rows together")
    p.add_argument("--out", default="vs_brax")
    p.add_argument("--row", help=argparse.SUPPRESS)  # internal: run this one row here
    args = p.parse_args(argv)
    out = Path(args.out + ".jsonl")
    if args.row:
        algo, _, extra = args.row.partition(":")
        target = None if args.full else args.target
        if algo == "brax":
            sys.path.insert(0, str(ROOT))
            import experiments  # noqa: F401
            from gedisc_jax.cli.arguments import resolve

            cfg = resolve(["preset=fast", "algo=ppo", f"env={args.env}"])[0]
            brax_row(args.env, args.steps, cfg.num_evals + 1, out, target, args.row)
        else:
            overrides = [o for o in re.split(r",(?=\w+=)", extra) if o]  # a value may hold commas: hidden=[32,32]
            ours_row(args.env, algo, overrides, out, target, args.row)
        return 0

    out.parent.mkdir(parents=True, exist_ok=True)
    target = args.target
    t_start = time.perf_counter()
    for label in args.rows:
        algo = label.partition(":")[0]
        if algo not in ("brax", "ppo", "gedisc"):
            print(f"row {label!r} is not valid; choose brax, ppo or gedisc[:key=value,...]", file=sys.stderr)
            return 2
    for label in args.rows:
        left = args.deadline_s - (time.perf_counter() - t_start)
        if left < 30:
            emit(out, kind="skipped", row=label, reason=f"deadline: {left:.0f} s left")
            continue
        row_target = None if label == "brax" else (target or ANCHOR_TARGETS.get(args.env))
        cmd = [sys.executable, __file__, "--row", label, "--env", args.env, "--out", args.out,
               "--steps", str(args.steps)] + (["--full"] if args.full or row_target is None else
                                               ["--target", str(row_target)])
        try:
            res = subprocess.run(cmd, timeout=left, cwd=ROOT)
            if res.returncode:
                emit(out, kind="failed", row=label, returncode=res.returncode)
        except subprocess.TimeoutExpired:
            emit(out, kind="timeout", row=label, after_s=round(left))
        if label == "brax" and target is None:
            lines = [json.loads(l) for l in out.read_text().splitlines()]
            brax_evals = [l["ret"] for l in lines if l["kind"] == "eval" and l["row"] == "brax"]
            target = brax_evals[-1] if brax_evals else None
    lines = [json.loads(l) for l in out.read_text().splitlines()]
    target = target or ANCHOR_TARGETS.get(args.env, float("nan"))
    summaries = [summarise(label, lines, target) for label in args.rows]
    for s in summaries:
        emit(out, **s)
    Path(args.out + ".md").write_text(table(summaries, args.env, target))
    print(table(summaries, args.env, target))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
