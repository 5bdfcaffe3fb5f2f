# @package _global_
# ACER as OpenAI baselines implements it (docs/ALGORITHMS.md §11: acer/acer.py::learn defaults; acer.py's docstring).
# Discrete envs only (gymnax and atari/<Game>; conf/atari/acer.yaml adds Table III's Atari settings).
algo: acer
num_envs: 8            # nenvs
batch_size: 160        # 8 envs × 20 steps (nsteps = 20): one on-policy call per iteration
eval_every: 8000       # a multiple of 160
network: auto          # the tanh MLP of `hidden` (vectors), the Nature CNN (84×84 frames): one trunk, π and Q heads
policy_head_gain: 0.01 # baselines acer/policies.py: pi init_scale 0.01
obs_norm: false        # baselines' ACER normalises neither observations nor rewards
reward_scale: false
lr_init: 7.0e-4
lr_floor: 7.0e-4       # constant, as baselines' Atari schedule; its learn() default lrschedule='linear' is lr_floor=0
                       # (annealed to 0 over so short a run as CartPole's 160k steps, the seeds stall near 220)
ent_coef: 0.01
max_grad_norm: 10.0
gamma: 0.99
q_coef: 0.5
trunc_c: 10.0          # c
trust_region: true
trust_delta: 1.0       # δ
polyak: 0.99           # α of the average policy network
replay_ratio: 4.0      # n ~ Poisson(4) replay calls after each on-policy call
replay_max: 12         # static cap on n (P(Poisson(4) > 12) ≈ 2.7e-4); not in baselines (fixed shapes)
# the replay of small tasks (gymnax), as stable-baselines' ACER defaults; Atari (conf/atari/acer.yaml) keeps
# baselines' Table III values: replay_size=50000 replay_start=10000
replay_size: 5000      # buffer_size, steps per env: 250 segments of 8 × 20 (40,000 transitions)
replay_start: 1000     # steps per env before replay starts (50 segments)
replay_frames_once: false # Atari: true (each frame of the stacks stored once)
rmsprop_decay: 0.99    # rprop_alpha
rmsprop_eps: 1.0e-5    # rprop_epsilon
