"""What evaluation costs late in a run, measured at its trained policy: the run's own programs (its config.yaml,
seeds and chunks, built by ``runner.compiled_run``), its checkpoint restored as a resume restores it, then, in
one process and alternating (a shared machine's load moves all three alike), median of --reps after a warm-up:

  (a) one training chunk (``CompiledRun.chunk``) continuing from the restored state,
  (b) the evaluate call of that chunk's eval points, as the runner makes it (``CompiledRun.evaluate``),
  (c) the same evaluate call at the step-0 points (``CompiledRun.init``'s: the initial policy).

    python benchmarks/eval_share.py RUN_DIR [RUN_DIR ...] --reps 3 --out eval_share.json

Host envs (gym/): the evaluated episodes' lengths and returns are read off the eval instances as they step
(each instance's first episode after the call's reset is the one evaluated; the vmapped ``while_loop`` steps
every instance until the longest ends, so the call's length in host steps is that longest episode). Their mean
returns are checked against the evaluate call's. The checkpoint is copied to a temporary directory before it is
restored, so the run directory is only read.

Whole-run estimate: each of the run's evaluate calls (step 0, then one per chunk) costs about T(L) = T0 + (T1 -
T0)·(L - L0)/(L1 - L0), the straight line through (c) and (b) in the call's longest episode L. eval.csv holds
mean returns, not lengths, so L of a call is estimated from its largest mean return R (over seeds and points)
as min(limit, R / r), from two values of r: 1, Hopper's healthy reward ("upper": a policy that moves forward
earns more a step, so this bounds L from above, to within the few per cent by which a policy that falls earns
less: the initial one earns 0.95), and the late policy's measured return a step ("lower", as long as earlier
policies earn less a step). Every chunk's training is priced at (a), the late chunk (for GeDISC, whose epochs
grow with the stored batches, that overstates early training, so its shares are then lower bounds). Prints one
JSON line per timed repetition (rep 0: the warm-up) and one per run."""
from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path


def _xla_flags(argv: list[str]) -> None:
    """Before jax is imported: experiments/__init__.py's scheduler flag, and --devices host devices (the
    campaign's runs had XLA_FLAGS=--xla_force_host_platform_device_count=2: 5 seeds padded to 6 runs, the
    shape of their checkpoints)."""
    devices = next((a.partition("=")[2] for a in argv if a.startswith("--devices=")), "2")
    for flag in (f"--xla_force_host_platform_device_count={devices}",
                 "--xla_cpu_enable_concurrency_optimized_scheduler=false"):
        if flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()


_xla_flags(sys.argv)

import numpy as np  # noqa: E402

from cpu_profile import record_row  # noqa: E402  (benchmarks/ is on sys.path when run as a script)


class EvalEpisodes:
    """Each eval (non-strict) host set's instances since its last reset: steps taken by the set (the call's
    length), and every instance's first episode: its length and raw return. Wraps ``HostSet.reset``/``step``
    (reads their results, changes nothing)."""

    def __init__(self):
        from gedisc_jax.envs import gymnasium as gym_env

        self.sets: dict[int, dict] = {}
        reset, step = gym_env.HostSet.reset, gym_env.HostSet.step
        log = self.sets

        def logged_reset(hs, key_data):
            obs = reset(hs, key_data)
            if not hs.strict:
                log[id(hs)] = {"calls": 0, "alive": np.ones(hs.n, bool), "length": np.zeros(hs.n, np.int64),
                               "ret": np.zeros(hs.n, np.float64)}
            return obs

        def logged_step(hs, ticks, actions):
            out = step(hs, ticks, actions)
            if not hs.strict and id(hs) in log:
                e = log[id(hs)]
                reward, term, trunc = (np.asarray(x) for x in out[2:5])
                e["calls"] += 1
                e["length"] += e["alive"]
                e["ret"] += np.where(e["alive"], reward, 0.0)
                e["alive"] &= ~(term | trunc)
            return out

        gym_env.HostSet.reset, gym_env.HostSet.step = logged_reset, logged_step

    def clear(self):
        self.sets.clear()

    def read(self) -> dict:
        """The one eval set reset since ``clear``: its steps, first episodes' lengths and returns [n]."""
        (e,) = self.sets.values()
        return {"host_steps": e["calls"], "lengths": e["length"].copy(), "returns": e["ret"].copy()}


def load_run(run_dir: Path):
    """(cfg, hp, run options) of a run directory's config.yaml, as a resume reads it (a run key added since:
    its default), validated."""
    from omegaconf import OmegaConf

    from gedisc_jax import config
    from gedisc_jax.cli.arguments import split_run

    flat = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"), resolve=True)
    defaults = OmegaConf.to_container(OmegaConf.load(config.CONF_DIR / "config.yaml"))
    for k in config.RUN_KEYS:
        flat.setdefault(k, defaults[k])
    cfg, hp, run_opts, _ = split_run(flat)
    return cfg, hp, run_opts


def restore_copy(run_dir: Path, step: int | None, compiled):
    """The checkpoint ``step`` (None: the older of the kept ones, so that the warm-up chunk is the run's next
    chunk) restored from a copy in a temporary directory, its host envs reset as a resume does. (step, state)."""
    from gedisc_jax.host.checkpoint import CHECKPOINT_DIR, Checkpoints

    saved = sorted(int(p.name) for p in (run_dir / CHECKPOINT_DIR).iterdir() if p.name.isdigit())
    step = saved[0] if step is None else step
    tmp = Path(tempfile.mkdtemp(prefix="eval_share_"))
    try:
        shutil.copytree(run_dir / CHECKPOINT_DIR / str(step), tmp / CHECKPOINT_DIR / str(step))
        per_chunk = compiled.blocks * compiled.trainer.cfg.iters_per_eval
        checkpoints = Checkpoints(tmp, 0, per_chunk, keep=len(saved) + 1)
        _, state, _, _ = checkpoints.restore(compiled.state_shape, chunk=step)
        checkpoints.close()
        if compiled.host_stepped:
            state = compiled.fresh_envs(state)
        return step, state
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def episodes_of(log: EvalEpisodes, runs: int, padded: int, points: int, returns) -> dict:
    """The call's episodes (instances ordered padded run, point, episode; the padding rows dropped) and how far
    their mean returns lie from the evaluate call's."""
    got = log.read()
    rets = got["returns"].reshape(padded, points, -1)[:runs]
    lengths = got["lengths"].reshape(padded, points, -1)[:runs]
    return {"host_steps": got["host_steps"], "len_max": int(lengths.max()), "len_mean": float(lengths.mean()),
            "len_min": int(lengths.min()), "return_per_step": float(rets.sum() / lengths.sum()),
            "returns_max_abs_diff": float(np.max(np.abs(rets.mean(axis=-1) - np.asarray(returns)[:runs, :points])))}


def measure(run_dir: Path, step: int | None, reps: int, log: EvalEpisodes) -> dict:
    import jax

    from gedisc_jax.host import runner, startup

    cfg, hp, run_opts = load_run(run_dir)
    startup.enable_compile_cache(run_opts["compile_cache"])
    t = time.perf_counter()
    compiled, _ = runner.compiled_run(cfg, run_opts["seeds"], run_opts["seed"], run_opts["chunks"])
    compile_s = time.perf_counter() - t
    hp_dev = compiled.put_hyperparams(hp)
    _, points0 = compiled.init(compiled.keys, hp_dev)  # the step-0 eval points (the initial policy)
    step, state = restore_copy(run_dir, step, compiled)
    runs, blocks = compiled.runs, compiled.blocks
    times = {"chunk": [], "eval_late": [], "eval_step0": []}
    episodes = {}
    for rep in range(reps + 1):  # rep 0: the warm-up
        t = time.perf_counter()
        state, (metrics, points) = jax.block_until_ready(compiled.chunk(state, hp_dev))
        times["chunk"].append(time.perf_counter() - t)
        for name, pts in (("eval_late", points), ("eval_step0", points0)):
            log.clear()
            t = time.perf_counter()
            returns = jax.block_until_ready(compiled.evaluate([pts]))
            times[name].append(time.perf_counter() - t)
            episodes.setdefault(name, []).append(episodes_of(log, runs, compiled.padded_runs, blocks, returns))
        print(json.dumps({"rep": rep, **{k: round(v[-1], 3) for k, v in times.items()},
                          "len_max_late": episodes["eval_late"][-1]["len_max"],
                          "len_max_step0": episodes["eval_step0"][-1]["len_max"]}), flush=True)
    med = {k: statistics.median(v[1:]) for k, v in times.items()}
    out = {"run_dir": str(run_dir), "algo": cfg.algo, "env": cfg.env, "seeds": runs,
           "chunks": compiled.num_chunks, "eval_points_per_chunk": blocks,
           "iterations_per_chunk": blocks * cfg.iters_per_eval, "eval_group": compiled.eval_group,
           "checkpoint": step, "reps": reps, "compile_s": compile_s,
           "chunk_s": med["chunk"], "eval_late_s": med["eval_late"], "eval_step0_s": med["eval_step0"],
           "times": times, "eval_share_late": med["eval_late"] / (med["chunk"] + med["eval_late"])}
    for name in ("eval_late", "eval_step0"):
        e = episodes[name]
        out[f"{name}_episodes"] = e[-1] | {"len_max_per_rep": [x["len_max"] for x in e]}
    out.update(whole_run(run_dir, cfg, compiled, out))
    return out


def whole_run(run_dir: Path, cfg, compiled, m: dict) -> dict:
    """The share over the whole run: every evaluate call priced by its estimated longest episode (eval.csv's
    returns; the module's docstring), every chunk's training at the late chunk's."""
    with open(run_dir / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    per_block = cfg.eval_every
    blocks = compiled.blocks
    by_call: dict[int, float] = {}
    for r in rows:
        b = int(r["env_steps"]) // per_block  # eval block (0: step 0)
        call = 0 if b == 0 else 1 + (b - 1) // blocks
        by_call[call] = max(by_call.get(call, -np.inf), float(r["return"]))
    late, step0 = m["eval_late_episodes"], m["eval_step0_episodes"]
    l0, l1, t0, t1 = step0["len_max"], late["len_max"], m["eval_step0_s"], m["eval_late_s"]
    limit = getattr(compiled.trainer.env, "episode_length", None) or cfg.episode_length or 1000
    price = lambda length: t0 + (t1 - t0) * (length - l0) / max(l1 - l0, 1)
    out = {"eval_calls": len(by_call), "s_per_host_step": (t1 - t0) / max(l1 - l0, 1)}
    train = compiled.num_chunks * m["chunk_s"]
    for name, r in (("upper", 1.0), ("lower", late["return_per_step"])):
        lengths = [min(limit, max(l0, by_call[c] / r)) for c in sorted(by_call)]
        evals = sum(price(length) for length in lengths)
        out[f"run_eval_s_{name}"] = evals
        out[f"run_mean_call_len_{name}"] = float(np.mean(lengths))
        out[f"run_eval_share_{name}"] = evals / (evals + train)
    out["run_train_s"] = train
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", nargs="+", type=Path, help="finished runs with checkpoints/ (read only)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: the older one kept)")
    ap.add_argument("--devices", default="2", help="XLA host devices, as the run had them (write --devices=N)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from gedisc_jax.host.startup import quiet_known_noise

    quiet_known_noise()
    log = EvalEpisodes()
    rows = []
    for run_dir in args.run_dirs:
        record_row(rows, measure(run_dir, args.step, args.reps, log), args.out, hidden=("times",))


if __name__ == "__main__":
    main()
