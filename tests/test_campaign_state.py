"""The campaign's bookkeeping without training: ``commit=true`` commits exactly a finished program's files (no
checkpoints, nothing else of the tree, even while another git command holds the index for a moment), and
``status`` reads a results directory as it stands (done, in progress with its steps, not started)."""
from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path

import pytest

from gedisc_jax.host import campaign as C


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=True).stdout


def test_commit_keeps_exactly_the_finished_programs_files(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    _git(repo, "config", "user.email", "t@t")
    _git(repo, "config", "user.name", "t")
    (repo / "other.py").write_text("x = 1\n")
    _git(repo, "add", "other.py")
    _git(repo, "commit", "-qm", "start")
    (repo / "other.py").write_text("x = 2  # someone's uncommitted work\n")
    results = repo / "docs" / "results" / "cpu"
    run = results / "hopper_ppo" / "compare_1" / "run"
    (run / "checkpoints" / "7").mkdir(parents=True)
    (run / "checkpoints" / "7" / "state").write_text("big")
    (run / "eval.csv").write_text("seed,env_steps,return\n0,0,1.0\n")
    (results / "hopper_ppo" / "DONE.json").write_text("{}")
    (results / "hopper_ppo" / C.PID_FILE).write_text("123\n")
    (results / "campaign.json").write_text("{}")
    (results / "campaign.md").write_text("# campaign\n")
    (results / ".gitignore").write_text(C.RESULTS_GITIGNORE)
    (results / "later_program").mkdir()
    (results / "later_program" / "log.txt").write_text("running")
    lines = []
    lock = repo / ".git" / "index.lock"
    lock.write_text("")  # another git command holds the index for a moment
    threading.Timer(1.0, lock.unlink).start()
    C.git_committer("campaign paper-cpu", log=lines.append)(
        "hopper_ppo", [results / "hopper_ppo", results / C.STATE, results / "campaign.md", results / ".gitignore"])
    assert lines == ["[campaign] hopper_ppo: committed"]
    assert _git(repo, "log", "-1", "--format=%s").strip() == "campaign paper-cpu: hopper_ppo finished"
    committed = sorted(_git(repo, "show", "--name-only", "--format=", "HEAD").split())
    prefix = "docs/results/cpu/"
    assert committed == [prefix + p for p in (".gitignore", "campaign.json", "campaign.md", "hopper_ppo/DONE.json",
                                              "hopper_ppo/compare_1/run/eval.csv")]
    assert _git(repo, "status", "--short", "other.py").strip() == "M other.py"  # left as it was


def _in_progress(out: Path, arg: str, eval_rows: str) -> Path:
    """A comparison of one program started in ``out`` (total_steps 4,000 in 4 chunks of 2 evaluation periods)
    whose run has evaluated ``eval_rows``."""
    run = out / "compare_1" / "run_b"
    run.mkdir(parents=True)
    (out / "compare_1" / "comparison.json").write_text(json.dumps(
        {"command": ["python", "-m", "experiments.compare", arg], "programs": [{}], "runs": [], "started": {"1": "run_b"}}))
    (run / "config.yaml").write_text("total_steps: 4000\neval_every: 500\nchunks: 4\n")
    (run / "eval.csv").write_text("seed,env_steps,return\n" + eval_rows)
    return run


def test_status_reads_done_in_progress_and_not_started(tmp_path):
    results = tmp_path / "results"
    programs = [C.Program("a", "compare", ["algo=ppo"], 100.0), C.Program("b", "compare", ["algo=gedisc"], 1000.0),
                C.Program("c", "compare", ["algo=disc"], 500.0)]
    (results / "a").mkdir(parents=True)
    (results / "a" / C.DONE).write_text(json.dumps({"wall_s": 90.0, "dir": "a/compare_1"}))
    run = _in_progress(results / "b", "algo=gedisc", "0,0,1\n0,1000,2\n1,1000,2\n0,1500,2\n1,1500,2\n")
    assert C.progress(programs[1], results) == (0.0, 0, 4000)  # evaluated to 1,500 but nothing checkpointed
    for chunk, complete in ((0, True), (1, False)):  # chunk 0's save completed, chunk 1's was cut
        (run / "checkpoints" / str(chunk)).mkdir(parents=True)
        if complete:
            (run / "checkpoints" / str(chunk) / "SHA256SUMS").write_text("")
    attempt = {"status": "cut", "wall_s": 720.0, "progress_from": 0.0, "progress_to": 0.25}
    (results / C.STATE).write_text(json.dumps({"programs": {"b": {"attempts": [attempt]}}}))
    lines = C.status_lines(programs, results)
    assert lines[0].split()[:2] == ["a", "done"]
    assert "in progress" in lines[1] and "1,000/4,000 steps per seed checkpointed" in lines[1]
    assert "25 % done" in lines[1]
    assert "≈ 0.6 h left" in lines[1]  # its own rate: 720 s for a quarter, 2,160 s to go (the plan's: 770 s)
    assert "not started" in lines[2] and "≈ 0.1 h left" in lines[2]  # the plan's 500 s
    assert lines[3].startswith("1/3 done; ≈ 0.7 h of programs left")
    assert C.progress(programs[1], results) == (0.25, 1000, 4000)


def test_a_program_in_progress_resumes_only_from_the_commit_it_started_with(tmp_path):
    results = tmp_path / "results"
    program = C.Program("b", "compare", ["algo=gedisc"], 1000.0)
    run = _in_progress(results / "b", "algo=gedisc", "0,0,1\n0,1000,2\n")
    (results / "b" / "log.txt").write_text("# 2026-12-18T15:29:51 commit aaaa111: -m experiments.compare\nsteps\n"
                                          "# 2026-12-18T17:00:00 commit bbbb222: -m experiments.compare resume=x\n")
    assert C.started_commit(results / "b") == "aaaa111"  # the start, not the latest resume
    C.check_same_commit([program], results, "cccc333")  # no checkpoint yet: it restarts its run, any code may
    (run / "checkpoints" / "3").mkdir(parents=True)
    (run / "checkpoints" / "3" / "SHA256SUMS").write_text("")
    C.check_same_commit([program], results, "aaaa111")  # the same code: fine
    import pytest

    with pytest.raises(C.CampaignBusy, match="program b was started at commit aaaa111 and this checkout is "
                                             "cccc333: resume it from a checkout of that commit"):
        C.check_same_commit([program], results, "cccc333")
    # a campaign told to run only other programs leaves b as it is: newer code may run those
    other = C.Program("d", "compare", ["algo=ppo"], 1e9)  # never fits: nothing starts
    with pytest.raises(C.CampaignBusy, match="program b was started at commit aaaa111"):
        C.campaign([program, other], results, budget_s=5, reserve_s=1, log=lambda line: None)
    state = C.campaign([program, other], results, budget_s=5, reserve_s=1, log=lambda line: None, only=["d"])
    assert (state["programs"]["b"]["status"], state["programs"]["d"]["status"]) == ("pending", "pending")
    (results / "b" / C.DONE).write_text("{}")  # finished: the next program may use newer code
    C.check_same_commit([program], results, "cccc333")


def test_a_program_that_finished_while_no_campaign_watched_is_recorded_not_rerun(tmp_path):
    """The campaign was killed while its program went on and finished (it runs in its own session): the next
    campaign writes its DONE.json, records it, hands it to on_finished, and starts nothing."""
    results = tmp_path / "results"
    d = results / "a" / "compare_1"
    d.mkdir(parents=True)
    (d / "comparison.json").write_text(json.dumps({"command": ["python", "-m", "experiments.compare", "algo=ppo"],
                                                   "programs": [{}], "runs": [{"dir": "run"}], "started": {"1": "run"}}))
    (d / "results.md").write_text("# results\n")
    (results / "a" / "log.txt").write_text("# 2026-12-18T15:29:51 commit aaaa111: -m experiments.compare\n")
    (results / "a" / C.PID_FILE).write_text("999999999\n")  # its process has ended
    kept, lines = [], []
    state = C.campaign([C.Program("a", "compare", ["algo=ppo"], 10.0)], results, budget_s=60, reserve_s=1,
                       log=lines.append, on_finished=lambda name, paths: kept.append(name))
    assert kept == ["a"] and lines == ["[campaign] a: finished while no campaign watched it; recorded"]
    assert json.loads((results / "a" / C.DONE).read_text())["dir"] == "a/compare_1"
    assert state["programs"]["a"]["status"] == "finished"
    assert state["programs"]["a"]["attempts"][-1]["commit"] == "aaaa111"
    assert not (results / "a" / C.PID_FILE).exists()
    # status: done, its wall time unknown (no campaign timed it)
    assert C.status_lines([C.Program("a", "compare", ["algo=ppo"], 10.0)], results)[0].split() == \
        ["a", "done", "?", "s", "a/compare_1"]


def test_attempt_walls_sum_the_attempts_of_the_programs_directory():
    """A program's wall time: the recorded attempts from its last fresh start on (a command without resume=),
    leaving out attempts started more than a minute before its directory was; incomplete when the first one
    counted is a resume (its fresh start was never recorded: the campaign was killed)."""
    fresh = ["-m", "experiments.compare", "env=cartpole", "out=r/p"]
    resume = ["-m", "experiments.compare", "resume=r/p/compare_20261224-100000"]
    a = lambda started, wall, cmd: {"started": started, "wall_s": wall, "command": cmd}  # noqa: E731
    # fresh, cut, resumed twice: all three
    attempts = [a("2026-12-24T09:59:58", 100.0, fresh), a("2026-12-24T11:00:00", 50.5, resume),
                a("2026-12-24T12:00:00", 7.0, resume)]
    assert C.attempt_walls(attempts, "2026-12-24T10:00:00") == ([100.0, 50.5, 7.0], True)
    # an older directory's attempts (moved aside: started before this one) and an unwatched finish (no wall)
    older = [a("2026-12-23T08:00:00", 900.0, fresh), a("2026-12-23T09:00:00", 300.0, resume)]
    unwatched = {"status": "finished", "note": "finished while no campaign watched it", "commit": "x", "dir": "p/d"}
    assert C.attempt_walls(older + attempts + [unwatched], "2026-12-24T10:00:00") == ([100.0, 50.5, 7.0], True)
    # without the directory's time a fresh start still resets the sum
    assert C.attempt_walls(older + attempts, None) == ([100.0, 50.5, 7.0], True)
    # the fresh start unrecorded: only resumes, so a lower bound
    assert C.attempt_walls(attempts[1:], "2026-12-24T10:00:00") == ([50.5, 7.0], False)
    assert C.attempt_walls([], None) == ([], False)
    assert C._dir_started("p/compare_20261224-100000") == "2026-12-24T10:00:00"
    assert C._dir_started("p/somewhere") is None


def test_time_left_is_the_measured_rate_over_the_attempts_else_the_plans_estimate():
    """A program's time left: wall ÷ the fraction of it the attempts' checkpoints gained, summed over every
    attempt that recorded both ends (one that gained nothing, e.g. stopped before its first checkpoint, still
    counts its wall); without such a record, the plan's estimate for what is left."""
    p = C.Program("b", "compare", ["algo=gedisc"], 1000.0)
    a = lambda wall, lo, hi: {"status": "cut", "wall_s": wall, "progress_from": lo, "progress_to": hi}  # noqa: E731
    # an unrecorded first attempt took it to 0.4; then 600 s for 0.4 -> 0.6 and 100 s lost at a stop
    rec = {"attempts": [{"status": "cut", "wall_s": 50.0}, a(600.0, 0.4, 0.6), a(100.0, 0.6, 0.6)]}
    assert C.time_left(p, rec, 0.6) == pytest.approx(700.0 / 0.2 * 0.4)
    # only from the last fresh start on: an earlier directory (moved aside, maybe other arguments) is not counted
    fresh = {**a(300.0, 0.0, 0.5), "command": ["-m", "experiments.compare", "algo=gedisc"]}
    resumed = {**a(100.0, 0.5, 0.6), "command": ["-m", "experiments.compare", "resume=b/compare_1"]}
    assert C.time_left(p, {"attempts": [a(9000.0, 0.0, 0.1), fresh, resumed]}, 0.6) == pytest.approx(400.0 / 0.6 * 0.4)
    # nothing gained yet: the plan's estimate (at least 1.25 x the longest cut attempt)
    assert C.time_left(p, {"attempts": [a(100.0, 0.0, 0.0)]}, 0.0) == C.estimate(p, {"attempts": [a(100.0, 0, 0)]})
    assert C.time_left(p, {"attempts": [a(2000.0, 0.0, 0.0)]}, 0.0) == 2500.0
    assert C.time_left(p, {}, 0.5) == pytest.approx(1000.0 * 0.5 + 20.0)  # plan's: what is left + 2 % compile


def test_source_commit_never_writes_the_index(tmp_path, monkeypatch):
    """The commit a program runs is read without taking .git/index.lock: a plain ``git status`` of a file whose
    stat data changed rewrites the index under that lock, and a campaign killed meanwhile (the kill test does
    it to the repository it runs in) would leave the lock behind and stop every later commit."""
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "f").write_text("a\n")
    _git(repo, "add", "f")
    _git(repo, "-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "x")
    head = _git(repo, "rev-parse", "HEAD").strip()
    time.sleep(1.1)
    (repo / "f").touch()  # same content, new mtime: the index's stat data is stale
    index = (repo / ".git" / "index").read_bytes()
    monkeypatch.chdir(repo)
    assert C.source_commit() == head
    assert (repo / ".git" / "index").read_bytes() == index  # not rewritten: no lock was taken
    _git(repo, "status", "--porcelain")  # a plain status does rewrite it (what this test guards against)
    assert (repo / ".git" / "index").read_bytes() != index
    (repo / "f").write_text("b\n")
    assert C.source_commit() == head + "+dirty"
