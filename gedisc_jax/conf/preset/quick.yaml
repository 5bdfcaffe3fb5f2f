# @package _global_
# A small CPU budget (≈ 4 min on a 2-core CPU): inverted_pendulum, 5 seeds in one program, 24,576 env steps
# each. `python -m experiments.run preset=quick`; any key given on the command line still wins.
env: inverted_pendulum
seeds: 5
num_envs: 32
batch_size: 1024
eval_every: 2048
total_steps: 24576
