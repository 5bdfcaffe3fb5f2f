# PPO on Atari, Table III / baselines ppo2 atari defaults (docs/ALGORITHMS.md §9). Applied on top of algo/ppo.yaml
# whenever env=atari/<Game>; any key given on the command line still wins.
num_envs: 8
batch_size: 1024
epochs: 4
minibatches: 4
eps1: 0.1
ent_coef: 0.01
value_clip: 0.1
max_grad_norm: 0.5
lr_init: 2.5e-4
lr_floor: 0.0         # lr = 2.5e-4·frac, annealed to zero
total_steps: 10000000
eval_every: 102400
eval_policy: sample   # a greedy policy that never presses FIRE stalls Breakout until the 27k-step cut
network: nature_cnn
obs_norm: false
reward_scale: false
