"""Faults a long run meets (issue 19): damaged checkpoints are skipped and the resumed run still equals
the uninterrupted one; a failed write is one line and exit 1 with the last good checkpoint intact;
SIGINT/SIGTERM stop after the chunk with a checkpoint (exit 130/143) and the resumed run is bit-identical;
a second signal stops at once; comparisons and sweeps resume only what had not finished."""
import errno
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gedisc_jax import faults
from gedisc_jax.host.checkpoint import CHECKPOINT_DIR, DAMAGED_DIR, MANIFEST, verify, write_manifest
from helpers import CHECKPOINT_ARGS as ARGS, fail_writes, final_checkpoint

ROOT = Path(__file__).resolve().parents[1]
# orbax leaves an asyncio loop behind after a failed read or write, which Python reports when collecting it
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
PER_CHUNK = 16  # ARGS: 8 chunks of 16 iterations, a checkpoint after each (keep_checkpoints=2)


@pytest.fixture
def reference(checkpoint_reference):
    """An uninterrupted run of ARGS (conftest: one per session, its program shared with test_checkpoint)."""
    return checkpoint_reference


def _unfinished_copy(reference: Path, dest: Path) -> Path:
    """The reference run as it was before its last chunk's outputs: resume restores checkpoint 7 (or,
    if 7 is damaged, 6) and rewrites the rest."""
    shutil.copytree(reference, dest)
    for name in ("summary.json", "curve.png"):
        (dest / name).unlink()
    return dest


def _assert_same_run(run_dir: Path, reference: Path):
    for name in ("eval.csv", "metrics.csv"):
        assert (run_dir / name).read_bytes() == (reference / name).read_bytes(), name
    ref_state, state = final_checkpoint(reference), final_checkpoint(run_dir)
    assert ref_state.keys() == state.keys()
    for k in ref_state:
        np.testing.assert_array_equal(state[k], ref_state[k], err_msg=k)


def _failed_run(main, tmp_path, capsys):
    """Run ARGS into tmp_path expecting a fault: exit 1; (the run directory, the stderr lines)."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(ARGS + [f"out={tmp_path}"])
    assert e.value.code == 1
    (run_dir,) = tmp_path.iterdir()
    return run_dir, capsys.readouterr().err.splitlines()


def _data_files(step_dir: Path) -> list[Path]:
    return sorted((step_dir / "state").rglob("d/*"), key=lambda p: -p.stat().st_size)


def _truncate(step_dir: Path):
    for f in _data_files(step_dir):
        with open(f, "r+b") as fh:
            fh.truncate(f.stat().st_size // 3)


def _flip_bit(step_dir: Path):
    f = _data_files(step_dir)[0]  # the largest: the replay buffer's chunk
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x10
    f.write_bytes(bytes(data))


def _truncate_and_rechecksum(step_dir: Path):
    """Damage that the checksums cannot see (as if the files were bad before they were hashed): orbax's
    read-back is what finds it."""
    _truncate(step_dir)
    write_manifest(step_dir)


@pytest.mark.parametrize("damage, reason", [(_truncate, "does not match its checksum"),
                                            (_flip_bit, "does not match its checksum"),
                                            (_truncate_and_rechecksum, "cannot be read back")])
def test_damaged_latest_checkpoint_is_skipped_and_the_resumed_run_equals_the_uninterrupted(
        reference, tmp_path, capsys, damage, reason):
    from experiments.run import main

    run_dir = _unfinished_copy(reference, tmp_path / "run")
    assert verify(run_dir / CHECKPOINT_DIR / "7") is None and verify(run_dir / CHECKPOINT_DIR / "6") is None
    damage(run_dir / CHECKPOINT_DIR / "7")
    capsys.readouterr()
    main([f"resume={run_dir}", "progress=false"])
    err = capsys.readouterr().err.splitlines()
    damaged = [line for line in err if "is damaged" in line]
    assert len(damaged) == 1 and f"{run_dir / CHECKPOINT_DIR / '7'} is damaged" in damaged[0] and reason in damaged[0]
    assert damaged[0].startswith("warning: ") and damaged[0].endswith("skipped")
    assert (run_dir / DAMAGED_DIR / "7").is_dir()  # set aside, not deleted
    assert (run_dir / "summary.json").is_file()
    _assert_same_run(run_dir, reference)  # resumed from 6: chunk 7 recomputed, bit-identical
    assert verify(run_dir / CHECKPOINT_DIR / "7") is None  # the new checkpoint 7


def test_no_usable_checkpoint_is_one_line_and_exit_2(reference, tmp_path, capsys):
    from experiments.run import main

    run_dir = _unfinished_copy(reference, tmp_path / "run")
    _flip_bit(run_dir / CHECKPOINT_DIR / "7")
    (run_dir / CHECKPOINT_DIR / "6" / MANIFEST).unlink()  # as if its save had been cut short
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main([f"resume={run_dir}", "progress=false"])
    assert e.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert [line.split(" is damaged")[0] for line in err[:2]] == [
        f"warning: checkpoint {run_dir / CHECKPOINT_DIR / n}" for n in ("7", "6")]
    assert "has no SHA256SUMS" in err[1]
    assert len(err) == 3 and err[2].startswith(f"error: no usable checkpoint under {run_dir / CHECKPOINT_DIR}")
    assert err[2].endswith("start it again")


def test_a_failed_append_leaves_whole_rows_and_a_failed_replace_the_old_file(tmp_path):
    log = faults.AppendFile(tmp_path / "eval.csv")
    log.append("seed,env_steps,return\r\n0,0,9.5\r\n")

    class HalfThenFull:  # the disk fills in the middle of the next rows
        def __init__(self, f):
            self.f = f

        def write(self, data):
            if len(data) > 4:
                return self.f.write(data[:len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def fileno(self):
            return self.f.fileno()

    log._f = HalfThenFull(log._f)
    with pytest.raises(faults.WriteFailed, match=r"eval.csv failed: No space left on device \[Errno 28\]"):
        log.append("0,4096,21.0\r\n1,4096,17.25\r\n")
    assert (tmp_path / "eval.csv").read_bytes() == b"seed,env_steps,return\r\n0,0,9.5\r\n"

    faults.atomic_write(tmp_path / "summary.json", "{}\n")
    def full_disk(fd):  # the temporary file is written, then the disk is full
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(os, "fsync", full_disk)
        with pytest.raises(faults.WriteFailed, match=r"summary.json failed: No space left on device"):
            faults.atomic_write(tmp_path / "summary.json", '{"env": "cartpole"}\n')
    assert (tmp_path / "summary.json").read_text() == "{}\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.csv", "summary.json"]  # no temporary left


# site[:n] -> the chunk whose write fails (None: after training); chunk c is saved as checkpoints/c
# (eval.csv: header, step 0, chunk 0, chunk 1; tb: 2 event files, then a flush per seed per chunk)
# (summary.json is written as config.yaml and the report files are: whole or not at all, tested above)
SITES = {"eval.csv:4": 1, "metrics.csv:4": 2, "tb:9": 1, "checkpoint:3": 2, "curve.png": None}


@pytest.mark.parametrize("site", SITES)
def test_a_write_that_fails_is_one_line_exit_1_and_the_last_checkpoint_stays(reference, tmp_path, capsys,
                                                                            monkeypatch, site):
    from experiments.run import main

    with pytest.MonkeyPatch.context() as patch:
        fail_writes(patch, site)
        run_dir, err = _failed_run(main, tmp_path, capsys)
    assert len(err) == 1, err
    name = site.split(":")[0]
    assert err[0].startswith(f"error: writing {run_dir}") and name.replace("tb", "tb/seed_") in err[0]
    assert "failed: No space left on device [Errno 28]" in err[0]
    good = [int(p.name) for p in (run_dir / CHECKPOINT_DIR).iterdir() if p.name.isdigit() and verify(p) is None]
    last = max(good)
    assert last == (SITES[site] - 1 if SITES[site] is not None else 7)
    assert (f"the last good checkpoint is {run_dir / CHECKPOINT_DIR / str(last)} (iteration {(last + 1) * PER_CHUNK}), "
            f"left intact; free some space, then continue with: python -m experiments.run resume={run_dir}") in err[0]
    assert not (run_dir / "summary.json").exists()
    assert not list((run_dir / CHECKPOINT_DIR).glob("*tmp*"))
    for log in ("eval.csv", "metrics.csv"):  # whole rows, the same as the uninterrupted run's so far
        if (run_dir / log).exists():
            text = (run_dir / log).read_bytes()
            assert text.endswith(b"\r\n") and (reference / log).read_bytes().startswith(text)
    if site == "metrics.csv:4":  # continue as the line says: the same run as the uninterrupted one
        main([f"resume={run_dir}", "progress=false"])
        _assert_same_run(run_dir, reference)


def test_a_checkpoint_write_refused_by_the_os_is_one_line(reference, tmp_path, capsys, monkeypatch):
    """A real OS failure inside orbax's and tensorstore's threads (a file-size limit: EFBIG, as a full disk
    fails them with ENOSPC): one line, the earlier checkpoint intact, nothing left of the failed one."""
    from experiments.run import main
    from gedisc_jax.host.checkpoint import Checkpoints

    save = Checkpoints.save

    def limited_save(self, chunk, *args):
        if chunk < 1:
            return save(self, chunk, *args)
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, hard))  # the state's data file is larger
        try:
            return save(self, chunk, *args)
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
            signal.signal(signal.SIGXFSZ, old_handler)

    monkeypatch.setattr(Checkpoints, "save", limited_save)
    run_dir, err = _failed_run(main, tmp_path, capsys)
    assert err == [f"error: writing {run_dir / CHECKPOINT_DIR / '1'} failed: File too large [Errno 27]; the last good "
                   f"checkpoint is {run_dir / CHECKPOINT_DIR / '0'} (iteration 16), left intact; fix the cause, then "
                   f"continue with: python -m experiments.run resume={run_dir}"]
    assert sorted(p.name for p in (run_dir / CHECKPOINT_DIR).iterdir()) == ["0"]
    assert verify(run_dir / CHECKPOINT_DIR / "0") is None


def test_sigint_saves_a_checkpoint_exits_130_and_the_resumed_run_is_bit_identical(reference, tmp_path, capsys,
                                                                                 monkeypatch):
    from experiments.run import main
    from gedisc_jax.reporting.results import RunWriter

    write_chunk = RunWriter.write_chunk
    calls = []

    def ctrl_c_in_chunk_4(self, *args):  # a real SIGINT, delivered while chunk 4 runs
        write_chunk(self, *args)
        calls.append(bool(args[2]))  # metrics come once per chunk (evaluations come in groups)
        if args[2] and sum(calls) == 4:  # chunk 3's metrics, read while chunk 4 runs
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(RunWriter, "write_chunk", ctrl_c_in_chunk_4)
    capsys.readouterr()
    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN in a shell's background job
    with pytest.raises(SystemExit) as e:
        main(ARGS + [f"out={tmp_path}", "checkpoint_every=48"])  # due at chunks 2 and 5: chunk 4 is saved for the stop
    assert e.value.code == 130
    assert signal.getsignal(signal.SIGINT) is before  # handlers restored
    (run_dir,) = tmp_path.iterdir()
    err = capsys.readouterr().err.splitlines()
    stopped = sorted(int(p.name) for p in (run_dir / CHECKPOINT_DIR).iterdir())
    assert stopped == [2, 4] and verify(run_dir / CHECKPOINT_DIR / "4") is None
    assert err == ["SIGINT: stopping after the chunk in flight (a second Ctrl-C stops at once)",
                   f"interrupted at iteration {5 * PER_CHUNK}; continue with: python -m experiments.run resume={run_dir}"]
    monkeypatch.setattr(RunWriter, "write_chunk", write_chunk)
    main([f"resume={run_dir}", "progress=false"])
    _assert_same_run(run_dir, reference)


def _start(code_or_module, args, cwd):
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{ROOT / 'tests'}", PYTHONUNBUFFERED="1")
    head = ["-m", code_or_module] if not code_or_module.startswith("import") else ["-c", code_or_module]
    return subprocess.Popen([sys.executable, *head, *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for_rows(path_glob, cwd: Path, rows: int, proc, timeout=600):
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        files = list(cwd.glob(path_glob))
        if files and files[0].read_text().count("\n") >= rows:
            return
        time.sleep(0.02)
    raise AssertionError(f"no {rows} rows in {path_glob}: {proc.poll()}")


def test_sigterm_without_checkpoints_saves_one_for_preemption_exits_143_and_resumes_exactly(reference, tmp_path):
    from experiments.run import main

    out = tmp_path / "out"
    proc = _start("experiments.run", ARGS + [f"out={out}", "checkpoint_every=0"], tmp_path)
    _wait_for_rows("out/*/metrics.csv", tmp_path, 1 + 2 * PER_CHUNK, proc)  # chunk 0's metrics: chunk 1 in flight
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 143, stderr[-2000:]
    (run_dir,) = out.iterdir()
    (step,) = [int(p.name) for p in (run_dir / CHECKPOINT_DIR).iterdir()]
    assert 1 <= step < 7 and verify(run_dir / CHECKPOINT_DIR / str(step)) is None
    assert stderr.splitlines() == [
        "SIGTERM: stopping after the chunk in flight (a second SIGTERM stops at once)",
        f"interrupted at iteration {(step + 1) * PER_CHUNK}; continue with: python -m experiments.run resume={run_dir}"]
    main([f"resume={run_dir}", "progress=false"])
    for name in ("eval.csv", "metrics.csv"):
        assert (run_dir / name).read_bytes() == (reference / name).read_bytes(), name


SLOW_RUN = ("import sys, time; from gedisc_jax.reporting.results import RunWriter; w = RunWriter.write_chunk; "
            "RunWriter.write_chunk = lambda self, *a: (w(self, *a), time.sleep(0.5))[0]; "
            "from experiments.run import main; from gedisc_jax.cli.process import run_command; run_command(main)")


def test_a_second_ctrl_c_stops_at_once_and_the_saved_checkpoints_stay(tmp_path):
    out = tmp_path / "out"
    proc = _start(SLOW_RUN, ARGS + [f"out={out}"], tmp_path)  # 0.5 s after each chunk's logs
    _wait_for_rows("out/*/metrics.csv", tmp_path, 1 + 2 * 2 * PER_CHUNK, proc)  # chunk 1's: checkpoint 0 is saved
    proc.send_signal(signal.SIGINT)
    assert proc.stderr.readline().startswith("SIGINT: stopping after the chunk in flight")
    t = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGINT and time.perf_counter() - t < 1.0
    (run_dir,) = out.iterdir()
    good = [p for p in (run_dir / CHECKPOINT_DIR).iterdir() if p.name.isdigit()]
    assert good and all(verify(p) is None for p in good)


def test_compare_interrupted_in_its_second_program_resumes_only_that_one(reference, tmp_path, capsys, monkeypatch):
    import experiments.compare as compare
    from gedisc_jax.host.compare import ABLATIONS
    from gedisc_jax.reporting.results import RunWriter

    # two variants of one program (eps_b is traced): the compiled program of the reference, whose config
    # (eps_b=0.45, GeDISC's default) is the second variant's
    monkeypatch.setitem(ABLATIONS, "faults", [("eps_b=0.3", ["eps_b=0.3"]), ("eps_b=0.45", ["eps_b=0.45"])])
    args = [a for a in ARGS if not a.startswith("algo=")] + ["ablation=faults", f"out={tmp_path / 'cmp'}"]
    write_chunk = RunWriter.write_chunk
    calls = []

    def sigterm_in_program_2(self, *a):
        write_chunk(self, *a)
        calls.append(bool(a[2]))  # metrics come once per chunk
        if a[2] and sum(calls) == 8 + 2:  # program 1's 8 chunks, program 2's first 2 (once: not on eval calls)
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(RunWriter, "write_chunk", sigterm_in_program_2)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        compare.main(args)
    assert e.value.code == 143
    (cmp_dir,) = (tmp_path / "cmp").iterdir()
    first, second = sorted((d for d in cmp_dir.iterdir() if d.is_dir()), key=lambda d: (d / "summary.json").exists())[::-1]
    assert (first / "summary.json").exists() and not (second / "summary.json").exists()
    err = capsys.readouterr().err.splitlines()
    assert err[-1] == (f"[2/2] eps_b=0.45 on cartpole: interrupted at iteration {2 * PER_CHUNK}; continue with: "
                       f"python -m experiments.compare resume={cmp_dir}")
    first_bytes = {p: p.read_bytes() for p in first.rglob("*") if p.is_file()}
    monkeypatch.setattr(RunWriter, "write_chunk", write_chunk)
    result = compare.main([f"resume={cmp_dir}"])
    assert "finished earlier" in capsys.readouterr().out
    assert {p: p.read_bytes() for p in first.rglob("*") if p.is_file()} == first_bytes  # not trained again
    assert sorted(d.name for d in cmp_dir.iterdir() if d.is_dir()) == sorted([first.name, second.name])
    assert [Path(s["run_dir"]).name for s in result["summaries"]] == [first.name, second.name]
    results = (cmp_dir / "results.md").read_text()
    assert "eps_b=0.3" in results and "eps_b=0.45" in results
    for name in ("eval.csv", "metrics.csv"):  # the resumed program equals the same program uninterrupted
        assert (second / name).read_bytes() == (reference / name).read_bytes(), name
    assert (first / "eval.csv").read_bytes() != (reference / "eval.csv").read_bytes()  # eps_b=0.3 differs
    with pytest.raises(SystemExit) as e:
        compare.main([f"resume={cmp_dir}"])
    assert e.value.code == 2 and "already finished" in capsys.readouterr().err


def test_sweep_resume_skips_the_finished_groups(tmp_path, capsys, monkeypatch):
    """The sweep's bookkeeping (groups kept exactly, only the unfinished one trained again) with a stand-in
    for the compiled program; a real SIGINT stops it between chunks."""
    import experiments.sweep as sweep_cli
    from gedisc_jax.host import runner
    from helpers import CARTPOLE_TINY

    trained = []

    def fake_run_sweep(cfg, hps, seeds, seed, chunks, on_chunk, stop, checked):
        assert checked  # the command checked every point before its directory was made
        (hp,) = hps
        n, iters = cfg.num_evals + 1, cfg.num_iterations
        trained.append(float(hp.eps_b))
        if len(trained) == 2 and interrupt:
            os.kill(os.getpid(), signal.SIGINT)  # delivered in the second group's first chunk
            if faults.stop_requested(stop):
                raise faults.interrupt(0, 4, None, None, None, None, stop)
        value = np.float32(hp.eps_b) * np.arange(seeds * n, dtype=np.float32).reshape(seeds, n) / 7
        return runner.RunResult(cfg=cfg, hp=hps, seeds=seeds, seed=seed,
                                eval_steps=cfg.eval_every * np.arange(n), eval_returns=value,
                                metrics={"n_act": np.full((seeds, iters), hp.eps_b, np.float32)},
                                final_state=None, compile_s=1.0, wall_s=2.0, train_s=1.0,
                                train_episodes={"train_return_all": value[:, -1] + 1})

    monkeypatch.setattr(runner, "run_sweep", fake_run_sweep)
    args = [f"{k}={v}" for k, v in CARTPOLE_TINY.items()] + ["seeds=2", "eps_b=[0.1,0.3]", "memory_gb=1e-9",
                                                            "progress=false"]
    interrupt = False
    sweep_cli.main(args + [f"out={tmp_path / 'whole'}"])
    interrupt, trained = True, []
    with pytest.raises(SystemExit) as e:
        sweep_cli.main(args + [f"out={tmp_path / 'cut'}"])
    assert e.value.code == 130 and trained == [0.1, 0.3]
    (cut,) = (tmp_path / "cut").iterdir()
    assert capsys.readouterr().err.splitlines()[-1] == (
        "interrupted at iteration 4 of group 2 of 2; 1 finished group(s) kept (a group in flight starts again: sweeps "
        f"save no checkpoints within a group); continue with: python -m experiments.sweep resume={cut}")
    interrupt, trained = False, []
    sweep_cli.main([f"resume={cut}"])
    assert trained == [0.3]  # group 1 was kept
    (whole,) = (tmp_path / "whole").iterdir()
    for name in ("sweep.csv", "point_0/eval.csv", "point_1/eval.csv", "point_1/metrics.csv"):
        assert (cut / name).read_bytes() == (whole / name).read_bytes(), name
    with pytest.raises(SystemExit) as e:
        sweep_cli.main([f"resume={cut}"])
    assert e.value.code == 2 and "already finished" in capsys.readouterr().err
