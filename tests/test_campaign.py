"""experiments.campaign: finished programs are never re-run, programs whose estimate does not fit are not
started, a running one is cut only at the reserve and recorded as unfinished, and the results are packed
into one tarball without checkpoints. The programs here are stand-ins (a tiny script that writes what
experiments.compare writes), so the logic is tested in seconds."""
from __future__ import annotations

import json
import sys
import tarfile
import textwrap

import pytest

import experiments
from experiments.campaign import main
from gedisc_jax.host import campaign as C

FAKE = textwrap.dedent('''
    import json, sys, time
    from pathlib import Path
    opts = dict(a.split("=", 1) for a in sys.argv[1:])
    out = Path(opts["out"])
    d = out / "compare_20270101-000000"
    (d / "run" / "checkpoints" / "3").mkdir(parents=True)
    (d / "run" / "checkpoints" / "3" / "state").write_text("big")
    (d / "run" / "eval.csv").write_text("seed,env_steps,return\\n0,0,1.0\\n")
    (d / "comparison.json").write_text(json.dumps({"programs": [{}], "runs": []}))
    print("started", flush=True)
    time.sleep(float(opts.get("sleep", 0)))
    if int(opts.get("rc", 0)):
        print("error: something broke", file=sys.stderr)
        raise SystemExit(int(opts["rc"]))
    (d / "comparison.json").write_text(json.dumps({"programs": [{}], "runs": [{"dir": "run"}]}))
    (d / "results.md").write_text("# results\\n")
''')


@pytest.fixture
def fake(tmp_path, monkeypatch):
    script = tmp_path / "fake_program.py"
    script.write_text(FAKE)
    monkeypatch.setattr(C.Program, "argv", lambda self, out: [sys.executable, str(script), *self.args, f"out={out}"])
    return tmp_path


def _plan(tmp_path, entries, name="plan.yaml"):
    import yaml

    path = tmp_path / name
    path.write_text(yaml.safe_dump({"results": str(tmp_path / "results" / "2027-01-01-tiny"), "programs": entries}))
    return path


def _status(results):
    state = json.loads((results / "campaign.json").read_text())
    return {n: (r["status"], len(r["attempts"])) for n, r in state["programs"].items()}


def test_skip_finish_cut_and_pack(fake, capsys):
    results = fake / "results" / "2027-01-01-tiny"
    entries = [{"name": "a", "args": ["sleep=0.1"], "estimate_s": 1},
               {"name": "big", "args": ["sleep=0.1"], "estimate_s": 1000},  # never fits: never started
               {"name": "c", "args": ["sleep=0.1"], "estimate_s": 1},
               {"name": "bad", "args": ["rc=1"], "estimate_s": 1}]
    plan = _plan(fake, entries)
    out = main([str(plan), "budget_s=60", "reserve_s=5", "report=false", f"pack={fake / 'OUT'}"])
    assert _status(results) == {"a": ("finished", 1), "big": ("pending", 0), "c": ("finished", 1), "bad": ("failed", 1)}
    assert not (results / "big").exists()
    assert json.loads((results / "a" / "DONE.json").read_text())["dir"] == "a/compare_20270101-000000"
    state = json.loads((results / "campaign.json").read_text())
    assert "something broke" in state["programs"]["bad"]["attempts"][0]["error"]
    assert "| a | compare | `sleep=0.1` | finished |" in (results / "campaign.md").read_text()
    # one tarball of the results dir, checkpoints left out
    assert out["tarball"] == str(fake / "OUT" / "2027-01-01-tiny.tgz")
    with tarfile.open(out["tarball"]) as tar:
        names = tar.getnames()
    assert "2027-01-01-tiny/a/compare_20270101-000000/run/eval.csv" in names
    assert "2027-01-01-tiny/campaign.json" in names and "2027-01-01-tiny/c/DONE.json" in names
    assert not [n for n in names if "checkpoints" in n]
    assert "2/4 finished" in capsys.readouterr().out

    # second call: the finished programs are not run again, the failed one is retried, big still does not fit
    a_log = (results / "a" / "log.txt").stat().st_mtime_ns
    main([str(plan), "budget_s=60", "reserve_s=5", "report=false", f"pack={fake / 'OUT'}"])
    assert _status(results) == {"a": ("finished", 1), "big": ("pending", 0), "c": ("finished", 1), "bad": ("failed", 2)}
    assert (results / "a" / "log.txt").stat().st_mtime_ns == a_log
    assert (results / "_unfinished" / "bad_1" / "log.txt").is_file()  # the earlier attempt, moved aside
    assert len(json.loads((results / "campaign.json").read_text())["sessions"]) == 2


def test_the_log_records_the_xla_flags_a_program_ran_with(fake, monkeypatch):
    """The host device count (XLA_FLAGS) lays out a CPU run, hence its float rounding: the log's second line."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=5")
    results = fake / "results" / "2027-01-01-tiny"
    main([str(_plan(fake, [{"name": "a", "args": ["sleep=0"], "estimate_s": 1}])), "budget_s=60", "reserve_s=5", "report=false",
          f"pack={fake / 'OUT'}"])
    first, second = (results / "a" / "log.txt").read_text().splitlines()[:2]
    assert first.startswith("# ") and " commit " in first
    assert second == "# XLA_FLAGS=--xla_force_host_platform_device_count=5"


def test_a_program_that_overruns_is_cut_at_the_reserve_and_rerun_from_scratch(fake):
    results = fake / "results" / "2027-01-01-tiny"
    plan = _plan(fake, [{"name": "slow", "args": ["sleep=60"], "estimate_s": 1}])
    main([str(plan), "budget_s=4", "reserve_s=1.5", "report=false", f"pack={fake / 'OUT'}"])
    state = json.loads((results / "campaign.json").read_text())
    (attempt,) = state["programs"]["slow"]["attempts"]
    assert attempt["status"] == "cut" and 2.0 <= attempt["wall_s"] < 3.5  # cut at budget − reserve
    assert not (results / "slow" / "DONE.json").exists()
    assert "started" in (results / "slow" / "log.txt").read_text().splitlines()  # the partial output is kept
    # the next estimate is ≥ 1.25 × the time it ran: with 2.5 s left it is not started again
    assert (attempt["progress_from"], attempt["progress_to"]) == (0.0, 0.0)  # no checkpoint: no measured rate
    slow = C.Program("slow", "compare", [], 1.0)
    assert C.time_left(slow, state["programs"]["slow"]) == C.estimate(slow, state["programs"]["slow"]) >= 1.25 * 2.0
    main([str(plan), "budget_s=4", "reserve_s=1.5", "report=false", f"pack={fake / 'OUT'}"])
    assert _status(results)["slow"] == ("cut", 1)
    # once it is quick (a changed plan, the same name), it runs from scratch; the cut attempt is moved aside
    plan = _plan(fake, [{"name": "slow", "args": ["sleep=0"], "estimate_s": 1}])
    main([str(plan), "budget_s=30", "reserve_s=1.5", "report=false", f"pack={fake / 'OUT'}"])
    assert _status(results)["slow"] == ("finished", 2)
    assert (results / "_unfinished" / "slow_1" / "log.txt").is_file()


def test_dry_run_starts_nothing(fake, capsys):
    results = fake / "results" / "2027-01-01-tiny"
    plan = _plan(fake, [{"name": f"p{i}", "args": [], "estimate_s": 100} for i in range(4)])
    out = main([str(plan), "budget_s=340", "reserve_s=30", "dry_run=true"])
    assert out["state"]["sessions"][0]["ran"] == ["p0", "p1", "p2"] and out["state"]["sessions"][0]["skipped"] == ["p3"]
    assert not any(results.glob("p*")) and not (results / "campaign.json").exists()


def test_parallel_programs_share_the_budget(fake):
    results = fake / "results" / "2027-01-01-tiny"
    plan = _plan(fake, [{"name": f"p{i}", "args": ["sleep=1.5"], "estimate_s": 2} for i in range(3)])
    out = main([str(plan), "budget_s=30", "reserve_s=1", "parallel=3", "report=false", f"pack={fake / 'OUT'}"])
    assert _status(results) == {f"p{i}": ("finished", 1) for i in range(3)}
    assert out["state"]["sessions"][0]["wall_s"] < 4.0  # side by side, not 3 × 1.5 s one after another
    # dry runs plan the slots: 4 programs of 100 s in 310 s fit two at a time, not one at a time
    plan = _plan(fake, [{"name": f"q{i}", "args": [], "estimate_s": 100} for i in range(4)], "plan2.yaml")
    two = main([str(plan), "budget_s=340", "dry_run=true", "parallel=2"])["state"]["sessions"][-1]
    assert two["ran"] == ["q0", "q1", "q2", "q3"] and two["skipped"] == []


@pytest.mark.parametrize("entries,message", [
    ([{"name": "x", "args": ["env=hopper"]}], "estimate_s=None must be a positive number"),
    ([{"name": "x", "module": "run", "estimate_s": 1}], "module='run' is not valid; choose one of: compare, sweep"),
    ([{"name": "x", "estimate_s": 1}, {"name": "x", "estimate_s": 1}], "name='x' is used twice"),
    ([{"name": "x", "args": ["out=/tmp"], "estimate_s": 1}], "args must not set out="),
])
def test_bad_plans_are_one_line_exit_2(tmp_path, capsys, entries, message):
    with pytest.raises(SystemExit) as e:
        main([str(_plan(tmp_path, entries)), "dry_run=true"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_only_starts_the_named_programs_and_leaves_the_rest_recorded(fake):
    """only=[c]: c runs; a (before it in the plan) is neither started nor dropped from the records and the
    campaign's table; a name not in the plan is one line naming the closest, exit 2, before anything runs."""
    results = fake / "results" / "2027-01-01-tiny"
    plan = _plan(fake, [{"name": "a", "args": ["sleep=0"], "estimate_s": 1},
                        {"name": "c", "args": ["sleep=0"], "estimate_s": 1}])
    main([str(plan), "budget_s=60", "reserve_s=5", "report=false", f"pack={fake / 'OUT'}", "only=[c]"])
    assert _status(results) == {"a": ("pending", 0), "c": ("finished", 1)}
    assert not (results / "a").exists()
    assert "| a | compare | `sleep=0` | pending |" in (results / "campaign.md").read_text()


def test_only_with_a_name_not_in_the_plan_is_one_line_exit_2(fake, capsys):
    plan = _plan(fake, [{"name": "ant_ppo", "args": ["sleep=0"], "estimate_s": 1}])
    with pytest.raises(SystemExit) as e:
        main([str(plan), "budget_s=60", "only=[ant_pop]"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: only: 'ant_pop' is not a program of the plan (closest: 'ant_ppo'); its programs: ant_ppo"]
    assert not (fake / "results").exists()


def test_the_paper_plan_resolves():
    """experiments/plans/paper-1M.yaml: 6 MJX tasks × 4 algorithms × 5 seeds × 1M, each a valid compare program."""
    from pathlib import Path

    from gedisc_jax.cli.compare import plan as compare_plan

    programs, results = C.load_plan(Path(experiments.__file__).parent / "plans" / "paper-1M.yaml")
    assert results.startswith("docs/results/") and len(programs) == 24
    pairs = set()
    for p in programs:
        q = compare_plan(p.args)
        (prog,) = q.programs
        assert (prog.cfg.total_steps, prog.run_opts["seeds"], prog.cfg.stagger_starts) == (1_000_000, 5, True)
        assert prog.cfg.batch_size == (1024 if prog.algo == "geppo" else 2048)  # Table II
        pairs.add((prog.env, prog.algo))
    assert {e for e, _ in pairs} == {"humanoid", "humanoidstandup", "ant", "halfcheetah", "hopper", "walker2d"}
    assert len(pairs) == 24


def test_help_names_no_machine_or_dated_path(capsys):
    """--help describes the command, not one machine's conventions: no $OUT default, no dated results path."""
    import re

    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    text = capsys.readouterr().out
    assert exit_info.value.code == 0
    assert "experiments/plans/paper-cpu.yaml status" in text and "usage: python -m experiments.campaign" in text
    assert "$OUT" not in text and "device" not in text
    assert not re.search(r"\d{4}-\d{2}-\d{2}", text), re.findall(r"\S*\d{4}-\d{2}-\d{2}\S*", text)


def test_pack_defaults_beside_the_results_even_with_out_set(fake, monkeypatch):
    results = fake / "results" / "2027-01-01-tiny"
    plan = _plan(fake, [{"name": "a", "args": ["sleep=0.1"], "estimate_s": 1}])
    monkeypatch.setenv("OUT", str(fake / "elsewhere"))
    out = main([str(plan), "budget_s=60", "reserve_s=5", "report=false"])
    assert out["tarball"] == str(results.parent / "2027-01-01-tiny.tgz")


def test_pack_checkpoints_keeps_the_newest_complete_checkpoint_of_unfinished_programs_only(fake):
    """pack_checkpoints=true: an unfinished program's runs travel with their newest complete checkpoint (the
    one a resume continues from) and nothing older, newer-but-incomplete or damaged; a finished program's
    checkpoints stay behind; so the tarball unpacked elsewhere resumes there."""
    results = fake / "results" / "2027-01-01-tiny"
    plan = _plan(fake, [{"name": "a", "args": ["sleep=0"], "estimate_s": 1},
                        {"name": "cut", "args": ["rc=1"], "estimate_s": 1}])
    main([str(plan), "budget_s=60", "reserve_s=5", "report=false", f"pack={fake / 'OUT'}"])
    run = results / "cut" / "compare_20270101-000000" / "run"
    for n, complete in ((3, True), (5, True), (7, False)):  # 7: a save cut short (no manifest)
        (run / "checkpoints" / str(n)).mkdir(parents=True, exist_ok=True)
        (run / "checkpoints" / str(n) / "state").write_text(f"state {n}")
        if complete:
            (run / "checkpoints" / str(n) / "SHA256SUMS").write_text("sums\n")
    (run / "checkpoints_damaged" / "9").mkdir(parents=True)
    (run / "checkpoints_damaged" / "9" / "state").write_text("bad")
    (results / "a" / "compare_20270101-000000" / "run" / "checkpoints" / "3" / "SHA256SUMS").write_text("sums\n")
    out = main([str(plan), "budget_s=1", "reserve_s=0", "report=false", "dry_run=false", "only=[a]",
                f"pack={fake / 'OUT'}", "pack_checkpoints=true"])
    with tarfile.open(out["tarball"]) as tar:
        names = set(tar.getnames())
    base = "2027-01-01-tiny/cut/compare_20270101-000000/run"
    assert {f"{base}/checkpoints/5/state", f"{base}/checkpoints/5/SHA256SUMS", f"{base}/eval.csv"} <= names
    assert not [n for n in names if "checkpoints/3" in n and "/cut/" in n]
    assert not [n for n in names if "checkpoints/7" in n or "checkpoints_damaged" in n]
    assert not [n for n in names if "/a/" in n and "checkpoints" in n]  # finished: its checkpoints stay behind
    # without the option, no checkpoint at all
    out = main([str(plan), "budget_s=1", "reserve_s=0", "report=false", "only=[a]", f"pack={fake / 'OUT'}"])
    with tarfile.open(out["tarball"]) as tar:
        assert not [n for n in tar.getnames() if "checkpoints" in n]


def test_pack_checkpoints_must_be_true_or_false(fake, capsys):
    plan = _plan(fake, [{"name": "a", "args": ["sleep=0"], "estimate_s": 1}])
    with pytest.raises(SystemExit) as exit_info:
        main([str(plan), "pack_checkpoints=newest"])
    assert exit_info.value.code == 2
    assert "pack_checkpoints='newest' must be true or false" in capsys.readouterr().err
