"""The seed axis sharded over the two host devices gives the same run as on one device.

The one-device run is a subprocess (the device count is fixed when jax starts). Four seeds: two per
device, the layout that deadlocked XLA:CPU while the orthogonal initializer was a batched LAPACK QR."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from gedisc_jax import preset
from gedisc_jax.host.runner import padded_runs, run, seed_sharding
from helpers import CARTPOLE_TINY

ROOT = Path(__file__).resolve().parents[1]
CONFIG = CARTPOLE_TINY
SEEDS = 4
METRICS = ("value_loss", "policy_loss", "n_act", "mean_rho_prime", "alpha_is")

ONE_DEVICE = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from gedisc_jax import preset
    from gedisc_jax.host.runner import run
    assert jax.device_count() == 1, jax.devices()
    cfg, hp = preset("gedisc", **json.loads(sys.argv[1]))
    r = run(cfg, hp, seeds=int(sys.argv[2]), chunks=2)
    np.savez(sys.argv[3], eval_returns=r.eval_returns, **{k: r.metrics[k] for k in json.loads(sys.argv[4])})
""")


@pytest.fixture(scope="module")
def four_seeds():
    assert jax.device_count() == 2
    assert len(seed_sharding(SEEDS).mesh.devices.flat) == 2  # the run really is split over both devices
    cfg, hp = preset("gedisc", **CONFIG)
    return run(cfg, hp, seeds=SEEDS, chunks=2)


def test_an_odd_seed_count_is_padded_and_still_split_over_both_devices(four_seeds):
    """3 seeds on 2 devices: the run axis is padded to 4 (the extra row repeats seed 0 and is dropped),
    so both devices work, with the same two runs per device as the 4-seed run: seeds 0-2 equal its
    first three to float32 rounding."""
    assert [padded_runs(n) for n in (1, 2, 3, 4, 5)] == [1, 2, 4, 4, 6]
    assert len(seed_sharding(3).mesh.devices.flat) == 2 and len(seed_sharding(1).mesh.devices.flat) == 1
    cfg, hp = preset("gedisc", **CONFIG)
    three = run(cfg, hp, seeds=3, chunks=2)
    assert three.eval_returns.shape == (3, four_seeds.eval_returns.shape[1])
    assert {v.shape for v in three.metrics.values()} == {(3, four_seeds.metrics["value_loss"].shape[1])}
    assert {v.shape for v in three.train_episodes.values()} == {(3,)}
    np.testing.assert_allclose(three.eval_returns, four_seeds.eval_returns[:3], rtol=1e-5, atol=1e-4)
    for k in METRICS:
        np.testing.assert_allclose(three.metrics[k], four_seeds.metrics[k][:3], rtol=1e-4, atol=1e-6, err_msg=k)


def _one_device_process_env(**extra) -> dict:
    """Environment of a subprocess whose jax sees one CPU device."""
    return {**os.environ, "PYTHONPATH": str(ROOT), **extra,
            # conftest's flags with one host device
            "XLA_FLAGS": os.environ["XLA_FLAGS"].replace("device_count=2", "device_count=1")}


def test_seed_0_of_four_equals_a_single_seed_run(four_seeds):
    """Seed i's key does not depend on the seed count, so seed 0 of the sharded 4-seed run is the same
    computation as a 1-seed run (a different XLA program: agreement to float32 rounding, while another
    key differs at the first iteration by O(1))."""
    cfg, hp = preset("gedisc", **CONFIG)
    one = run(cfg, hp, seeds=1, chunks=2)
    np.testing.assert_allclose(one.eval_returns[0], four_seeds.eval_returns[0], rtol=1e-4, atol=1e-3)
    for k in METRICS:
        np.testing.assert_allclose(one.metrics[k][0], four_seeds.metrics[k][0], rtol=1e-3, atol=1e-5, err_msg=k)
    assert not np.allclose(four_seeds.metrics["value_loss"][0], four_seeds.metrics["value_loss"][1])


def test_four_seeds_on_two_devices_equal_one_device(four_seeds, tmp_path):
    two = four_seeds

    out = tmp_path / "one_device.npz"
    subprocess.run([sys.executable, "-c", ONE_DEVICE, json.dumps(CONFIG), str(SEEDS), str(out), json.dumps(METRICS)],
                   env=_one_device_process_env(), check=True, timeout=600)
    one = np.load(out)

    # The per-device program is the same computation on half the batch; agreement to float32 rounding.
    np.testing.assert_allclose(two.eval_returns, one["eval_returns"], rtol=1e-5, atol=1e-4)
    for k in METRICS:
        np.testing.assert_allclose(two.metrics[k], one[k], rtol=1e-4, atol=1e-6, err_msg=k)
    # the four seeds are four different runs
    assert len({tuple(np.round(row, 3)) for row in two.metrics["value_loss"]}) == SEEDS


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_two(module: str, args: list[str], tmp_path, distributed: bool = True,
               llvm_o0: bool = False) -> list[subprocess.Popen]:
    """``python -m module args [distributed=true]`` as two processes of one CPU device each (gloo
    collectives, as two hosts would run; a resumed run takes distributed=true from its config).
    ``llvm_o0``: XLA:CPU's LLVM at -O0, which halves these tiny programs' compile time (docs/TESTING.md); only
    for a test whose runs are compared with each other, never with a run of the suite's default flags."""
    port = _free_port()
    procs = []
    for i in range(2):
        env = _one_device_process_env(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
                                      JAX_PROCESS_ID=str(i))
        if llvm_o0:
            env["XLA_FLAGS"] += " --xla_backend_optimization_level=0"
        procs.append(subprocess.Popen([sys.executable, "-m", module, *args] + ["distributed=true"] * distributed,
                                      env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      text=True))
    return procs


def _two_processes(module: str, args: list[str], tmp_path, llvm_o0: bool = False) -> list[str]:
    """Both processes of ``_start_two`` must succeed. Returns their outputs."""
    procs = _start_two(module, args, tmp_path, llvm_o0=llvm_o0)
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    return outs


def _curves(eval_csv, runs: int) -> np.ndarray:
    rows = np.loadtxt(eval_csv, delimiter=",", skiprows=1)  # seed, env_steps, return
    return np.stack([rows[rows[:, 0] == s, 2] for s in range(runs)])


def test_distributed_sweep_equals_the_in_process_sweep(tmp_path):
    """``experiments.sweep distributed=true``: 2 points × 2 seeds = 4 runs over the 2 processes (2 per
    device, the layout of the two-device in-process sweep); process 0 writes the one sweep directory,
    whose per-point curves equal the in-process sweep's. The in-process reference (4 runs, hyperparameters
    along the run axis) lowers to the same programs as test_sweep's 4 points × 1 seed lr/γ/λ sweep: one
    compile for both, through the persistent cache."""
    from gedisc_jax.host.sweep import sweep

    cfg, hp = preset("gedisc", **CONFIG)
    ref = sweep(cfg, hp, {"eps1": [0.2, 0.4]}, seeds=2, chunks=2, on_plan=None, value_clip_follows_eps1=True)
    args = [f"{k}={v}" for k, v in CONFIG.items()] + ["algo=gedisc", "eps1=[0.2,0.4]", "seeds=2", "chunks=2",
                                                       "progress=false", f"out={tmp_path / 'runs'}"]
    outs = _two_processes("experiments.sweep", args, tmp_path)
    (sweep_dir,) = (tmp_path / "runs").iterdir()
    for i in range(2):
        np.testing.assert_allclose(_curves(sweep_dir / f"point_{i}" / "eval.csv", 2), ref.eval_returns[i],
                                   rtol=1e-5, atol=1e-4)
    assert "sweep directory" in outs[0] and "sweep directory" not in outs[1]


def test_distributed_comparison_writes_one_directory(four_seeds, tmp_path):
    """``experiments.compare distributed=true`` (one program, 4 seeds over the 2 processes): process 0
    writes the one comparison directory and reports; its curve equals the in-process two-device run. (A
    comparison's run is ``experiments.run``'s: the same ``train_and_write``, so this is also the test that a
    two-process run equals a one-process run on two devices.)"""
    args = [f"{k}={v}" for k, v in CONFIG.items()] + ["algos=[gedisc]", f"seeds={SEEDS}", "chunks=2",
                                                       "progress=false", f"out={tmp_path / 'runs'}"]
    outs = _two_processes("experiments.compare", args, tmp_path)
    (cmp_dir,) = (tmp_path / "runs").iterdir()
    manifest = json.loads((cmp_dir / "comparison.json").read_text())
    assert [r["label"] for r in manifest["runs"]] == ["gedisc"]
    gedisc_dir = cmp_dir / manifest["runs"][0]["dir"]
    np.testing.assert_allclose(_curves(gedisc_dir / "eval.csv", SEEDS), four_seeds.eval_returns, rtol=1e-5, atol=1e-4)
    assert "comparison directory" in outs[0] and "comparison directory" not in outs[1]
    assert "run directory" in outs[0] and "run directory" not in outs[1]  # only process 0 reports


def _kill_after_first_checkpoint(procs, out: Path) -> None:
    """SIGKILL every process of a distributed run as soon as its first checkpoint is complete."""
    deadline = time.time() + 600
    while time.time() < deadline:
        dirs = list(out.glob("*/checkpoints/0"))
        if dirs and (dirs[0] / "SHA256SUMS").exists():  # written once the save is complete
            break
        time.sleep(0.02)
    for p in procs:
        p.send_signal(signal.SIGKILL)
    for p in procs:
        p.wait(timeout=60)
    assert [p.returncode for p in procs] == [-signal.SIGKILL] * 2


def test_distributed_run_killed_and_resumed_is_bit_identical(tmp_path):
    """``checkpoint_every`` with ``distributed=true``: both processes take part in every (collective)
    orbax save; the pair is killed after the first checkpoint, resumed as a pair, and its logs equal an
    uninterrupted two-process run's byte for byte. Its six processes run with LLVM at -O0 (``_start_two``):
    they are compared only with each other."""
    config = {**CONFIG, "total_steps": 16384, "eval_every": 4096}  # 4 chunks of 16 iterations
    args = [f"{k}={v}" for k, v in config.items()] + ["algo=gedisc", f"seeds={SEEDS}", "chunks=4", "progress=false",
                                                       "checkpoint_every=16"]
    outs = _two_processes("experiments.run", args + [f"out={tmp_path / 'reference'}"], tmp_path, llvm_o0=True)
    (ref_dir,) = (tmp_path / "reference").iterdir()  # process 1 wrote nothing
    assert "run directory" in outs[0] and "run directory" not in outs[1]  # only process 0 reports

    cut = tmp_path / "killed"
    _kill_after_first_checkpoint(_start_two("experiments.run", args + [f"out={cut}"], tmp_path, llvm_o0=True), cut)
    (run_dir,) = cut.iterdir()
    assert not (run_dir / "summary.json").exists(), "the run finished before it could be killed"

    resumed = _start_two("experiments.run", [f"resume={run_dir}"], tmp_path, distributed=False, llvm_o0=True)
    outs = [p.communicate(timeout=600)[0] for p in resumed]
    assert [p.returncode for p in resumed] == [0, 0], outs
    assert "resuming" in outs[0] and "resuming" not in outs[1], outs
    for name in ("eval.csv", "metrics.csv"):
        assert (run_dir / name).read_bytes() == (ref_dir / name).read_bytes(), name
