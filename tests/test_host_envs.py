"""Host envs (gymnasium stepped through a host callback inside the compiled program): each instance
steps exactly once per step and in order, flags and final observations match a plain gymnasium loop
with the same actions and seeds, PPO and GeDISC learn gym/InvertedPendulum-v5, a seed repeats, and a run
resumed in a new process resets its envs afresh and says that it is not exact."""
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gedisc_jax.envs.registry import ENV_NAMES, make_env
from gedisc_jax.envs import gymnasium as gymnasium_envs
from gedisc_jax.envs.gymnasium import HostEnv, instance_keys, seeds_from_keys
from helpers import config_from_overrides

SEEDS, ENVS = 2, 3


def _rollout(env, num_envs):
    """jit(vmap over seeds) of reset + a scan of steps with given actions: the runner's shape."""

    def one_seed(key, actions):
        state = env.reset(key, num_envs)
        return jax.lax.scan(lambda s, a: env.step(s, a), state, actions)

    return jax.jit(jax.vmap(one_seed))


# -- a counting task: logs every host step, obs = (steps since reset, the action's first entry) ----
CALLS: list[tuple[int, int]] = []  # (instance uid, its step number), in host call order


class Counter(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-10.0, 10.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.uid, self.total = seed, 0
        self.t = 0
        return np.array([0.0, 0.0], np.float32), {}

    def step(self, action):
        self.total += 1
        self.t += 1
        CALLS.append((self.uid, self.total))
        a = float(action[0])
        return np.array([self.t, a], np.float32), a, False, False, {}


gym.register("GedsicTest/Counter-v0", entry_point=Counter, max_episode_steps=4)


def test_each_instance_steps_once_per_step_in_order():
    env = HostEnv("gym/GedsicTest/Counter-v0", host_vector="sync")  # CALLS is this process's log
    steps = 6
    CALLS.clear()
    keys = jax.random.split(jax.random.PRNGKey(0), SEEDS)
    actions = jnp.arange(SEEDS * steps * ENVS, dtype=jnp.float32).reshape(SEEDS, steps, ENVS, 1) / 10
    state, res = _rollout(env, ENVS)(keys, actions)
    uids = [s for k in keys for s in seeds_from_keys(np.asarray(instance_keys(k, ENVS)))]
    n = SEEDS * ENVS
    assert len(set(uids)) == n
    # lockstep: host call t steps every instance once, each for its t-th time
    assert len(CALLS) == steps * n
    for t in range(steps):
        assert sorted(CALLS[t * n:(t + 1) * n]) == sorted((u, t + 1) for u in uids)
    # every instance got its own action (no mix-up between seeds and envs), in order
    np.testing.assert_allclose(res.reward, actions[..., 0], rtol=1e-6)
    np.testing.assert_array_equal(state.physics.tick, steps)
    # the 4-step TimeLimit truncates at step 4; gymnasium resets and the count restarts
    expect_t = np.array([1, 2, 3, 4, 1, 2], np.float32)
    np.testing.assert_array_equal(res.final_obs[..., 0], np.broadcast_to(expect_t[None, :, None], (SEEDS, steps, ENVS)))
    np.testing.assert_array_equal(res.truncation[:, 3], True)
    np.testing.assert_array_equal(res.obs[:, 3, :, 0], 0.0)
    assert not res.termination.any()


def test_repeated_call_gets_the_same_answer_and_steps_nothing():
    """XLA may run a pure_callback again: the same ticks with the same actions get the first answer back,
    and no instance takes another step; the next step goes on from there."""
    env = HostEnv("gym/GedsicTest/Counter-v0", host_vector="sync")
    reset = jax.jit(lambda k: env.reset(k, 5))
    step = jax.jit(env.step)
    state = reset(jax.random.PRNGKey(2))
    actions = jnp.arange(5.0)[:, None]
    first_state, first = jax.device_get(step(state, actions))
    calls = len(CALLS)
    again_state, again = jax.device_get(step(state, actions))  # the call, repeated
    assert len(CALLS) == calls  # nothing stepped
    host = env.host_set("train", 5)
    assert host.repeats == 1 and env.failure() is None
    np.testing.assert_array_equal(again.obs, first.obs)
    np.testing.assert_array_equal(again.reward, [0.0, 1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(again_state.physics.tick, [1] * 5)
    _, nxt = jax.device_get(step(first_state, actions))
    np.testing.assert_array_equal(nxt.obs[:, 0], [2.0] * 5)  # step 2 of every episode
    assert len(CALLS) == calls + 5


def test_stale_state_with_other_actions_is_rejected_in_one_line():
    """A train-role step with tokens the host has already consumed, and other actions, does not step the
    wrong episode: the set records one line (raised by the runner after the chunk) and answers blanks."""
    env = HostEnv("gym/GedsicTest/Counter-v0", host_vector="sync")
    reset = jax.jit(lambda k: env.reset(k, 4))
    step = jax.jit(env.step)
    state = reset(jax.random.PRNGKey(1))
    step(state, jnp.zeros((4, 1)))
    calls = len(CALLS)
    _, res = jax.device_get(step(state, jnp.ones((4, 1))))
    assert len(CALLS) == calls
    error = env.failure()
    assert error is not None and "\n" not in str(error)
    assert "instance 0 was handed tick 0 but has taken 1 steps" in str(error)
    assert res.termination.all() and not res.reward.any()
    gymnasium_envs._SETS.pop(("GedsicTest/Counter-v0", None, "train", 4, "sync"))  # no other test sees it failed


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_matches_plain_gymnasium_loop(mode):
    """In this process (sync) and over worker processes (async): the same trajectories as gymnasium."""
    limit, steps = 12, 30
    env = HostEnv("gym/InvertedPendulum-v5", episode_length=limit, host_vector=mode)
    keys = jax.random.split(jax.random.PRNGKey(3), SEEDS)
    # env 0 holds still (time limit), envs 1, 2 push hard (the pole falls: termination); beyond the bounds
    noise = jax.random.normal(jax.random.PRNGKey(4), (SEEDS, steps, ENVS, 1)) * 4.0
    actions = noise * jnp.array([0.0, 1.0, 1.0])[None, None, :, None]
    _, res = _rollout(env, ENVS)(keys, actions)
    res = jax.tree_util.tree_map(np.asarray, res)
    actions = np.asarray(actions)
    saw_term = saw_trunc = False
    for s in range(SEEDS):
        for e, seed in enumerate(seeds_from_keys(np.asarray(instance_keys(keys[s], ENVS)))):
            raw = gym.make("InvertedPendulum-v5", max_episode_steps=limit)
            raw.reset(seed=seed)
            ret = 0.0
            for t in range(steps):
                obs, r, term, trunc, _ = raw.step(np.clip(actions[s, t, e], -3.0, 3.0))
                ret += r
                np.testing.assert_allclose(res.final_obs[s, t, e], obs, rtol=1e-5, atol=1e-6)
                assert res.reward[s, t, e] == pytest.approx(r)
                assert res.termination[s, t, e] == term and res.truncation[s, t, e] == (trunc and not term)
                if term or trunc:
                    assert res.finished_return[s, t, e] == pytest.approx(ret)
                    obs, _ = raw.reset()
                    ret = 0.0
                np.testing.assert_allclose(res.obs[s, t, e], obs, rtol=1e-5, atol=1e-6)
                saw_term |= term
                saw_trunc |= trunc and not term
    assert saw_term and saw_trunc


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_eval_instances_stop_at_the_end_of_their_episode(mode):
    """The eval role (core/evaluation.py's episodes, one per instance after a reset) steps an instance only
    until its episode ends: the returns are a plain gymnasium loop's, one episode per seed, and the host
    steps the instances the episodes' lengths in total, not 'instances × longest episode'."""
    from gedisc_jax.core.evaluation import _episode_returns

    limit, n = 25, 6
    env = HostEnv("gym/InvertedPendulum-v5", episode_length=limit, host_vector=mode)
    # a PD push on the pole's angle and angular velocity: positive gains balance it, negative ones drop it
    gain = np.array([1.0, -0.2, -1.0, 0.5, -3.0, 2.0], np.float32)[:, None]
    act = lambda g, obs: g * 10.0 * obs[..., 1:2] + g * 2.0 * obs[..., 3:4]

    def returns(key):
        state = env.reset(key, n, with_pool=False)
        return _episode_returns(env, state, lambda t, obs: act(jnp.asarray(gain), obs), n)

    key = jax.random.PRNGKey(7)
    host = env.host_set("eval", n)
    before = host.instance_steps
    got = np.asarray(jax.jit(returns)(key))
    stepped = host.instance_steps - before
    lengths, expect = [], []
    for e, seed in enumerate(seeds_from_keys(np.asarray(instance_keys(key, n)))):
        raw = gym.make("InvertedPendulum-v5", max_episode_steps=limit)
        obs, _ = raw.reset(seed=seed)
        ret, steps, done = np.float32(0.0), 0, False
        while not done:
            action = act(gain[e], np.asarray(obs, np.float32))
            obs, r, term, trunc, _ = raw.step(np.clip(action, -3.0, 3.0))
            ret, steps, done = ret + np.float32(r), steps + 1, term or trunc
        lengths.append(steps)
        expect.append(ret)
    assert min(lengths) < max(lengths) == limit  # episodes of unequal length, the longest at the limit
    np.testing.assert_allclose(got, expect, rtol=1e-6)
    assert stepped == sum(lengths) < n * max(lengths)


def test_async_equals_sync_with_staggered_starts():
    """gym/CartPole-v1 pushed left, right, …: no termination in 30 steps, so every episode ends at the
    12-step limit. Staggered starts set each instance's TimeLimit on the host: env i truncates at steps
    12 − ⌊i·12/4⌋, then every 12; the worker pool gives the very same arrays as the in-process vector env
    (and the two slices of the 8 instances really are stepped in two processes)."""
    from gedisc_jax.envs.base import stagger_starts
    from gedisc_jax.envs.gymnasium import usable_cores
    from test_stagger import _balanced_actions, _trunc_steps, expected_truncations

    limit, steps, envs = 12, 30, 4
    keys = jax.random.split(jax.random.PRNGKey(5), SEEDS)
    actions = jnp.broadcast_to(_balanced_actions(steps, envs), (SEEDS, steps, envs))
    out = {}
    for mode in ("sync", "async"):
        env = HostEnv("gym/CartPole-v1", episode_length=limit, host_vector=mode)

        def one_seed(key, acts):
            state = stagger_starts(env, env.reset(key, envs))
            return jax.lax.scan(env.step, state, acts)

        state, res = jax.jit(jax.vmap(one_seed))(keys, actions)
        out[mode] = jax.tree_util.tree_map(np.asarray, (state, res))
        host = env.host_set("train", SEEDS * envs)
        assert host.mode == mode and host.steps == steps
    pool = HostEnv("gym/CartPole-v1", limit, "async").host_set("train", SEEDS * envs).vec
    w = min(usable_cores(), SEEDS * envs)  # one slice per core: slice 0 here, the others in workers
    assert len(pool.procs) == w - 1 and pool.bounds == [SEEDS * envs * i // w for i in range(w + 1)]
    assert all(p.is_alive() for p in pool.procs)
    jax.tree_util.tree_map(np.testing.assert_array_equal, out["sync"], out["async"])
    state, res = out["async"]
    assert not res.termination.any()
    for s in range(SEEDS):
        assert _trunc_steps(res.truncation[s]) == expected_truncations([0, 3, 6, 9], limit, steps)
        counted = [list(np.flatnonzero(res.episode_end[s, :, e]) + 1) for e in range(envs)]
        assert counted == [[12, 24], [21], [18, 30], [15, 27]]  # the shortened first episodes are not counted
        np.testing.assert_array_equal(res.finished_return[s][res.episode_end[s]], 12.0)
    np.testing.assert_array_equal(state.physics.tick, steps)


def test_host_vector_auto_and_validation(monkeypatch):
    from gedisc_jax import ConfigError, preset
    from gedisc_jax.envs import gymnasium as host_envs

    monkeypatch.setattr(host_envs, "usable_cores", lambda: 1)
    assert host_envs.vector_mode("auto") == "sync"
    monkeypatch.setattr(host_envs, "usable_cores", lambda: 16)
    assert host_envs.vector_mode("auto") == "async" and host_envs.vector_mode("sync") == "sync"
    with pytest.raises(ConfigError, match="host_vector='pool' is not valid; choose one of: auto, sync, async"):
        preset("ppo", env="gym/Hopper-v5", host_vector="pool")


def test_registered_names_and_spaces():
    assert {"gym/BipedalWalkerHardcore-v3", "gym/Hopper-v5", "gym/InvertedPendulum-v5"} <= set(ENV_NAMES)
    walker = make_env("gym/BipedalWalkerHardcore-v3")  # Box2D
    assert (walker.obs_shape, walker.action_size, walker.episode_length) == ((24,), 4, 2000)
    hopper = make_env("gym/Hopper-v5", 500)  # MuJoCo C engine; the config's limit replaces the TimeLimit
    assert (hopper.obs_shape, hopper.action_size, hopper.episode_length, hopper.discrete) == ((11,), 3, 500, False)


# -- learning and determinism, through the runner (two seeds sharded over the two CPU devices) ----
# Episodes capped at 200 steps (return ≤ 200) and GeDISC with M = 8 stored batches: the evaluations
# (host steps) and the pre-update pass over the buffer are what cost time here.
HOST_SMALL = ["env=gym/InvertedPendulum-v5", "episode_length=200", "num_envs=16", "batch_size=512",
              "eval_every=2048", "chunks=2", "total_steps=16384"]
ALGO_SMALL = {"ppo": ["algo=ppo"], "gedisc": ["algo=gedisc", "num_batches=8"]}


def _run(algo):
    from gedisc_jax.host.runner import run

    cfg, hp, opts = config_from_overrides(HOST_SMALL + ALGO_SMALL[algo] + ["seeds=2"])
    return run(cfg, hp, seeds=2, seed=opts["seed"], chunks=opts["chunks"])


@pytest.fixture(scope="module")
def ppo_run():
    return _run("ppo")


@pytest.mark.parametrize("algo", ["ppo", "gedisc"])
def test_learns_host_inverted_pendulum(algo, ppo_run):
    r = ppo_run if algo == "ppo" else _run(algo)
    first, last = r.eval_returns[:, 0].mean(), r.eval_returns[:, -1].mean()
    assert r.eval_returns.shape == (2, 9)
    assert first < 60 and last > 150, r.eval_returns  # random policy ≈ 25; the cap is 200


def test_same_seed_twice_is_identical(ppo_run):
    again = _run("ppo")  # the compiled programs are reused; the host envs are re-seeded by init
    np.testing.assert_array_equal(again.eval_returns, ppo_run.eval_returns)
    for k, v in ppo_run.metrics.items():
        np.testing.assert_array_equal(again.metrics[k], v, err_msg=k)


def test_cli_accepts_gym_names_and_rejects_unknown_ones(capsys):
    from gedisc_jax.cli.arguments import resolve
    from gedisc_jax.faults import BadInput

    cfg, _, _, _ = resolve(["env=gym/Hopper-v5", "algo=ppo"])
    assert cfg.env == "gym/Hopper-v5"
    with pytest.raises(BadInput) as e:  # one line, exit code 2 (cli.process)
        resolve(["env=gym/Nope-v0"])
    err = str(e.value).splitlines()
    assert e.value.exit_code == 2 and len(err) == 1 and "env='gym/Nope-v0'" in err[0] and "gym/Hopper-v5" in err[0]



# -- resume in a new process, whose host instances were never reset -----------------------------------
def test_resumed_host_env_run_restarts_its_envs_and_says_it_is_not_exact(tmp_path, ppo_run):
    """ppo_run's config and program (2 chunks of 4 blocks, two seeds on the two devices) through the CLI with a
    checkpoint after each chunk, cut back to chunk 0's checkpoint as if stopped there, and resumed with
    ``resume=`` in a new process. That used to fail inside the first chunk ("host env InvertedPendulum-v5:
    stepped before any reset"); now the envs are reset afresh, the note is printed, the run finishes and writes
    the remaining rows, and the restored rows are the uninterrupted run's."""
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from experiments.run import main
    from gedisc_jax.envs.registry import host_stepped
    from gedisc_jax.cli.arguments import resolve
    from gedisc_jax.host.training import resume_note

    assert host_stepped("gym/Hopper-v5") and host_stepped("atari/Pong") and not host_stepped("cartpole")
    assert resume_note(resolve(["env=cartpole"])[0]) is None  # JAX-native envs resume exactly, without the note
    main(HOST_SMALL + ALGO_SMALL["ppo"] + ["seeds=2", "checkpoint_every=1", "progress=false",
                                           f"out={tmp_path / 'ref'}"])  # uninterrupted: ppo_run's program
    (ref,) = (tmp_path / "ref").iterdir()
    run_dir = tmp_path / "cut"  # as it was when stopped after chunk 0's checkpoint
    shutil.copytree(ref, run_dir)
    for name in ("summary.json", "curve.png", "eval.csv", "metrics.csv"):
        (run_dir / name).unlink()
    shutil.rmtree(run_dir / "checkpoints" / "1")

    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root), PYTHONUNBUFFERED="1")
    res = subprocess.run([sys.executable, "-m", "experiments.run", f"resume={run_dir}", "progress=false"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    notes = [line for line in res.stdout.splitlines() if line.startswith("note: env=gym/InvertedPendulum-v5")]
    assert len(notes) == 1 and "stepped outside JAX" in notes[0] and "not bit-identical" in notes[0], res.stdout
    assert (run_dir / "summary.json").is_file() and sorted(os.listdir(run_dir / "checkpoints")) == ["0", "1"]
    for name, restored in (("eval.csv", 1 + 2 * 5), ("metrics.csv", 1 + 2 * 16)):  # header + rows up to chunk 0
        lines, ref_lines = (run_dir / name).read_text().splitlines(), (ref / name).read_text().splitlines()
        assert len(lines) == len(ref_lines) == restored + {"eval.csv": 2 * 4, "metrics.csv": 2 * 16}[name], name
        assert lines[:restored] == ref_lines[:restored], name
        assert name == "eval.csv" or lines != ref_lines  # new episodes after the resume: a different run
    rows = [line.split(",") for line in (run_dir / "eval.csv").read_text().splitlines()[1:]]
    assert sorted((int(s), int(t)) for s, t, _ in rows) == [(s, t) for s in (0, 1) for t in range(0, 16385, 2048)]


# -- a worker that dies mid-run -----------------------------------------------------------------------
def test_a_worker_killed_mid_run_ends_it_with_one_line_and_the_resume_command(tmp_path):
    """kill -9 of one async worker of a gym/ run: the run ends with one line on stderr that names the env,
    the worker and how it died, the last good checkpoint and the resume command (no tracebacks); the
    checkpoints are intact, and that command finishes the run."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    import psutil

    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root), PYTHONUNBUFFERED="1")
    args = HOST_SMALL[:-1] + ["total_steps=65536", "chunks=8", "algo=ppo", "seeds=2", "host_vector=async",
                              "checkpoint_every=1", "progress=false", f"out={tmp_path}"]
    proc = subprocess.Popen([sys.executable, "-m", "experiments.run", *args], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not list(tmp_path.glob("*/checkpoints/0/SHA256SUMS")):  # a checkpoint exists: mid-run
        assert proc.poll() is None and time.monotonic() - t0 < 300, proc.communicate()
        time.sleep(0.05)
    # the pool's workers are the fork server's children (the fork server is the run's child)
    workers = [c for c in psutil.Process(proc.pid).children(recursive=True) if c.ppid() != proc.pid]
    assert workers, "no host env worker processes found"
    os.kill(workers[0].pid, signal.SIGKILL)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, (out[-2000:], err[-3000:])
    import re

    # XLA's own compile-time log lines (W1218 12:00:00.0 ... spmd_partitioner) are not the run's output
    lines = [line for line in err.splitlines() if line.strip() and not re.match(r"[WIE]\d{4} \d\d:", line)]
    assert len(lines) == 1, err[-5000:]
    (run_dir,) = tmp_path.glob("gym-InvertedPendulum-v5_ppo_*")
    assert lines[0].startswith("error: env=gym/InvertedPendulum-v5: its host worker process") and \
        "was killed by SIGKILL" in lines[0], lines[0]
    assert f"continue with: python -m experiments.run resume={run_dir}" in lines[0], lines[0]
    assert "the last good checkpoint is" in lines[0]
    res = subprocess.run([sys.executable, "-m", "experiments.run", f"resume={run_dir}", "progress=false"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (run_dir / "summary.json").is_file()


def test_workers_leave_the_runs_process_group():
    """SIGTERM (a scheduler's preemption, `kill -- -PGID`) and Ctrl-C's SIGINT reach every process of the run's
    group; the run stops after the chunk in flight and saves a checkpoint, so its host env workers, in a group
    of their own, must not get them and keep stepping until it closes them."""
    import functools
    import os

    from gedisc_jax.envs.gymnasium import _PoolVector

    make = functools.partial(gym.make, "InvertedPendulum-v5")
    pool = _PoolVector(make, 4, workers=2, env_id="gym/InvertedPendulum-v5")
    try:
        first = pool.reset([0, 1, 2, 3])
        assert all(os.getpgid(proc.pid) == proc.pid != os.getpgid(0) for proc in pool.procs)
        out = pool.step(np.zeros((4, 1), np.float32))
        assert np.asarray(out[0]).shape == first.shape and np.isfinite(np.asarray(out[0])).all()
    finally:
        pool.close()
    assert not any(proc.is_alive() for proc in pool.procs)
