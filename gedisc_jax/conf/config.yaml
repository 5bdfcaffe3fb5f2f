# Defaults of `python -m experiments.run`. `algo=` picks a preset from algo/ (Table II); any key can
# be overridden on the command line, e.g. `env=humanoid seeds=5 eps1=0.3`.
defaults:
  - _self_
  - algo: gedisc
  - preset: null  # preset=quick | fast: a named preset from preset/ (applied over the algo's preset; its per-algo part in <preset>/<algo>.yaml)

# --- run ----------------------------------------------------------------------------------------
env: inverted_pendulum
seeds: 5            # vmapped in one compiled program
seed: 0             # seed i uses fold_in(PRNGKey(seed), i)
out: runs           # each run writes a new directory under this folder
progress: true
chunks: 20          # about this many host round-trips (progress, logs) per run
checkpoint_every: 0 # >0: save the whole run state at the first chunk end past every multiple of this many iterations, and at the end (0: off)
keep_checkpoints: 2 # the last K checkpoints are kept
resume: null        # RUN_DIR: continue a killed run from its latest checkpoint (its own config is used)
compile_cache: ~/.cache/gedisc_jax/xla  # JAX's persistent compilation cache (a second run of a command skips XLA's compile); null: off. JAX_COMPILATION_CACHE_DIR wins when set
preempt_checkpoint: true # SIGTERM (a scheduler's preemption) saves a checkpoint after the chunk in flight even with checkpoint_every=0
distributed: false  # true: one process per host; jax.distributed.initialize() from the JAX_* variables or the cluster (SLURM, …)

# --- structure (static) ---------------------------------------------------------------------------
num_envs: 64        # E parallel envs; N = E × T (64 × 32 on a GPU; num_envs=1 is the paper's single stream)
batch_size: 2048    # N
epochs: 10
minibatches: 32
minibatch_buckets: 4 # static minibatch widths M, M/2, M/4, M/8 batches: each iteration's epochs run at the smallest that holds its n_act reused batches (same draws, same loss; 1 = always the full width)
total_steps: 1000000
lr_horizon_steps: null  # null: the lr anneals over total_steps; N: over a run of N steps (a cut run keeps the full run's schedule)
eval_every: 4096
eval_episodes: 5
eval_batch: 64      # evaluation points per run evaluated side by side in one call (every few chunks, at least 4 calls a run)
eval_policy: mode       # mode (deterministic: mean / most likely action) | sample (drawn from the policy; Atari)
episode_length: null   # null: the env's own limit (MuJoCo 1000, CartPole 500)
stagger_starts: true    # env i starts its first episode at step floor(i·L/E) (cut short, left out of the training-episode stats), so the E envs do not hit the time limit together; false: all start at 0
host_vector: auto       # host envs (gym/<id>): async (one slice per CPU core: slice 0 in this process, the rest in worker processes) | sync (one SyncVectorEnv in this process) | auto (async if > 1 core)
atari_engine: host     # atari/<Game>: host (ale-py stepped by a jax.pure_callback, same-step reset) | ffi (ale-py's XLA FFI custom calls, next-step reset modelled as masked transitions; docs/ALGORITHMS.md §1)
truncation: bootstrap   # bootstrap | terminal (the authors' code treats time limits as terminal)
alpha_rule: code        # code (×2/÷2, clip [2^-10, 64]) | paper (eq. 7)
hidden: [64, 64]        # the actor's layer widths (and the critic's unless critic_hidden is set)
critic_hidden: null     # null: as hidden (the paper); preset=fast: Brax's [256, 256, 256, 256, 256]
activation: tanh        # hidden-layer activation of the MLPs: tanh (the paper) | swish (Brax's PPO) | relu
network: auto           # auto (from the obs shape: vectors → mlp, 84×84 frames → nature_cnn) | mlp | nature_cnn | minatar_cnn
policy_head_gain: 0.1   # shared-trunk policy head gain (√0.01 as in the GeDISC Atari code; the issue text says 0.01)
obs_norm: true          # running observation normalisation
reward_scale: true      # divide rewards by the running discounted-return std

# --- traced hyperparameters (shared by all algos unless the preset sets them) -------------------------
gamma: 0.99
lam: 0.95
lr_init: 3.0e-4
lr_floor: 1.0e-4
j_target: 1.0e-3
alpha_init: 1.0
vf_coef: 0.5
ent_coef: 0.0
lr_critic: 3.0e-4   # critic lr when optimizer=split (GePPO)
lr_scale: 1.0       # multiplies every learning rate (sweepable)
reward_multiplier: 1.0  # rewards × this, after reward_scale (Brax's reward_scaling; preset=fast: 0.1)

# --- pluggable parts (each algo preset sets its own) --------------------------------------------------
batch_filter: joint       # joint (GeDISC eq. 4) | per_dim (DISC) | none
filter_inclusive: true    # keep at mean ρ' <= 1 + eps_b (the code); false: < (the paper)
objective: clip           # clip (double clip; PPO and GePPO are special cases) | disc
adv_norm: truncated       # advantage-normalisation weight: truncated min(1,ρ_k) | untruncated ρ_k | weighted ρ_k·w
optimizer: joint          # joint (one lr, global-norm clip) | split (actor lr + clip; critic lr_critic)
lr_rule: anneal           # anneal max(lr_floor, lr_init·frac) | tv (GePPO's adaptive actor lr)
sample_weights: uniform   # uniform | age (GePPO policy weights by batch age)
policy_weights: [0.1, 0.2, 0.3, 0.4]
adam_eps: 1.0e-5
