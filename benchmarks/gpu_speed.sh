#!/usr/bin/env bash
# Issue 16's speed measurements on one H100 / H200, within BUDGET seconds (default 540).
#
#   source benchmarks/gpu_env.sh          # wheels installed, PYTHONPATH and XLA_FLAGS set
#   bash benchmarks/gpu_speed.sh          # results into $OUT (default: /tmp/speed-out)
#   PARTS="brax seeds" bash benchmarks/gpu_speed.sh     # only some parts (a second run)
#
# Parts, in order of value (each with its own timeout, never past the budget's end):
#   breakdown_push  Push 16384 envs: rollout / physics / GAE / update / iteration + a
#                   jax.profiler trace of one iteration (tarred: profile-push.tgz)
#   levers_push     Push 16384 envs, unroll 16, 10 x 32, MLP 400-300: one lever at a time
#   breakdown_ant   AntMaze 4096 envs x 64
#   phase_ant       AntMaze GPU preset's PAIR phase split (BC timed with 1 epoch, scaled)
#   phase_push      Push GPU preset's PAIR phase split (relabeling only, as the preset)
#   brax            brax's PPO beside ours, AntMaze 4096 envs x 64, 10 x 32, 256-256
#   seeds           Push, run.num_seeds 1 / 2 / 4 at 4096 envs per seed
#   sweep           Push, 3 seeds at 4096 envs per seed, alone and with 2 run.sweep variants
#                   (issue 29: the pair's call over the single one's, goal < 1.5x)
# Each part writes one JSON into $OUT; at the end they are merged into
# $OUT/speed-all.json ({file name: record}; split it with
#   python3 -c "import json,sys; [json.dump(r, open(f'benchmarks/results/{k}','w'), indent=2)
#               for k, r in json.load(open(sys.argv[1])).items()]" speed-all.json )
# so $OUT holds 3 files: speed-all.json, profile-push.tgz, log.txt (every part's output).
# A part cut by its timeout leaves what its finished points wrote (the levers and seeds
# records are rewritten after every point, brax's after ours already). PARTS picks parts;
# they always run in the order above (PARTS="seeds levers_push" runs levers_push first).
# DRY_RUN=1 only writes the commands into log.txt (tests/test_benchmarks_speed.py parses them).
# Estimates (H100, from the README's compile times and steps/s plus the CPU runs'
# program counts): breakdown_push ~60 s, levers ~25 s per lever, breakdown_ant ~70 s,
# phase_ant ~150 s, phase_push ~70 s, brax ~150 s, seeds ~70 s, sweep ~100 s: all of them need about
# two runs of this script (the second with PARTS="phase_push brax seeds" or what was cut).
set -u
OUT=${OUT:-/tmp/speed-out}
BUDGET=${BUDGET:-540}
PARTS=${PARTS:-"breakdown_push levers_push breakdown_ant phase_ant phase_push brax seeds sweep"}
LEVERS=${LEVERS:-"unroll64 bf16 flatten_adam fuse_policy_value donate minibatch_gather code_levers xla_no_command_buffer xla_latency_hiding"}
mkdir -p "$OUT"
PY=${PYTHON:-python3}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
LOG="$OUT/log.txt"
START=$(date +%s)
export PYTHONUNBUFFERED=1

# run NAME TIMEOUT CMD...: runs CMD with min(TIMEOUT, what is left of the budget - 5 s)
run() {
  local name=$1 limit=$2; shift 2
  local left=$(( BUDGET - ($(date +%s) - START) - 5 ))
  case " $PARTS " in *" $name "*) ;; *) return 0 ;; esac
  if (( left < 20 )); then
    echo "== $name: skipped, ${left}s of the budget left" | tee -a "$LOG"; return 0
  fi
  (( limit > left )) && limit=$left
  echo "== $name (timeout ${limit}s, $(( $(date +%s) - START ))s into the budget)" | tee -a "$LOG"
  local t0=$(date +%s)
  if [ -n "${DRY_RUN:-}" ]; then echo "CMD $*" >>"$LOG"; return 0; fi
  timeout --kill-after=5 "$limit" "$@" >>"$LOG" 2>&1
  echo "== $name: exit $? after $(( $(date +%s) - t0 ))s" | tee -a "$LOG"
}

TP="$PY $HERE/throughput.py"
PUSH="--env push --num-envs 16384 --unroll 16 --minibatches 32 --epochs 10 --hidden 400 300"

run breakdown_push 110 $TP $PUSH --breakdown --repeats 3 --profile-dir /tmp/speed-profile \
    --out "$OUT"
if [ -d /tmp/speed-profile ]; then
  tar -czf "$OUT/profile-push.tgz" -C /tmp speed-profile && rm -rf /tmp/speed-profile
  if [ "$(stat -c %s "$OUT/profile-push.tgz")" -gt 15000000 ]; then  # 16 MiB a file comes back
    echo "profile-push.tgz over 15 MB: dropped (its summary is in the breakdown JSON)" | tee -a "$LOG"
    rm -f "$OUT/profile-push.tgz"
  fi
fi
# shellcheck disable=SC2086
run levers_push 250 $TP $PUSH --iterations 2 --repeats 2 --levers $LEVERS --point-timeout 60 \
    --out "$OUT"
run breakdown_ant 110 $TP --env antmaze --num-envs 4096 --unroll 64 --minibatches 32 \
    --epochs 10 --hidden 256 256 --breakdown --repeats 2 --out "$OUT"
run phase_ant 200 $PY "$HERE/phase_split.py" --env antmaze --repeats 0 --bc-epochs 1 \
    --no-whole-phase --out "$OUT"
run phase_push 100 $PY "$HERE/phase_split.py" --env push --repeats 2 --out "$OUT"
run brax 200 $PY "$HERE/brax_ppo.py" --env antmaze --num-envs 4096 --unroll 64 \
    --minibatches 32 --epochs 10 --hidden 256 256 --iterations 3 --out "$OUT"
run seeds 100 $TP --env push --num-envs 4096 --unroll 16 --minibatches 32 --epochs 10 \
    --hidden 400 300 --iterations 2 --repeats 2 --seeds 1 2 4 --point-timeout 60 --out "$OUT"
run sweep 170 $TP --env push --num-envs 4096 --unroll 16 --minibatches 32 --epochs 10 \
    --hidden 400 300 --iterations 2 --repeats 3 --seeds 3 --sweep ppo.intrinsic-alpha=0,0.5 \
    --point-timeout 80 --out "$OUT"
# one JSON for all parts (keyed by each record's usual file name, so that the lead can
# write them to benchmarks/results/), to stay within the files that come back
$PY - "$OUT" <<'PYEOF' >>"$LOG" 2>&1
import glob, json, os, sys
out = sys.argv[1]
paths = sorted(p for p in glob.glob(os.path.join(out, "*.json")) if not p.endswith("speed-all.json"))
merged = {}
if os.path.exists(os.path.join(out, "speed-all.json")):  # a second run adds to the first
    merged = json.load(open(os.path.join(out, "speed-all.json")))
for p in paths:
    merged[os.path.basename(p)] = json.load(open(p))
if merged:
    json.dump(merged, open(os.path.join(out, "speed-all.json"), "w"), indent=1)
    for p in paths:
        os.remove(p)
print("merged", [os.path.basename(p) for p in paths], "into speed-all.json")
PYEOF
echo "== done after $(( $(date +%s) - START ))s; files:" | tee -a "$LOG"
ls -la "$OUT" | tee -a "$LOG"
