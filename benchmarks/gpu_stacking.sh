#!/usr/bin/env bash
# Issue 15's stacking physics measurements on one H100 / H200, within BUDGET seconds
# (default 540, so the whole command ends before 560 s). From the repo root, .whl/ carried:
#
#   bash benchmarks/gpu_stacking.sh                      # results into $OUT (default /tmp/stacking-out)
#   PARTS="levers" bash benchmarks/gpu_stacking.sh       # only some parts, in the order given
#   PARTS="levers" LEVERS="default;16ms x 5 substeps" bash benchmarks/gpu_stacking.sh
#   COMBINE="16ms x 5 substeps;palm_condim=1 (own group)" PARTS=combo bash benchmarks/gpu_stacking.sh
#
# It sources benchmarks/gpu_env.sh (installs the carried mujoco / mujoco-mjx / brax / tyro
# wheels into /tmp/site, sets PYTHONPATH and XLA_FLAGS) unless SKIP_SETUP=1 or DRY_RUN=1.
# Parts (each with its own timeout, never past the budget's end; every point of a part
# runs in its own worker with --point-timeout, and the part's JSON and CSV are rewritten
# after every point, so a cut part keeps what it measured):
#   cubes_4096   --sweep cubes (1..6 cubes gripper, 1 and 6 arm) at 4096 envs, timing only
#   cubes_16384  the same at 16384 envs
#   levers       --sweep levers at 4096 envs: each LEVERS entry of stacking_physics.py in its
#                order (LEVERS="a;b" picks some), with the acceptance checks at 64 envs
#                (tower_ok, pick_place_ok)
#   breakdown    default and 16 ms x 5 at 4096 envs: one physics step vs its mjx.collision
#                and mjx.solve parts
#   combo        one point combining the LEVERS entries named in COMBINE (';'-separated),
#                at 4096 and 16384 envs, with checks and breakdown
# Each part writes $OUT/<part>/stacking-physics-*.json and .csv; $OUT/log.txt has every
# part's output. DRY_RUN=1 only writes the commands, shell-quoted, into log.txt (the tests
# parse them with the benchmark's own parser).
# Timed calls are 20 control steps, 2 repeats. Every point compiles its own programs
# (timing, then the checks' rollout), so one run of the budget measures only part of the
# levers; run again with PARTS=levers and LEVERS set to the names the log did not reach.
set -u
OUT=${OUT:-/tmp/stacking-out}
BUDGET=${BUDGET:-540}
PARTS=${PARTS:-"cubes_4096 cubes_16384 levers breakdown"}
mkdir -p "$OUT"
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
LOG="$OUT/log.txt"
START=$(date +%s)
export PYTHONUNBUFFERED=1
if [ -z "${DRY_RUN:-}" ] && [ -z "${SKIP_SETUP:-}" ]; then
  cd "$HERE/.." && source "$HERE/gpu_env.sh" >>"$LOG" 2>&1 || { echo "setup failed" | tee -a "$LOG"; exit 1; }
fi
PY=${PYTHON:-python3}
source "$HERE/gpu_parts.sh"  # run_part NAME TIMEOUT CMD...

SP="$PY $HERE/stacking_physics.py"
IFS=';' read -ra LEVER_NAMES <<< "${LEVERS:-}"
IFS=';' read -ra COMBINE_NAMES <<< "${COMBINE:-}"
COMMON="--steps 20 --repeats 2"
for part in $PARTS; do
  case $part in
    cubes_4096)
      run_part cubes_4096 120 $SP --sweep cubes --num-envs 4096 $COMMON --check-envs 0 \
          --point-timeout 60 --out "$OUT/cubes_4096" --csv ;;
    cubes_16384)
      run_part cubes_16384 100 $SP --sweep cubes --num-envs 16384 $COMMON --check-envs 0 \
          --point-timeout 60 --out "$OUT/cubes_16384" --csv ;;
    levers)
      if (( ${#LEVER_NAMES[@]} )); then
        run_part levers 250 $SP --sweep levers --levers "${LEVER_NAMES[@]}" --num-envs 4096 $COMMON \
            --check-envs 64 --point-timeout 150 --out "$OUT/levers" --csv
      else
        run_part levers 250 $SP --sweep levers --num-envs 4096 $COMMON --check-envs 64 \
            --point-timeout 150 --out "$OUT/levers" --csv
      fi ;;
    breakdown)
      run_part breakdown 120 $SP --sweep levers --levers default "16ms x 5 substeps" --num-envs 4096 \
          $COMMON --check-envs 0 --breakdown --point-timeout 100 --out "$OUT/breakdown" --csv ;;
    combo)
      run_part combo 200 $SP --combine "${COMBINE_NAMES[@]}" --num-envs 4096 16384 $COMMON \
          --check-envs 64 --breakdown --point-timeout 150 --out "$OUT/combo" --csv ;;
    *) echo "== unknown part $part (known: cubes_4096 cubes_16384 levers breakdown combo)" \
         | tee -a "$LOG" ;;
  esac
done
echo "== done after $(( $(date +%s) - START ))s; files:" | tee -a "$LOG"
ls -laR "$OUT" | tee -a "$LOG"
