"""``experiments.campaign``'s work: run the programs of a plan (``experiments.compare`` or
``experiments.sweep`` invocations, each in its own process group) that have no finished result yet,
within a time budget, at most ``parallel`` at a time; record every attempt in RESULTS/campaign.json and
campaign.md (``reporting.campaign_report``); report the finished comparisons together
(``experiments.plot``) and pack RESULTS into one tarball without checkpoints. The rules:
experiments/campaign.py's docstring."""
from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

from gedisc_jax.host.cli import fail
from gedisc_jax.reporting.campaign_report import campaign_markdown

MODULES = ("compare", "sweep")
DONE = "DONE.json"
STATE = "campaign.json"
RESERVE_S = 30.0  # kept free for packing at the end
CUT_GRACE_S = 10.0  # SIGTERM → SIGKILL
USAGE = ("usage: python -m experiments.campaign PLAN.yaml [budget_s=540] [results=DIR] [pack=DIR] [reserve_s=30] "
         "[parallel=1] [dry_run=false] [report=true]")


@dataclasses.dataclass
class Program:
    name: str
    module: str
    args: list[str]
    estimate_s: float

    def argv(self, out: Path) -> list[str]:
        """The command line of this program with its results under ``out``."""
        return [sys.executable, "-m", f"experiments.{self.module}", *self.args, f"out={out}"]


def load_plan(path: str | os.PathLike) -> tuple[list[Program], str | None]:
    """(programs, default results directory) of a plan file; a one-line error, exit 2, on a bad one."""
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as e:
        fail(f"cannot read the plan {str(path)!r}: {e.strerror or e}")
    except yaml.YAMLError as e:
        fail(f"the plan {str(path)!r} is not valid YAML: {str(e).splitlines()[0]}")
    results = None
    if isinstance(data, dict):
        results = data.get("results")
        data = data.get("programs")
    if not isinstance(data, list) or not data:
        fail(f"the plan {str(path)!r} must be a non-empty list of programs (or a mapping with programs:)")
    programs, seen = [], set()
    for i, entry in enumerate(data):
        where = f"plan entry {i + 1}"
        if not isinstance(entry, dict):
            fail(f"{where} must be a mapping with name, args and estimate_s")
        unknown = set(entry) - {"name", "module", "args", "estimate_s"}
        if unknown:
            fail(f"{where} has unknown key(s) {', '.join(sorted(unknown))}; valid: name, module, args, estimate_s")
        name = entry.get("name")
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name) or name.startswith("_"):
            fail(f"{where}: name={name!r} must be letters, digits, '.', '_' or '-' (not starting with '_')")
        if name in seen:
            fail(f"{where}: name={name!r} is used twice")
        seen.add(name)
        module = entry.get("module", "compare")
        if module not in MODULES:
            fail(f"{where} ({name}): module={module!r} is not valid; choose one of: {', '.join(MODULES)}")
        args = entry.get("args", [])
        if isinstance(args, str):
            args = args.split()
        if not isinstance(args, list) or not all(isinstance(a, str) and "=" in a for a in args):
            fail(f"{where} ({name}): args must be a list of key=value strings")
        if any(a.startswith("out=") for a in args):
            fail(f"{where} ({name}): args must not set out= (the campaign puts each program under its results dir)")
        est = entry.get("estimate_s")
        if isinstance(est, bool) or not isinstance(est, (int, float)) or not est > 0:
            fail(f"{where} ({name}): estimate_s={est!r} must be a positive number of seconds")
        programs.append(Program(name, module, list(args), float(est)))
    return programs, results


# --- state of a results directory ------------------------------------------------------------------

def complete_output(module: str, out: Path) -> str | None:
    """The program's result directory under ``out`` if it is complete (a comparison with every planned
    run in its manifest; a sweep with its sweep.csv), else None."""
    if module == "compare":
        for d in sorted(out.glob("compare_*")):
            try:
                m = json.loads((d / "comparison.json").read_text())
            except (OSError, ValueError):
                continue
            if m.get("programs") and len(m.get("runs", [])) == len(m["programs"]) and (d / "results.md").is_file():
                return d.name
        return None
    for d in sorted(out.glob("sweep_*")):
        if (d / "sweep.csv").is_file():
            return d.name
    return None


def finished(results: Path, name: str) -> dict | None:
    path = results / name / DONE
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _load_state(results: Path) -> dict:
    try:
        return json.loads((results / STATE).read_text())
    except (OSError, ValueError):
        return {"programs": {}}


def _move_aside(results: Path, name: str) -> str | None:
    """A partial directory of an earlier, unfinished attempt → RESULTS/_unfinished/<name>_<n>/."""
    src = results / name
    if not src.exists():
        return None
    dest_root = results / "_unfinished"
    dest_root.mkdir(exist_ok=True)
    n = 1
    while (dest_root / f"{name}_{n}").exists():
        n += 1
    shutil.move(str(src), str(dest_root / f"{name}_{n}"))
    return f"_unfinished/{name}_{n}"


def estimate(program: Program, record: dict) -> float:
    """The plan's estimate, raised to 1.25 × the longest earlier attempt that was cut (it needs more than that)."""
    cut = [a["wall_s"] for a in record.get("attempts", []) if a.get("status") == "cut"]
    return max([program.estimate_s] + [1.25 * w for w in cut])


# --- one program -----------------------------------------------------------------------------------

@dataclasses.dataclass
class Running:
    program: Program
    proc: subprocess.Popen
    argv: list[str]
    out: Path
    moved: str | None
    t0: float
    logf: object


def start_program(program: Program, results: Path) -> Running:
    """Start ``program`` with its results in RESULTS/<name>/ (an earlier partial attempt moved aside)."""
    moved = _move_aside(results, program.name)
    out = results / program.name
    out.mkdir(parents=True)
    argv = program.argv(out)
    logf = open(out / "log.txt", "w")
    proc = subprocess.Popen(argv, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)  # its own process group: a cut ends its children too
    return Running(program, proc, argv, out, moved, time.monotonic(), logf)


def finish_program(r: Running, cut: bool, log=print) -> dict:
    """The attempt record of a program that ended (or, ``cut``, is to be ended now): finished | failed | cut."""
    if cut:
        _end_group(r.proc)
    rc = r.proc.wait()
    r.logf.close()
    wall = time.monotonic() - r.t0
    program = r.program
    attempt = {"started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(time.time() - wall)),
               "wall_s": round(wall, 1), "rc": rc, "command": r.argv[1:], "moved_aside": r.moved}
    output = None if cut else complete_output(program.module, r.out)
    if cut:
        attempt["status"] = "cut"
    elif rc == 0 and output:
        attempt["status"] = "finished"
        attempt["dir"] = f"{program.name}/{output}"
        (r.out / DONE).write_text(json.dumps({"name": program.name, "wall_s": attempt["wall_s"],
                                              "dir": attempt["dir"], "command": r.argv[1:]}, indent=2) + "\n")
    else:
        attempt["status"] = "failed"
        attempt["error"] = _tail(r.out / "log.txt")
    log(f"[campaign] {program.name}: {attempt['status']} after {wall:.0f} s" + (f" (rc {rc})" if rc else ""))
    return attempt


def _end_group(proc: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGTERM, CUT_GRACE_S), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def _tail(path: Path, lines: int = 3) -> str:
    try:
        return " | ".join(path.read_text(errors="replace").strip().splitlines()[-lines:])
    except OSError:
        return ""


# --- the campaign ----------------------------------------------------------------------------------

def campaign(programs: list[Program], results: Path, budget_s: float, reserve_s: float = RESERVE_S,
             dry_run: bool = False, parallel: int = 1, log=print, poll_s: float = 0.2) -> dict:
    """Run the unfinished programs that fit into ``budget_s`` (from now, ``reserve_s`` kept for packing), at
    most ``parallel`` at a time, in plan order; returns the state written to RESULTS/campaign.json."""
    start = time.monotonic()
    deadline = start + budget_s - reserve_s
    results.mkdir(parents=True, exist_ok=True)
    state = _load_state(results)
    records = state.setdefault("programs", {})
    session = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "budget_s": budget_s, "parallel": parallel,
               "ran": [], "skipped": []}
    queue = []
    for p in programs:
        rec = records.setdefault(p.name, {"attempts": []})
        rec.update(module=p.module, args=p.args, estimate_s=p.estimate_s)
        done = finished(results, p.name)
        if done is not None:
            rec.update(status="finished", dir=done.get("dir"), wall_s=done.get("wall_s"))
        else:
            rec["status"] = rec.get("status") if rec.get("status") in ("cut", "failed") else "pending"
            queue.append(p)
    running: list[Running] = []
    planned_end = [start] * parallel  # dry run: when each slot would be free again

    def record(attempt, name):
        rec = records[name]
        rec["attempts"].append(attempt)
        rec["status"] = attempt["status"]
        if attempt["status"] == "finished":
            rec.update(dir=attempt["dir"], wall_s=attempt["wall_s"])
        _save_state(results, state)

    while queue or running:
        now = time.monotonic()
        for p in list(queue):  # start what fits while a slot is free; what does not fit now never will
            slot_free = (min(planned_end) if dry_run else now) if (dry_run or len(running) < parallel) else None
            if slot_free is None:
                break
            need, left = estimate(p, records[p.name]), deadline - slot_free
            queue.remove(p)
            if need > left:
                log(f"[campaign] {p.name}: not started (estimate {need:.0f} s, {max(left, 0):.0f} s left)")
                session["skipped"].append(p.name)
                continue
            session["ran"].append(p.name)
            if dry_run:
                log(f"[campaign] {p.name}: would start (estimate {need:.0f} s, {left:.0f} s left)")
                planned_end[planned_end.index(slot_free)] = slot_free + need
                continue
            log(f"[campaign] {p.name}: starting (estimate {need:.0f} s, {left:.0f} s left)")
            running.append(start_program(p, results))
        if not running:
            continue
        time.sleep(poll_s)
        past = time.monotonic() >= deadline  # the reserve is reached: cut what still runs (last resort)
        for r in list(running):
            if past or r.proc.poll() is not None:
                running.remove(r)
                record(finish_program(r, cut=past and r.proc.poll() is None, log=log), r.program.name)
    state.setdefault("sessions", []).append({**session, "wall_s": round(time.monotonic() - start, 1)})
    if not dry_run:
        _save_state(results, state)
        (results / "campaign.md").write_text(campaign_markdown(programs, state))
    return state


def _save_state(results: Path, state: dict) -> None:
    tmp = results / (STATE + ".tmp")
    tmp.write_text(json.dumps(state, indent=2) + "\n")
    tmp.replace(results / STATE)


def report(results: Path, programs: list[Program], timeout_s: float, log=print) -> Path | None:
    """``experiments.plot`` over the finished comparisons, into RESULTS/report/ (None if there is none, or it
    did not end within ``timeout_s``: packing must still fit the budget)."""
    dirs = [results / d["dir"] for p in programs if p.module == "compare" and (d := finished(results, p.name))]
    if not dirs or timeout_s <= 0:
        return None
    cmd = [sys.executable, "-m", "experiments.plot", *map(str, dirs), "--out", str(results / "report")]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        log(f"[campaign] report not finished within {timeout_s:.0f} s; run experiments.plot on the comparisons later")
        return None
    if proc.returncode != 0:
        log(f"[campaign] report failed: {_tail_text(proc.stderr)}")
        return None
    return results / "report"


def _tail_text(text: str) -> str:
    return " | ".join(text.strip().splitlines()[-3:])


def pack(results: Path, dest: Path) -> Path:
    """RESULTS as one tarball without checkpoints: DEST/<results dir name>.tgz."""
    dest.mkdir(parents=True, exist_ok=True)
    path = dest / f"{results.name}.tgz"

    def no_checkpoints(info: tarfile.TarInfo):
        return None if "checkpoints" in Path(info.name).parts else info

    tmp = path.with_suffix(".tgz.tmp")
    with tarfile.open(tmp, "w:gz") as tar:
        tar.add(results, arcname=results.name, filter=no_checkpoints)
    tmp.replace(path)
    return path


def _parse(argv: list[str]) -> tuple[str, dict]:
    if not argv or "=" in argv[0]:
        fail("give the plan file first. " + USAGE)
    opts = {"budget_s": 540.0, "results": None, "pack": None, "reserve_s": RESERVE_S, "dry_run": False, "report": True,
            "parallel": 1}
    for a in argv[1:]:
        key, sep, value = a.partition("=")
        if not sep or key not in opts:
            fail(f"unknown argument {a!r}; valid keys: {', '.join(opts)}")
        if key in ("budget_s", "reserve_s"):
            try:
                opts[key] = float(value)
            except ValueError:
                fail(f"{key}={value!r} must be a number of seconds")
            if opts[key] < 0 or (key == "budget_s" and opts[key] == 0):
                fail(f"{key}={value!r} must be positive")
        elif key == "parallel":
            if not value.isdigit() or int(value) < 1:
                fail(f"parallel={value!r} must be a positive integer")
            opts[key] = int(value)
        elif key in ("dry_run", "report"):
            if value.lower() not in ("true", "false"):
                fail(f"{key}={value!r} must be true or false")
            opts[key] = value.lower() == "true"
        else:
            opts[key] = value
    return argv[0], opts


def campaign_main(argv: list[str]) -> dict:
    """``python -m experiments.campaign PLAN.yaml [key=value ...]``: run what fits of the plan, then report
    the finished comparisons and pack the results directory (not on a dry run)."""
    t0 = time.monotonic()
    plan_path, opts = _parse(argv)
    programs, default_results = load_plan(plan_path)
    results = opts["results"] or default_results
    if not results:
        fail("no results directory: give results=DIR or set results: in the plan")
    results = Path(results)
    # the budget counts from the start of this command: what parsing took is already spent
    budget = opts["budget_s"] - (time.monotonic() - t0)
    state = campaign(programs, results, budget, opts["reserve_s"], opts["dry_run"], opts["parallel"])
    out = {"results": str(results), "state": state}
    if opts["dry_run"]:
        return out
    if opts["report"]:  # within the reserve, leaving 10 s of it for the tarball
        left = opts["budget_s"] - (time.monotonic() - t0) - 10.0
        out["report"] = str(report(results, programs, left) or "")
    dest = Path(opts["pack"] or os.environ.get("OUT") or results.parent)
    out["tarball"] = str(pack(results, dest))
    recs = state["programs"]
    done = [p.name for p in programs if recs[p.name].get("status") == "finished"]
    print(f"[campaign] {len(done)}/{len(programs)} finished; results {results}; tarball {out['tarball']}; "
          f"{time.monotonic() - t0:.0f} s of {opts['budget_s']:.0f}", flush=True)
    return out
