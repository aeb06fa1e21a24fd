#!/usr/bin/env bash
# Issue 28: MJX-JAX against MuJoCo Warp (env option impl=warp) on one H100 / H200.
#
# The warp-lang wheel (149 MB) is over what one device call carries (64 MiB in all, with
# the 38 MB of .whl/), so it travels in parts over back-to-back calls while the machine
# stays warm, and is reassembled under /tmp:
#
#   here:    bash benchmarks/gpu_warp.sh split /tmp/warp/warp_lang-1.18.0-*.whl
#            # -> .warp_parts/part-aa .. part-ae (30 MB each, git-ignored) + SHA256
#   device:  call 1 (carry .warp_parts/part-aa, part-ab, SHA256):  bash benchmarks/gpu_warp.sh stash
#            call 2 (carry .warp_parts/part-ac, part-ad): the same
#            call 3 (carry .warp_parts/part-ae and .whl): stash, install, then run a part
#            then (carry .whl):   PARTS=stack_4096_warp bash benchmarks/gpu_warp.sh run
#                                 PARTS="stack_16384 antmaze_4096" bash benchmarks/gpu_warp.sh run
#   (two 30 MiB parts a call stay under the 64 MiB a call carries; experiments/QUEUE.md 3b)
#
# stash copies the carried parts to /tmp/warp-parts/; install checks that all parts are
# there (the SHA256 of the whole wheel), cats them into /tmp/warp.whl and installs it
# into /tmp/warp-site (no dependencies: numpy is in the image). `pip list | grep warp`
# first: if the image has warp-lang already, install says so and skips the parts.
# run sources benchmarks/gpu_env.sh (the carried mujoco / mujoco-mjx / brax wheels) unless
# SKIP_SETUP=1 or DRY_RUN=1, puts /tmp/warp-site on PYTHONPATH and bounds JAX's pool
# (Warp allocates outside it): XLA_PYTHON_CLIENT_MEM_FRACTION=0.6 unless set.
# Parts of run (each with its own timeout, never past BUDGET, default 540 s):
#   stack_4096_jax   stacking 1..6 cubes (gripper; arm at 1 and 6) at 4096 envs on JAX, the
#                    acceptance checks at 64 envs on each (tower_ok, pick_place_ok)
#   stack_4096_warp  the same on Warp
#   stack_16384   the same at 16384 envs, timing only (the checks do not depend on the batch)
#   antmaze_4096  AntMaze at 4096 envs, physics-only and end-to-end PPO, JAX then Warp
#   graph_modes   6 cubes at 4096 envs under Warp with warp_graph_mode=jax and =warp
# Results: $OUT/<part>/*.json and .csv, every part's output in $OUT/log.txt. DRY_RUN=1
# writes the commands, shell-quoted, into log.txt only (the tests parse them).
set -u
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
ROOT=$(cd "$HERE/.." && pwd)
PARTS_DIR=${PARTS_DIR:-$ROOT/.warp_parts}
STASH=${STASH:-/tmp/warp-parts}
SITE=${WARP_SITE:-/tmp/warp-site}
mode=${1:-run}

case $mode in
  split)
    wheel=${2:?usage: gpu_warp.sh split WHEEL}
    mkdir -p "$PARTS_DIR" && rm -f "$PARTS_DIR"/part-*
    split -b 30M "$wheel" "$PARTS_DIR/part-"
    (cd "$(dirname "$wheel")" && sha256sum "$(basename "$wheel")") > "$PARTS_DIR/SHA256"
    ls -la "$PARTS_DIR"; exit 0 ;;
  stash)
    mkdir -p "$STASH"
    cp -v "$PARTS_DIR"/part-* "$PARTS_DIR"/SHA256 "$STASH"/ 2>/dev/null
    ls -la "$STASH"; exit 0 ;;
  install)
    if python3 -m pip list 2>/dev/null | grep -i '^warp-lang'; then
      echo "warp-lang is in the image: nothing to install"; exit 0
    fi
    [ -f "$STASH/SHA256" ] || { echo "no $STASH/SHA256: stash the parts first"; exit 1; }
    name=$(awk '{print $2}' "$STASH/SHA256")
    cat "$STASH"/part-* > "/tmp/$name"
    (cd /tmp && sha256sum -c "$STASH/SHA256") || { echo "parts missing or corrupt:"; ls -la "$STASH"; exit 1; }
    python3 -m pip install -q --no-index --no-deps --no-compile --target "$SITE" "/tmp/$name" \
      && PYTHONPATH=$SITE python3 -c "import warp; print('warp', warp.__version__)"
    exit $? ;;
  run) ;;
  *) echo "usage: gpu_warp.sh split WHEEL | stash | install | run"; exit 2 ;;
esac

OUT=${OUT:-/tmp/warp-out}
BUDGET=${BUDGET:-540}
PARTS=${PARTS:-"stack_4096_jax stack_4096_warp stack_16384 antmaze_4096"}
mkdir -p "$OUT"
LOG="$OUT/log.txt"
START=$(date +%s)
export PYTHONUNBUFFERED=1
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.6}
if [ -z "${DRY_RUN:-}" ] && [ -z "${SKIP_SETUP:-}" ]; then
  cd "$ROOT" && source "$HERE/gpu_env.sh" >>"$LOG" 2>&1 || { echo "setup failed" | tee -a "$LOG"; exit 1; }
  export PYTHONPATH=$SITE:${PYTHONPATH:-}
  python3 -c "import warp" >>"$LOG" 2>&1 || { echo "warp-lang missing: run install" | tee -a "$LOG"; exit 1; }
fi
PY=${PYTHON:-python3}
source "$HERE/gpu_parts.sh"  # run_part NAME TIMEOUT CMD...

SP="$PY $HERE/stacking_physics.py"
COMMON="--steps 20 --repeats 2"
for part in $PARTS; do
  case $part in
    stack_4096_jax|stack_4096_warp)
      run_part "$part" 520 $SP --sweep cubes --num-envs 4096 $COMMON --impls "${part##*_}" \
          --check-envs 64 --point-timeout 120 --out "$OUT/$part" --csv ;;
    stack_16384)
      run_part stack_16384 300 $SP --sweep cubes --num-envs 16384 $COMMON --impls jax warp \
          --check-envs 0 --point-timeout 90 --out "$OUT/stack_16384" --csv ;;
    antmaze_4096)
      for impl in jax warp; do
        run_part "antmaze_4096_$impl" 200 $PY "$HERE/throughput.py" --env antmaze --num-envs 4096 \
            --env-option "impl=$impl" --repeats 2 --out "$OUT/antmaze_4096_$impl"
      done ;;
    graph_modes)
      for g in jax warp; do
        run_part "graph_$g" 150 $SP --point n_cubes=6 impl=warp "warp_graph_mode=$g" \
            --num-envs 4096 --steps 20 --repeats 2 --check-envs 0 --point-timeout 140 \
            --out "$OUT/graph_$g" --csv
      done ;;
    *) echo "== unknown part $part (known: stack_4096_jax stack_4096_warp stack_16384" \
         "antmaze_4096 graph_modes)" \
         | tee -a "$LOG" ;;
  esac
done
echo "== done after $(( $(date +%s) - START ))s; files:" | tee -a "$LOG"
ls -laR "$OUT" | tee -a "$LOG"
