#!/bin/bash
# Several thesis presets at once on one GPU, every sweep's task x group pieces as worker processes
# (`workers=auto`) under one MPS daemon, from the repository root:
#   bash experiments/bench/gpu/presets.sh table3.4,fig3.6,table3.3,fig4.2 [SECONDS]
# Each preset runs `python -m experiments.sweep preset=P out=$RUNS/P $EXTRA` under `timeout SECONDS`
# (default 3600) with its share of the GPU memory (by its number of workers). The same command again
# resumes every unfinished piece from its last checkpoint (keep $RUNS). Logs: $RUNS/P.log, the wall
# time and exit status of each call: $RUNS/P.walls. Then $OUT/presets.tgz.* (15 MB parts; join with
# `cat presets.tgz.* | tar xz`) holds the run directories without checkpoints and event files.
# RUNS (default /tmp/presets), OUT (default ./presets-out), EXTRA (more sweep words, e.g. seeds=12).
set -u
OUT=${OUT:-$PWD/presets-out}; RUNS=${RUNS:-/tmp/presets}
mkdir -p "$OUT" "$RUNS"
. "$(dirname "$0")/wheels.sh"
PRESETS=${1:?comma list of presets}; LIMIT=${2:-3600}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$RUNS/.jax-cache}  # a resume skips compiling
. "$(dirname "$0")/mps.sh"; mps_start
workers() {  # pieces of a preset, at most 8 (experiments.workers.MAX_AUTO)
  python3 -c "from experiments import sweep, workers; print(min(len(workers.pieces(sweep.parse(['preset=$1']))), workers.MAX_AUTO))"
}
declare -A W; total=0
for p in ${PRESETS//,/ }; do W[$p]=$(workers "$p") || exit 2; total=$(( total + W[$p] )); done
echo "presets $PRESETS: $total workers, ${LIMIT}s"
for p in ${PRESETS//,/ }; do
  share=$(python3 -c "print(f'{0.9 * ${W[$p]} / $total:.3f}')")
  ( s=$(date +%s)
    XLA_PYTHON_CLIENT_MEM_FRACTION=$share timeout -k 10 "$LIMIT" python3 -m experiments.sweep preset="$p" \
      out="$RUNS/$p" ${EXTRA:-} >> "$RUNS/$p.log" 2>&1
    echo "rc=$? wall=$(( $(date +%s) - s ))s" >> "$RUNS/$p.walls" ) &
done
wait
mps_stop
for p in ${PRESETS//,/ }; do
  echo "== $p: $(tail -1 "$RUNS/$p.walls"), pieces done: $(ls "$RUNS/$p/parts" 2>/dev/null | grep -vc '^random')"
done
(cd "$RUNS" && tar czf - --exclude=checkpoints --exclude=tensorboard --exclude=.jax-cache \
  $(ls -d */ | tr -d /) *.log *.walls | split -b 15M - "$OUT/presets.tgz.")
ls "$OUT"
