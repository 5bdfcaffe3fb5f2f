"""experiments.run: one-line errors with exit code 2 before anything compiles, and the files a run writes."""
import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gedisc_jax.reporting.results import new_run_dir
from helpers import GEDISC_SMALL, config_from_overrides

ROOT = Path(__file__).resolve().parents[1]


def _cli(args, cwd, timeout=900):
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "experiments.run", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


BAD = [
    (["env=walker3d"], "env='walker3d' is not a known env", "did you mean walker2d?"),
    (["env=humanoidd"], "env='humanoidd'", "did you mean humanoid? (python -m experiments.run --help lists the envs)"),
    (["total_step=1000"], "'total_step' is not a known config key", "did you mean total_steps?"),
    (["--env=hopper"], "'--env=hopper'", "write env=hopper"),
    (["eps1=[0.2,0.4"], "'eps1=[0.2,0.4'", "a list is written key=[a,b]"),
    (["algo=trpo"], "algo='trpo'", "gedisc, ppo"),
    (["num_envs=0"], "num_envs=0", "positive integer"),
    (["num_envs=100"], "num_envs=100", "divisors of 2048"),
    (["seeds=-1"], "seeds=-1", "positive integer"),
    (["total_steps=0"], "total_steps=0", "positive integer"),
    (["eps1=0"], "eps1=0", "(0.0, inf]"),
    (["eps2=-0.5"], "eps2=-0.5", "(0.0, inf]"),
    (["eps_b=-1"], "eps_b=-1", "[0.0, inf]"),
    (["gamma=1.5"], "gamma=1.5", "(0.0, 1.0]"),
    (["truncation=maybe"], "truncation='maybe'", "bootstrap, terminal"),
    (["learning_rate=3"], "'learning_rate'", "--help lists the keys"),
    (["eval_every=1000"], "eval_every=1000", "multiple of batch_size"),
    (["distributed=yes"], "distributed='yes'", "true or false"),
    (["preset=slow"], "preset='slow'", "quick"),
]


@pytest.mark.parametrize("args,names,choices", BAD, ids=[b[0][0] for b in BAD])
def test_bad_input_is_one_line_exit_2(tmp_path, args, names, choices):
    res = _cli(args + [f"out={tmp_path}"], cwd=tmp_path, timeout=120)
    assert res.returncode == 2, res.stderr
    lines = [l for l in res.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and len(lines[0]) < 200, res.stderr  # a suggestion, not every valid name
    assert names in lines[0] and choices in lines[0], lines[0]
    assert "compiling" not in res.stdout
    assert not any(tmp_path.iterdir()), "nothing may be written for bad input"


def test_quick_preset_is_the_readme_budget():
    """README's first command: preset=quick is the five overrides it replaced, and a key beside it wins."""
    quick = "env=inverted_pendulum seeds=5 num_envs=32 batch_size=1024 eval_every=2048 total_steps=24576".split()
    assert config_from_overrides(["preset=quick"]) == config_from_overrides(quick)
    assert config_from_overrides(["preset=quick", "seeds=2", "algo=ppo"]) == config_from_overrides(
        quick[:1] + quick[2:] + ["seeds=2", "algo=ppo"])


def test_fast_preset_is_brax_recipe_with_per_algorithm_parts():
    """preset=fast (conf/preset/fast.yaml + conf/fast/<algo>.yaml): Brax's PPO recipe for both algorithms, PPO
    with Brax's loss, GeDISC with its own loss and M = 4; a key on the command line wins over both parts."""
    from gedisc_jax.config import ConfigError, validate

    for algo in ("ppo", "gedisc"):
        cfg, hp, run_opts = config_from_overrides(["preset=fast", f"algo={algo}"])
        validate(cfg, hp)
        assert (cfg.env, cfg.num_envs, cfg.num_steps, cfg.epochs, cfg.minibatches) == ("humanoid", 2048, 160, 8, 32)
        assert (cfg.hidden, cfg.critic_hidden, cfg.activation) == ((32,) * 4, (256,) * 5, "swish")
        assert (hp.gamma, hp.lr_init, hp.lr_floor, hp.ent_coef, hp.reward_multiplier) == (0.97, 3e-4, 3e-4, 1e-3, 0.1)
        assert (cfg.reward_scale, cfg.eval_policy, cfg.eval_episodes, cfg.eval_batch) == (False, "sample", 128, 1)
        assert cfg.env_steps == 18 * 1_638_400 and run_opts["seeds"] == 1
    ppo, ppo_hp, _ = config_from_overrides(["preset=fast", "algo=ppo"])
    assert (ppo.num_batches, ppo_hp.eps1, ppo_hp.value_clip, ppo_hp.max_grad_norm) == (1, 0.3, float("inf"), float("inf"))
    ged, ged_hp, _ = config_from_overrides(["preset=fast", "algo=gedisc"])
    assert (ged.num_batches, ged_hp.eps1, ged_hp.eps2, ged_hp.value_clip, ged.is_penalty) == (4, 0.4, 0.8, 0.4, True)
    ged, ged_hp, _ = config_from_overrides(["preset=fast", "algo=gedisc", "num_batches=8", "eps1=0.2", "gamma=0.99"])
    assert (ged.num_batches, ged_hp.eps1, ged_hp.value_clip, ged_hp.gamma) == (8, 0.2, 0.2, 0.99)
    # without the preset nothing changes: the paper's networks and rewards
    paper, paper_hp, _ = config_from_overrides(["algo=gedisc"])
    assert (paper.critic_hidden, paper.activation, paper_hp.reward_multiplier) == (None, "tanh", 1.0)
    assert (paper.minibatch_buckets, paper.minibatch_spacing) == (4, "halving")  # the widths 8, 16, 32, 64 batches
    with pytest.raises(ConfigError, match=r"preset=fast is not defined for algo=disc; choose algo among: gedisc, ppo"):
        config_from_overrides(["preset=fast", "algo=disc"])
    bad = [(["activation=gelu"], r"activation='gelu' is not valid; choose one of: tanh, swish, relu"),
           (["minibatch_spacing=linear"], r"minibatch_spacing='linear' is not valid; choose one of: halving, even"),
           (["critic_hidden=[0]"], r"critic_hidden=\[0\] must be a non-empty list of positive integers or null"),
           (["reward_multiplier=0"], r"reward_multiplier=0 is out of range"),
           # a conv trunk is fixed: the MLP keys would be ignored, so they are refused
           (["env=atari/Pong", "network=auto", "activation=swish"],
            r"^activation='swish' is not used by network=nature_cnn .*choose network=mlp$"),
           (["env=breakout_minatar", "network=minatar_cnn", "hidden=[32]", "critic_hidden=[16]"],
            r"^hidden=\[32\], critic_hidden=\[16\] are not used by network=minatar_cnn")]
    for overrides, message in bad:
        cfg, hp, _ = config_from_overrides(overrides)
        with pytest.raises(ConfigError, match=message):
            validate(cfg, hp)
    for ok in (["env=atari/Pong", "network=mlp", "hidden=[32]"], ["env=breakout_minatar", "activation=relu"]):
        validate(*config_from_overrides(ok)[:2])  # an MLP on frames or on MinAtar's planes uses them


def test_run_writes_every_file(tmp_path, capsys, gedisc_small_run):
    # In-process, with the overrides of the learning test: its compiled program (conftest) is reused.
    from experiments.run import main

    main(GEDISC_SMALL + ["seeds=2", f"out={tmp_path}", "progress=true"])
    stdout = capsys.readouterr().out
    (run_dir,) = list(tmp_path.iterdir())
    names = {p.name for p in run_dir.iterdir()}
    assert {"config.yaml", "eval.csv", "metrics.csv", "summary.json", "curve.png", "tb"} <= names
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in ("env", "algo", "seeds", "total_steps", "wall_s", "compile_s", "env_steps_per_s"):
        assert key in summary
    assert summary["env"] == "inverted_pendulum" and summary["algo"] == "gedisc" and summary["seeds"] == 2
    assert len(summary["per_seed"]) == 2
    with open(run_dir / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    num_evals = 16384 // 2048
    assert len(rows) == 2 * (num_evals + 1)
    assert {int(r["env_steps"]) for r in rows} == {2048 * i for i in range(num_evals + 1)}
    # one final return everywhere: per seed the mean of its last 5 evaluations; the last one under its own name
    curves = [[float(r["return"]) for r in rows if r["seed"] == str(s)] for s in range(2)]
    final = [sum(c[-5:]) / 5 for c in curves]
    for s in range(2):
        assert summary["per_seed"][s]["final_return"] == pytest.approx(final[s])
        assert summary["per_seed"][s]["last_eval_return"] == pytest.approx(curves[s][-1])
    assert summary["final_return_mean"] == pytest.approx(sum(final) / 2)
    assert summary["last_eval_return_mean"] == pytest.approx((curves[0][-1] + curves[1][-1]) / 2)
    assert final != [c[-1] for c in curves]  # the two differ here, so the checks tell them apart
    assert f"{summary['final_return_mean']:.1f} ± {summary['final_return_std']:.1f}" in stdout  # the run's table
    from experiments.plot import main as plot_main  # experiments.plot's results.csv and results.md say the same

    plot_main([str(run_dir), f"out={tmp_path / 'report'}"])
    with open(tmp_path / "report" / "results.csv") as f:
        (table_row,) = list(csv.DictReader(f))
    assert float(table_row["final_mean"]) == pytest.approx(summary["final_return_mean"], rel=1e-5)
    assert f"{summary['final_return_mean']:.1f} ± {summary['final_return_std']:.1f}" in (
        tmp_path / "report" / "results.md").read_text()
    with open(run_dir / "metrics.csv") as f:
        metrics = list(csv.DictReader(f))
    assert len(metrics) == 2 * (16384 // 512)
    assert {"n_act", "mean_rho_prime", "alpha_is", "j_is", "inner_clip_frac", "outer_clip_frac"} <= set(metrics[0])
    assert list((run_dir / "tb").glob("seed_*/events.out.tfevents.*"))
    assert (run_dir / "curve.png").stat().st_size > 1000
    assert "final return" in stdout and "last eval return" in stdout  # the closing table
    assert "steps 16,384/16,384" in stdout  # progress lines (not a terminal)
    # each evaluation is shown once, as it is written, with the return eval.csv holds
    shown = re.findall(r"^eval return (\S+) at (\S+) steps", stdout, re.M)
    assert [int(step.replace(",", "")) for _, step in shown] == [2048 * i for i in range(num_evals + 1)]
    for value, step in shown:
        at = [float(r["return"]) for r in rows if int(r["env_steps"]) == int(step.replace(",", ""))]
        assert float(value.replace(",", "")) == pytest.approx(sum(at) / 2, abs=0.051)
    assert not re.search(r"^steps .*eval return", stdout, re.M)  # chunk lines no longer repeat a stale eval
    assert "eps1: 0.4" in (run_dir / "config.yaml").read_text()


def test_run_directories_are_never_reused(tmp_path):
    a = new_run_dir(tmp_path, "x")
    (a / "eval.csv").write_text("keep")
    b = new_run_dir(tmp_path, "x")
    assert a != b and (a / "eval.csv").read_text() == "keep"


def test_run_dir_of_an_env_name_with_a_slash_is_one_level(tmp_path):
    """experiments.compare names runs <env>_<algo>: env=atari/Breakout must not ask for a subfolder."""
    d = new_run_dir(tmp_path / "cmp", "atari/Breakout_gedisc")
    assert d.parent == tmp_path / "cmp" and d.name.startswith("atari-Breakout_gedisc_") and d.is_dir()


def test_unwritable_out_is_a_clean_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    res = _cli([f"out={blocker}/sub", "total_steps=4096"], cwd=tmp_path, timeout=120)
    assert res.returncode == 2
    assert "cannot create a run directory" in res.stderr


def test_rounding_total_steps_down_is_said():
    """total_steps trains whole eval periods; a remainder is announced with the steps actually trained."""
    from gedisc_jax.cli.arguments import resolve
    from gedisc_jax.host.training import steps_note

    cfg = resolve(["env=atari/Breakout", "total_steps=200000"])[0]  # Atari evaluates every 102,400 steps
    assert cfg.env_steps == 102400
    assert steps_note(cfg) == ("note: total_steps=200000 is not a multiple of eval_every=102400: training 102,400 "
                               "env steps (1 eval period); choose a multiple of eval_every to train exactly "
                               "total_steps")
    assert steps_note(resolve(["env=atari/Breakout", "total_steps=204800"])[0]) is None


def test_gpu_autotuning_off_for_a_cnn_is_said():
    """--xla_gpu_autotune_level=0 with convolutions on the GPU gets a note; MLPs, the CPU and other levels do not."""
    from gedisc_jax.cli.arguments import resolve
    from gedisc_jax.host.training import autotune_note

    atari = resolve(["env=atari/Breakout"])[0]
    off = "--xla_force_host_platform_device_count=2 --xla_gpu_autotune_level=0"
    assert autotune_note(atari, "gpu", off).startswith("note: XLA_FLAGS has --xla_gpu_autotune_level=0")
    assert autotune_note(atari, "cpu", off) is None
    assert autotune_note(atari, "gpu", "--xla_gpu_autotune_level=4") is None
    assert autotune_note(atari, "gpu", "--xla_gpu_autotune_level=02") is None  # not level 0
    assert autotune_note(resolve(["env=breakout_minatar"])[0], "gpu", off) is None  # auto → mlp
    assert autotune_note(resolve(["env=breakout_minatar", "network=minatar_cnn"])[0], "gpu", off) is not None


def test_help_lists_envs_algorithms_presets_and_keys(tmp_path):
    res = _cli(["--help"], cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    for listed in ("humanoid", "cartpole", "gym/Hopper-v5", "Breakout", "gedisc, ppo, disc, geppo, acer",
                   "fast, quick", "total_steps", "eps_b", "replay_start", "seeds"):
        assert listed in res.stdout, listed
    assert "gedisc_jax.host" not in res.stdout and "gedisc_jax.core" not in res.stdout  # no internal module


def test_plot_takes_out_like_every_command_and_reads_old_summaries(tmp_path, capsys):
    """experiments.plot RUN out=DIR (and --out); another key=value is one line, exit 2. A run directory written
    before the final return had one definition (summary.json with final_eval_return only) still loads."""
    from experiments.plot import main
    from gedisc_jax.reporting.report import load_runs
    from gedisc_jax.reporting.results import summary_value

    run = tmp_path / "old_run"
    run.mkdir()
    (run / "config.yaml").write_text("env: hopper\nalgo: gedisc\n")
    (run / "eval.csv").write_text("seed,env_steps,return\n" + "".join(
        f"{s},{t * 1000},{10 * t + s}\n" for s in range(2) for t in range(7)))
    old = {"label": "old", "per_seed": [{"seed": s, "final_eval_return": 60.0 + s} for s in range(2)],
           "final_eval_return_mean": 60.5, "wall_s": 1.0, "compile_s": 0.5}
    (run / "summary.json").write_text(json.dumps(old))
    main([str(run), f"out={tmp_path / 'a'}"])
    main([str(run), "--out", str(tmp_path / "b")])
    for d in ("a", "b"):
        with open(tmp_path / d / "results.csv") as f:
            (row,) = list(csv.DictReader(f))
        assert float(row["final_mean"]) == pytest.approx((np.mean([20, 30, 40, 50, 60]) * 2 + 1) / 2)
    (r,), _ = load_runs([run])
    assert r.label == "old" and summary_value(r.summary["per_seed"][1], "last_eval_return") == 61.0
    assert summary_value(r.summary, "last_eval_return_mean") == 60.5
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main([str(run), "outt=x"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "'outt=x'" in err and "out=DIR" in err, err


NOISY_COMMAND = '''
import os, sys
import experiments
from gedisc_jax.cli.process import run_command

ALARM = (b"\\n********************************\\n[Compiling module jit_chunk] Very slow compile? If you want to file "
         b"a bug, run with envvar XLA_FLAGS=--xla_dump_to=/tmp/foo and attach the results.\\n"
         b"********************************\\n")


def main():
    os.write(2, b"before\\n")
    os.write(2, b"E1218 16:00:00.123456  1234 slow_operation_alarm.cc:73] " + ALARM)  # XLA's alarm, as it logs it
    print("a python line", file=sys.stderr)
    os.write(2, b"E1218 16:02:00.1  1234 slow_operation_alarm.cc:140] The operation took 2m3.4s\\n" + ALARM)
    os.write(2, b"E1218 other.cc:12] a real C++ error\\n")
    from gedisc_jax.envs.registry import make_env

    make_env("inverted_pendulum")  # imports brax and mujoco.mjx (warp)
    raise SystemExit(3)


run_command(main)
'''


def test_known_noise_is_silenced_and_the_rest_of_stderr_kept(tmp_path):
    """A command's stderr without mujoco's "Failed to import warp" lines, Brax's "not actively being maintained"
    warning and XLA's slow-compile alarm; every other line kept, in order, and the exit code."""
    script = tmp_path / "noisy.py"
    script.write_text(NOISY_COMMAND)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 3, res.stderr
    assert res.stderr.splitlines() == ["before", "a python line", "E1218 other.cc:12] a real C++ error"], res.stderr
