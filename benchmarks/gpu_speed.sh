#!/usr/bin/env bash
# Issue 16's timings on one GPU, each group in one device call, the code before the change side by side:
# OLD is a copy of the tree before it (e.g. `git archive 3189852 | tar -x -C .bench/old`, carried to the device).
#
#   benchmarks/gpu_speed.sh ratios DIR  # trainer ÷ raw physics on humanoid (GeDISC 1 and 5 seeds, PPO), old then new
#   benchmarks/gpu_speed.sh paper DIR   # `python -m experiments.run env=humanoid seeds=5` cold, then with a warm
#                                       # compilation cache; then the ant trainer rows, old then new
#   benchmarks/gpu_speed.sh xla DIR     # XLA settings A/B on the new code's humanoid GeDISC row (XLA_AB="name|flags;...")
#
# Every row runs alone on the card, one process after another. JSON rows and logs go to DIR.
set -u
MODE=${1:?ratios | paper | xla}
DIR=${2:?output directory}
OLD=${OLD:-.bench/old}
STEPS=${STEPS:-65536}
mkdir -p "$DIR"
DIR=$(cd "$DIR" && pwd)
export PYTHONUNBUFFERED=1

rows() {  # rows TREE TAG RAW TRAINERS: benchmarks/throughput.py of that tree
  echo "== $(date +%T) $2"
  (cd "$1" && python3 benchmarks/throughput.py --raw "$3" --trainers "$4" --steps "$STEPS" \
     --out "$DIR/bench_$2.json") >"$DIR/bench_$2.log" 2>&1
  grep -E '^\{"kind"' "$DIR/bench_$2.log" | cut -c1-400
}

paper_run() {  # paper_run TAG: the 1M humanoid command, whole process timed
  echo "== $(date +%T) $1"
  local t0; t0=$(date +%s.%N)
  python3 -m experiments.run env=humanoid seeds=5 out="$DIR/runs" compile_cache="$DIR/xla_cache" \
    >"$DIR/paper_$1.log" 2>&1
  local rc=$?
  echo "$1: exit $rc, process wall $(echo "$(date +%s.%N) - $t0" | bc) s"
  grep -E "compilation cache|compiling|wall|mean ±" "$DIR/paper_$1.log" | tail -4
}

case "$MODE" in
  ratios)
    H="humanoid:gedisc:1:noeval,humanoid:ppo:1:noeval,humanoid:gedisc:5:noeval"
    rows "$OLD" humanoid_old "humanoid:64,humanoid:320" "$H"
    rows . humanoid_new "humanoid:64,humanoid:320" "$H" ;;
  paper)
    rm -rf "$DIR/xla_cache"
    paper_run cold
    paper_run warm
    A="ant:gedisc:1:noeval,ant:ppo:1:noeval"
    rows "$OLD" ant_old "ant:64" "$A"
    rows . ant_new "ant:64" "$A" ;;
  xla)
    IFS=';' read -ra settings <<<"${XLA_AB:-default|;autotune0|--xla_gpu_autotune_level=0}"
    for s in "${settings[@]}"; do
      name=${s%%|*}; flags=${s#*|}
      XLA_FLAGS="${XLA_FLAGS:-} $flags" rows . "xla_$name" "" "humanoid:gedisc:1:noeval,humanoid:ppo:1:noeval"
    done ;;
  *) echo "usage: $0 ratios|paper|xla DIR" >&2; exit 2 ;;
esac
echo "== $(date +%T) done"
