"""End-to-end training on inverted_pendulum (MJX): learning, seed independence, determinism."""
import numpy as np
import pytest

from gedisc_jax.host.runner import run
from helpers import DISC_SMALL, GEDISC_SMALL, GEPPO_SMALL, config_from_overrides


# Each algorithm's own bar (issue 22: one shared bar of 900 at the last evaluation let everything pass, as
# all four reach 1000 here). Measured on these configs (2 seeds, CPU, 2026-12-17): every final evaluation is
# 1000, and the mean eval return over the 8 evaluations after step 0 (how fast each learns) is GeDISC 557.9,
# PPO 598.7, DISC 427.4, GePPO 740.2. The bar: final mean ≥ 900 and the mean over training ≥ 75 % of the
# measured value — room for a new XLA or jax version to move the curve, not for a much slower learner.
MEASURED_MEAN_RETURN = {"gedisc": 557.9, "ppo": 598.7, "disc": 427.4, "geppo": 740.2}
MARGIN = 0.75


def assert_learns(r, algo):
    final, during = r.eval_returns[:, -1].mean(), r.eval_returns[:, 1:].mean()
    assert final >= 900 and during >= MARGIN * MEASURED_MEAN_RETURN[algo], (algo, final, during, r.eval_returns)


def _run(overrides, seeds):
    cfg, hp, opts = config_from_overrides(overrides)
    return run(cfg, hp, seeds=seeds, seed=opts["seed"], chunks=opts["chunks"])


@pytest.fixture
def gedisc_two_seeds(gedisc_small_run):
    return gedisc_small_run  # conftest: trained once per session


def test_gedisc_learns_inverted_pendulum(gedisc_two_seeds):
    r = gedisc_two_seeds
    assert r.eval_returns.shape == (2, r.cfg.num_evals + 1)
    assert r.eval_returns[:, 0].max() < 200  # an untrained policy falls quickly
    assert_learns(r, "gedisc")


def test_gedisc_diagnostics_are_sane(gedisc_two_seeds):
    m = gedisc_two_seeds.metrics
    iters = gedisc_two_seeds.cfg.num_iterations
    expected = {"n_act", "mean_rho_prime", "inner_clip_frac", "outer_clip_frac", "max_is_weight",
                "min_is_weight", "j_is", "alpha_is", "lr", "policy_loss", "value_loss", "approx_kl",
                "explained_variance", "train_return"}
    assert expected <= set(m)
    for k in expected - {"train_return"}:
        assert m[k].shape == (2, iters) and np.isfinite(m[k]).all(), k
    # reuse grows from the newest batch alone up to several old batches, never past M
    assert (m["n_act"][:, 0] == 1).all()
    assert m["n_act"].max() > 1 and m["n_act"].max() <= gedisc_two_seeds.cfg.num_batches
    assert (m["mean_rho_prime"] >= 1.0).all()
    assert (m["alpha_is"] >= 2.0 ** -10).all() and (m["alpha_is"] <= 64).all()
    assert (m["min_is_weight"] <= 1.0).all() and (m["max_is_weight"] >= 1.0).all()
    # the schedule, iteration by iteration: max(lr_floor, lr_init·(1 − (k−1)/K))
    hp = gedisc_two_seeds.hp
    k = np.arange(1, iters + 1)
    np.testing.assert_allclose(m["lr"], np.broadcast_to(np.maximum(hp.lr_floor, hp.lr_init * (1 - (k - 1) / iters)),
                                                        (2, iters)), rtol=1e-5)
    # α_IS follows the code's rule from each iteration's mean J_IS (×2 above 1.5·J_targ, ÷2 below J_targ/1.5)
    a, j = m["alpha_is"].astype(np.float64), m["j_is"].astype(np.float64)
    want = np.clip(np.where(j[:, :-1] > 1.5 * hp.j_target, a[:, :-1] * 2,
                            np.where(j[:, :-1] < hp.j_target / 1.5, a[:, :-1] / 2, a[:, :-1])), 2.0 ** -10, 64)
    np.testing.assert_allclose(a[:, 1:], want, rtol=1e-6)
    np.testing.assert_allclose(a[:, 0], hp.alpha_init, rtol=1e-6)
    assert len(np.unique(a)) > 2  # α moved both ways or several times: the check is not of a constant


def test_same_seed_twice_is_identical(gedisc_two_seeds):
    again = _run(GEDISC_SMALL + ["seeds=2"], seeds=2)
    np.testing.assert_array_equal(again.eval_returns, gedisc_two_seeds.eval_returns)
    for k, v in gedisc_two_seeds.metrics.items():
        np.testing.assert_array_equal(again.metrics[k], v, err_msg=k)


def test_ppo_learns_inverted_pendulum(ppo_small_run):
    r = ppo_small_run
    assert_learns(r, "ppo")
    assert (r.metrics["n_act"] == 1).all()  # PPO never reuses
    assert (r.metrics["outer_clip_frac"] == 0).all()  # eps2 = inf: no second clip


def test_disc_learns_inverted_pendulum():
    r = _run(DISC_SMALL + ["seeds=2"], seeds=2)
    assert_learns(r, "disc")
    assert r.metrics["n_act"].max() > 1  # the per-dimension filter lets old batches in
    assert (r.metrics["outer_clip_frac"] == 0).all()


def test_geppo_learns_inverted_pendulum():
    r = _run(GEPPO_SMALL + ["seeds=2"], seeds=2)
    assert_learns(r, "geppo")
    assert r.metrics["n_act"].max() == 4 and (r.metrics["n_act"][:, 3:] == 4).all()  # no filter: all M = 4 batches
    tv = r.metrics["total_variation"]
    lr = r.metrics["lr"]
    # the adaptive rule: the next lr is this lr ÷1.03 above ε/2, ×1.03 below ε/4
    expected = np.where(tv[:, :-1] > 0.05, lr[:, :-1] / 1.03, np.where(tv[:, :-1] < 0.025, lr[:, :-1] * 1.03, lr[:, :-1]))
    np.testing.assert_allclose(lr[:, 1:], expected, rtol=1e-5)
