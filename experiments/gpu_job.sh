#!/bin/bash
# One bounded GPU command: install the carried wheels, run an experiment of
# experiments/run.py inside a time budget, leave its CSV / PNG / JSON and the log in $OUT.
#
#   bash experiments/gpu_job.sh push-fig5 --runs pair sil ppo --time-budget 480
#
# Run from the repository root on the device machine, with `.whl` carried (wheels of the
# packages its image lacks: `bash ../shared/device/fetch-wheels.sh` on the CPU machine).
# Every argument goes to experiments/run.py; --out defaults to $OUT.
#
# Compilation cache that travels: JAX's persistent cache lives in $PAIR_JAX_CACHE
# (default /tmp/pair-jax-cache). If `.gpucache/jax-cache.tgz` was carried, it is unpacked
# there first; with SAVE_CACHE=1 the cache is packed back into $OUT/jax-cache.tgz when it
# is under 24 MB (keep it under `.gpucache/`, git-ignored, and carry it next time).
#
# PACK=1: everything the job writes (the runner's CSV / PNG / JSON, the log, its portable
# files in ckpt/, and the metrics.csv / levels.csv of the experiment's run directories as
# metrics.tgz) goes into one file, $OUT/<experiment>-job.tgz: the device returns 8 files a
# command, so several jobs in one command each send one. `experiments/collect.py` reads it.
set -uo pipefail
cd "$(dirname "$0")/.."
: "${OUT:=experiments/results}"
WHEELS="${WHEELS:-.whl}"  # the carried wheels' folder
if [ -d "$WHEELS" ] && ls "$WHEELS"/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site "$WHEELS"/*.whl || exit 1
  export PYTHONPATH="/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}"
else
  export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
fi
export PAIR_JAX_CACHE="${PAIR_JAX_CACHE:-/tmp/pair-jax-cache}"
mkdir -p "$PAIR_JAX_CACHE"
if [ -f .gpucache/jax-cache.tgz ]; then
  tar xzf .gpucache/jax-cache.tgz -C "$PAIR_JAX_CACHE" && \
    echo "compilation cache: $(ls "$PAIR_JAX_CACHE" | wc -l) entries unpacked"
fi
export PYTHONUNBUFFERED=1 XLA_FLAGS="${XLA_FLAGS:---xla_gpu_triton_gemm_any=true}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null
python3 -c 'import importlib.metadata as m, jax; print("jax", jax.__version__, "orbax-checkpoint", m.version("orbax-checkpoint"), jax.devices())'
job_out="$OUT"
[ -n "${PACK:-}" ] && job_out=$(mktemp -d)
python3 experiments/run.py --out "$job_out" "$@" 2>&1 | tee "$job_out/log.txt"
rc=${PIPESTATUS[0]}
if [ -n "${PACK:-}" ]; then
  runs_dir=runs/experiments prev=
  for a in "$@"; do [ "$prev" = --runs-dir ] && runs_dir=$a; prev=$a; done
  (cd "$runs_dir/$1" 2>/dev/null && tar czf "$job_out/metrics.tgz" $(ls -d */metrics.csv */levels.csv 2>/dev/null))
  tar czf "$OUT/$1-job.tgz" -C "$job_out" . && rm -rf "$job_out" && \
    echo "packed $OUT/$1-job.tgz"
fi
if [ -n "${SAVE_CACHE:-}" ]; then
  tar czf /tmp/jax-cache.tgz -C "$PAIR_JAX_CACHE" . && size=$(stat -c %s /tmp/jax-cache.tgz)
  echo "compilation cache: $(ls "$PAIR_JAX_CACHE" | wc -l) entries, ${size:-0} bytes packed" | tee -a "$OUT/log.txt"
  (( ${size:-0} < 24000000 )) && cp /tmp/jax-cache.tgz "$OUT/jax-cache.tgz"
fi
exit "$rc"
