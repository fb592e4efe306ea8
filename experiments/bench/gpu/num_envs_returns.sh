#!/bin/bash
# Table 3.4's learning at several numbers of envs per run, on one GPU:
#   NS="16 64 8 4" TASKS=inverted_pendulum,reacher SEEDS=48 LIMIT=520 bash experiments/bench/gpu/num_envs_returns.sh
# from the repository root, with the wheels in .whl/ (README.md beside this script). Every task x N runs
# `experiments.sweep preset=table3.4 env=T num_envs=N seeds=SEEDS` at once under an MPS daemon, each
# under `timeout LIMIT`, then `experiments.report RUN_N --baseline RUN_16` compares each N with 16.
# VARIANTS="task:N:word ...": more sweeps, each one more sweep word, compared against <task>-<N>
# (e.g. VARIANTS="swimmer:16:solver_iterations=8"). EXTRA: more words for every sweep (e.g.
# total_steps=8192 for a smoke run). Results: $OUT (default ./returns-out) holds <name>/{config,results}.json
# + metrics.npz, the logs and cmp/<name>/comparison.md.
set -u
OUT=${OUT:-$PWD/returns-out}
. "$(dirname "$0")/wheels.sh"
: "${TASKS:=inverted_pendulum,reacher}" "${NS:=16 64 8 4}" "${VARIANTS:=}"
R=/tmp/returns; mkdir -p $R "$OUT"
. "$(dirname "$0")/mps.sh"; mps_start
set -- ${TASKS//,/ }; NT=$#; set -- $NS; NN=$#; set -- $VARIANTS
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.84 / ($NT * $NN + $#), 3))")
sweep() {  # sweep NAME TASK N [WORD]
  timeout -k 5 "${LIMIT:-520}" python3 -m experiments.sweep preset=table3.4 env="$2" num_envs="$3" seeds="${SEEDS:-48}" \
    out=$R/$1 progress=on ${EXTRA:-} ${4:-} > $R/$1.log 2>&1 &
}
vname() { IFS=: read -r task n word <<< "$1"; name=$task-$n${word:+-${word//=/_}}; }
for task in ${TASKS//,/ }; do for n in $NS; do sweep $task-$n $task $n; done; done
for v in $VARIANTS; do vname $v; sweep $name $task $n $word; done
wait
mps_stop
compare() {  # compare NEW BASE LABEL
  [ -f $R/$1/results.json ] && [ -f $R/$2/results.json ] && \
    python3 -m experiments.report $R/$1 --baseline $R/$2 --out $R/cmp/$1 | grep "^| [A-Z]" | sed "s/^/$3 /"
}
for task in ${TASKS//,/ }; do for n in $NS; do [ $n = 16 ] || compare $task-$n $task-16 N=$n; done; done
for v in $VARIANTS; do vname $v; [ -n "$word" ] && compare $name $task-$n $name; done
(cd $R && cp -r --parents $(ls -d */config.json */results.json */metrics.npz cmp 2>/dev/null) *.log "$OUT"/)
ls "$OUT"
