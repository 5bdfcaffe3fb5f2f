# ACER on Atari, Table III / baselines acer defaults.py atari() (docs/ALGORITHMS.md §11). Applied on top of
# algo/acer.yaml whenever env=atari/<Game>; any key given on the command line still wins.
num_envs: 8
batch_size: 160       # 8 envs × 20 steps
lr_init: 7.0e-4
lr_floor: 7.0e-4      # lrschedule='constant'
total_steps: 10000000 # agent steps (40M frames)
eval_every: 102400    # 640 iterations, as the other Atari presets
eval_policy: sample
network: nature_cnn
obs_norm: false
reward_scale: false
truncation: terminal  # baselines: the 108k-frame cut ends the return like a termination (and no final frames are stored)
replay_size: 50000    # baselines' buffer_size, steps per env: 2,500 segments of 8 × 20 (algo/acer.yaml: 5,000 for small tasks)
replay_start: 10000   # steps per env before replay starts (500 segments; small tasks: 1,000)
replay_frames_once: true  # each frame stored once: 27 frames per env and segment instead of 21 stacks of 4 (≈ 3.8 GB per seed)
