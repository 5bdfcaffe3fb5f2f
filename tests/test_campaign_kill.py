"""A campaign of real (tiny, gymnax CartPole) programs killed with SIGKILL — the campaign and every program
process, as when work stops at a time limit — inside a program, during a checkpoint write and between
programs, then started again, finishes every program, never re-runs a finished one, resumes the unfinished
one from its newest good checkpoint (not from zero), and, JAX-native env, ends with eval.csv and
metrics.csv byte-identical to an uninterrupted campaign's. A SIGTERM to the campaign alone stops it as a
user would: its program saves a checkpoint after the chunk in flight, the attempt is recorded as a cut, one
line says how to continue, and the program's DONE.json adds up its recorded attempts."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from gedisc_jax.host import campaign as C
from tests.helpers import CHECKPOINT_ARGS

ROOT = Path(__file__).resolve().parents[1]
PROGRAMS = [{"name": "p1", "args": CHECKPOINT_ARGS, "estimate_s": 60},
            {"name": "p2", "args": [a for a in CHECKPOINT_ARGS if a != "algo=gedisc"] + ["algo=ppo"], "estimate_s": 60}]


def _plan(tmp_path: Path, results: Path) -> Path:
    plan = tmp_path / f"plan_{results.name}.yaml"
    cache = f"compile_cache={tmp_path / 'xla'}"  # every start after the first reuses the compiled programs
    programs = [{**p, "args": p["args"] + [cache]} for p in PROGRAMS]
    plan.write_text(yaml.safe_dump({"results": str(results), "programs": programs}))
    return plan


def _start(plan: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # the CLI must order its lines itself
    env["PYTHONPATH"] = str(ROOT)
    cmd = [sys.executable, "-m", "experiments.campaign", str(plan), "budget_s=600", "report=false",
           f"pack={plan.parent / 'packs'}"]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def _kill_everything(proc: subprocess.Popen, results: Path) -> None:
    """SIGKILL the campaign and every program group it started (they run in their own sessions)."""
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    for pid_file in results.glob("*/RUNNING.pid"):
        try:
            os.killpg(int(pid_file.read_text()), signal.SIGKILL)
        except (ProcessLookupError, ValueError):
            pass
    time.sleep(0.5)


def _wait_for(condition, proc: subprocess.Popen, timeout: float = 300.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if (found := condition()) is not None:
            return found
        if proc.poll() is not None:
            pytest.fail(f"the campaign ended before the kill point: {proc.stdout.read()[-2000:]}")
        time.sleep(0.02)
    pytest.fail("kill point not reached in time")


def _run_dir(results: Path, name: str) -> Path | None:
    runs = [d for d in results.glob(f"{name}/compare_*/cartpole_*") if d.is_dir()]
    return runs[0] if runs else None


def _complete_checkpoints(results: Path, name: str) -> list[Path]:
    run = _run_dir(results, name)
    if run is None or not (run / "checkpoints").is_dir():
        return []
    return sorted((p for p in (run / "checkpoints").iterdir() if p.name.isdigit() and (p / "SHA256SUMS").is_file()),
                  key=lambda p: int(p.name))


def _logs(results: Path) -> dict:
    out = {}
    for name in ("p1", "p2"):
        run = _run_dir(results, name)
        out[name] = {f: (run / f).read_bytes() for f in ("eval.csv", "metrics.csv")}
    return out


def test_sigkill_at_several_points_then_resume_equals_an_uninterrupted_campaign(tmp_path):
    # uninterrupted
    reference = tmp_path / "reference"
    proc = _start(_plan(tmp_path, reference))
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out[-3000:]
    expected = _logs(reference)

    results = tmp_path / "killed"
    plan = _plan(tmp_path, results)
    # 1. inside program 1, once it has saved two checkpoints
    proc = _start(plan)
    _wait_for(lambda: True if len(_complete_checkpoints(results, "p1")) >= 2 else None, proc)
    _kill_everything(proc, results)
    assert not (results / "p1" / "DONE.json").exists()
    # 2. during a checkpoint write: the newest checkpoint is left without its SHA256SUMS (the mark of a
    # complete save) and with a truncated file, as a kill in the middle of the save leaves it
    *_, newest = _complete_checkpoints(results, "p1")
    (newest / "SHA256SUMS").unlink()
    biggest = max((f for f in newest.rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)
    biggest.write_bytes(biggest.read_bytes()[: biggest.stat().st_size // 2])
    resumed_from = int(_complete_checkpoints(results, "p1")[-1].name)
    # 3. between programs: as soon as program 1 has finished
    proc = _start(plan)
    _wait_for(lambda: True if (results / "p1" / "DONE.json").exists() else None, proc)
    _kill_everything(proc, results)
    log1 = (results / "p1" / "log.txt").read_text()
    assert "resume=" in log1 and "from its newest usable checkpoint" in log1, log1[-3000:]  # continued, not restarted
    # ... from the newest good checkpoint: the damaged one was set aside, not restored
    assert (_run_dir(results, "p1") / "checkpoints_damaged" / newest.name).is_dir()
    assert int(newest.name) > resumed_from
    # 4. SIGTERM to the campaign process alone, inside program 2 once it has saved a checkpoint of this start
    def newest_p2() -> int:
        return max([int(c.name) for c in _complete_checkpoints(results, "p2")], default=-1)

    before = newest_p2()
    proc = _start(plan)
    _wait_for(lambda: True if newest_p2() > before else None, proc)
    program_group = int((results / "p2" / "RUNNING.pid").read_text())
    os.kill(proc.pid, signal.SIGTERM)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 143, out[-3000:]
    lines = out.strip().splitlines()
    assert "[campaign] SIGTERM: stopping; each running program stops after its chunk in flight" in out, out[-3000:]
    assert lines[-1] == (f"[campaign] stopped by SIGTERM: 1/2 finished; p2 saved a checkpoint and will resume; "
                         f"continue with: python -m experiments.campaign {plan} budget_s=600 report=false "
                         f"pack={plan.parent / 'packs'}"), lines[-3:]
    assert not (results / "p2" / "RUNNING.pid").exists() and not (results / "p2" / "DONE.json").exists()
    with pytest.raises(ProcessLookupError):  # the program's process group is gone
        os.killpg(program_group, 0)
    last = json.loads((results / "campaign.json").read_text())["programs"]["p2"]["attempts"][-1]
    assert last["status"] == "cut" and last["stopped_by"] == "SIGTERM" and last["rc"] == 143, last
    # how far the attempt took program 2 (its checkpoints), which is what its measured rate is made of
    assert last["progress_from"] < last["progress_to"] < 1.0, last
    p2 = {q.name: q for q in C.load_plan(plan)[0]}["p2"]
    assert last["progress_to"] == round(C.progress(p2, results)[0], 6), last
    newest = int(_complete_checkpoints(results, "p2")[-1].name)  # saved after the chunk in flight: nothing lost
    assert f"interrupted at iteration {(newest + 1) * 16}; continue with" in (results / "p2" / "log.txt").read_text()
    # 5. the last start finishes what is left and runs nothing twice
    proc = _start(plan)
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out[-3000:]
    state = json.loads((results / "campaign.json").read_text())
    assert state["programs"]["p1"]["status"] == "finished" and state["programs"]["p2"]["status"] == "finished"
    assert "p1: starting" not in out  # finished: never started again
    assert not (results / "_unfinished" / "p1_1").exists()  # program 1 was never thrown away and restarted
    assert _logs(results) == expected
    # program 2's wall time is the sum of its two recorded attempts (the stopped one and the last)
    done = json.loads((results / "p2" / "DONE.json").read_text())
    walls = [a["wall_s"] for a in state["programs"]["p2"]["attempts"][-2:]]
    assert done["attempts"] == 2 and done["attempt_wall_s"] == walls and done["wall_s"] == round(sum(walls), 1)
    final = state["programs"]["p2"]["attempts"][-1]
    assert (final["progress_from"], final["progress_to"]) == (last["progress_to"], 1.0), final
