"""Checkpoints and exact resume: a run killed with SIGKILL and resumed ends bit-identical to an
uninterrupted one; NaN/Inf stops a run with the iteration and seed named."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import CHECKPOINT_ARGS as ARGS, final_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def _start(args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "experiments.run", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_killed_and_resumed_run_is_bit_identical(tmp_path, checkpoint_reference):
    ref_dir, cut_out = checkpoint_reference, tmp_path / "killed"  # uninterrupted, in this process

    killed = _start(ARGS + [f"out={cut_out}"], tmp_path)
    deadline = time.time() + 900
    while time.time() < deadline:  # SIGKILL as soon as the first checkpoint is complete (chunk 0 of 8)
        dirs = list(cut_out.glob("*/checkpoints/0"))
        if dirs and (dirs[0] / "SHA256SUMS").exists():  # written once the save is complete
            break
        time.sleep(0.02)
    killed.send_signal(signal.SIGKILL)
    killed.wait(timeout=60)
    (run_dir,) = cut_out.iterdir()
    assert not (run_dir / "summary.json").exists(), "the run finished before it could be killed"
    assert killed.returncode == -signal.SIGKILL

    resumed = _start([f"resume={run_dir}", "progress=false"], tmp_path)
    out, err = resumed.communicate(timeout=900)
    assert resumed.returncode == 0, err[-2000:]
    assert "resuming" in out
    for name in ("eval.csv", "metrics.csv"):
        assert (run_dir / name).read_bytes() == (ref_dir / name).read_bytes(), name
    ref_state, state = final_checkpoint(ref_dir), final_checkpoint(run_dir)
    assert ref_state.keys() == state.keys()
    for k in ref_state:
        np.testing.assert_array_equal(state[k], ref_state[k], err_msg=k)


def test_resume_refuses_finished_runs_and_other_overrides(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cases = [([f"resume={tmp_path}"], "not a run directory"),
             ([f"resume={tmp_path}", "seeds=3"], "cannot be combined with resume=")]
    (tmp_path / "done").mkdir()
    (tmp_path / "done" / "config.yaml").write_text("env: inverted_pendulum\n")
    (tmp_path / "done" / "summary.json").write_text("{}")
    cases.append(([f"resume={tmp_path / 'done'}"], "already finished"))
    for args, message in cases:
        res = subprocess.run([sys.executable, "-m", "experiments.run", *args], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 2 and message in res.stderr and res.stderr.count("\n") == 1, res.stderr


def test_nan_stops_the_run_naming_iteration_and_seed(checkpoint_reference):
    from gedisc_jax.host.runner import NonFiniteError, run
    from helpers import config_from_overrides

    # CartPole: after the overflow MJX's solver would run every remaining step at its iteration limit.
    # The checkpoint reference's program (2 seeds, 8 chunks), which the session holds: a learning rate that
    # overflows the params needs no new program (hyperparameters are traced).
    cfg, hp, opts = config_from_overrides(ARGS)
    with pytest.raises(NonFiniteError, match=r"NaN/Inf in params, loss or gradients at iteration \d+ of seed [01]"):
        run(cfg, hp.replace(lr_init=1e38, lr_floor=1e38), seeds=opts["seeds"], seed=opts["seed"],
            chunks=opts["chunks"])


def test_a_checkpoint_saved_on_another_device_count_is_padded_anew(tmp_path):
    """3 runs saved on 2 devices (padded to 4 rows: seed 0 repeated) restore into 1 device's 3 rows and into
    a 6-row layout (rows 0, 1, 2, 0, 1, 2), the runs' values unchanged; the logs come back as saved."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from gedisc_jax.host.checkpoint import Checkpoints

    def layout(rows, devices):
        return NamedSharding(Mesh(np.array(jax.devices()[:devices]), ("seeds",)), PartitionSpec("seeds"))

    runs = 3
    params = np.arange(runs * 5, dtype=np.float32).reshape(runs, 5) * 1.5
    step = np.array([7, 8, 9], np.int32)
    padded = np.arange(4) % runs
    saved = {"params": jax.device_put(params[padded], layout(4, 2)), "step": jax.device_put(step[padded], layout(4, 2))}
    evals = [np.array([[1.0], [2.0], [3.0]])]
    metrics = [{"value_loss": np.array([[0.5], [0.25], [0.125]])}]
    Checkpoints(tmp_path, every_iterations=1, iterations_per_chunk=1).save(0, saved, evals, metrics)

    for rows, devices in ((3, 1), (6, 2), (4, 2)):
        abstract = {k: jax.ShapeDtypeStruct((rows,) + v.shape[1:], v.dtype, sharding=layout(rows, devices))
                    for k, v in saved.items()}
        chunk, state, got_evals, got_metrics = Checkpoints(tmp_path, 1, 1).restore(abstract)
        again = np.arange(rows) % runs
        assert chunk == 0
        np.testing.assert_array_equal(np.asarray(state["params"]), params[again])
        np.testing.assert_array_equal(np.asarray(state["step"]), step[again])
        assert state["params"].sharding == abstract["params"].sharding
        np.testing.assert_array_equal(got_evals, evals[0])
        np.testing.assert_array_equal(got_metrics["value_loss"], metrics[0]["value_loss"])
