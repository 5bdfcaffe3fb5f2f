# Issue 17, runs 1: the paper's Fig 4 / Table II setting on the MJX tasks, 6 tasks x 4 algorithms x 5 seeds
# x 1M env steps per seed, each (task, algorithm) one experiments.compare program (defaults = Table II:
# N = 2048 = 64 envs x 32 steps, eval every 4096 steps, 5 deterministic episodes; stagger_starts on).
#   python -m experiments.campaign experiments/plans/paper-1M.yaml budget_s=540 pack=$OUT
# estimate_s: wall time alone on one H100, compile included; from session 5's humanoid GeDISC 1M
# (363 s, docs/RESULTS.md) plus a margin; PPO/GePPO guessed lower (M <= 4). Replace them with the
# wall_s that campaign.json records. GeDISC and PPO first: if the device time runs out, the main
# comparison is complete first.
results: docs/results/2026-12-16-paper-1M
programs:
  - name: humanoid_gedisc
    args: [env=humanoid, algo=gedisc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: humanoid_ppo
    args: [env=humanoid, algo=ppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: humanoidstandup_gedisc
    args: [env=humanoidstandup, algo=gedisc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: humanoidstandup_ppo
    args: [env=humanoidstandup, algo=ppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: ant_gedisc
    args: [env=ant, algo=gedisc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: ant_ppo
    args: [env=ant, algo=ppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: halfcheetah_gedisc
    args: [env=halfcheetah, algo=gedisc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: halfcheetah_ppo
    args: [env=halfcheetah, algo=ppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: hopper_gedisc
    args: [env=hopper, algo=gedisc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: hopper_ppo
    args: [env=hopper, algo=ppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: walker2d_gedisc
    args: [env=walker2d, algo=gedisc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: walker2d_ppo
    args: [env=walker2d, algo=ppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: humanoid_disc
    args: [env=humanoid, algo=disc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: humanoid_geppo
    args: [env=humanoid, algo=geppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: humanoidstandup_disc
    args: [env=humanoidstandup, algo=disc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: humanoidstandup_geppo
    args: [env=humanoidstandup, algo=geppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: ant_disc
    args: [env=ant, algo=disc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: ant_geppo
    args: [env=ant, algo=geppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: halfcheetah_disc
    args: [env=halfcheetah, algo=disc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: halfcheetah_geppo
    args: [env=halfcheetah, algo=geppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: hopper_disc
    args: [env=hopper, algo=disc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: hopper_geppo
    args: [env=hopper, algo=geppo, seeds=5, total_steps=1000000]
    estimate_s: 360
  - name: walker2d_disc
    args: [env=walker2d, algo=disc, seeds=5, total_steps=1000000]
    estimate_s: 420
  - name: walker2d_geppo
    args: [env=walker2d, algo=geppo, seeds=5, total_steps=1000000]
    estimate_s: 360
