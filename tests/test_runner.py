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
