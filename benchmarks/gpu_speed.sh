#!/usr/bin/env bash
# Issue 16's timings on one GPU, the code before the change side by side in the same device call: OLD is a
# copy of the tree before it (e.g. `git archive 3189852 | tar -x -C .bench/old`, carried to the device).
#
#   benchmarks/gpu_speed.sh DIR STEP [STEP ...]
#
# Steps, each alone on the card, one process after another:
#   humanoid_new, humanoid_old  trainer ÷ raw physics on humanoid: raw 64 and 320 envs; GeDISC 1 and 5 seeds, PPO
#                               1 seed, one evaluation at the end (benchmarks/throughput.py of that tree)
#   ant_new, ant_old            the same on ant (raw 64 envs; GeDISC, PPO)
#   paper_cold, paper_warm      `python -m experiments.run env=humanoid seeds=5` (1M steps, 245 evaluations), the
#                               whole process timed, first with an empty compilation cache, then with the cache
#                               the first left (new code only)
#   atari_engine                Atari at Table III settings on Breakout, atari_engine=host vs ffi (PPO and GeDISC,
#                               1 seed, 8 envs), then ffi with 3 seeds and with 32 envs (issue 21)
#   xla                         XLA settings A/B on the new code's humanoid GeDISC and PPO rows
#                               (XLA_AB="name|flags;name|flags", default: XLA's defaults vs autotune level 0)
# DEADLINE_S (default 570): a step whose estimated time does not fit before it is skipped. After every step
# DIR is packed into TARBALL (default DIR.tgz), so a call cut short still returns the finished steps.
set -u
DIR=${1:?output directory}; shift
OLD=${OLD:-.bench/old}
STEPS=${STEPS:-65536}
DEADLINE_S=${DEADLINE_S:-570}
mkdir -p "$DIR"
DIR=$(cd "$DIR" && pwd)
TARBALL=${TARBALL:-$DIR.tgz}
export PYTHONUNBUFFERED=1
T0=$(date +%s)

fits() {  # fits SECONDS: whether a step of that estimated length ends before the deadline
  local left=$(( DEADLINE_S - ($(date +%s) - T0) ))
  if [ "$1" -gt "$left" ]; then echo "== skipped $STEP (needs ~$1 s, $left s left)"; return 1; fi
}

rows() {  # rows TREE TAG RAW TRAINERS [XLA_FLAGS]
  (cd "$1" && XLA_FLAGS="${5:-${XLA_FLAGS:-}}" python3 benchmarks/throughput.py --raw "$3" --trainers "$4" \
     --steps "$STEPS" --out "$DIR/bench_$2.json") >"$DIR/bench_$2.log" 2>&1
  grep -E '^\{"kind"' "$DIR/bench_$2.log" | python3 -c '
import json, sys
for line in sys.stdin:
    r = json.loads(line)
    print(" ", {k: (round(v, 2) if isinstance(v, float) else v) for k, v in r.items() if k != "compile_by_program"})'
}

paper_run() {  # paper_run TAG
  local t0; t0=$(date +%s.%N)
  python3 -m experiments.run env=humanoid seeds=5 out="$DIR/runs_$1" compile_cache="$DIR/xla_cache" >"$DIR/paper_$1.log" 2>&1
  echo "  $1: exit $?, process wall $(python3 -c "print(round($(date +%s.%N) - $t0, 1))") s"
  grep -E "compilation cache|compiling|wall |mean ±" "$DIR/paper_$1.log" | tail -4
}

H="humanoid:gedisc:1:noeval,humanoid:ppo:1:noeval,humanoid:gedisc:5:noeval"
A="ant:gedisc:1:noeval,ant:ppo:1:noeval"
AB=atari/Breakout
AT="$AB:ppo:1:noeval:envs=8:atari_engine=host,$AB:ppo:1:noeval:envs=8:atari_engine=ffi"
AT+=",$AB:gedisc:1:noeval:envs=8:atari_engine=host,$AB:gedisc:1:noeval:envs=8:atari_engine=ffi"
AT+=",$AB:ppo:3:noeval:envs=8:atari_engine=ffi,$AB:ppo:1:noeval:envs=32:atari_engine=ffi"
for STEP in "$@"; do
  echo "== $(date +%T) $STEP ($(( $(date +%s) - T0 )) s in)"
  case "$STEP" in
    humanoid_new) fits 200 && rows . "$STEP" "humanoid:64,humanoid:320" "$H" ;;
    humanoid_old) fits 230 && rows "$OLD" "$STEP" "humanoid:64,humanoid:320" "$H" ;;
    ant_new) fits 120 && rows . "$STEP" "ant:64" "$A" ;;
    ant_old) fits 140 && rows "$OLD" "$STEP" "ant:64" "$A" ;;
    paper_cold) rm -rf "$DIR/xla_cache"; fits 200 && paper_run cold ;;
    paper_warm) fits 150 && paper_run warm ;;
    xla)
      IFS=';' read -ra settings <<<"${XLA_AB:-default|;autotune0|--xla_gpu_autotune_level=0}"
      for s in "${settings[@]}"; do
        name=${s%%|*}; flags=${s#*|}
        fits 130 && echo " $name: $flags" && rows . "xla_$name" "" "humanoid:gedisc:1:noeval,humanoid:ppo:1:noeval" "$flags"
      done ;;
    atari_engine)  # issue 21: the Atari engines side by side at Table III settings (Breakout, eval at the end only)
      fits 240 && (STEPS=${ATARI_STEPS:-20480} rows . atari_engine "" "$AT") ;;
    *) echo "unknown step $STEP" >&2; exit 2 ;;
  esac
  tar --exclude=xla_cache --exclude=checkpoints -czf "$TARBALL" -C "$(dirname "$DIR")" "$(basename "$DIR")"
done
echo "== $(date +%T) done ($(( $(date +%s) - T0 )) s)"
