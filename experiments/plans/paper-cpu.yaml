# The paper's comparison (Fig 4 / Table II) on its own simulators, on the CPU: gymnasium MuJoCo v5 and Box2D,
# 5 seeds, Table II presets, 5 deterministic episodes an evaluation, the same learning-rate horizon (the run's own)
# for all. Two protocols (docs/RESULTS.md, "The paper's comparison at 1M steps"):
# - Hopper-v5: 1,003,520 env steps (490 iterations of N = 2048 = 64 envs x 32 steps), an evaluation every 4,096
#   steps (the paper's), chunks=35 (14 iterations a chunk), checkpoint_every=28;
# - the other six tasks: 1,007,616 steps (492 iterations), an evaluation every 8,192, chunks=41 (12 iterations and
#   3 eval points a chunk), checkpoint_every=12. Evaluation measured at the trained 1M Hopper policies costs 54-56 %
#   of PPO's run at 4,096 (docs/BENCHMARKS.md, "Evaluation at a trained policy"), over the quarter at which the
#   protocol moves to 8,192; a host env's evaluation costs in proportion to its instances x host steps (the width of
#   an evaluate call does not change the cost of an instance-step), so 8,192 halves it. Hopper keeps 4,096 so that
#   its four algorithms (and the j_target and num_envs=1 points) share one protocol with the pair run first.
# The GeDISC, DISC and GePPO programs after the hopper and HalfCheetah ones run minibatch_spacing=even with
# minibatch_buckets=8: the same draws and loss, minibatches padded to the next multiple of 8 batches instead of
# the next power of two, which changes only the float rounding of the sums over a minibatch's rows
# (tests/test_update.py) and makes the epochs of a 1M GeDISC Hopper-v5 run ≈ 27 % cheaper on 2 cores
# (docs/BENCHMARKS.md, "The gradient step, and evenly spaced minibatch widths").
# Host devices: the first seven programs (hopper x3, HalfCheetah, Walker2d) ran with 2 XLA host devices (5 seeds
# padded to 6), the rest with 5 (one a seed; 19 % less training time, float rounding only: docs/BENCHMARKS.md).
# Run in the background, niced, resumable (docs/CAMPAIGNS.md):
#   export XLA_FLAGS="--xla_force_host_platform_device_count=5 --xla_cpu_enable_concurrency_optimized_scheduler=false"
#   nice -n 19 python -m experiments.campaign experiments/plans/paper-cpu.yaml budget_s=86400 commit=true
#   python -m experiments.campaign experiments/plans/paper-cpu.yaml status
# A checkpoint every ~4-8 minutes of a GeDISC run on 2 cores, so a stop loses at most that. estimate_s: wall
# seconds alone on the 2-core machine, from the measured hopper 1M runs (GeDISC 4,283 s, PPO 1,884 s, shared);
# num_envs=1 from a short run (PPO on Hopper-v5, 5 seeds: 1,642 env steps/s, shared, 2026-12-23); the other
# tasks scaled by guess (Walker2d from HalfCheetah's rates: GeDISC 2,881 s, PPO 631 s for 5 × 1M); Ant from a late
# chunk of its GeDISC run (≈ 220 s for 12 iterations on 5 devices, docs/BENCHMARKS.md) and PPO as Walker2d's 1,090 s
# scaled by Ant's 2.2 × dearer host step; GeDISC at num_envs=1 from its first 60 % (≈ 3,800 s to 401,408 steps,
# 3,013 s more to 602,112); status replaces them with each program's own rate once it has run.
# Order: hopper first (GeDISC trails there; the J_IS target is the lead): the Table II pair at this protocol;
# then the pairs of HalfCheetah, Walker2d and Ant, each of which fits one stretch of the machine with other work
# beside it (checkpoints do not outlive the working tree, so a program must finish where it started); then the
# remaining hopper points (a GeDISC hopper program took 9,272 s shared), GeDISC and PPO on the other three, then
# DISC and GePPO on all seven. Hopper estimates are the measured runs' wall times (shared). The j_target points
# are two compare programs, not one sweep: a sweep keeps no checkpoint inside a group, and a 1M group on 2 cores
# runs for hours.
results: docs/results/cpu-paper-1M
programs:
  - name: hopper_gedisc_jtarget-3e-3
    args: [env=gym/Hopper-v5, algo=gedisc, seeds=5, total_steps=1003520, eval_every=4096, chunks=35, checkpoint_every=28, j_target=0.003]
    estimate_s: 9300
  - name: hopper_ppo
    args: [env=gym/Hopper-v5, algo=ppo, seeds=5, total_steps=1003520, eval_every=4096, chunks=35, checkpoint_every=28]
    estimate_s: 4400
  - name: hopper_gedisc
    args: [env=gym/Hopper-v5, algo=gedisc, seeds=5, total_steps=1003520, eval_every=4096, chunks=35, checkpoint_every=28]
    estimate_s: 9300
  - name: halfcheetah_gedisc
    args: [env=gym/HalfCheetah-v5, algo=gedisc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12]
    estimate_s: 6000
  - name: halfcheetah_ppo
    args: [env=gym/HalfCheetah-v5, algo=ppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12]
    estimate_s: 3000
  - name: walker2d_gedisc
    args: [env=gym/Walker2d-v5, algo=gedisc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 3000
  - name: walker2d_ppo
    args: [env=gym/Walker2d-v5, algo=ppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12]
    estimate_s: 900
  - name: ant_gedisc
    args: [env=gym/Ant-v5, algo=gedisc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 10000
  - name: ant_ppo
    args: [env=gym/Ant-v5, algo=ppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12]
    estimate_s: 2400
  - name: hopper_gedisc_jtarget-1e-2
    args: [env=gym/Hopper-v5, algo=gedisc, seeds=5, total_steps=1003520, eval_every=4096, chunks=35, checkpoint_every=28, j_target=0.01]
    estimate_s: 9300
  - name: hopper_gedisc_envs1
    args: [env=gym/Hopper-v5, algo=gedisc, seeds=5, total_steps=1003520, eval_every=4096, chunks=35, checkpoint_every=28, num_envs=1]
    estimate_s: 12800
  - name: hopper_ppo_envs1
    args: [env=gym/Hopper-v5, algo=ppo, seeds=5, total_steps=1003520, eval_every=4096, chunks=35, checkpoint_every=28, num_envs=1]
    estimate_s: 5000
  - name: humanoid_gedisc
    args: [env=gym/Humanoid-v5, algo=gedisc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 7000
  - name: humanoid_ppo
    args: [env=gym/Humanoid-v5, algo=ppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12]
    estimate_s: 4000
  - name: humanoidstandup_gedisc
    args: [env=gym/HumanoidStandup-v5, algo=gedisc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 7000
  - name: humanoidstandup_ppo
    args: [env=gym/HumanoidStandup-v5, algo=ppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12]
    estimate_s: 4000
  - name: bipedalwalkerhardcore_gedisc
    args: [env=gym/BipedalWalkerHardcore-v3, algo=gedisc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 5000
  - name: bipedalwalkerhardcore_ppo
    args: [env=gym/BipedalWalkerHardcore-v3, algo=ppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12]
    estimate_s: 2500
  - name: hopper_disc
    args: [env=gym/Hopper-v5, algo=disc, seeds=5, total_steps=1003520, eval_every=4096, chunks=35, checkpoint_every=28]
    estimate_s: 4500
  - name: hopper_geppo
    args: [env=gym/Hopper-v5, algo=geppo, seeds=5, total_steps=1003520, eval_every=4096, chunks=35, checkpoint_every=28]
    estimate_s: 3300
  - name: humanoid_disc
    args: [env=gym/Humanoid-v5, algo=disc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 7000
  - name: humanoid_geppo
    args: [env=gym/Humanoid-v5, algo=geppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 5500
  - name: halfcheetah_disc
    args: [env=gym/HalfCheetah-v5, algo=disc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12]
    estimate_s: 4500
  - name: halfcheetah_geppo
    args: [env=gym/HalfCheetah-v5, algo=geppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12]
    estimate_s: 3300
  - name: walker2d_disc
    args: [env=gym/Walker2d-v5, algo=disc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 4500
  - name: walker2d_geppo
    args: [env=gym/Walker2d-v5, algo=geppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 3300
  - name: ant_disc
    args: [env=gym/Ant-v5, algo=disc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 10000
  - name: ant_geppo
    args: [env=gym/Ant-v5, algo=geppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 7000
  - name: humanoidstandup_disc
    args: [env=gym/HumanoidStandup-v5, algo=disc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 7000
  - name: humanoidstandup_geppo
    args: [env=gym/HumanoidStandup-v5, algo=geppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 5500
  - name: bipedalwalkerhardcore_disc
    args: [env=gym/BipedalWalkerHardcore-v3, algo=disc, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 5000
  - name: bipedalwalkerhardcore_geppo
    args: [env=gym/BipedalWalkerHardcore-v3, algo=geppo, seeds=5, total_steps=1007616, eval_every=8192, chunks=41, checkpoint_every=12, minibatch_spacing=even, minibatch_buckets=8]
    estimate_s: 3750
