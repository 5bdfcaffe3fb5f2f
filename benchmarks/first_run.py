"""A first run, cold: ``python -m experiments.run preset=quick`` in a subprocess with the persistent
compilation cache off (``compile_cache=null``), so every program compiles. Reports the wall time of the
whole command, the CPU time of the process (user + sys, which on a shared machine says more than the wall
time), the run's own "compile" seconds (tracing, lowering and XLA compiling of its programs), and every XLA
compilation the process made (``JAX_LOG_COMPILES``): how many, and the slowest with their seconds.

    python benchmarks/first_run.py --out first_run.json                 # preset=quick
    python benchmarks/first_run.py --keep runs_dir -- seeds=2           # extra keys for the command

``--keep DIR`` writes the run directory there (eval.csv and metrics.csv, to compare two trees' results).
Run it from another tree to compare: the command runs in the tree this script sits in."""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMPILED = re.compile(r"Finished XLA compilation of (.+?) in ([0-9.]+) sec")
RUN_LINE = re.compile(r"wall ([0-9.]+) s \(compile ([0-9.]+) s\)")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="first_run.json")
    p.add_argument("--keep", default=None, help="write the run directory under this folder")
    p.add_argument("keys", nargs="*", help="extra key=value arguments of experiments.run")
    a = p.parse_args()
    out_dir = a.keep or tempfile.mkdtemp(prefix="first_run_")
    env = dict(os.environ, JAX_LOG_COMPILES="1")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cmd = [sys.executable, "-m", "experiments.run", "preset=quick", "compile_cache=null", f"out={out_dir}"] + a.keys
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
        raise SystemExit(proc.returncode)
    compiles = [(name, float(s)) for name, s in COMPILED.findall(proc.stderr + proc.stdout)]
    run = RUN_LINE.search(proc.stdout)
    git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    row = {"date": time.strftime("%Y-%m-%d %H:%M"), "commit": git, "tree": str(ROOT), "python": platform.python_version(),
           "cpus": os.cpu_count(), "load_avg_1m_at_end": round(os.getloadavg()[0], 2), "command": " ".join(cmd[1:]),
           "wall_s": round(wall, 1),
           "cpu_s": round(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime, 1),
           "run_wall_s": float(run.group(1)) if run else None, "run_compile_s": float(run.group(2)) if run else None,
           "programs_compiled": len(compiles),
           "xla_compile_s_sum": round(sum(s for _, s in compiles), 1),
           "slowest": [[n, round(s, 1)] for n, s in sorted(compiles, key=lambda c: -c[1])[:5]]}
    print(json.dumps(row), flush=True)
    Path(a.out).write_text(json.dumps(row, indent=2) + "\n")


if __name__ == "__main__":
    main()
