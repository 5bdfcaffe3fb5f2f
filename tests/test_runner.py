"""The runner's evaluation groups: eval points wait on the device for several chunks and run side by
side in one call; the eval log must be the one that evaluating each chunk's points after it gives."""
from __future__ import annotations

import dataclasses

import numpy as np

from gedisc_jax import preset
from gedisc_jax.host.runner import compiled_run, eval_group_chunks, run

from helpers import CARTPOLE_TINY


def test_eval_group_chunks():
    cfg, _ = preset("gedisc", **{**CARTPOLE_TINY, "total_steps": 8192, "eval_batch": 6})
    assert eval_group_chunks(cfg, blocks=2, num_chunks=4, host_stepped=False) == 3  # ⌈6 / 2⌉
    assert eval_group_chunks(cfg, blocks=2, num_chunks=2, host_stepped=False) == 2  # never more than the run has
    assert eval_group_chunks(cfg, blocks=8, num_chunks=4, host_stepped=False) == 1  # a chunk holds enough points
    assert eval_group_chunks(cfg, blocks=2, num_chunks=4, host_stepped=True) == 1  # host envs: one chunk per call


def test_grouped_evaluations_equal_per_chunk_evaluations():
    base = {**CARTPOLE_TINY, "total_steps": 8192}  # 8 evaluations, chunks=4: 2 per chunk, 4 chunks
    results, calls = {}, {}
    for eval_batch in (1, 6):  # one chunk per call, or 3 chunks per call (the last call padded: 1 of 3)
        cfg, hp = preset("gedisc", **base, eval_batch=eval_batch)
        seen = calls[eval_batch] = {"eval_steps": [], "metric_rows": 0, "trained": []}

        def on_chunk(done, steps, evals, metrics, seen=seen):
            seen["eval_steps"] += [int(s) for s in steps]
            seen["metric_rows"] += next(iter(metrics.values())).shape[1] if metrics else 0
            seen["trained"].append(done)

        results[eval_batch] = run(cfg, hp, seeds=2, chunks=4, on_chunk=on_chunk)
        program, _ = compiled_run(cfg, 2, 0, 4)
        assert (program.blocks, program.num_chunks, program.eval_group) == (2, 4, 1 if eval_batch == 1 else 3)
    per_chunk, grouped = results[1], results[6]
    np.testing.assert_array_equal(grouped.eval_steps, per_chunk.eval_steps)
    assert grouped.eval_returns.shape == (2, 9)
    np.testing.assert_allclose(grouped.eval_returns, per_chunk.eval_returns, rtol=1e-6)
    assert len(np.unique(per_chunk.eval_returns)) > 2  # the returns vary, so the comparison means something
    for k in per_chunk.metrics:
        np.testing.assert_array_equal(grouped.metrics[k], per_chunk.metrics[k], err_msg=k)
    for eval_batch, seen in calls.items():
        # every evaluation reaches the callback once, in step order; every iteration's metrics once
        assert seen["eval_steps"] == list(per_chunk.eval_steps), eval_batch
        assert seen["metric_rows"] == per_chunk.cfg.num_iterations
        assert seen["trained"] == sorted(seen["trained"]) and seen["trained"][-1] == 8
    assert dataclasses.replace(grouped.cfg, eval_batch=1) == per_chunk.cfg


def _read_csv(path):
    import csv

    with open(path) as f:
        return list(csv.reader(f))


def _train_dir(args, out):
    from experiments.run import main

    main(args + [f"out={out}"])
    (run_dir,) = out.iterdir()
    return run_dir


def test_chunks_do_not_change_the_run_and_each_eval_sees_exactly_its_steps(tmp_path, checkpoint_reference):
    """checkpoint_reference is CHECKPOINT_ARGS in 8 chunks (a program the session already holds). The same run
    in one chunk must write the same eval.csv and metrics.csv, value for value. And the evaluation logged at
    step s must be of the parameters after exactly s env steps: a run of total_steps = s (the lr annealed
    over the reference's horizon) evaluated only at its end must log the reference's step-s returns and its
    first s / N iterations' metrics. An eval point taken a block early or late, or a chunk boundary that
    skipped or repeated an iteration, breaks one of the two."""
    from helpers import CHECKPOINT_ARGS

    ref_eval = _read_csv(checkpoint_reference / "eval.csv")
    ref_metrics = _read_csv(checkpoint_reference / "metrics.csv")
    one = _train_dir(CHECKPOINT_ARGS + ["chunks=1", "checkpoint_every=0"], tmp_path / "one_chunk")
    assert _read_csv(one / "eval.csv") == ref_eval
    assert _read_csv(one / "metrics.csv") == ref_metrics
    header, rows = ref_eval[0], ref_eval[1:]
    assert header == ["seed", "env_steps", "return"] and len(rows) == 2 * 9  # 2 seeds × (step 0 + 8 evals)
    assert len({r[2] for r in rows}) > 3  # the returns vary: equal files mean something

    s = 16384  # 4 of the reference's 8 eval periods (64 iterations of N = 256)
    cut = _train_dir(CHECKPOINT_ARGS + ["chunks=1", "checkpoint_every=0", f"total_steps={s}", f"eval_every={s}",
                                        "lr_horizon_steps=32768"], tmp_path / "cut")
    cut_eval = _read_csv(cut / "eval.csv")[1:]
    assert [r[1] for r in cut_eval] == ["0", "0", str(s), str(s)]
    assert cut_eval == [r for r in rows if int(r[1]) in (0, s)]
    cut_metrics = _read_csv(cut / "metrics.csv")
    assert cut_metrics[0] == ref_metrics[0]
    assert cut_metrics[1:] == [r for r in ref_metrics[1:] if int(r[1]) <= s // 256]
    assert len(cut_metrics) == 1 + 2 * 64
