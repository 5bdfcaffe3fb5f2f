# Issue 17: why GeDISC trails PPO on hopper (~1.8x at ~300k steps, ../shared/measurements/2026-12-15-h200),
# before the 1M table. Both programs at 299,008 steps (146 batches of 2,048) with the 1M run's learning-rate
# schedule (lr_horizon_steps=1000000), so each is the first 30 % of a 1M run.
#   python -m experiments.campaign experiments/plans/hopper-diagnosis.yaml budget_s=540 pack=$OUT
# 1. one sweep program over the traced parts in which GeDISC's preset differs from PPO's: the batch-filter
#    threshold eps_b, the outer clip eps2 (inf = PPO's none), the value clip (PPO 0.2, GeDISC = eps1 = 0.4)
#    and the inner clip eps1 (PPO 0.2, GeDISC 0.4): 3 x 2 x 2 x 2 = 24 points x 3 seeds, one compile.
#    The gradient clip is not an axis: the CPU pilot (docs/RESULTS.md, "Hopper diagnosis: a CPU pilot")
#    found max_grad_norm 0.5 vs inf and lr_scale 0.5 vs 1 without effect, eps_b=0 (no reuse) still behind
#    PPO, and eps2=inf ahead of 0.8 (3 seeds, not significant).
# 2. the static difference, the minibatch sampler (GeDISC draws with replacement, PPO shuffles), with PPO at the
#    same budget and schedule as the reference: one compare directory, gedisc (sampler=shuffle) and ppo.
results: docs/results/2026-12-17-hopper-diagnosis
programs:
  - name: hopper_gedisc_traced_parts
    module: sweep
    args: [env=hopper, algo=gedisc, seeds=3, total_steps=299008, lr_horizon_steps=1000000,
           "eps_b=[0,0.2,0.45]", "eps2=[0.8,inf]", "value_clip=[0.2,0.4]", "eps1=[0.2,0.4]"]
    estimate_s: 420
  - name: hopper_sampler_shuffle_vs_ppo
    args: ["envs=[hopper]", "algos=[gedisc,ppo]", seeds=3, total_steps=299008, lr_horizon_steps=1000000,
           sampler=shuffle]
    estimate_s: 300
