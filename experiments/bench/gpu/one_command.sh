#!/bin/bash
# The plain command of a preset as a user runs it, timed from a fresh run directory and an empty
# compilation cache, from the repository root:
#   bash experiments/bench/gpu/one_command.sh [PRESET] [SECONDS] [WORD ...]   # table3.4, 560
# Runs `python -m experiments.sweep preset=PRESET WORD ... out=$RUNS/PRESET` under `timeout -s INT SECONDS`
# (the workers checkpoint their chunks in flight and stop; killed 15 s later), then writes to $OUT
# (default ./one-command-out): gpu.txt (card, versions), PRESET.log (ending with the exit status and
# wall time) and PRESET.tgz (the run directory without checkpoints, event files and curves). A
# command that finished has results.json with its wall time (`experiments.bench.latest t34_run=`);
# one that did not resumes with the same sweep command (RUNS kept, default /tmp/one-command).
set -u
PRESET=${1:-table3.4}; LIMIT=${2:-560}; shift $(( $# < 2 ? $# : 2 ))  # the rest: sweep words (e.g. workers=9)
OUT=${OUT:-$PWD/one-command-out}; RUNS=${RUNS:-/tmp/one-command}
mkdir -p "$OUT" "$RUNS"
. "$(dirname "$0")/wheels.sh"
{ nvidia-smi --query-gpu=name --format=csv,noheader
  python3 -c "import jax, mujoco; print('jax', jax.__version__, 'mujoco', mujoco.__version__)"; } | tee "$OUT/gpu.txt"
rm -rf "$HOME/.cache/mmpo_jax" "${RUNS:?}/$PRESET"
s=$(date +%s.%N)
timeout -s INT -k 15 "$LIMIT" python3 -m experiments.sweep preset="$PRESET" "$@" out="$RUNS/$PRESET" > "$OUT/$PRESET.log" 2>&1
rc=$?
echo "rc=$rc wall_s=$(python3 -c "import time; print(round(time.time() - $s, 1))")" | tee -a "$OUT/$PRESET.log"
(cd "$RUNS" && tar czf "$OUT/$PRESET.tgz" --exclude=checkpoints --exclude=tensorboard --exclude=metrics.npz "$PRESET")
grep -E "done:|baseline:|interrupted|total wall" "$OUT/$PRESET.log" | cut -c1-160
