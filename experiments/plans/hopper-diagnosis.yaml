# Issue 17: why GeDISC trails PPO on hopper (~1.8x at ~300k steps, ../shared/measurements/2026-12-15-h200),
# before the 1M table. Every program at 299,008 steps (146 batches of 2,048) with the 1M run's learning-rate
# schedule (lr_horizon_steps=1000000), so each is the first 30 % of a 1M run; 8 seeds, since the CPU pilot
# (docs/RESULTS.md, "Hopper diagnosis: a CPU pilot") found hopper bimodal at this budget (a seed either hops,
# 1,500-3,300, or stays near 450-1,000): PPO's two sets of 3 seeds gave 972 and 2,609.
#   python -m experiments.campaign experiments/plans/hopper-diagnosis.yaml budget_s=540 pack=$OUT
# 1. one sweep program over the traced parts in which GeDISC's preset differs from PPO's: the batch-filter
#    threshold eps_b (0 = no reuse), the outer clip eps2 (inf = PPO's none) and the value clip (PPO 0.2,
#    GeDISC = eps1 = 0.4): 2 x 2 x 2 = 8 points x 8 seeds, one compile. The pilot found the gradient clip,
#    lr_scale and eps1 (0.2 vs 0.4) without a clear effect, so they are not axes.
# 2. the J_IS penalty off (is_penalty is static), the same eps_b x eps2 points: in the pilot GeDISC without
#    reuse (eps_b = 0) trailed PPO with the penalty and the sampler of the preset and caught up without them.
# 3. the other static difference, the minibatch sampler (GeDISC draws with replacement, PPO shuffles), with
#    PPO at the same budget and schedule as the reference: one compare directory, gedisc (sampler=shuffle), ppo.
results: docs/results/2026-12-17-hopper-diagnosis
programs:
  - name: hopper_gedisc_traced_parts
    module: sweep
    args: [env=hopper, algo=gedisc, seeds=8, total_steps=299008, lr_horizon_steps=1000000,
           "eps_b=[0,0.45]", "eps2=[0.8,inf]", "value_clip=[0.2,0.4]"]
    estimate_s: 420
  - name: hopper_gedisc_no_penalty
    module: sweep
    args: [env=hopper, algo=gedisc, seeds=8, total_steps=299008, lr_horizon_steps=1000000, is_penalty=false,
           "eps_b=[0,0.45]", "eps2=[0.8,inf]"]
    estimate_s: 300
  - name: hopper_sampler_shuffle_vs_ppo
    args: ["envs=[hopper]", "algos=[gedisc,ppo]", seeds=8, total_steps=299008, lr_horizon_steps=1000000,
           sampler=shuffle]
    estimate_s: 300
