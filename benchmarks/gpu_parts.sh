# Sourced by the GPU scripts (gpu_stacking.sh, gpu_warp.sh): one bounded part of a command.
# Needs BUDGET (s), START (date +%s at the command's start) and LOG; DRY_RUN=1 writes the
# command, shell-quoted, into LOG instead of running it (the tests parse those lines).

# run_part NAME TIMEOUT CMD...: CMD with min(TIMEOUT, what is left of the budget - 5 s)
run_part() {
  local name=$1 limit=$2; shift 2
  local left=$(( BUDGET - ($(date +%s) - START) - 5 ))
  if (( left < 20 )); then
    echo "== $name: skipped, ${left}s of the budget left" | tee -a "$LOG"; return 0
  fi
  (( limit > left )) && limit=$left
  echo "== $name (timeout ${limit}s, $(( $(date +%s) - START ))s into the budget)" | tee -a "$LOG"
  local t0=$(date +%s)
  if [ -n "${DRY_RUN:-}" ]; then { printf 'CMD'; printf ' %q' "$@"; echo; } >>"$LOG"; return 0; fi
  timeout --kill-after=5 "$limit" "$@" >>"$LOG" 2>&1
  echo "== $name: exit $? after $(( $(date +%s) - t0 ))s" | tee -a "$LOG"
}
