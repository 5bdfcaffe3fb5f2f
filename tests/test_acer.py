"""ACER (gedisc_jax/core/acer.py, docs/ALGORITHMS.md §11): the estimators against NumPy loops, the trust-region
step against its closed form, the masked Poisson replay count, the continuous-env error, and learning
CartPole through the CLI (run directory, logs, summary, plot)."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.core import acer
from gedisc_jax.core.normalization import Normalizer

ROOT = Path(__file__).resolve().parents[1]
EPS = 1e-6  # baselines' ε


def _retrace_numpy(rewards, dones, q_taken, values, rho_bar, bootstrap, gamma, truncated=None, trunc_value=None):
    """The loop of the issue (baselines ``q_retrace``), one env at a time."""
    T, E = rewards.shape
    out = np.zeros((T, E))
    for e in range(E):
        q_ret = bootstrap[e]
        for t in reversed(range(T)):
            if truncated is not None and truncated[t, e]:
                q_ret = trunc_value[t, e]
            q_ret = rewards[t, e] + gamma * (1.0 - dones[t, e]) * q_ret
            out[t, e] = q_ret
            q_ret = rho_bar[t, e] * (q_ret - q_taken[t, e]) + values[t, e]
    return out


def _retrace_inputs(seed, T=9, E=3):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(T, E)), rng.random((T, E)) < 0.25, rng.normal(size=(T, E)), rng.normal(size=(T, E)),
            np.minimum(1.0, rng.exponential(size=(T, E))), rng.normal(size=E))


@pytest.mark.parametrize("seed", [0, 1])
def test_retrace_targets_match_the_numpy_loop(seed):
    r, d, q, v, rho_bar, boot = _retrace_inputs(seed)
    assert d.any() and not d.all()
    got = acer.retrace_targets(jnp.asarray(r, jnp.float32), jnp.asarray(d), jnp.asarray(q, jnp.float32),
                               jnp.asarray(v, jnp.float32), jnp.asarray(rho_bar, jnp.float32),
                               jnp.asarray(boot, jnp.float32), 0.97)
    np.testing.assert_allclose(np.asarray(got), _retrace_numpy(r, d, q, v, rho_bar, boot, 0.97), rtol=1e-5, atol=1e-5)


def test_retrace_targets_bootstrap_at_truncation():
    r, d, q, v, rho_bar, boot = _retrace_inputs(2)
    rng = np.random.default_rng(3)
    truncated = (rng.random(d.shape) < 0.2) & ~d
    trunc_value = rng.normal(size=d.shape) * 10
    assert truncated.any()
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    got = acer.retrace_targets(f32(r), jnp.asarray(d), f32(q), f32(v), f32(rho_bar), f32(boot), 0.99,
                               jnp.asarray(truncated), f32(trunc_value))
    want = _retrace_numpy(r, d, q, v, rho_bar, boot, 0.99, truncated, trunc_value)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
    # where truncated, the target is r + γ·V(final obs): nothing of the next episode is carried over
    np.testing.assert_allclose(np.asarray(got)[truncated], (r + 0.99 * trunc_value)[truncated], rtol=1e-5)


@pytest.mark.parametrize("delta", [0.05, 1.0, 1e3])
def test_trust_region_step_is_the_closed_form_projection(delta):
    rng = np.random.default_rng(4)
    g = rng.normal(size=(64, 6)) * 3
    f_avg = rng.dirichlet(np.ones(6), 64)
    f = rng.dirichlet(np.ones(6), 64)
    k = -f_avg / (f + EPS)  # ∇_f KL(f_avg ‖ f), as the trainer uses it
    z, adj = acer.trust_region_step(jnp.asarray(g, jnp.float32), jnp.asarray(k, jnp.float32), delta)
    kg = np.sum(k * g, -1)
    want_adj = np.maximum(0.0, (kg - delta) / np.sum(k * k, -1))
    want = g - want_adj[:, None] * k
    np.testing.assert_allclose(np.asarray(adj), want_adj, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(z), want, rtol=1e-4, atol=1e-4)
    # the constraint kᵀz ≤ δ holds, with equality where it was active, and z = g where it was not
    kz = np.sum(k * np.asarray(z), -1)
    active = kg > delta
    assert np.all(kz <= delta + 1e-3 * np.maximum(1.0, abs(delta)))
    np.testing.assert_allclose(kz[active], delta, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(np.asarray(z)[~active], g[~active], rtol=1e-6)
    if delta == 1.0:
        assert 0 < active.sum() < len(active), "both cases must occur"


def test_bias_correction_gain_and_its_gradient_match_a_numpy_loop():
    rng = np.random.default_rng(5)
    n, A, c = 40, 5, 1.5  # a small c so that many actions have ρ > c (a non-zero correction)
    probs = rng.dirichlet(np.ones(A), n)
    mu = rng.dirichlet(np.ones(A) * 0.5, n)
    rho = probs / (mu + EPS)
    q = rng.normal(size=(n, A))
    v = np.sum(probs * q, -1)
    gain = np.zeros(n)
    grad = np.zeros((n, A))
    for i in range(n):
        for a in range(A):
            w = (q[i, a] - v[i]) * max(0.0, 1.0 - c / (rho[i, a] + EPS)) * probs[i, a]
            gain[i] += np.log(probs[i, a] + EPS) * w
            grad[i, a] = w / (probs[i, a] + EPS)  # the weight is held constant
    assert np.count_nonzero(grad) > n  # the correction is active for many (sample, action) pairs
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    fn = lambda p: acer.bias_correction_gain(p, f32(q), f32(v), f32(rho), c)
    np.testing.assert_allclose(np.asarray(fn(f32(probs))), gain, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.grad(lambda p: fn(p).sum())(f32(probs))), grad, rtol=1e-4, atol=1e-4)


def test_masked_repeat_runs_each_vmapped_count_capped_at_the_static_max():
    counts = jnp.asarray([0, 1, 4, 12, 13, 40], jnp.int32)
    body = lambda i, c: (c[0] + 1, c[1] + i)  # trips, and the sum of the trip indices
    trips, index_sum = jax.jit(jax.vmap(lambda n: acer.masked_repeat(body, (jnp.int32(0), jnp.int32(0)), n, 12)))(
        counts)
    want = np.minimum(np.asarray(counts), 12)
    np.testing.assert_array_equal(np.asarray(trips), want)
    np.testing.assert_array_equal(np.asarray(index_sum), want * (want - 1) // 2)


def test_replay_calls_are_poisson_capped_and_wait_for_replay_start():
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    n = np.asarray(jax.vmap(lambda k: acer.replay_calls(k, 4.0, 12, True))(keys))
    assert n.min() == 0 and n.max() <= 12
    assert abs(n.mean() - 4.0) < 0.06 and abs(n.var() - 4.0) < 0.25  # Poisson(4): mean = variance = 4
    capped = np.asarray(jax.vmap(lambda k: acer.replay_calls(k, 4.0, 3, True))(keys))
    assert capped.max() == 3 and np.mean(capped == 3) > 0.5  # P(n ≥ 3) ≈ 0.76
    assert not np.asarray(jax.vmap(lambda k: acer.replay_calls(k, 4.0, 12, False))(keys)).any()


def _tiny_trainer(**overrides):
    from gedisc_jax.config import preset
    from gedisc_jax.core.algorithms import make_train

    cfg, hp = preset("acer", **{**dict(env="cartpole", total_steps=1600, eval_every=160, replay_size=100,
                                       replay_start=60), **overrides})
    return make_train(cfg), hp


@pytest.fixture(scope="module")
def tiny_vmapped():
    """A tiny ACER config's init and iteration, jitted and vmapped over 3 seeds as the runner does: replay from
    replay_start // T = 3 segments, a ring of replay_size // T = 5, at most replay_max = 9 replay calls."""
    trainer, hp = _tiny_trainer(replay_max=9)
    init = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)))
    step = jax.jit(jax.vmap(trainer.iteration, in_axes=(0, None)))
    return init, step, hp


def _iterate(tiny_vmapped, replay_ratio, iterations):
    init, step, hp = tiny_vmapped
    hp = hp.replace(replay_ratio=replay_ratio).as_arrays()  # traced: the same compiled program
    state = init(jax.random.split(jax.random.PRNGKey(1), 3), hp)
    rows = []
    for _ in range(iterations):
        state, m = step(state, hp)
        rows.append({k: np.asarray(m[k]) for k in ("updates", "replay_calls", "buffer_segments")})
    return state, {k: np.stack([r[k] for r in rows]) for k in rows[0]}


def test_iteration_updates_once_plus_its_own_replay_count_per_seed(tiny_vmapped):
    """Each seed makes 1 + its own n updates; no replay before 3 segments are stored; the ring holds 5."""
    state, m = _iterate(tiny_vmapped, 6.0, 8)
    np.testing.assert_array_equal(m["buffer_segments"][:, 0], [1, 2, 3, 4, 5, 5, 5, 5])
    np.testing.assert_array_equal(m["updates"], m["replay_calls"] + 1)
    calls = m["replay_calls"]
    assert not calls[:2].any() and calls[2:].all()  # Poisson(6) is 0 with probability 0.0025
    assert calls.max() <= 9 and len(np.unique(calls[2:])) > 1  # the seeds' counts differ
    assert np.asarray(state.buffer.count).tolist() == [5, 5, 5]


def test_capped_replay_count_reaches_the_static_max(tiny_vmapped):
    _, m = _iterate(tiny_vmapped, 50.0, 4)  # Poisson(50) exceeds replay_max = 9 with probability ≈ 1
    np.testing.assert_array_equal(m["replay_calls"][2:], 9)
    np.testing.assert_array_equal(m["updates"][2:], 10)


def test_continuous_env_is_one_line_exit_2(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    res = subprocess.run([sys.executable, "-m", "experiments.run", "algo=acer", "env=hopper", f"out={tmp_path}"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr
    assert "algo=acer" in lines[0] and "env='hopper'" in lines[0] and "cartpole" in lines[0], lines[0]
    assert "compiling" not in res.stdout
    assert not any(tmp_path.iterdir()), "nothing may be written for bad input"


# ACER solving CartPole with its defaults: 8 envs × 20 steps, the small-task replay (5,000-step buffer, replay from
# 1,000 steps per env: 50 segments) and the constant lr (lr_floor = lr_init, as baselines' Atari schedule: annealed
# to 0 over 160k steps the runs stall near 220); a checkpoint after each of the 4 chunks (250 iterations), 2 kept.
# Seen (2 seeds, CPU): 500 from 144k steps on; with Atari's replay ACER reaches 265 in 300k steps.
ACER_CARTPOLE = ["algo=acer", "env=cartpole", "total_steps=160000", "eval_every=8000",
                 "eval_episodes=5", "seeds=2", "chunks=4", "checkpoint_every=250", "progress=false"]
SOLVED = 475.0  # CartPole-v1's threshold: every seed's last two evaluations (the maximum is 500)


@pytest.fixture(scope="module")
def cartpole_run(tmp_path_factory):
    from experiments.run import main

    out = tmp_path_factory.mktemp("acer_cartpole")
    summary = main(ACER_CARTPOLE + [f"out={out}"])
    (run_dir,) = list(out.iterdir())
    return run_dir, summary


def test_acer_learns_cartpole_through_the_cli(cartpole_run, tmp_path):
    from experiments.plot import main as plot_main

    run_dir, summary = cartpole_run
    names = {p.name for p in run_dir.iterdir()}
    assert {"config.yaml", "eval.csv", "metrics.csv", "summary.json", "curve.png", "tb"} <= names
    assert json.loads((run_dir / "summary.json").read_text())["algo"] == "acer"
    with open(run_dir / "eval.csv") as fh:
        rows = list(csv.DictReader(fh))
    steps = sorted({int(r["env_steps"]) for r in rows})
    assert steps == list(range(0, 160001, 8000))
    returns = {(int(r["seed"]), int(r["env_steps"])): float(r["return"]) for r in rows}
    first = np.mean([returns[(s, 0)] for s in (0, 1)])
    assert first < 60, first
    for s in (0, 1):  # solved: both seeds at CartPole's threshold in their last two evaluations
        assert min(returns[(s, t)] for t in steps[-2:]) >= SOLVED, (s, rows)
    with open(run_dir / "metrics.csv") as fh:
        metrics = list(csv.DictReader(fh))
    assert len(metrics) == 2 * 160000 // 160
    replays = np.asarray([float(m["replay_calls"]) for m in metrics])  # rows: iteration-major, 2 seeds each
    assert replays[:2 * 49].sum() == 0 and 3.5 < replays[2 * 49:].mean() < 4.5  # from 50 segments (1,000 steps)
    assert summary["train_return_last100_mean"] > 200
    report = plot_main([str(run_dir), f"out={tmp_path / 'report'}"])
    assert (tmp_path / "report" / "curves.png").is_file(), report


def test_resumed_acer_run_is_bit_identical(cartpole_run, tmp_path):
    """The whole ACER state (replay buffer, average network, RMSProp moments, env and key) is checkpointed:
    the CartPole run resumed from its chunk-1 checkpoint ends with the same logs and state (the same
    compiled programs: the config is the same)."""
    import shutil

    import orbax.checkpoint as ocp
    from experiments.run import main

    ref_dir, _ = cartpole_run
    assert sorted(p.name for p in (ref_dir / "checkpoints").iterdir() if p.name.isdigit()) == ["2", "3"]
    cut_dir = tmp_path / "cut"
    shutil.copytree(ref_dir, cut_dir)
    shutil.rmtree(cut_dir / "checkpoints" / "3")  # as if killed during the last chunk
    (cut_dir / "summary.json").unlink()
    main([f"resume={cut_dir}", "progress=false"])
    for name in ("eval.csv", "metrics.csv"):
        assert (cut_dir / name).read_bytes() == (ref_dir / name).read_bytes(), name

    def final(run_dir):
        with ocp.CheckpointManager(run_dir / "checkpoints") as manager:
            restored = manager.restore(3, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                                 logs=ocp.args.StandardRestore()))
        return jax.tree_util.tree_map(np.asarray, restored["state"])

    ref_state, state = final(ref_dir), final(cut_dir)
    leaves = jax.tree_util.tree_leaves_with_path(ref_state)
    # the replay buffer's observations, [seeds, replay_size // T slots, T + 1, E, 4], are in the checkpoint
    assert any(np.shape(a) == (2, 250, 21, 8, 4) for _, a in leaves)
    for (path, a), b in zip(leaves, jax.tree_util.tree_leaves(state)):
        np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))


def _stacked_frames(seed, steps, envs, restarts, size=5, stack=4):
    """[steps, envs, size, size, stack] uint8 stacks of a frame stream (newest last) that restarts with an
    arbitrary stack (new random older frames) after each step listed in ``restarts[e]``."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((steps, envs, size, size, stack), np.uint8)
    for e in range(envs):
        window = list(rng.integers(0, 256, (stack, size, size), dtype=np.uint8))
        for t in range(steps):
            if t > 0:
                if t - 1 in restarts[e]:
                    window = list(rng.integers(0, 256, (stack, size, size), dtype=np.uint8))
                else:
                    window = window[1:] + [rng.integers(0, 256, (size, size), dtype=np.uint8)]
            obs[t, e] = np.stack(window, -1)
    return obs


def test_frames_stored_once_decode_to_the_stacks():
    # env 0 never restarts; the others after step 0, 2, 9, 19 (s_20, the bootstrap observation, is a restart)
    restarts = [[], [0], [2], [9], [19]]
    obs = _stacked_frames(0, 21, 5, restarts)
    fs = jax.jit(acer.encode_frames)(jnp.asarray(obs))
    assert fs.head.shape == (3, 5, 5, 5) and fs.newest.shape == (21, 5, 5, 5) and fs.restart.shape == (3, 5, 5, 5)
    np.testing.assert_array_equal(np.asarray(fs.restart_at)[0], [-1, 0, 2, 9, 19])
    np.testing.assert_array_equal(np.asarray(jax.jit(acer.decode_frames)(fs)), obs)
    assert not np.asarray(fs.lost).any()
    # two restarts of one env in a segment: counted as lost (the earlier restart's stacks cannot be rebuilt)
    obs2 = _stacked_frames(1, 21, 2, [[], [3, 12]])
    fs2 = jax.jit(acer.encode_frames)(jnp.asarray(obs2))
    np.testing.assert_array_equal(np.asarray(fs2.lost)[0], [0, 1])
    decoded = np.asarray(jax.jit(acer.decode_frames)(fs2))
    np.testing.assert_array_equal(decoded[:, 0], obs2[:, 0])
    np.testing.assert_array_equal(decoded[13:, 1], obs2[13:, 1])  # from the last restart on: exact
    assert (decoded[4:7, 1] != obs2[4:7, 1]).any()


def test_frames_stored_once_go_through_the_buffer():
    obs = _stacked_frames(2, 21, 3, [[], [5], [11]])
    seg = acer.Segment(obs=jax.jit(acer.encode_frames)(jnp.asarray(obs)), final_obs=None,
                       action=jnp.zeros((20, 3), jnp.int32), reward=jnp.zeros((20, 3)),
                       termination=jnp.zeros((20, 3), bool), truncation=jnp.zeros((20, 3), bool),
                       mu=jnp.zeros((20, 3, 4)))
    buf = acer.AcerBuffer.create(jax.tree_util.tree_map(jnp.zeros_like, seg), 4)
    buf = buf.add(jax.tree_util.tree_map(jnp.zeros_like, seg)).add(seg)
    newest = buf.sample(jax.random.PRNGKey(0), newest=True)
    np.testing.assert_array_equal(np.asarray(jax.jit(acer.decode_frames)(newest.obs)), obs)


def _baselines_loss(trainer, params, seg, hp, weight=None):
    """baselines' ``loss = loss_policy + q_coef·loss_q − ent_coef·entropy`` written out (``acer/acer.py``);
    ``weight`` [T, E]: every mean taken over the rows with weight 1 only (masked transitions)."""
    T = seg.action.shape[0]
    if weight is not None:
        jnp_mean = lambda x: jnp.sum(weight * x) / jnp.sum(weight)
    else:
        jnp_mean = jnp.mean
    logits, q_all = trainer.networks.logits_and_q(params, seg.obs)
    f_all = jax.nn.softmax(logits, -1)
    v_all = jnp.sum(f_all * q_all, -1)
    f, q, v = f_all[:T], q_all[:T], v_all[:T]
    take = lambda x: jnp.take_along_axis(x, seg.action[..., None], -1)[..., 0]
    rho = f / (seg.mu + EPS)
    rho_i, q_i, f_i = take(rho), take(q), take(f)
    qret, qrets = v_all[T], []
    dones = (seg.termination | seg.truncation).astype(jnp.float32)
    for t in reversed(range(T)):
        qret = seg.reward[t] + hp.gamma * qret * (1.0 - dones[t])
        qrets.append(qret)
        qret = jnp.minimum(1.0, rho_i[t]) * (qret - q_i[t]) + v[t]
    qret = jax.lax.stop_gradient(jnp.stack(qrets[::-1]))
    sg = jax.lax.stop_gradient
    loss_f = -jnp_mean(jnp.log(f_i + EPS) * sg((qret - v) * jnp.minimum(hp.trunc_c, rho_i)))
    loss_bc = -jnp_mean(jnp.sum(jnp.log(f + EPS) * sg((q - v[..., None]) * jax.nn.relu(1.0 - hp.trunc_c / (rho + EPS))
                                                       * f), -1))
    loss_q = jnp_mean(jnp.square(qret - q_i) * 0.5)
    entropy = jnp_mean(-jnp.sum(f * jnp.log(f + 1e-6), -1))
    return loss_f + loss_bc + hp.q_coef * loss_q - hp.ent_coef * entropy


@pytest.mark.parametrize("trust_region,delta", [(False, 1.0), (True, 1e9), (True, 1e-3)])
def test_gradients_are_baselines_loss_gradient_unless_the_trust_region_binds(trust_region, delta):
    trainer, hp = _tiny_trainer(trust_region=trust_region, trust_delta=delta, truncation="terminal", trunc_c=1.3)
    hp = hp.as_arrays()
    T, E, A = 20, 8, 2
    ks = jax.random.split(jax.random.PRNGKey(3), 8)
    params = trainer.networks.init(ks[0], (4,))
    params = jax.tree_util.tree_map(lambda x: x + 0.3 * jax.random.normal(ks[1], x.shape), params)  # sharper π
    avg_params = jax.tree_util.tree_map(lambda x: x + 0.2 * jax.random.normal(ks[2], x.shape), params)
    seg = acer.Segment(obs=jax.random.normal(ks[3], (T + 1, E, 4)), final_obs=None,
                       action=jax.random.randint(ks[4], (T, E), 0, A), reward=jax.random.normal(ks[5], (T, E)),
                       termination=jax.random.uniform(ks[6], (T, E)) < 0.1, truncation=jnp.zeros((T, E), bool),
                       mu=jax.random.dirichlet(ks[7], jnp.ones(A) * 0.7, (T, E)))
    normalizer = Normalizer.create((4,), E, False, False)  # the preset's: no normalisation
    grads, metrics = jax.jit(trainer.gradients)(params, avg_params, seg, normalizer, hp)
    want = jax.jit(jax.grad(lambda p: _baselines_loss(trainer, p, seg, hp)))(params)
    flat = lambda tree: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(tree)])
    assert float(metrics["mean_rho"]) != pytest.approx(1.0, abs=0.05)
    if delta < 1:  # the constraint binds on many samples: the step is pulled towards the average policy
        assert float(metrics["trust_region_adj"]) > 0
        assert not np.allclose(flat(grads), flat(want), rtol=1e-2, atol=1e-4)
    else:
        assert float(metrics["trust_region_adj"]) == 0
        np.testing.assert_allclose(flat(grads), flat(want), rtol=2e-4, atol=1e-6)


@pytest.mark.parametrize("trust_region,delta", [(False, 1.0), (True, 1e-3)])
def test_gradients_leave_masked_rows_out(trust_region, delta):
    """atari_engine=ffi's reset steps (Segment.valid False, each right after an episode end): the gradient is
    that of baselines' loss with every mean over the valid rows (without a binding trust region), and no
    content of a masked row reaches it (with one too: a masked row's g is 0, so is its projection)."""
    trainer, hp = _tiny_trainer(trust_region=trust_region, trust_delta=delta, truncation="terminal", trunc_c=1.3)
    hp = hp.as_arrays()
    T, E, A = 20, 8, 2
    ks = jax.random.split(jax.random.PRNGKey(4), 12)
    params = trainer.networks.init(ks[0], (4,))
    params = jax.tree_util.tree_map(lambda x: x + 0.3 * jax.random.normal(ks[1], x.shape), params)
    term = jax.random.uniform(ks[6], (T, E)) < 0.15
    valid = ~jnp.concatenate([jnp.zeros((1, E), bool), term[:-1]])  # the step after each termination
    assert 5 <= int((~valid).sum()) < T * E // 3
    seg = acer.Segment(obs=jax.random.normal(ks[3], (T + 1, E, 4)), final_obs=None,
                       action=jax.random.randint(ks[4], (T, E), 0, A), reward=jax.random.normal(ks[5], (T, E)),
                       termination=term, truncation=jnp.zeros((T, E), bool),
                       mu=jax.random.dirichlet(ks[7], jnp.ones(A) * 0.7, (T, E)), valid=valid)
    normalizer = Normalizer.create((4,), E, False, False)
    gradients = jax.jit(trainer.gradients)
    avg_params = jax.tree_util.tree_map(lambda x: x + 0.2 * jax.random.normal(ks[2], x.shape), params)
    grads, metrics = gradients(params, avg_params, seg, normalizer, hp)
    flat = lambda tree: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(tree)])
    if not trust_region:
        masked = jax.jit(jax.grad(lambda p: _baselines_loss(trainer, p, seg, hp, valid.astype(jnp.float32))))(params)
        np.testing.assert_allclose(flat(grads), flat(masked), rtol=2e-4, atol=1e-6)
        unmasked = jax.jit(jax.grad(lambda p: _baselines_loss(trainer, p, seg, hp)))(params)
        assert not np.allclose(flat(grads), flat(unmasked), rtol=1e-2, atol=1e-4)  # the masked rows would count
    else:
        assert float(metrics["trust_region_adj"]) > 0  # the projection binds on valid rows
    bad = ~valid
    other = seg.replace(obs=seg.obs.at[:T].set(jnp.where(bad[..., None], 50.0, seg.obs[:T])),
                        action=jnp.where(bad, 1 - seg.action, seg.action), reward=jnp.where(bad, 9.0, seg.reward),
                        mu=jnp.where(bad[..., None], jnp.asarray([0.99, 0.01]), seg.mu))
    grads2, metrics2 = gradients(params, avg_params, other, normalizer, hp)
    np.testing.assert_allclose(flat(grads2), flat(grads), rtol=1e-5, atol=1e-7)
    for k in ("policy_loss", "q_loss", "entropy", "mean_rho", "explained_variance", "trust_region_adj"):
        np.testing.assert_allclose(float(metrics2[k]), float(metrics[k]), rtol=1e-5, err_msg=k)


def test_compare_plans_acer_by_name_with_its_presets(capsys):
    from experiments.compare import main
    from gedisc_jax.cli.compare import plan

    p = plan(["envs=[cartpole,atari/Breakout]", "algos=[ppo,acer]", "seeds=2"])
    acer_programs = {q.env: q for q in p.programs if q.algo == "acer"}
    assert set(acer_programs) == {"cartpole", "atari/Breakout"}
    assert all(q.cfg.batch_size == 160 and q.cfg.num_envs == 8 for q in acer_programs.values())
    assert acer_programs["atari/Breakout"].cfg.replay_frames_once and acer_programs["atari/Breakout"].hp.lr_floor == 7e-4
    assert not acer_programs["cartpole"].cfg.replay_frames_once
    assert "acer" not in {q.algo for q in plan(["envs=[inverted_pendulum]", "seeds=2"]).programs}  # by name only
    with pytest.raises(SystemExit) as e:
        main(["envs=[hopper]", "algos=[acer]"])
    assert e.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and "algo=acer" in lines[0] and "cartpole" in lines[0], lines


@pytest.mark.parametrize("overrides", [dict(env="cartpole"), dict(env="atari/Breakout"),
                                       dict(env="atari/Breakout", replay_frames_once=False)])
def test_sweep_memory_estimate_is_the_replay_buffer(overrides):
    """The sweep's memory plan for ACER (``acer.estimate_run_bytes``) against the buffer ``init`` builds."""
    from gedisc_jax.config import preset
    from gedisc_jax.envs.registry import make_env

    cfg, hp = preset("acer", **{**overrides, "replay_size": 2000, "replay_start": 1000})
    env = make_env(cfg.env)
    trainer = acer.AcerTrainer(cfg, env=env)
    state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0), hp.as_arrays())
    buffer_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state.buffer))
    estimate = acer.estimate_run_bytes(cfg, env.obs_shape, env.action_size, 1 if cfg.network == "nature_cnn" else 4)
    assert buffer_bytes <= estimate <= 1.15 * buffer_bytes, (estimate, buffer_bytes)
    # what host.sweep plans with: the registry's trainer class answers for its algorithm
    from gedisc_jax.core.algorithms import ALGORITHMS

    assert ALGORITHMS["acer"].trainer.run_bytes(cfg, env, 1 if cfg.network == "nature_cnn" else 4) == estimate


def test_the_registry_asks_acers_trainer_for_its_checks_and_run_header():
    """No module outside core/acer.py tests for algo=acer: config.validate and the run header ask the trainer
    class algorithms.ALGORITHMS names (train.Trainer's answers for the other algorithms)."""
    import dataclasses

    from gedisc_jax.config import ConfigError, preset, validate
    from gedisc_jax.core.algorithms import ALGORITHMS
    from gedisc_jax.core.train import Trainer
    from gedisc_jax.reporting.console import run_header

    assert ALGORITHMS["acer"].trainer is acer.AcerTrainer and ALGORITHMS["gedisc"].trainer is Trainer
    cfg, hp = preset("acer", env="cartpole")
    assert "(N = 8 envs × 20 steps, replay 250 segments) → d" in run_header(cfg, 2, "d")
    late = dataclasses.replace(cfg, replay_start=6_000)
    with pytest.raises(ConfigError, match="^replay_start=6000 must be at most replay_size=5000$"):
        validate(late, hp)
    cfg, hp = preset("gedisc", env="cartpole")
    assert f"steps, M = {cfg.num_batches}) → d" in run_header(cfg, 2, "d")
    validate(dataclasses.replace(cfg, replay_start=6_000), hp)  # ACER's keys: checked for ACER only


def test_small_tasks_replay_as_stable_baselines_and_atari_as_table_iii():
    """gymnax tasks: stable-baselines' ACER replay (a 5,000-step buffer per env, replay from 1,000 steps); Atari
    keeps Table III's 50,000 and 10,000, and those are the same two keys away on a small task."""
    from gedisc_jax.config import preset

    for env in ("cartpole", "acrobot", "breakout_minatar"):
        cfg, _ = preset("acer", env=env)
        assert (cfg.replay_size, cfg.replay_start, cfg.num_steps) == (5000, 1000, 20), env
    atari, _ = preset("acer", env="atari/Breakout")
    assert (atari.replay_size, atari.replay_start) == (50_000, 10_000)
    big, _ = preset("acer", env="cartpole", replay_size=50_000, replay_start=10_000)
    assert (big.replay_size // big.num_steps, big.replay_start // big.num_steps) == (2500, 500)
