"""Kernels per gradient step, read from XLA's optimized HLO (no timing): the update of the paper preset at
humanoid's shapes (obs 244, actions 17, M = 64, N = 2048, 32 minibatches) compiled for the backend at
hand, and the top-level instructions of the gradient step's loop body counted by kind (on a GPU each
fusion, gather, dot or reduction outside a fusion is a kernel launch).

    python benchmarks/step_kernels.py --out step_kernels.json      # this tree
    python .bench/old/benchmarks/step_kernels.py                   # an older tree (script copied in)
"""
from __future__ import annotations

import argparse
import collections
import inspect
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import experiments  # noqa: F401,E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from gedisc_jax import preset  # noqa: E402
from gedisc_jax.core.networks import make_networks  # noqa: E402
from gedisc_jax.core.objectives import OBJECTIVES  # noqa: E402
from gedisc_jax.core.update import Samples, StepCoefficients, run_epochs  # noqa: E402

SKIP = {"parameter", "tuple", "get-tuple-element", "constant", "bitcast", "copy-start", "copy-done"}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--algo", default="gedisc")
    p.add_argument("--n-act", type=int, default=10, help="batches kept this iteration (humanoid: 7-12)")
    p.add_argument("--out", default="step_kernels.json")
    a = p.parse_args()
    cfg, hp = preset(a.algo, env="humanoid", epochs=1)
    obs, act, M, N = 244, 17, cfg.num_batches, cfg.batch_size
    R = M * N
    rng = np.random.default_rng(0)
    f = lambda *s: jnp.asarray(rng.normal(size=s).astype(np.float32))
    on = np.zeros(R, np.float32)
    on[-N:] = 1
    samples = Samples(obs=f(R, obs), action=f(R, act), behaviour_log_prob=f(R), log_rho=0.1 * f(R), advantage=f(R),
                      target=f(R), old_value=f(R), on_policy=jnp.asarray(on),
                      behaviour_log_prob_per_dim=f(R, act) if OBJECTIVES[cfg.objective].per_dim else None)
    included = jnp.asarray(np.arange(M) >= M - a.n_act)
    networks = make_networks(act, cfg.hidden)
    params = networks.init(jax.random.PRNGKey(0), obs)
    opt_state = optax.scale_by_adam(eps=cfg.adam_eps).init(params)
    args = (jax.random.PRNGKey(1), params, opt_state, samples, included, networks, hp.as_arrays(), jnp.float32(1.0),
            jnp.float32(3e-4), jnp.float32(3e-4), cfg)
    fn = lambda *xs: run_epochs(*xs[:5], networks, StepCoefficients(*xs[5:9]), cfg)
    hlo = jax.jit(fn).lower(*[x for i, x in enumerate(args) if i not in (5, 10)]).compile().as_text()
    # computations: "name { ... }" blocks; the gradient step is the innermost loop body with a gather
    comps = dict(re.findall(r"\n(?:ENTRY )?%?([\w.\-]+) [^\n]*\{\n(.*?)\n\}", hlo, re.S))
    bodies = {}
    for name, text in comps.items():
        kinds = collections.Counter()
        for line in text.splitlines():
            m = re.search(r"= [^ ]+ (\w[\w\-]*)\(", line)
            if m and m.group(1) not in SKIP:
                kinds[m.group(1)] += 1
        if "while" not in kinds and ("gather" in kinds or any("gather" in line for line in text.splitlines())):
            bodies[name] = kinds
    used = {n: k for n, k in bodies.items() if re.search(rf"body=%?{re.escape(n)}\b", hlo)}
    step = max(used.items(), key=lambda kv: sum(kv[1].values())) if used else (None, collections.Counter())
    row = {"backend": jax.default_backend(), "tree": str(Path(__file__).resolve().parents[1]), "algo": a.algo,
           "n_act": a.n_act, "has_run_axis": "run_axis" in inspect.signature(run_epochs).parameters,
           "step_body": step[0], "top_level_instructions": sum(step[1].values()), "by_kind": dict(step[1]),
           "loop_bodies_with_gathers": {n: sum(k.values()) for n, k in used.items()}}
    print(json.dumps(row), flush=True)
    Path(a.out).write_text(json.dumps(row, indent=2) + "\n")


if __name__ == "__main__":
    main()
