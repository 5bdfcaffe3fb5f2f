# Issue 17: why GeDISC trails PPO on hopper (~1.8x at ~300k steps, ../shared/measurements/2026-12-15-h200),
# before the 1M table. Every program at 299,008 steps (146 batches of 2,048) with the 1M run's learning-rate
# schedule (lr_horizon_steps=1000000), so each is the first 30 % of a 1M run; 6-8 seeds, since the CPU pilot
# (docs/RESULTS.md, "Hopper diagnosis: a CPU pilot") found hopper's final returns right-skewed at this budget
# (most seeds end at 400-1,300, a few hop at 1,450-3,400): PPO's two sets of 3 seeds gave 972 and 2,609.
#   python -m experiments.campaign experiments/plans/hopper-diagnosis.yaml budget_s=540 pack=$OUT
# The pilot's lead: the J_IS penalty (J_targ = 1e-3) holds GeDISC's KL per iteration ~9x below PPO's, and
# GeDISC without it (and without reuse) learns like PPO. So:
# 1. one sweep over the penalty's target j_target (PPO's own J_IS is ~1e-2 on hopper), the batch-filter
#    threshold eps_b (0 = no reuse) and the outer clip eps2 (inf = PPO's none): 3 x 2 x 2 = 12 points x 6 seeds,
#    one compile. The gradient clip, lr_scale and eps1 showed no clear effect in the pilot: not axes.
# 2. the penalty off (is_penalty is static) with eps_b x value_clip (PPO 0.2, GeDISC = eps1 = 0.4), 8 seeds.
# 3. the other static difference, the minibatch sampler (GeDISC draws with replacement, PPO shuffles), with
#    PPO at the same budget and schedule as the reference: one compare directory, gedisc (sampler=shuffle), ppo.
results: docs/results/2026-12-17-hopper-diagnosis
programs:
  - name: hopper_gedisc_penalty_target
    module: sweep
    args: [env=hopper, algo=gedisc, seeds=6, total_steps=299008, lr_horizon_steps=1000000,
           "j_target=[0.001,0.003,0.01]", "eps_b=[0,0.45]", "eps2=[0.8,inf]"]
    estimate_s: 420
  - name: hopper_gedisc_no_penalty
    module: sweep
    args: [env=hopper, algo=gedisc, seeds=8, total_steps=299008, lr_horizon_steps=1000000, is_penalty=false,
           "eps_b=[0,0.45]", "value_clip=[0.2,0.4]"]
    estimate_s: 300
  - name: hopper_sampler_shuffle_vs_ppo
    args: ["envs=[hopper]", "algos=[gedisc,ppo]", seeds=8, total_steps=299008, lr_horizon_steps=1000000,
           sampler=shuffle]
    estimate_s: 300
