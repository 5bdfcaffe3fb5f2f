"""A transcript of what the commands say to bad input, to --help and to a dry run: each command's exit code,
stdout and stderr, so a change to the command line can be checked message by message against the last
recording (a diff of two transcripts), and a reader can see every one-line error in one place.

    python benchmarks/cli_messages.py --out docs/results/DATE-cpu-cli-messages/messages.md
    diff OLD/messages.md NEW/messages.md

Nothing here compiles or trains: every command stops before the first program (bad input: one line, exit 2;
--help and a campaign's dry run: exit 0). The tests hold the rules (tests/test_cli.py and the modules of each
command); this is the record. Run from the repository root; commands run in a temporary folder, whose path is
written as TMP."""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (module, arguments); "TMP" is replaced by a fresh temporary folder
COMMANDS = [
    ("run", ["env=walker3d"]),
    ("run", ["env=humanoidd"]),
    ("run", ["total_step=1000"]),
    ("run", ["--env=hopper"]),
    ("run", ["eps1=[0.2,0.4"]),
    ("run", ["algo=trpo"]),
    ("run", ["num_envs=100"]),
    ("run", ["gamma=1.5"]),
    ("run", ["preset=slow"]),
    ("run", ["resume=TMP/no_such_run"]),
    ("run", ["out=/proc/no_such_dir"]),
    ("run", ["--help"]),
    ("sweep", ["epss1=[0.2,0.4]"]),
    ("sweep", ["env=humanoidd", "eps1=[0.2,0.4]"]),
    ("sweep", ["seeds=2"]),
    ("sweep", ["--help"]),
    ("compare", ["envs=[hopperr]"]),
    ("compare", ["algos=[gedisc,trpo]"]),
    ("compare", ["--help"]),
    ("campaign", ["TMP/no_such_plan.yaml"]),
    ("campaign", ["experiments/plans/paper-cpu.yaml", "budget_s=-1"]),
    ("campaign", ["experiments/plans/paper-cpu.yaml", "dry_run=true", "budget_s=3600", "results=TMP/campaign"]),
    ("campaign", ["--help"]),
    ("plot", ["TMP/no_such_run"]),
    ("plot", ["--help"]),
]


def run(module: str, args: list[str], tmp: str) -> dict:
    argv = [a.replace("TMP", tmp) for a in args]
    env = dict(os.environ, COLUMNS="120")
    p = subprocess.run([sys.executable, "-m", f"experiments.{module}", *argv], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    clean = lambda s: s.replace(tmp, "TMP").rstrip()  # noqa: E731 - the temporary path varies per run
    return {"command": f"python -m experiments.{module} {' '.join(args)}", "exit": p.returncode,
            "stdout": clean(p.stdout), "stderr": clean(p.stderr)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="messages.md")
    a = ap.parse_args()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    lines = [f"# What the commands say (commit `{commit}`, {time.strftime('%Y-%m-%d')})", "",
             f"`python benchmarks/cli_messages.py`: {len(COMMANDS)} commands, each with its exit code, stdout and "
             "stderr (TMP = a temporary folder).", ""]
    with tempfile.TemporaryDirectory() as tmp:
        for module, args in COMMANDS:
            r = run(module, args, tmp)
            print(f"{r['exit']}  {r['command']}", flush=True)
            lines += [f"## `{r['command']}`", "", f"exit {r['exit']}", ""]
            for stream in ("stdout", "stderr"):
                if r[stream]:
                    lines += [f"{stream}:", "", "```", r[stream], "```", ""]
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
