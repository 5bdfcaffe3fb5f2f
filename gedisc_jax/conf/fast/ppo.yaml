# preset=fast, PPO's part: Brax's loss (clipping_epsilon 0.3, no value clip, no gradient clip).
eps1: 0.3
value_clip: .inf
max_grad_norm: .inf
