# GeDISC on Atari, Table III and the authors' Atari code (docs/ALGORITHMS.md §9). Applied on top of algo/gedisc.yaml
# whenever env=atari/<Game>; any key given on the command line still wins.
num_envs: 8
batch_size: 1024      # 8 envs × 128 steps
num_batches: 16
epochs: 4
minibatches: 4        # 256 on-policy samples per step, plus (n_act − 1)·256 old ones
eps1: 0.1
eps2: 0.4
eps_b: 0.1
ent_coef: 0.01
value_clip: 0.1
max_grad_norm: 1.0
lr_init: 2.5e-4
lr_floor: 3.0e-5      # the code's floor (not in Table III)
total_steps: 10000000 # agent steps (40M frames)
eval_every: 102400
eval_policy: sample   # a greedy policy that never presses FIRE stalls Breakout until the 27k-step cut
network: nature_cnn
obs_norm: false       # pixels: /255 in the network
reward_scale: false   # rewards are clipped to {-1, 0, 1} by the env wrapper
minibatch_buckets: 1  # one update width: each width is another copy of the CNN update for XLA to compile and autotune, and the update is a small share of an Atari iteration (docs/BENCHMARKS.md, session 7)
