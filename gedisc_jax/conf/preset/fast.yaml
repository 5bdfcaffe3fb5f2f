# @package _global_
# Thousands of GPU envs and few gradient steps per sample: the recipe of Brax's own PPO trainer on MJX humanoid
# (shared/BENCHMARKS-ANCHORS.md; brax 0.14.2 `ppo.train` arguments and `make_ppo_networks` defaults), for
# `python -m experiments.run preset=fast algo=ppo|gedisc env=humanoid`. The per-algorithm part is in
# conf/fast/<algo>.yaml (PPO's clip as Brax's; GeDISC's small M); any key on the command line still wins.
# Each line names the Brax argument it follows, or why it differs. README "On a GPU: preset=fast".
env: humanoid
seeds: 1
num_envs: 2048           # num_envs
batch_size: 327680       # N = 2048 envs × T 160 = Brax's batch_size 1024 × num_minibatches 32 × unroll_length 10
epochs: 8                # num_updates_per_batch
minibatches: 32          # num_minibatches (10,240 rows of the newest batch per gradient step)
total_steps: 30000000    # num_timesteps (rounded down to whole eval periods: 29,491,200)
eval_every: 1638400      # 5 iterations (Brax: num_evals=5 over 30M; more points here for the time-to-target table)
eval_episodes: 128       # num_eval_envs: one episode each
eval_policy: sample      # deterministic_eval=False: Brax evaluates the stochastic policy
eval_batch: 1            # evaluate each point when it is reached, so its wall time is when its return was known
gamma: 0.97              # discounting
lam: 0.95                # gae_lambda
lr_init: 3.0e-4          # learning_rate, constant (no schedule)
lr_floor: 3.0e-4
ent_coef: 1.0e-3         # entropy_cost
vf_coef: 0.5             # vf_coefficient (both halve the squared error: 0.25 × MSE)
adam_eps: 1.0e-8         # optax.adam's default
obs_norm: true           # normalize_observations
reward_scale: false      # Brax has no running return normalisation ...
reward_multiplier: 0.1   # ... but reward_scaling 0.1
hidden: [32, 32, 32, 32] # policy_hidden_layer_sizes
critic_hidden: [256, 256, 256, 256, 256]  # value_hidden_layer_sizes
activation: swish        # activation
# Not followed (named here so nothing differs silently): Brax's tanh-squashed Gaussian with a softplus scale
# (this project keeps its Gaussian with a state-independent log-std, actions clipped by the env); Brax's GAE over
# unrolls of 10 steps bootstrapped at each unroll's end (here over T = 160); stagger_starts (Brax starts all
# envs together); truncation=bootstrap (Brax's bootstrap_on_timeout=False).
