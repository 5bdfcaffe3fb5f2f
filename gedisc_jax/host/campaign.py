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

from gedisc_jax.faults import SIGNAL_NAMES, BadInput, SignalHandlers
from gedisc_jax.host.chunks import checkpointed_steps
from gedisc_jax.reporting.campaign_report import campaign_markdown

MODULES = ("compare", "sweep")
DONE = "DONE.json"
PID_FILE = "RUNNING.pid"  # the process group of a program in flight (a second campaign must not start it too)
STATE = "campaign.json"
RESERVE_S = 30.0  # kept free for packing at the end
CUT_GRACE_S = 10.0  # SIGTERM → SIGKILL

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
        raise BadInput(f"cannot read the plan {str(path)!r}: {e.strerror or e}")
    except yaml.YAMLError as e:
        raise BadInput(f"the plan {str(path)!r} is not valid YAML: {str(e).splitlines()[0]}")
    results = None
    if isinstance(data, dict):
        results = data.get("results")
        data = data.get("programs")
    if not isinstance(data, list) or not data:
        raise BadInput(f"the plan {str(path)!r} must be a non-empty list of programs (or a mapping with programs:)")
    programs, seen = [], set()
    for i, entry in enumerate(data):
        where = f"plan entry {i + 1}"
        if not isinstance(entry, dict):
            raise BadInput(f"{where} must be a mapping with name, args and estimate_s")
        unknown = set(entry) - {"name", "module", "args", "estimate_s"}
        if unknown:
            raise BadInput(f"{where} has unknown key(s) {', '.join(sorted(unknown))}; valid: name, module, args, estimate_s")
        name = entry.get("name")
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name) or name.startswith("_"):
            raise BadInput(f"{where}: name={name!r} must be letters, digits, '.', '_' or '-' (not starting with '_')")
        if name in seen:
            raise BadInput(f"{where}: name={name!r} is used twice")
        seen.add(name)
        module = entry.get("module", "compare")
        if module not in MODULES:
            raise BadInput(f"{where} ({name}): module={module!r} is not valid; choose one of: {', '.join(MODULES)}")
        args = entry.get("args", [])
        if isinstance(args, str):
            args = args.split()
        if not isinstance(args, list) or not all(isinstance(a, str) and "=" in a for a in args):
            raise BadInput(f"{where} ({name}): args must be a list of key=value strings")
        if any(a.startswith("out=") for a in args):
            raise BadInput(f"{where} ({name}): args must not set out= (the campaign puts each program under its results dir)")
        est = entry.get("estimate_s")
        if isinstance(est, bool) or not isinstance(est, (int, float)) or not est > 0:
            raise BadInput(f"{where} ({name}): estimate_s={est!r} must be a positive number of seconds")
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


def progress(program: Program, results: Path) -> tuple[float, int, int]:
    """(fraction done, env steps kept, env steps planned) of a program's unfinished directory, from its
    manifest and its runs' newest complete checkpoints (steps per seed, what a resume continues from; a sweep
    counts finished groups only: a group has no checkpoint inside it). (0, 0, 0) when nothing of it exists yet."""
    out = results / program.name
    sub = resumable_output(program.module, out) if out.is_dir() else None
    if sub is None:
        return 0.0, 0, 0
    d = out / sub
    try:
        manifest = json.loads((d / ("comparison.json" if program.module == "compare" else "sweep.json")).read_text())
    except (OSError, ValueError):
        return 0.0, 0, 0
    if program.module == "sweep":
        groups = manifest.get("groups") or []
        done = manifest.get("done") or []
        n = len(groups) if isinstance(groups, list) else int(groups or 0)
        return (len(done) / n if n else 0.0), 0, 0
    n = len(manifest.get("programs", [])) or 1
    runs = {r["dir"] for r in manifest.get("runs", [])}
    reached = planned = 0
    fraction = 0.0
    for name in manifest.get("started", {}).values():
        total, last = _run_steps(d / name)
        planned += total
        reached += total if name in runs else last
        fraction += 1.0 if name in runs else (last / total if total else 0.0)
    return fraction / n, reached, planned


def _run_steps(run_dir: Path) -> tuple[int, int]:
    """(total_steps, the env steps its newest complete checkpoint holds) of a run directory (per seed): what a
    resume keeps, not how far eval.csv got (a run stopped between checkpoints, or whose checkpoints are gone,
    continues from less)."""
    import yaml

    try:
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
        total, eval_every, chunks = int(cfg["total_steps"]), int(cfg["eval_every"]), int(cfg.get("chunks") or 1)
    except (OSError, ValueError, KeyError, TypeError, AttributeError, yaml.YAMLError):
        return 0, 0
    return total, checkpointed_steps(run_dir, total, eval_every, chunks)


def _fresh_start(attempt: dict) -> bool:
    """Whether a recorded attempt started its program afresh (a command without ``resume=``): the attempts of a
    program's current directory are those from its last fresh start on."""
    command = attempt.get("command")
    return bool(command) and not any(str(c).startswith("resume=") for c in command)


def time_left(program: Program, record: dict, done: float = 0.0) -> float:
    """Seconds the program still needs (``done``: the fraction its checkpoints already hold), the one rule
    that both scheduling and ``status`` use: from the program's own measured rate where its attempts recorded
    how far they took it (their wall time ÷ the fraction of the program their checkpoints gained, summed over
    the attempts from its last fresh start on, so what resumes and chunks lost at a stop cost is in the rate;
    an earlier directory may have had other arguments), else from the plan's estimate (``estimate``)."""
    measured: list[tuple[float, float]] = []
    for a in record.get("attempts", []):
        if _fresh_start(a):
            measured = []
        if a.get("wall_s") is not None and "progress_from" in a and "progress_to" in a:
            measured.append((a["wall_s"], a["progress_to"] - a["progress_from"]))
    gained = sum(d for _, d in measured)
    if gained > 0:
        return sum(w for w, _ in measured) / gained * (1.0 - done)
    return estimate(program, record, done)


def estimate(program: Program, record: dict, done: float = 0.0) -> float:
    """Seconds the program still needs: the plan's estimate for what is left of it (``done``: the fraction
    its checkpoints already hold; a resume costs a compile, counted as 2 % of the estimate). A program that
    cannot resume (``done`` 0) and was cut before needs at least 1.25 × its longest cut attempt."""
    if done > 0:
        return program.estimate_s * (1.0 - done) + 0.02 * program.estimate_s
    cut = [a["wall_s"] for a in record.get("attempts", []) if a.get("status") == "cut"]
    return max([program.estimate_s] + [1.25 * w for w in cut])


def running_pid(out: Path) -> int | None:
    """The pid of a program of ``out`` still in flight (a campaign that was killed leaves its programs'
    process groups behind: they must end before the program is started again), else None."""
    try:
        pid = int((out / PID_FILE).read_text().strip())
        os.killpg(pid, 0)
    except (OSError, ValueError):
        return None
    return pid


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
    commit: str = "unknown"
    progress_from: float = 0.0  # the fraction of the program its checkpoints held when this attempt started


def resumable_output(module: str, out: Path) -> str | None:
    """The unfinished comparison or sweep directory under ``out`` that ``resume=`` can continue (its
    comparison.json or sweep.json exists), else None."""
    pattern, manifest = ("compare_*", "comparison.json") if module == "compare" else ("sweep_*", "sweep.json")
    found = [d for d in sorted(out.glob(pattern)) if (d / manifest).is_file()]
    return found[-1].name if found else None


def _same_command(program: Program, out: Path, sub: str) -> bool:
    """Whether the directory ``out/sub`` was started with the plan's current arguments for ``program``
    (a program whose arguments changed in the plan starts again, its old directory moved aside)."""
    manifest = "comparison.json" if program.module == "compare" else "sweep.json"
    try:
        command = json.loads((out / sub / manifest).read_text())["command"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if program.module == "compare":
        command = command[3:]  # comparison.json keeps "python -m experiments.compare" in front; sweep.json does not
    return [a for a in command if not a.startswith("out=")] == program.args


def start_program(program: Program, results: Path, log=print) -> Running:
    """Start ``program`` with its results in RESULTS/<name>/: an unfinished comparison or sweep there,
    started with the same arguments, is resumed from its checkpoints (``resume=``); anything else there
    is moved aside and the program starts from scratch."""
    out = results / program.name
    sub = resumable_output(program.module, out) if out.is_dir() else None
    if sub is not None and _same_command(program, out, sub):
        argv = [sys.executable, "-m", f"experiments.{program.module}", f"resume={out / sub}"]
        moved, mode = None, "a"
        log(f"[campaign] {program.name}: resuming {sub}")
        held = progress(program, results)[0]
    else:
        moved = _move_aside(results, program.name)
        out.mkdir(parents=True)
        argv, mode, held = program.argv(out), "w", 0.0
    logf = open(out / "log.txt", mode)
    commit = source_commit()
    logf.write(f"# {time.strftime('%Y-%m-%dT%H:%M:%S')} commit {commit}: {' '.join(argv[1:])}\n")
    if os.environ.get("XLA_FLAGS"):  # the host device count sets a CPU run's layout, hence its float rounding
        logf.write(f"# XLA_FLAGS={os.environ['XLA_FLAGS']}\n")
    logf.flush()
    proc = subprocess.Popen(argv, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)  # its own process group: a cut ends its children too
    (out / PID_FILE).write_text(f"{proc.pid}\n")
    return Running(program, proc, argv, out, moved, time.monotonic(), logf, commit, held)


def source_commit() -> str:
    """The commit of the code the programs run (the working directory's checkout), '+dirty' if it has
    uncommitted changes to tracked files; 'unknown' outside a git checkout."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        # --no-optional-locks: a status may otherwise rewrite the index under .git/index.lock, and a campaign
        # killed meanwhile would leave that lock behind, which stops every later commit in the repository
        dirty = subprocess.run(["git", "--no-optional-locks", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def finish_program(r: Running, cut: bool, log=print, stopped: str | None = None) -> dict:
    """The attempt record of a program that ended (or, ``cut``, is to be ended now): finished | failed | cut.
    ``stopped``: the signal the campaign forwarded to it (``StopForwarding``). Unless it finished anyway, a
    program that then exits 143 / 130 stopped after its chunk in flight with a checkpoint (``stopped_by``); one
    killed by the signal before its handlers were installed is a cut too (nothing of it to lose); any other
    exit is a failure."""
    if cut:
        _end_group(r.proc)
    rc = r.proc.wait()
    r.logf.close()
    (r.out / PID_FILE).unlink(missing_ok=True)
    wall = time.monotonic() - r.t0
    program = r.program
    attempt = {"started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(time.time() - wall)),
               "wall_s": round(wall, 1), "rc": rc, "command": r.argv[1:], "commit": r.commit,
               "moved_aside": r.moved}
    output = None if cut else complete_output(program.module, r.out)
    clean_stop = stopped is not None and rc in (128 + signal.SIGTERM, 128 + signal.SIGINT)
    if cut or (stopped is not None and not (rc == 0 and output) and (clean_stop or rc < 0)):
        attempt["status"] = "cut"
        if clean_stop and not cut:
            attempt["stopped_by"] = stopped
    elif rc == 0 and output:
        attempt["status"] = "finished"
        attempt["dir"] = f"{program.name}/{output}"
        (r.out / DONE).write_text(json.dumps({"name": program.name, "wall_s": attempt["wall_s"],
                                              "dir": attempt["dir"], "command": r.argv[1:]}, indent=2) + "\n")
    else:
        attempt["status"] = "failed"
        attempt["error"] = _tail(r.out / "log.txt")
    # how far the attempt took the program (its checkpoints'), for the measured rate of ``time_left``
    attempt["progress_from"] = round(r.progress_from, 6)
    attempt["progress_to"] = 1.0 if attempt["status"] == "finished" else round(progress(program, r.out.parent)[0], 6)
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

class CampaignBusy(RuntimeError):
    """A program of the plan is still in flight from an earlier campaign, or would be resumed by other code
    than it started with (one-line message)."""


def started_commit(out: Path) -> str | None:
    """The commit the program's current directory was started with: the first line of its log.txt,
    written by ``start_program`` (``# <time> commit <sha>: <command>``), so it survives a SIGKILL."""
    try:
        with open(out / "log.txt") as f:
            first = f.readline()
    except OSError:
        return None
    m = re.match(r"# \S+ commit (\S+): ", first)
    return m.group(1) if m else None


def _holds_state(program: Program, out: Path) -> bool:
    """Whether resuming would continue trained state: a complete checkpoint of a comparison's run, or a
    sweep's finished groups (without either, the program starts its run afresh, by any code)."""
    if program.module == "sweep":
        return any(out.glob("sweep_*/groups/group_*.npz"))
    return any(out.glob("compare_*/*/checkpoints/*/SHA256SUMS"))


def check_same_commit(programs: list[Program], results: Path, here: str) -> None:
    """A program in progress is resumed only by the code it started with: the campaign moves to newer code
    between programs. ``CampaignBusy`` names the program, both commits and how to go on."""
    for p in programs:
        out = results / p.name
        if finished(results, p.name) is None and progress(p, results)[0] > 0 and _holds_state(p, out):
            began = started_commit(out)
            if began is not None and began != here:
                raise CampaignBusy(
                    f"program {p.name} was started at commit {began} and this checkout is {here}: resume it from "
                    f"a checkout of that commit (git worktree add --detach ../campaign {began.split('+')[0]}), "
                    f"or give same_commit=false where a test shows the training maths unchanged")


def mark_unwatched_finishes(programs: list[Program], results: Path) -> list[Program]:
    """Programs whose output is complete though no campaign recorded it (the campaign was killed while the
    program went on and finished): their DONE.json is written now, so they are never run again. Returns them."""
    found = []
    for p in programs:
        out = results / p.name
        if finished(results, p.name) is None and out.is_dir() and running_pid(out) is None and \
                (sub := complete_output(p.module, out)) is not None:
            (out / DONE).write_text(json.dumps({"name": p.name, "wall_s": None, "dir": f"{p.name}/{sub}",
                                                "command": None, "note": "finished while no campaign watched it"},
                                               indent=2) + "\n")
            (out / PID_FILE).unlink(missing_ok=True)
            found.append(p)
    return found


RESULTS_GITIGNORE = "checkpoints/\ncheckpoints_damaged/\n" + PID_FILE + "\n_unfinished/\n*.tgz\n*.tmp\n"


def campaign(programs: list[Program], results: Path, budget_s: float, reserve_s: float = RESERVE_S,
             dry_run: bool = False, parallel: int = 1, log=print, poll_s: float = 0.2,
             on_finished=None, same_commit: bool = True, only: list[str] | None = None) -> dict:
    """Run the unfinished programs that fit into ``budget_s`` (from now, ``reserve_s`` kept for packing), at
    most ``parallel`` at a time, in plan order, each resumed from its checkpoints where it has them; returns
    the state written to RESULTS/campaign.json. ``on_finished(name, paths)`` is called after each program
    that finished, with the files to keep (e.g. to commit them). ``same_commit``: a program in progress is
    resumed only from the commit it started with (``check_same_commit``). ``only``: the names of the programs
    this call may start or resume (the others are left as they are, in progress or not; all stay recorded).
    SIGINT / SIGTERM stop it (``StopForwarding``): the running programs save a checkpoint and end, their attempts
    are recorded as cuts, and the session's record holds ``stopped`` (the signal's name)."""
    start = time.monotonic()
    chosen = programs if only is None else [p for p in programs if p.name in set(only)]
    refuse_if_running(programs, results)
    unwatched = [] if dry_run else mark_unwatched_finishes(programs, results)
    if same_commit:
        check_same_commit(chosen, results, source_commit())
    results.mkdir(parents=True, exist_ok=True)
    if not dry_run and not (results / ".gitignore").exists():  # checkpoints and partial attempts stay out of git
        (results / ".gitignore").write_text(RESULTS_GITIGNORE)
    state = _load_state(results)
    session = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "budget_s": budget_s, "parallel": parallel,
               "ran": [], "skipped": []}
    queue = [p for p in _unfinished(programs, results, state.setdefault("programs", {})) if p in chosen]
    _record_unwatched(unwatched, results, state, log, on_finished)
    scheduler = _Scheduler(programs, results, state, queue, session, start, start + budget_s - reserve_s, parallel,
                           dry_run, log, on_finished)
    scheduler.run(poll_s)
    if scheduler.stopped:
        session["stopped"] = scheduler.stopped
    state.setdefault("sessions", []).append({**session, "wall_s": round(time.monotonic() - start, 1)})
    if not dry_run:
        _save_state(results, state)
        (results / "campaign.md").write_text(campaign_markdown(programs, state))
    return state


def refuse_if_running(programs: list[Program], results: Path) -> None:
    """``CampaignBusy`` if a program of the plan still runs from an earlier campaign (two would write its
    directory at once)."""
    busy = [(p.name, pid) for p in programs if (pid := running_pid(results / p.name)) is not None]
    if busy:
        name, pid = busy[0]
        raise CampaignBusy(f"program {name} is still running (process group {pid}) from an earlier campaign; "
                           f"wait for it or stop it (kill -- -{pid}), then start the campaign again")


def _unfinished(programs: list[Program], results: Path, records: dict) -> list[Program]:
    """The programs still to run, in plan order; every program's record brought up to date (its plan entry,
    finished from its DONE.json, else pending unless its last attempt was cut or failed)."""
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
    return queue


def _record_unwatched(unwatched: list[Program], results: Path, state: dict, log, on_finished) -> None:
    """An attempt recorded for each program that finished while no campaign watched it
    (``mark_unwatched_finishes``), and its files handed to ``on_finished``."""
    records = state["programs"]
    for p in unwatched:
        log(f"[campaign] {p.name}: finished while no campaign watched it; recorded")
        records[p.name]["attempts"].append({"status": "finished", "note": "finished while no campaign watched it",
                                            "commit": started_commit(results / p.name), "dir": records[p.name]["dir"]})
        _save_state(results, state)
        if on_finished is not None:
            on_finished(p.name, [results / p.name, results / STATE, results / ".gitignore"])


class StopForwarding(SignalHandlers):
    """While active (``with StopForwarding(running, log): ...``, main thread only), SIGINT and SIGTERM stop the
    campaign: the first starts nothing more and sends SIGTERM to each running program's main process, which
    stops after its chunk in flight and saves a checkpoint (``faults.StopSignals``; its host-env workers are
    left to it); a second sends SIGTERM again, which stops the programs at once. The campaign waits for them,
    records each attempt (a cut, resumable) and ends. ``running``: the scheduler's list of ``Running``."""

    def __init__(self, running: list, log=print):
        self.running, self.log = running, log
        self.signal: str | None = None  # the first signal's name
        self.count = 0  # signals received
        self.sent: dict[int, int] = {}  # program pid -> SIGTERMs sent to it

    def _handle(self, signum, frame) -> None:
        name = SIGNAL_NAMES[signum]
        self.count += 1
        first = self.signal is None
        if first:
            self.signal = name
        self.forward()
        if first:
            line = (f"[campaign] {name}: stopping; each running program stops after its chunk in flight and saves a "
                    f"checkpoint, nothing more starts (a second {name} stops them at once)")
            try:
                self.log(line)
            except RuntimeError:  # the signal came in the middle of another write to stdout
                os.write(1, (line + "\n").encode())

    def forward(self) -> None:
        """As many SIGTERMs to each running program as signals came (also to one started as the first came)."""
        for r in list(self.running):
            while r.proc.returncode is None and self.sent.get(r.proc.pid, 0) < self.count:
                self.sent[r.proc.pid] = self.sent.get(r.proc.pid, 0) + 1
                try:
                    os.kill(r.proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    break


class _Scheduler:
    """One campaign session's programs in flight: started in plan order while a slot is free and their
    estimate fits before the deadline (in a dry run, only planned), polled, and each attempt recorded as it
    ends; a failed program that had made progress is resumed once more."""

    def __init__(self, programs, results: Path, state: dict, queue: list[Program], session: dict, start: float,
                 deadline: float, parallel: int, dry_run: bool, log, on_finished):
        self.programs, self.results, self.state, self.queue, self.session = programs, results, state, queue, session
        self.records = state["programs"]
        self.deadline, self.parallel, self.dry_run, self.log, self.on_finished = (deadline, parallel, dry_run, log,
                                                                                  on_finished)
        self.running: list[Running] = []
        self.planned_end = [start] * parallel  # dry run: when each slot would be free again
        self.retried: set[str] = set()
        self.stopped: str | None = None  # the signal that stopped this session (StopForwarding)
        self.stop: StopForwarding | None = None

    def run(self, poll_s: float) -> None:
        with StopForwarding(self.running, self.log) as stop:
            self.stop = stop
            while (self.queue and stop.signal is None) or self.running:
                if stop.signal is None:
                    self.start_what_fits(time.monotonic())
                stop.forward()
                if not self.running:
                    continue
                time.sleep(poll_s)
                # the reserve is reached: cut what still runs (last resort), unless it is already stopping
                past = time.monotonic() >= self.deadline and stop.signal is None
                for r in list(self.running):
                    if past or r.proc.poll() is not None:
                        self.running.remove(r)
                        self.record(finish_program(r, cut=past and r.proc.poll() is None, log=self.log,
                                                   stopped=stop.signal), r.program)
            self.stopped = stop.signal

    def start_what_fits(self, now: float) -> None:
        """Start what fits while a slot is free; what does not fit now never will (it leaves the queue)."""
        log, session = self.log, self.session
        for p in list(self.queue):
            if self.stop is not None and self.stop.signal is not None:
                break  # a stop came while starting the one before
            free = self.dry_run or len(self.running) < self.parallel
            slot_free = (min(self.planned_end) if self.dry_run else now) if free else None
            if slot_free is None:
                break
            need = time_left(p, self.records[p.name], progress(p, self.results)[0])
            left = self.deadline - slot_free
            self.queue.remove(p)
            if need > left:
                log(f"[campaign] {p.name}: not started (estimate {need:.0f} s, {max(left, 0):.0f} s left)")
                session["skipped"].append(p.name)
                continue
            session["ran"].append(p.name)
            if self.dry_run:
                log(f"[campaign] {p.name}: would start (estimate {need:.0f} s, {left:.0f} s left)")
                self.planned_end[self.planned_end.index(slot_free)] = slot_free + need
                continue
            log(f"[campaign] {p.name}: starting (estimate {need:.0f} s, {left:.0f} s left)")
            self.running.append(start_program(p, self.results, log=log))

    def record(self, attempt: dict, program: Program) -> None:
        results, state = self.results, self.state
        rec = self.records[program.name]
        rec["attempts"].append(attempt)
        rec["status"] = attempt["status"]
        if attempt.get("stopped_by"):
            self.session.setdefault("stopped_programs", []).append(program.name)
        if attempt["status"] == "finished":
            walls, complete = attempt_walls(rec["attempts"], _dir_started(attempt["dir"]))
            rec.update(dir=attempt["dir"], wall_s=round(sum(walls), 1))
            if len(walls) > 1 or not complete:  # DONE.json: the wall time over the recorded attempts
                done = finished(results, program.name) or {}
                done.update(wall_s=rec["wall_s"], attempts=len(walls), attempt_wall_s=walls)
                if not complete:
                    done["wall_s_note"] = ("a lower bound: the attempt that started this directory was not "
                                           "recorded (its campaign was killed)")
                tmp = results / program.name / (DONE + ".tmp")
                tmp.write_text(json.dumps(done, indent=2) + "\n")
                tmp.replace(results / program.name / DONE)
        _save_state(results, state)
        (results / "campaign.md").write_text(campaign_markdown(self.programs, state))
        if attempt["status"] == "finished" and self.on_finished is not None:
            self.on_finished(program.name, [results / program.name, results / STATE, results / "campaign.md",
                                            results / ".gitignore"])
        elif attempt["status"] == "failed" and program.name not in self.retried and \
                progress(program, results)[0] > 0:
            self.retried.add(program.name)  # e.g. a host env's worker died: resume it once more from its checkpoints
            self.log(f"[campaign] {program.name}: resuming it once more from its checkpoints")
            self.queue.insert(0, program)


def _dir_started(rel: str | None) -> str | None:
    """When a comparison or sweep directory (``name/compare_YYYYMMDD-HHMMSS``) was started, as the attempts'
    ``started`` format; None if its name carries no time."""
    m = re.search(r"_(\d{8})-(\d{6})$", rel or "")
    if not m:
        return None
    d, t = m.groups()
    return f"{d[:4]}-{d[4:6]}-{d[6:]}T{t[:2]}:{t[2:4]}:{t[4:]}"


def attempt_walls(attempts: list[dict], dir_started: str | None = None) -> tuple[list[float], bool]:
    """The wall times of the recorded attempts that made a program's result, and whether they are all of
    them: from the last attempt that started it afresh (a command without ``resume=``) on, leaving out those
    started before its directory was (``dir_started``, less a minute for the start-up before the directory is
    made: they belong to a directory moved aside). Incomplete when the first counted attempt is a resume: the
    fresh start before it was not recorded (a killed campaign records no attempt)."""
    walls: list[float] = []
    complete = False
    earliest = None
    if dir_started is not None:
        earliest = time.strftime("%Y-%m-%dT%H:%M:%S",
                                 time.localtime(time.mktime(time.strptime(dir_started, "%Y-%m-%dT%H:%M:%S")) - 60))
    for a in attempts:
        if a.get("wall_s") is None or (earliest is not None and a.get("started", "") < earliest):
            continue
        if _fresh_start(a):
            walls, complete = [], True
        walls.append(a["wall_s"])
    return walls, complete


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


def newest_complete_checkpoints(results: Path) -> set[Path]:
    """Per run directory of every program without a finished result, its newest complete checkpoint
    (checkpoints/<n>/ with its manifest): what a resume continues from."""
    from gedisc_jax.host.checkpoint import CHECKPOINT_DIR, MANIFEST

    keep = set()
    for program in (d for d in results.iterdir()
                    if d.is_dir() and not d.name.startswith("_") and not (d / DONE).is_file()):
        for ckpt_dir in program.glob(f"*_*/*/{CHECKPOINT_DIR}"):
            complete = [int(c.name) for c in ckpt_dir.iterdir() if c.name.isdigit() and (c / MANIFEST).is_file()]
            if complete:
                keep.add(ckpt_dir / str(max(complete)))
    return keep


def pack(results: Path, dest: Path, checkpoints: bool = False) -> Path:
    """RESULTS as one tarball: DEST/<results dir name>.tgz. Without checkpoints, or (``checkpoints``) with
    the newest complete checkpoint of each unfinished program's runs, so that unpacked on another machine
    (``tar xzf`` into RESULTS' parent) the next campaign there resumes them (docs/CAMPAIGNS.md)."""
    from gedisc_jax.host.checkpoint import CHECKPOINT_DIR, DAMAGED_DIR

    dest.mkdir(parents=True, exist_ok=True)
    path = dest / f"{results.name}.tgz"
    keep = ({Path(results.name) / c.relative_to(results) for c in newest_complete_checkpoints(results)}
            if checkpoints else set())

    def filtered(info: tarfile.TarInfo):
        name = Path(info.name)
        parts = name.parts
        if DAMAGED_DIR in parts:  # set aside by a resume: never needed again
            return None
        if CHECKPOINT_DIR not in parts:
            return info
        at = parts.index(CHECKPOINT_DIR)
        if at + 1 == len(parts):  # the checkpoints directory itself: kept if a checkpoint in it is
            return info if any(name == k.parent for k in keep) else None
        return info if Path(*parts[:at + 2]) in keep else None

    tmp = path.with_suffix(".tgz.tmp")
    with tarfile.open(tmp, "w:gz") as tar:
        tar.add(results, arcname=results.name, filter=filtered)
    tmp.replace(path)
    return path


def status_lines(programs: list[Program], results: Path) -> list[str]:
    """``PLAN.yaml status``: per program done / running / in progress (steps its checkpoints hold) / not
    started, and the time the rest is estimated to take (``time_left``: the program's own measured rate where it
    has one, else the plan's estimate)."""
    state = _load_state(results)
    lines, left_total = [], 0.0
    width = max(len(p.name) for p in programs)
    for p in programs:
        rec = state.get("programs", {}).get(p.name, {})
        done = finished(results, p.name)
        if done is not None:
            wall = done.get("wall_s")  # None: it finished while no campaign watched it
            wall = f"{wall:>8.0f} s" if wall is not None else "       ? s"
            lines.append(f"{p.name:<{width}}  done          {wall}  {done.get('dir', '')}")
            continue
        fraction, reached, planned = progress(p, results)
        pid = running_pid(results / p.name)
        left = time_left(p, rec, fraction)
        left_total += left
        what = "running" if pid is not None else ("in progress" if fraction > 0 else "not started")
        steps = f"{reached:,}/{planned:,} steps per seed checkpointed, " if planned else ""
        lines.append(f"{p.name:<{width}}  {what:<12}  {steps}{100 * fraction:.0f} % done, ≈ {left / 3600:.1f} h left"
                     + (f" (last attempt {rec['attempts'][-1]['status']})" if rec.get("attempts") else ""))
    n_done = sum(finished(results, p.name) is not None for p in programs)
    lines.append(f"{n_done}/{len(programs)} done; ≈ {left_total / 3600:.1f} h of programs left (one at a time), "
                 f"results in {results}")
    return lines


def git_committer(message_prefix: str, log=print, tries: int = 5):
    """An ``on_finished`` that commits a finished program's files (what RESULTS/.gitignore leaves: no
    checkpoints) in the git repository that holds RESULTS, only those paths, retrying while another git
    command holds the index."""
    def commit(name: str, paths: list[Path]) -> None:
        paths = [p for p in paths if p.exists()]
        repo = paths[0].parent
        rel = [str(p) for p in paths]
        for i in range(tries):
            # git in a session of its own: a Ctrl-C at the terminal (the campaign's stop) must not kill a commit
            add = subprocess.run(["git", "-C", str(repo), "add", "--", *rel], capture_output=True, text=True,
                                 start_new_session=True)
            if add.returncode == 0:
                msg = f"{message_prefix}: {name} finished"
                c = subprocess.run(["git", "-C", str(repo), "commit", "-q", "-m", msg, "--", *rel],
                                   capture_output=True, text=True, start_new_session=True)
                if c.returncode == 0:
                    log(f"[campaign] {name}: committed")
                    return
                err = c.stderr or c.stdout
            else:
                err = add.stderr
            if "index.lock" not in err:
                break
            time.sleep(2.0 * (i + 1))
        log(f"[campaign] {name}: not committed ({_tail_text(err)}); its results are in {paths[0]}")
    return commit
