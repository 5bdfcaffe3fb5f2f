# @package _global_
# GeDISC, Table II (ε_b = 0.45 as in the paper; the authors' code uses 0.4, docs/ALGORITHMS.md §4).
algo: gedisc
num_batches: 64
center: behaviour
is_penalty: true
sampler: replacement
batch_filter: joint
eps1: 0.4
eps2: 0.8
eps_b: 0.45
value_clip: null     # null = follow eps1, as the GeDISC code does
max_grad_norm: .inf  # no gradient clipping
