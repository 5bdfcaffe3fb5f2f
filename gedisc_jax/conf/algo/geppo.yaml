# @package _global_
# GePPO (Queeney et al. 2021) as in the GeDISC paper's Table II / the GeDISC code (docs/ALGORITHMS.md §8).
algo: geppo
batch_size: 1024
num_envs: 32
num_batches: 4
policy_weights: [0.1, 0.2, 0.3, 0.4]
sample_weights: age
center: behaviour
is_penalty: false
sampler: shuffle
batch_filter: none
objective: clip
adv_norm: untruncated
eps1: 0.1            # generalized clip around ρ_k
eps2: .inf
eps_b: .inf
value_clip: .inf     # weighted MSE critic
vf_coef: 1.0         # the critic's own objective ½·mean(w·(V − target)²)
max_grad_norm: 0.5   # actor only (optimizer: split)
optimizer: split
lr_rule: tv
lr_critic: 3.0e-4
adam_eps: 1.0e-8
