"""The cost of GeDISC's gradient step on the CPU, by minibatch width: the compiled epochs (``run_epochs``,
vmapped over the seeds with the runner's axis name, one branch of the width switch) at Hopper-v5's shapes
(obs 11, actions 3, 64×64 tanh actor and critic, M = 64, N = 2,048, 32 minibatches) on synthetic samples,
one epoch per call, ms per gradient step (min and median of --reps calls after a warm-up); optionally the
per-op split of one width (``--ops``: XLA:CPU's per-thunk trace events, read from jax.profiler's xplane
file) and, from a run's metrics.csv, the epochs' cost over that run under each width spacing (``--metrics``:
each iteration at the width its largest n_act over the seeds needs, priced by the measured steps).

    python benchmarks/cpu_step.py --widths 8,16,24,32,40,48,56,64 --ops 64 \\
        --metrics docs/results/2026-12-18-cpu-hopper-v5/hopper-v5-1M-gedisc/metrics.csv --out cpu_step.json
"""
from __future__ import annotations

import argparse
import collections
import csv
import glob
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

def _device_count_from_argv() -> int:
    """--devices N must reach XLA before jax is imported: the host platform's device count is fixed then."""
    argv = sys.argv[1:]
    for i, a in enumerate(argv):
        if a.startswith("--devices="):
            return int(a.split("=", 1)[1])
        if a == "--devices" and i + 1 < len(argv):
            return int(argv[i + 1])
    return 1


os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={_device_count_from_argv()} "
                                   "--xla_cpu_enable_concurrency_optimized_scheduler=false")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SEEDS, N, S, EPOCHS, OBS, ACT = 5, 2048, 32, 10, 11, 3  # Table II; Hopper-v5's obs and action sizes


def _varint(b, i):
    r = s = 0
    while True:
        c = b[i]
        i += 1
        r |= (c & 0x7F) << s
        s += 7
        if c < 0x80:
            return r, i


def _fields(b):
    """(field number, value) of one protobuf message, undecoded (varints as int, the rest as bytes)."""
    i = 0
    while i < len(b):
        key, i = _varint(b, i)
        kind = key & 7
        if kind == 0:
            v, i = _varint(b, i)
        elif kind == 2:
            n, i = _varint(b, i)
            v, i = b[i:i + n], i + n
        else:
            n = 8 if kind == 1 else 4
            v, i = b[i:i + n], i + n
        yield key >> 3, v


def thunk_times(xplane: bytes) -> collections.Counter:
    """Total duration (ms) per event name over the trace's planes (XSpace.planes → XPlane.lines → XLine.events,
    names from XPlane.event_metadata); XLA:CPU names each executed thunk after its HLO instruction."""
    total = collections.Counter()
    for field, plane in _fields(xplane):
        if field != 1:
            continue
        names, lines = {}, []
        for f, v in _fields(plane):
            if f == 3:
                lines.append(v)
            elif f == 4:
                entry = dict(_fields(v))
                names[entry.get(1)] = dict(_fields(entry.get(2, b""))).get(2, b"").decode(errors="replace")
        for line in lines:
            for f, event in _fields(line):
                if f == 4:
                    e = dict(_fields(event))
                    total[names.get(e.get(1, 0), "?")] += e.get(3, 0) / 1e9
    return total


def epochs_program(width: int, buckets: int = 1, spacing: str = "halving", n_act: int | None = None,
                   devices: int = 1):
    """The jitted epochs and their arguments; with ``devices`` > 1 the seed axis is padded to a multiple of it
    and sharded over that many host devices, as the runner lays out a run (host/runner.py, padded_runs)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from gedisc_jax.config import Hyperparams, TrainConfig
    from gedisc_jax.core.networks import make_networks
    from gedisc_jax.core.update import Samples, StepCoefficients, run_epochs

    rng = np.random.default_rng(0)
    rows = width * N
    runs = -(-SEEDS // devices) * devices

    def normal(*shape, loc=0.0, scale=1.0):
        return jnp.asarray(rng.normal(loc, scale, (runs,) + shape).astype(np.float32))

    on_policy = np.zeros((runs, rows), np.float32)
    on_policy[:, -N:] = 1.0
    samples = Samples(obs=normal(rows, OBS), action=normal(rows, ACT),
                      behaviour_log_prob=normal(rows, loc=-3, scale=0.3), log_rho=normal(rows, scale=0.1),
                      advantage=normal(rows), target=normal(rows), old_value=normal(rows),
                      on_policy=jnp.asarray(on_policy))
    # M = width batches, all kept, one bucket: one width, the full one (the program of that branch of a larger M)
    cfg = TrainConfig(batch_size=N, minibatches=S, epochs=1, num_batches=width, minibatch_buckets=buckets,
                      minibatch_spacing=spacing, sampler="replacement")
    hp = Hyperparams(eps1=0.4, eps2=0.8, value_clip=0.4).as_arrays()
    networks = make_networks(ACT, (64, 64))
    params = jax.vmap(lambda k: networks.init(k, OBS))(jax.random.split(jax.random.PRNGKey(0), runs))
    opt_state = jax.vmap(optax.scale_by_adam(eps=cfg.adam_eps).init)(params)
    included = jnp.asarray(np.arange(width) >= width - (n_act or width))[None].repeat(runs, 0)
    keys = jax.random.split(jax.random.PRNGKey(1), runs)
    coefficients = StepCoefficients(hp, jnp.float32(0.5), jnp.float32(3e-4), jnp.float32(3e-4))
    epochs = jax.vmap(lambda p, o, s, i, k: run_epochs(k, p, o, s, i, networks, coefficients, cfg, "runs"),
                      axis_name="runs")
    args = (params, opt_state, samples, included, keys)
    if devices == 1:
        return jax.jit(epochs), args
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sharding = NamedSharding(Mesh(np.array(jax.devices()[:devices]), ("seeds",)), PartitionSpec("seeds"))
    args = jax.device_put(args, sharding)
    return jax.jit(epochs, in_shardings=sharding, out_shardings=sharding), args


def time_width(width: int, reps: int, devices: int = 1) -> dict:
    import jax

    fn, args = epochs_program(width, devices=devices)
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(1e3 * (time.perf_counter() - t) / S)
    return {"width_batches": width, "rows": width * N // S, "devices": devices,
            "runs": -(-SEEDS // devices) * devices, "ms_per_step_min": min(times),
            "ms_per_step_median": statistics.median(times)}


def compile_seconds(spacing: str, buckets: int) -> dict:
    """Seconds to compile the epochs at M = 64 with every width of ``spacing`` × ``buckets`` (each width is one
    more copy of the update)."""
    fn, args = epochs_program(64, buckets, spacing, n_act=33)
    lowered = fn.lower(*args)
    t = time.perf_counter()
    lowered.compile()
    return {"spacing": spacing, "buckets": buckets, "compile_s": time.perf_counter() - t}


def op_split(width: int, calls: int = 3, top: int = 25) -> dict:
    """ms per gradient step of the heaviest thunks (their HLO names) at one width."""
    import jax

    fn, args = epochs_program(width)
    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        for _ in range(calls):
            jax.block_until_ready(fn(*args))
        jax.profiler.stop_trace()
        total = thunk_times(Path(glob.glob(f"{d}/**/*.xplane.pb", recursive=True)[0]).read_bytes())
    steps = calls * S
    wall = total.pop("ThunkExecutor::Execute (wait for completion)", 0.0) / steps
    ops = {k: v / steps for k, v in total.most_common() if not k.startswith(("ThunkExecutor", "$", "Slinky"))}
    return {"width_batches": width, "ms_per_step": wall, "ops_ms_per_step": sum(ops.values()),
            "top": dict(list(ops.items())[:top])}


def widths_over_run(metrics_csv: str, m: int = 64, per_batch: int = N // S) -> dict:
    """Minibatch widths (in rows) over a run's iterations: the largest n_act over its seeds each iteration, at
    the halving widths (the default, 4 buckets) and at the even ones (8 buckets)."""
    from gedisc_jax.core.update import minibatch_widths

    by_iteration = collections.defaultdict(float)
    with open(metrics_csv) as f:
        for row in csv.DictReader(f):
            by_iteration[int(row["iteration"])] = max(by_iteration[int(row["iteration"])], float(row["n_act"]))
    out = {}
    for name, widths in (("halving", minibatch_widths(m, 4)), ("even", minibatch_widths(m, 8, spacing="even"))):
        out[name] = [per_batch * min(w for w in widths if w >= n) for n in by_iteration.values()]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--widths", default="8,16,24,32,40,48,56,64", help="minibatch widths in batches of N/S rows")
    ap.add_argument("--reps", type=int, default=6)
    ap.add_argument("--devices", type=int, default=1,
                    help="host devices the 5 seeds are sharded over (padded to a multiple, as a run is)")
    ap.add_argument("--ops", type=int, default=0, help="also the per-op split at this width (0: none)")
    ap.add_argument("--compile", action="store_true", help="also the compile time of halving ×4 and even ×8")
    ap.add_argument("--metrics", default=None, help="a GeDISC run's metrics.csv: the epochs' cost over its widths")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import jax

    if jax.device_count() < args.devices:
        sys.exit(f"cpu_step.py: --devices {args.devices} but XLA_FLAGS gives {jax.device_count()} host devices "
                 "(unset XLA_FLAGS, or set --xla_force_host_platform_device_count to at least that)")
    result = {"steps": []}
    for w in (int(x) for x in args.widths.split(",")):
        row = time_width(w, args.reps, args.devices)
        print(json.dumps({k: round(v, 2) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
        result["steps"].append(row)
    if args.ops:
        result["ops"] = op_split(args.ops)
        print(json.dumps(result["ops"], indent=1), flush=True)
    if args.compile:
        result["compile"] = [compile_seconds("halving", 4), compile_seconds("even", 8)]
        print(json.dumps(result["compile"]), flush=True)
    if args.metrics:
        by_rows = collections.defaultdict(list)  # a width listed twice (e.g. 8,…,64,64,…,8): the mean of its rows
        for r in result["steps"]:
            by_rows[r["rows"]].append(r["ms_per_step_median"])
        per_rows = {rows: statistics.mean(ms) for rows, ms in by_rows.items()}
        runs = widths_over_run(args.metrics)
        result["run"] = {}
        for name, rows in runs.items():
            if all(r in per_rows for r in rows):
                epochs_s = sum(per_rows[r] for r in rows) * EPOCHS * S / 1e3
                result["run"][name] = {"iterations": len(rows), "mean_rows": statistics.mean(rows),
                                       "epochs_s": epochs_s}
        print(json.dumps(result["run"]), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
