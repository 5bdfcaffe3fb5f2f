# @package _global_
# PPO, Table II: the same pipeline with M = 1, centre 1, no second clip, no J_IS.
algo: ppo
num_batches: 1
center: one
is_penalty: false
sampler: shuffle
batch_filter: none
eps1: 0.2
eps2: .inf
eps_b: .inf
value_clip: 0.2
max_grad_norm: 0.5
