"""Mutation check of the core: hand-written mutants, each applied as a text patch to a temporary copy
of the package, each run against a fast test subset. A mutant is *killed* when the subset fails.

    python benchmarks/mutation.py                 # every mutant
    python benchmarks/mutation.py adv_sign c_rho  # the named ones
    python benchmarks/mutation.py --list          # names and descriptions
    python benchmarks/mutation.py --budget 1800   # stop starting new mutants after 1800 s

Each mutant replaces one exact snippet (it must occur exactly once in its file, so a refactor that
moves the code makes the script fail loudly instead of silently testing the original). The copy is
<tmp>/gedisc_jax + <tmp>/tests + pyproject.toml, and pytest runs with <tmp> as its working directory,
so the mutated package is the one imported (checked before the tests run). Results go to stdout as a
Markdown table row per mutant (docs/TESTING.md keeps the last full table).
"""
from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the fast subset: pure functions against NumPy loops, the update against its plain loop, pre_update
FAST_TESTS = ["tests/test_advantage.py", "tests/test_objectives.py", "tests/test_normalization.py",
              "tests/test_buffer.py", "tests/test_batch_filter.py", "tests/test_parts.py", "tests/test_sampling.py",
              "tests/test_adaptation.py", "tests/test_pre_update.py", "tests/test_train.py", "tests/test_networks.py",
              "tests/test_baselines.py", "tests/test_reduction.py", "tests/test_pipeline.py", "tests/test_update.py",
              "tests/test_rollout.py", "tests/test_chunks.py"]
TIMEOUT_S = 240

# (name, file, old snippet, new snippet, what the mutant breaks[, its own tests instead of FAST_TESTS])
MUTANTS = [
    ("adv_sign", "core/update.py",
     "norm_adv = normalize_advantages(mb.advantage, adv_norm(center, weight), mask)",
     "norm_adv = -normalize_advantages(mb.advantage, adv_norm(center, weight), mask)",
     "sign of the advantage in the policy loss"),
    ("centre_one", "core/update.py",
     "center = jnp.exp(mb.log_rho)",
     "center = jnp.ones_like(mb.log_rho)",
     "clip centre ρ_k replaced by 1"),
    ("eps_swap", "core/objectives.py",
     "clipped_policy_loss(ratio, center, norm_adv, hp.eps1, hp.eps2,",
     "clipped_policy_loss(ratio, center, norm_adv, hp.eps2, hp.eps1,",
     "ε₁ ↔ ε₂"),
    ("trace_cut_slots", "core/pre_update.py",
     "dones = data.termination | data.truncation",
     "dones = data.termination | data.truncation | (jnp.arange(data.termination.shape[0]) % self.cfg.num_steps\n"
     "                                            == self.cfg.num_steps - 1)[:, None]",
     "V-trace cut at every slot (batch) boundary"),
    ("c_rho", "core/advantage.py",
     "c = jnp.minimum(1.0, jnp.exp(log_rhos))",
     "c = jnp.exp(log_rhos)",
     "trace weight c = min(1, ρ) → ρ"),
    ("filter_flip", "core/batch_filter.py",
     "return m <= 1.0 + eps_b if inclusive else m < 1.0 + eps_b",
     "return m >= 1.0 + eps_b if inclusive else m > 1.0 + eps_b",
     "batch-filter comparison flipped"),
    ("newest_not_forced", "core/batch_filter.py",
     "return included.at[-1].set(True)",
     "return included",
     "newest batch not forced into the update"),
    ("slot_order_reversed", "core/buffer.py",
     "return (buffer.write_ptr + jnp.arange(buffer.num_slots)) % buffer.num_slots",
     "return (buffer.write_ptr - 1 - jnp.arange(buffer.num_slots)) % buffer.num_slots",
     "ring-buffer slots read newest → oldest"),
    ("behaviour_is_current_loss", "core/update.py",
     "log_ratio = logp - mb.behaviour_log_prob  # log ρ_θ = log π_θ/μ",
     "log_ratio = logp - jax.lax.stop_gradient(logp)",
     "behaviour log-prob replaced by the current one in the loss (ratio ≡ 1)"),
    ("behaviour_is_current_pre", "core/pre_update.py",
     "log_rho = jnp.where(row_valid, logp_k - data.behaviour_log_prob, 0.0)",
     "log_rho = jnp.where(row_valid, logp_k - logp_k, 0.0)",
     "behaviour log-prob replaced by π_k in pre_update (log ρ_k ≡ 0)"),
    ("alpha_flip", "core/adaptation.py",
     "alpha = jnp.where(mean_j_is > 1.5 * j_target, alpha * 2.0,\n"
     "                      jnp.where(mean_j_is < j_target / 1.5, alpha / 2.0, alpha))",
     "alpha = jnp.where(mean_j_is > 1.5 * j_target, alpha / 2.0,\n"
     "                      jnp.where(mean_j_is < j_target / 1.5, alpha * 2.0, alpha))",
     "α_IS update direction flipped"),
    ("jis_all_samples", "core/update.py",
     "on_mask = mask * mb.on_policy",
     "on_mask = mask",
     "J_IS over all samples, not the newest batch's"),
    ("value_clip_centre", "core/objectives.py",
     "clipped = old_values + jnp.clip(values - old_values, -value_clip, value_clip)",
     "clipped = targets + jnp.clip(values - targets, -value_clip, value_clip)",
     "value clip centred on the target instead of V_old"),
    ("obs_norm_frozen", "core/normalization.py",
     "return RunningMeanStd(mean, m2 / total, total, self.enabled)",
     "return self",
     "observation/return statistics never updated"),
    ("truncation_as_termination", "core/pre_update.py",
     "terminations = data.termination\n    else:",
     "terminations = data.termination | data.truncation\n    else:",
     "truncation treated as termination in bootstrap mode"),
    ("age_weights_reversed", "core/pre_update.py",
     "w = jnp.where(slot_valid, jnp.asarray(pol_weights, jnp.float32), 0.0)",
     "w = jnp.where(slot_valid, jnp.asarray(pol_weights, jnp.float32)[::-1], 0.0)",
     "GePPO age weights reversed (oldest gets the newest's weight)"),
    ("disc_sign_dropped", "core/objectives.py",
     "r = jnp.prod(sgn * jnp.minimum(sgn * ratio_per_dim, sgn * clipped), axis=-1)",
     "r = jnp.prod(jnp.minimum(ratio_per_dim, clipped), axis=-1)",
     "DISC sign rule dropped (min for every sign of Â)"),
    ("seed_keys_shared", "host/runner.py",
     "jax.random.fold_in(base, i) for i in range(seeds)",
     "jax.random.fold_in(base, 0) for i in range(seeds)",
     "every seed gets the same key"),
    ("invalid_log_rho_kept", "core/pre_update.py",
     "log_rho = jnp.where(row_valid, logp_k - data.behaviour_log_prob, 0.0)",
     "log_rho = logp_k - data.behaviour_log_prob",
     "log ρ not zeroed on never-written slots"),
    ("on_policy_oldest", "core/pre_update.py",
     ".at[-1].set(1.0)",
     ".at[0].set(1.0)",
     "on-policy mask on the oldest slot instead of the newest"),
    ("target_without_c", "core/advantage.py",
     "return advantages, values + c * advantages",
     "return advantages, values + advantages",
     "V-trace target V + A instead of V + c·A"),
    ("bootstrap_cut_by_done", "core/advantage.py",
     "deltas = rewards + gamma * (1.0 - terminations) * next_values - values",
     "deltas = rewards + gamma * (1.0 - dones) * next_values - values",
     "no bootstrap at truncations inside vtrace_gae"),
    ("adv_norm_untruncated", "core/objectives.py",
     '"truncated": lambda center, weight: jnp.minimum(1.0, center)',
     '"truncated": lambda center, weight: center',
     "GeDISC's advantage normalisation with ρ_k instead of min(1, ρ_k)"),
    ("split_clip_critic", "core/update.py",
     'jnp.full(p.shape, g == "actor", p.dtype)',
     'jnp.full(p.shape, g == "critic", p.dtype)',
     "GePPO's split optimiser clips the critic's gradient instead of the actor's"),
    ("critic_lr_ignored", "core/train.py",
     'critic_lr = hp.lr_critic if self.cfg.optimizer == "split" else lr',
     "critic_lr = lr",
     "GePPO's lr_critic ignored (the critic follows the actor's lr)"),
    ("sampler_newest_is_oldest", "core/sampling.py",
     "newest_start = (num_slots - 1) * batch_size",
     "newest_start = 0",
     "sampler's on-policy columns drawn from the oldest slot"),
    ("ev_over_pred", "core/pre_update.py",
     "return 1.0 - mvar(target - pred) / jnp.maximum(mvar(target), 1e-12)",
     "return 1.0 - mvar(target - pred) / jnp.maximum(mvar(pred), 1e-12)",
     "explained variance divided by Var(V) instead of Var(target)"),
    ("alpha_not_adapted", "core/train.py",
     'return self.parts.alpha_rule(alpha, step_metrics["j_is"], hp.j_target) if self.cfg.is_penalty else alpha',
     'return alpha + 0.0 * self.parts.alpha_rule(alpha, step_metrics["j_is"], hp.j_target)',
     "α_IS never adapted in the iteration"),
    ("rollout_stores_reset_obs", "core/rollout.py",
     "Transition(raw_obs, res.final_obs, action,",
     "Transition(raw_obs, res.obs, action,",
     "rollout stores the reset obs as next_obs at episode ends"),
    ("rollout_stores_clipped_action", "core/rollout.py",
     "Transition(raw_obs, res.final_obs, action,",
     "Transition(raw_obs, res.final_obs, jnp.clip(action, -1.0, 1.0),",
     "rollout stores the clipped action (the log-probs refer to the unclipped one)"),
    ("rollout_norm_with_current_obs", "core/rollout.py",
     "normalizer = normalizer.observe(res.obs, res.reward",
     "normalizer = normalizer.observe(raw_obs, res.reward",
     "normaliser updated with the obs just acted on instead of the next one"),
    ("checkpoint_due_exact_multiple", "host/checkpoint.py",
     "return done // self.every > before // self.every",
     "return done % self.every == 0",
     "checkpoint only when a chunk ends exactly on a multiple of checkpoint_every"),
    ("blocks_floor", "host/runner.py",
     "target = max(1, -(-num_evals // max(chunks, 1)))",
     "target = max(1, num_evals // max(chunks, 1))",
     "blocks per chunk from ⌊evals/chunks⌋ instead of ⌈·⌉"),
    ("weighted_norm_drops_w", "core/objectives.py",
     '"weighted": lambda center, weight: center * weight,',
     '"weighted": lambda center, weight: center,',
     "GePPO's weighted advantage normalisation without the age weights"),
    ("outer_clip_both_branches", "core/objectives.py",
     "loss = -masked_mean(weight * jnp.minimum(ratio * norm_adv, clipped * norm_adv), mask)",
     "loss = -masked_mean(weight * jnp.minimum(jnp.clip(ratio, 1.0 - eps2, 1.0 + eps2) * norm_adv, clipped * norm_adv), mask)",
     "outer clip applied to the unclipped branch too"),
    ("disc_filter_joint_ratios", "core/pre_update.py",
     "filter_input = log_rho_per_dim if batch_filter.per_dim else log_rho",
     "filter_input = log_rho",
     "DISC's per-dimension filter fed the joint log-ratios"),
    # issue 22's remaining points: runner, Atari adapter, sweeps (killed by the slower tests named in
    # docs/TESTING.md, outside FAST_TESTS: run them with --tests)
    ("eval_point_before_block", "core/train.py",
     "        state, metrics = jax.lax.scan(lambda s, _: self.iteration(s, hp), state, None,\n"
     "                                      length=self.cfg.iters_per_eval)\n"
     "        return state, (metrics, self.eval_point(state))",
     "        before = state\n"
     "        state, metrics = jax.lax.scan(lambda s, _: self.iteration(s, hp), state, None,\n"
     "                                      length=self.cfg.iters_per_eval)\n"
     "        return state, (metrics, self.eval_point(before))",
     "evaluation of the state a block early (the eval logged at step s sees s − eval_every steps)",
     ["tests/test_runner.py::test_chunks_do_not_change_the_run_and_each_eval_sees_exactly_its_steps"]),
    ("atari_final_obs_is_reset", "envs/atari.py",
     "            if game_over.any():",
     "            if False:",
     "Atari final_obs at a game end (and the frame-cap truncation) is the new game's first frame",
     ["tests/test_atari.py::test_frame_cap_truncates_and_final_obs_at_life_and_game_ends"]),
    ("sweep_groups_reversed", "host/sweep.py",
     "r = run_sweep(cfg, hps[g * k:(g + 1) * k],",
     "r = run_sweep(cfg, hps[(plan.programs - 1 - g) * k:(plan.programs - g) * k],",
     "a split sweep trains its groups' points in reverse order (results filed under the wrong points)",
     ["tests/test_sweep.py::test_sweep_over_lr_scale_gamma_lam_equals_separate_runs_and_a_split_sweep"]),
    ("sweep_final_last4", "reporting/stats.py",
     "return _per_seed(eval_returns)[..., -last:].mean(axis=-1)",
     "return _per_seed(eval_returns)[..., -last + 1:].mean(axis=-1)",
     "the final return over the last 4 evaluations instead of the documented 5",
     ["tests/test_sweep.py::test_sweep_cli_writes_one_directory_and_rejects_bad_grids"]),
    ("grouped_eval_steps_without_blocks", "host/runner.py",
     "in_flight.append((c, read_evals, (waiting[0][0] * blocks, ",
     "in_flight.append((c, read_evals, (waiting[0][0], ",
     "a grouped evaluation call's first block = its first chunk's index, not index × blocks per chunk",
     ["tests/test_runner.py::test_grouped_evaluations_equal_per_chunk_evaluations"]),
    # issue 21: masked transitions (atari_engine=ffi's reset steps)
    ("loss_counts_invalid_rows", "core/update.py",
     "        mask = mask * mb.valid",
     "        mask = mask",
     "the loss (and its advantage normalisation, J_IS, diagnostics) averaged over an engine's reset steps too",
     ["tests/test_masked_rows.py"]),
    ("filter_counts_invalid_rows", "core/pre_update.py",
     "rows = None if transition_valid is None else per_slot(transition_valid)",
     "rows = None",
     "the batch filter's mean ρ' over reset steps too",
     ["tests/test_masked_rows.py"]),
    ("normaliser_counts_invalid_rows", "core/normalization.py",
     "obs_rms=self.obs_rms.update(next_obs, valid),",
     "obs_rms=self.obs_rms.update(next_obs),",
     "observation statistics updated at reset steps",
     ["tests/test_masked_rows.py"]),
    ("ffi_reset_step_valid", "envs/atari_ffi.py",
     "return new_state, result.replace(valid=~reset_step)",
     "return new_state, result.replace(valid=jnp.ones_like(reset_step))",
     "the FFI engine's reset steps (action ignored, new game's first frame) stored as transitions",
     ["tests/test_atari_ffi.py::test_ffi_stream_is_the_host_stream_with_a_masked_reset_step_after_each_game",
      "tests/test_atari_ffi.py::test_rollout_stores_reset_steps_as_masked_rows_and_books_the_games"]),
    ("acer_counts_invalid_rows", "core/acer.py",
     "            weigh, n = (lambda x: w * x), jnp.maximum(jnp.sum(w), 1.0)",
     "            weigh, n = (lambda x: x), jnp.asarray(T * cfg.num_envs, jnp.float32)",
     "ACER's gradient over an engine's reset steps too",
     ["tests/test_acer.py::test_gradients_leave_masked_rows_out"]),
    ("ffi_score_across_games", "envs/atari_ffi.py",
     "game_return = jnp.where(reset_step, 0.0, phys.game_return + raw_reward)",
     "game_return = phys.game_return + raw_reward",
     "the FFI adapter's game score not restarted at a new game (scores summed over games)",
     ["tests/test_atari_ffi.py::test_ffi_stream_is_the_host_stream_with_a_masked_reset_step_after_each_game"]),
]


TESTS_DIR = ROOT / "tests"


def make_copy(tmp: Path) -> None:
    shutil.copytree(ROOT / "gedisc_jax", tmp / "gedisc_jax", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(TESTS_DIR, tmp / "tests", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp / "pyproject.toml")
    if (ROOT / "experiments").exists():
        shutil.copytree(ROOT / "experiments", tmp / "experiments", ignore=shutil.ignore_patterns("__pycache__"))


def apply(tmp: Path, file: str, old: str, new: str) -> None:
    path = tmp / "gedisc_jax" / file
    text = path.read_text()
    n = text.count(old)
    if n != 1:
        raise SystemExit(f"mutant snippet occurs {n} times in {file} (want exactly 1): {old!r}")
    path.write_text(text.replace(old, new))


def run_one(name, file, old, new, tests) -> tuple[str, float, str]:
    with tempfile.TemporaryDirectory(prefix=f"mutant_{name}_") as d:
        tmp = Path(d)
        make_copy(tmp)
        if old is not None:
            apply(tmp, file, old, new)
        where = subprocess.run([sys.executable, "-c", "import gedisc_jax; print(gedisc_jax.__file__)"], cwd=tmp,
                               capture_output=True, text=True).stdout.strip()
        if not where.startswith(str(tmp)):
            raise SystemExit(f"the copy is not the package imported ({where})")
        start = time.time()
        try:
            res = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                                 cwd=tmp, capture_output=True, text=True, timeout=TIMEOUT_S)
            elapsed = time.time() - start
            if res.returncode == 0:
                return "survived", elapsed, ""
            # the test id without the xdist group suffix ("...::test[case]@group" in pytest 9.2 with xdist 3.8)
            failed = [re.sub(r"@[^\s\]]*\]?$", "", ln.split(" ")[1]) for ln in res.stdout.splitlines()
                      if ln.startswith(("FAILED", "ERROR"))]
            return "killed", elapsed, failed[0] if failed else f"rc {res.returncode}"
        except subprocess.TimeoutExpired:
            return "killed (timeout)", time.time() - start, f"> {TIMEOUT_S} s"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="mutants to run (default: all)")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--budget", type=float, default=float("inf"), help="seconds; no new mutant starts after it")
    ap.add_argument("--tests", nargs="*", default=FAST_TESTS)
    ap.add_argument("--tests-dir", type=Path, default=None,
                    help="copy the tests from here instead (e.g. an older revision's, to compare suites)")
    ap.add_argument("--timeout", type=float, default=240, help="seconds per mutant (the learning tests "
                    "compile MJX programs: give them 900)")
    ap.add_argument("--check", action="store_true", help="only check that every snippet applies once")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated run")
    args = ap.parse_args(argv)
    global TESTS_DIR, TIMEOUT_S
    TIMEOUT_S = args.timeout
    if args.tests_dir is not None:
        TESTS_DIR = args.tests_dir.resolve()
        args.tests = [t for t in args.tests if (TESTS_DIR / Path(t).name).exists()]
    chosen = [m for m in MUTANTS if not args.names or m[0] in args.names]
    unknown = set(args.names) - {m[0] for m in MUTANTS}
    if unknown:
        raise SystemExit(f"unknown mutants: {', '.join(sorted(unknown))}")
    if args.list:
        for name, file, _, _, what, *_ in chosen:
            print(f"{name:28s} {file:18s} {what}")
        return 0
    if args.check:
        for name, file, old, new, *_ in chosen:
            n = (ROOT / "gedisc_jax" / file).read_text().count(old)
            if n != 1:
                raise SystemExit(f"{name}: snippet occurs {n} times in {file}")
        print(f"{len(chosen)} mutants apply")
        return 0
    t0 = time.time()
    print("| mutant | file | what it breaks | result | first failing test | s |")
    print("|---|---|---|---|---|---|")
    if not args.no_baseline:  # the unmutated copy must pass, or every mutant would look killed
        result, elapsed, first = run_one("baseline", "", None, None, args.tests)
        print(f"| (none) | | unmutated copy | {'passes' if result == 'survived' else 'FAILS: ' + first} | | "
              f"{elapsed:.0f} |", flush=True)
        if result != "survived":
            return 2
    survivors = 0
    for name, file, old, new, what, *own in chosen:
        if time.time() - t0 > args.budget:
            print(f"| {name} | {file} | {what} | not run (budget) | | |", flush=True)
            continue
        # a mutant with its own tests (a 6th item) runs them unless --tests names others
        tests = own[0] if own and args.tests == FAST_TESTS else args.tests
        result, elapsed, first = run_one(name, file, old, new, tests)
        survivors += result == "survived"
        print(f"| {name} | {file} | {what} | {result} | {first} | {elapsed:.0f} |", flush=True)
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
