# Defaults of `python -m experiments.run`. `algo=` picks a preset from algo/ (Table II); any key can
# be overridden on the command line, e.g. `env=humanoid seeds=5 eps1=0.3`.
defaults:
  - train_defaults  # the train keys: built by config.compose from the fields of TrainConfig and Hyperparams (core/config.py: each default and its comment), less config.ALGO_KEYS
  - _self_
  - algo: gedisc
  - preset: null  # preset=quick | fast: a named preset from preset/ (applied over the algo's preset; its per-algo part in <preset>/<algo>.yaml)

# --- run (config.RUN_KEYS: keys of the command, not of the train config) ------------------------------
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
