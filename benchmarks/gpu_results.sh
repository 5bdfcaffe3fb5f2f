#!/usr/bin/env bash
# The GPU runs behind docs/RESULTS.md, as concurrent processes on one GPU (each program compiles on the
# CPU while others train; the GPU is shared by time-slicing). Results go under runs/gpu/.
#
#   benchmarks/gpu_results.sh launch        # start every job in the background (setsid), then return
#   benchmarks/gpu_results.sh wait SECONDS  # print progress until all jobs end or SECONDS pass
#   benchmarks/gpu_results.sh collect DIR   # report + tarball of runs/gpu (without checkpoints) into DIR
#   benchmarks/gpu_results.sh chain "G1" "G2 G3" ...  # launch JOBS=G1, wait for it to end, then JOBS="G2 G3"...
#                                           # (timings alone on the card, then the learning runs together)
#   (atari-games and atari-bench are internal: the atari and atari_bench groups' loops)
#
# Budgets are environment variables: COMPARE_STEPS (MuJoCo comparison, per seed), MINATAR_STEPS,
# ATARI_STEPS, ATARI_EVAL_EVERY, ATARI_SEEDS, SEEDS; LR_HORIZON (lr_horizon_steps of the compare and minatar
# jobs: a cut run follows the lr schedule of a run of that many steps; unset = each run's own total_steps); COMPARE_ENVS and ATARI_GAMES the envs; JOBS picks the groups (default: main compare
# minatar atari; also xla = the Atari engine benchmark, bench = issue 2's ant trainer rows, sweep = issue 6's
# sweep-vs-sequential timing, scaling = issue 7's one-GPU sweep baseline, atari_bench = Atari trainer rows;
# the timings should run alone on the card: use `chain`). One (env, algo) program per process: `experiments.plot` merges the
# comparison dirs. XLA's GPU autotuning is off by default (AUTOTUNE=0) to shorten twenty concurrent
# compiles (the MLP and MJX matmuls are tiny); AUTOTUNE=4 restores XLA's default. The Atari programs
# (Nature-CNN convolutions) use ATARI_AUTOTUNE=4 unless told otherwise.
set -u
ROOT=runs/gpu
LOGS=$ROOT/logs
COMPARE_STEPS=${COMPARE_STEPS:-100000}
MINATAR_STEPS=${MINATAR_STEPS:-100000}
ATARI_STEPS=${ATARI_STEPS:-204800}  # a multiple of ATARI_EVAL_EVERY
ATARI_EVAL_EVERY=${ATARI_EVAL_EVERY:-20480}  # 20 iterations of 8 envs × 128 steps (the preset: 102,400)
ATARI_SEEDS=${ATARI_SEEDS:-1}  # seeds per Atari program (one compiled program; the paper ran 3)
SEEDS=${SEEDS:-5}
LR_HORIZON=${LR_HORIZON:-}  # e.g. 1000000: COMPARE_STEPS=102400 is then the first tenth of the 1M schedule
HORIZON_ARG=${LR_HORIZON:+lr_horizon_steps=$LR_HORIZON}
JOBS=${JOBS:-main compare minatar atari}
AUTOTUNE=${AUTOTUNE:-0}
SWEEP_STEPS=${SWEEP_STEPS:-40960}
COMPARE_ENVS=${COMPARE_ENVS:-humanoid ant hopper}
ATARI_GAMES=${ATARI_GAMES:-Breakout Pong SpaceInvaders}
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # many processes share the card
ATARI_AUTOTUNE=${ATARI_AUTOTUNE:-4}  # XLA's default for the CNN programs: cuDNN picks conv algorithms by timing
BASE_XLA_FLAGS=$(echo "${XLA_FLAGS:-}" | sed 's/--xla_gpu_autotune_level=[0-9]*//g')  # children re-read it
export XLA_FLAGS="$BASE_XLA_FLAGS --xla_gpu_autotune_level=$AUTOTUNE"

job() {  # job NAME CMD...: one background process with its own log
  local name=$1; shift
  setsid nohup "$@" >"$LOGS/$name.log" 2>&1 </dev/null &
  echo "$!" >"$LOGS/$name.pid"
}

wants() { [[ " $JOBS " == *" $1 "* ]]; }

launch() {
  mkdir -p "$LOGS"
  wants bench && job bench_ant python3 benchmarks/throughput.py --raw ant:64 \
    --trainers ant:gedisc:1:noeval,ant:ppo:1:noeval --steps 65536 --out $LOGS/bench_ant.json
  wants xla && job atari_xla python3 benchmarks/atari_xla.py --games Breakout,Pong --num-envs 8,64 --steps 2000 \
    --out $LOGS/atari_xla.json
  # Issue 2's main command at its defaults (1M steps per seed).
  wants main && job humanoid_gedisc_1M python3 -m experiments.run env=humanoid seeds="$SEEDS" out=$ROOT/main
  # Fig 4: every (env, algo) one program over seeds.
  wants compare && for env in $COMPARE_ENVS; do
    for algo in gedisc ppo disc geppo; do
      job "cmp_${env}_${algo}" python3 -m experiments.compare env=$env algo=$algo seeds="$SEEDS" \
        total_steps="$COMPARE_STEPS" $HORIZON_ARG out=$ROOT/compare
    done
  done
  # MinAtar: one process per (game, algorithm); eval.csv streams, so a cut run still has its curve.
  wants minatar && for game in breakout spaceinvaders asterix freeway; do
    for algo in gedisc ppo; do
      job "minatar_${game}_$algo" python3 -m experiments.compare env=${game}_minatar algo=$algo \
        seeds="$SEEDS" total_steps="$MINATAR_STEPS" $HORIZON_ARG ent_coef=0.01 out=$ROOT/minatar
    done
  done
  # Atari at Table III settings (presets applied by env=atari/<Game>), one seed: one game at a time,
  # its GeDISC and PPO programs side by side (six Atari programs sharing the card at once made no
  # training progress in 5 minutes, session 6), evaluations every ATARI_EVAL_EVERY steps so that a cut
  # run still has a curve.
  wants atari && job atari_games bash "$0" atari-games
  # Atari trainer rows (Pong, PPO and GeDISC, 20 iterations, no evaluation until the end) with XLA's
  # autotuning off and on, one program at a time: what the convolutions cost on the GPU.
  wants atari_bench && job bench_atari bash "$0" atari-bench
  # Issue 6: 3 x 2 grid x 5 seeds on humanoid as one program vs the 6 points one after another.
  wants sweep && job sweep_timing python3 benchmarks/sweep_timing.py --env humanoid --eps1 0.2,0.4,0.8 \
    --eps2 0.4,0.8 --seeds $SEEDS --total-steps $SWEEP_STEPS --out $LOGS/sweep_timing.json
  # Issue 7's one-GPU baseline: a 4 x 2 grid x 5 seeds sweep program alone (same script, --no-sequential).
  wants scaling && job scaling_1gpu python3 benchmarks/sweep_timing.py --env humanoid --eps1 0.1,0.2,0.4,0.8 \
    --eps2 0.4,0.8 --seeds $SEEDS --total-steps $SWEEP_STEPS --no-sequential --returns-out $LOGS/scaling_1gpu.npz \
    --out $LOGS/scaling_1gpu.json
  echo "launched $(ls $LOGS/*.pid | wc -l) jobs (XLA_FLAGS=$XLA_FLAGS)"
}

running() {
  local n=0
  for f in "$LOGS"/*.pid; do kill -0 "$(cat "$f")" 2>/dev/null && n=$((n + 1)); done
  echo $n
}

wait_jobs() {
  local until=$(( $(date +%s) + $1 ))
  while [ "$(date +%s)" -lt "$until" ]; do
    local n; n=$(running)
    echo "== $(date +%T) running: $n"
    for f in "$LOGS"/*.log; do printf '%-28s %s\n' "$(basename "$f" .log)" "$(tail -c 300 "$f" | tr '\r' '\n' | tail -n 1 | cut -c1-110)"; done
    [ "$n" -eq 0 ] && break
    sleep 45
  done
  nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader 2>/dev/null
  free -g | head -2
}

collect() {
  local dest=$1
  for d in $ROOT/compare $ROOT/minatar $ROOT/atari; do
    ls -d $d/compare_* >/dev/null 2>&1 && python3 -m experiments.plot $d/compare_* --out $d/report >$LOGS/plot_$(basename $d).log 2>&1
  done
  tar --exclude='checkpoints' -czf "$dest/gpu_runs.tgz" $ROOT
  ls -la "$dest"
}

atari_games() {  # one game after another; per game, GeDISC and PPO together
  export XLA_FLAGS="$BASE_XLA_FLAGS --xla_gpu_autotune_level=$ATARI_AUTOTUNE"
  for game in $ATARI_GAMES; do
    for algo in gedisc ppo; do
      python3 -m experiments.compare env=atari/$game algo=$algo seeds="$ATARI_SEEDS" total_steps="$ATARI_STEPS" \
        eval_every="$ATARI_EVAL_EVERY" out=$ROOT/atari >"$LOGS/atari_${game}_$algo.log" 2>&1 </dev/null &
    done
    wait
  done
}

atari_bench() {
  for level in 0 4; do
    XLA_FLAGS="$BASE_XLA_FLAGS --xla_gpu_autotune_level=$level" python3 benchmarks/throughput.py --raw "" \
      --trainers atari/Pong:ppo:1:noeval:envs=8,atari/Pong:gedisc:1:noeval:envs=8 --steps 20480 \
      --out "$LOGS/bench_atari_autotune$level.json"
  done
}

chain() {
  for group in "$@"; do
    echo "== $(date +%T) group: $group"
    JOBS="$group" launch
    while [ "$(running)" -gt 0 ]; do sleep 5; done
  done
  echo "== $(date +%T) chain done"
}

case "${1:-}" in
  launch) launch ;;
  wait) wait_jobs "${2:-540}" ;;
  collect) collect "${2:?collect DIR}" ;;
  chain) shift; chain "$@" ;;
  atari-games) atari_games ;;
  atari-bench) atari_bench ;;
  *) echo "usage: $0 launch | wait SECONDS | collect DIR | chain GROUPS..." >&2; exit 2 ;;
esac
