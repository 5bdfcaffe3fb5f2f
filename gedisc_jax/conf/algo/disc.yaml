# @package _global_
# DISC (Han & Sung 2019) as in the GeDISC code (docs/ALGORITHMS.md §8): dimension-wise clipping with the
# sign-product rule and self-normalisation, per-dimension batch filter, J_IS and α as GeDISC.
algo: disc
num_batches: 64
center: behaviour
is_penalty: true
sampler: replacement
batch_filter: per_dim
objective: disc
eps1: 0.4            # DISC's per-dimension clip ε
eps2: .inf
eps_b: 0.1
value_clip: 0.4
max_grad_norm: .inf
