"""The runner's evaluation groups: eval points wait on the device for several chunks and run side by
side in one call; the eval log must be the one that evaluating each chunk's points after it gives."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gedisc_jax import preset
from gedisc_jax.host import runner
from gedisc_jax.host.runner import compiled_run, eval_group_chunks, run

from helpers import CARTPOLE_TINY, CHECKPOINT_ARGS, config_from_overrides


def test_eval_group_chunks():
    cfg, _ = preset("gedisc", **{**CARTPOLE_TINY, "total_steps": 8192, "eval_batch": 6})
    assert runner.EVAL_CALLS_MIN == 4
    assert eval_group_chunks(cfg, blocks=2, num_chunks=16, host_stepped=False) == 3  # ⌈6 / 2⌉
    assert eval_group_chunks(cfg, blocks=2, num_chunks=8, host_stepped=False) == 2  # at least 4 calls: ⌈8 / 4⌉
    assert eval_group_chunks(cfg, blocks=2, num_chunks=9, host_stepped=False) == 3  # ⌈9 / 4⌉: calls of 3, 3, 3
    assert eval_group_chunks(cfg, blocks=2, num_chunks=3, host_stepped=False) == 1  # fewer chunks than calls: one each
    assert eval_group_chunks(cfg, blocks=8, num_chunks=16, host_stepped=False) == 1  # a chunk holds enough points
    assert eval_group_chunks(cfg, blocks=2, num_chunks=16, host_stepped=True) == 1  # host envs: one chunk per call
    # the paper's 1M run (244 evaluations: 61 chunks of 4) keeps its 4 calls of 16 chunks (64 points)
    paper, _ = preset("gedisc", env="humanoid")
    assert eval_group_chunks(paper, blocks=4, num_chunks=61, host_stepped=False) == 16
    # the CPU hopper pilot's 196,608 steps (48 evaluations: 16 chunks of 3) evaluate every 4 chunks, not at the end
    assert eval_group_chunks(paper, blocks=3, num_chunks=16, host_stepped=False) == 4


def test_grouped_evaluations_equal_per_chunk_evaluations(checkpoint_reference):
    """CHECKPOINT_ARGS's config (8 evaluations in 8 chunks of one block: the session's init and chunk programs,
    so only the evaluate programs are new) evaluated one chunk per call (eval_batch=1) and 3 chunks per call
    (eval_batch=3: calls of 3, 3 and 2 chunks, the last padded to 3) must log the same evaluations, metrics and
    callbacks; both equal the checkpoint reference's eval.csv (its calls: one chunk's points padded to the 2 of
    its program, since a checkpoint after every chunk evaluates what waits). The same run in 4 chunks of 2 blocks
    (its own small programs) with eval_batch 1 and 6 (calls of 3 chunks = 6 points, then 1 chunk padded to 3)
    must log them too: with several blocks per chunk a call's points are stacked chunk by chunk and its
    callback steps are chunk index × blocks, which one block per chunk cannot tell apart. The groups are those of
    eval_batch alone (eval_calls_min = 1; with the default 4, 8 chunks would be evaluated at most 2 per call)."""
    cfg0, hp, opts = config_from_overrides(CHECKPOINT_ARGS)
    seeds, seed, chunks = opts["seeds"], opts["seed"], opts["chunks"]
    results, calls = {}, {}
    layouts = {(chunks, 1): (1, 8, 1), (chunks, 3): (1, 8, 3), (4, 1): (2, 4, 1), (4, 6): (2, 4, 3)}
    for (n_chunks, eval_batch), layout in layouts.items():
        cfg = dataclasses.replace(cfg0, eval_batch=eval_batch)
        seen = calls[n_chunks, eval_batch] = {"eval_steps": [], "metric_rows": 0, "trained": []}

        def on_chunk(done, steps, evals, metrics, seen=seen):
            seen["eval_steps"] += [int(s) for s in steps]
            seen["metric_rows"] += next(iter(metrics.values())).shape[1] if metrics else 0
            seen["trained"].append(done)

        results[n_chunks, eval_batch] = run(cfg, hp, seeds=seeds, seed=seed, chunks=n_chunks, on_chunk=on_chunk,
                                            eval_calls_min=1)
        program, _ = compiled_run(cfg, seeds, seed, n_chunks, eval_calls_min=1)
        assert (program.blocks, program.num_chunks, program.eval_group) == layout
    per_chunk, grouped = results[chunks, 1], results[chunks, 3]
    for key in ((4, 1), (4, 6)):  # two blocks per chunk: the same evaluations and metrics
        np.testing.assert_array_equal(results[key].eval_steps, per_chunk.eval_steps)
        np.testing.assert_allclose(results[key].eval_returns, per_chunk.eval_returns, rtol=1e-6, err_msg=str(key))
        for k in per_chunk.metrics:
            np.testing.assert_allclose(results[key].metrics[k], per_chunk.metrics[k], rtol=1e-6, err_msg=f"{key} {k}")
    np.testing.assert_array_equal(grouped.eval_steps, per_chunk.eval_steps)
    assert grouped.eval_returns.shape == (2, 9)
    np.testing.assert_allclose(grouped.eval_returns, per_chunk.eval_returns, rtol=1e-6)
    assert len(np.unique(per_chunk.eval_returns)) > 2  # the returns vary, so the comparison means something
    ref = _read_csv(checkpoint_reference / "eval.csv")[1:]  # rows (seed, env_steps, return), step by step
    np.testing.assert_array_equal(per_chunk.eval_returns.T.ravel(), np.float32([float(r[2]) for r in ref]))
    for k in per_chunk.metrics:
        np.testing.assert_array_equal(grouped.metrics[k], per_chunk.metrics[k], err_msg=k)
    for (n_chunks, eval_batch), seen in calls.items():
        # every evaluation reaches the callback once, in step order; every iteration's metrics once
        assert seen["eval_steps"] == list(per_chunk.eval_steps), (n_chunks, eval_batch)
        assert seen["metric_rows"] == per_chunk.cfg.num_iterations == 128
        # done_evals: evaluation periods trained (blocks), whatever the chunking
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
    over the reference's horizon) must log the reference's step-0 and step-s returns and its first s / N
    iterations' metrics, and its final state (trained exactly s steps), evaluated directly, must return the
    reference's step-s returns. s = eval_every = 4096, one block in one chunk: the reference's init and chunk
    programs (only the one-call evaluate program is new). An eval point taken a block early or late, or a
    chunk boundary that skipped or repeated an iteration, breaks one of these."""
    import jax

    ref_eval = _read_csv(checkpoint_reference / "eval.csv")
    ref_metrics = _read_csv(checkpoint_reference / "metrics.csv")
    one = _train_dir(CHECKPOINT_ARGS + ["chunks=1", "checkpoint_every=0"], tmp_path / "one_chunk")
    assert _read_csv(one / "eval.csv") == ref_eval
    assert _read_csv(one / "metrics.csv") == ref_metrics
    header, rows = ref_eval[0], ref_eval[1:]
    assert header == ["seed", "env_steps", "return"] and len(rows) == 2 * 9  # 2 seeds × (step 0 + 8 evals)
    assert len({r[2] for r in rows}) > 3  # the returns vary: equal files mean something

    s = 4096  # the reference's first eval period (16 iterations of N = 256)
    cut_args = ["chunks=1", "checkpoint_every=0", f"total_steps={s}", "lr_horizon_steps=32768"]
    cut = _train_dir(CHECKPOINT_ARGS + cut_args, tmp_path / "cut")
    cut_eval = _read_csv(cut / "eval.csv")[1:]
    assert [r[1] for r in cut_eval] == ["0", "0", str(s), str(s)]
    assert cut_eval == [r for r in rows if int(r[1]) in (0, s)]
    cut_metrics = _read_csv(cut / "metrics.csv")
    assert cut_metrics[0] == ref_metrics[0]
    assert cut_metrics[1:] == [r for r in ref_metrics[1:] if int(r[1]) <= s // 256]
    assert len(cut_metrics) == 1 + 2 * 16

    # the cut run's final state, evaluated on its own (an eval point a block early would be the step-0 state)
    cfg, hp, opts = config_from_overrides(CHECKPOINT_ARGS + cut_args)
    result = run(cfg, hp, seeds=2, seed=opts["seed"], chunks=1)  # the CLI run's program, from this process's cache
    program, _ = compiled_run(cfg, 2, opts["seed"], 1)
    assert (program.blocks, program.num_chunks, program.eval_group) == (1, 1, 1)
    np.testing.assert_array_equal(result.eval_returns, np.float32([[float(r[2]) for r in cut_eval[i::2]]
                                                                   for i in range(2)]))
    point = jax.vmap(program.trainer.eval_point)(result.final_state)
    stack = jax.device_put(jax.tree_util.tree_map(lambda x: x[:, None], point), program.sharding)
    direct = np.asarray(program.evaluate([stack]))[:2, 0]
    at_s = np.float32([float(r[2]) for r in rows if int(r[1]) == s])
    np.testing.assert_array_equal(direct, at_s)
    at_0 = np.float32([float(r[2]) for r in rows if int(r[1]) == 0])
    assert (at_s != at_0).any()  # training moved the returns, so a step-0 point would not pass


def test_a_nan_stop_keeps_the_evaluations_before_it(checkpoint_reference, monkeypatch):
    """Evaluations wait for their group (here all 8 chunks in one call): a NaN/Inf in chunk 2 (iteration 6 of 16)
    stops the run, but the evaluations of chunks 0 and 1 (steps 4,096 and 8,192), still waiting, are
    evaluated and reported first, with the reference run's values; chunk 2's is not (it holds the NaN)."""
    cfg0, hp, opts = config_from_overrides(CHECKPOINT_ARGS)
    cfg = dataclasses.replace(cfg0, eval_batch=8)
    seeds, seed, chunks = opts["seeds"], opts["seed"], opts["chunks"]
    program, _ = compiled_run(cfg, seeds, seed, chunks, eval_calls_min=1)
    assert (program.blocks, program.num_chunks, program.eval_group) == (1, 8, 8)
    compiled_chunk, calls = program.chunk, []

    def chunk_with_a_nan(state, hp_dev):  # the program's chunk, its nonfinite flag raised at chunk 2
        state, (m, points) = compiled_chunk(state, hp_dev)
        calls.append(len(calls))
        if len(calls) == 3:
            m = dict(m)
            flag = np.zeros(np.shape(m["nonfinite"]), np.float32)
            flag.reshape(flag.shape[0], -1)[1, 5] = 1.0  # seed 1, the chunk's 6th iteration
            m["nonfinite"] = flag
        return state, (m, points)

    monkeypatch.setattr(program, "chunk", chunk_with_a_nan)
    seen = []
    with pytest.raises(runner.NonFiniteError, match=r"at iteration 38 of seed 1"):
        run(cfg, hp, seeds=seeds, seed=seed, chunks=chunks, on_chunk=lambda d, s, e, m: seen.append((s, e)),
            eval_calls_min=1)
    steps = [int(s) for s, _ in seen for s in s]
    assert steps == [0, 4096, 8192]
    ref = {int(r[1]): [] for r in _read_csv(checkpoint_reference / "eval.csv")[1:]}
    for r in _read_csv(checkpoint_reference / "eval.csv")[1:]:
        ref[int(r[1])].append(float(r[2]))
    got = np.concatenate([e for _, e in seen], axis=1)
    np.testing.assert_allclose(got, np.float32([ref[s] for s in steps]).T, rtol=1e-6)
