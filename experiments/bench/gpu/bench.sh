#!/bin/bash
# The benchmark phases on a GPU machine: `bash experiments/bench/gpu/bench.sh PHASES [T34_SECONDS]`
# from the repository root, with the wheels in .whl/ (README.md beside this script). PHASES is a comma
# list, run in this order:
#   raw    experiments.bench raw at the library's defaults, all tasks, batches RAW_BATCHES (1,4096)
#   train  experiments.bench train, 12 runs x 16 envs per task, TRAIN_ITERS (8) iterations per timed
#          call, one child process per task (procs=7); SPLIT=1 / PROFILE=1 add the split and a profile
#   ppo    experiments.bench brax_ppo: brax's PPO trainer (its own solver settings) and ours
#   t34    experiments.bench table3_4: the Table 3.4 protocol with PRESETS queued behind it, 7 sweeps at
#          a time under MPS, T34_SECONDS (600) at most; run folders in .t34/runs (a later run resumes them)
# Results go to $OUT (default ./bench-out): one folder per phase with its JSON, markdown and log, and
# $OUT/latest.json summarising them (experiments.bench.latest), and all of it in $OUT/bench.tgz. Time limits per phase: RAW_S (175),
# TRAIN_S (300), PPO_S (200); TASKS (all seven) limits raw and train.
set -u
OUT=${OUT:-$PWD/bench-out}
. "$(dirname "$0")/wheels.sh"
: "${RAW_S:=175}" "${TRAIN_S:=300}" "${PPO_S:=200}" "${TASKS:=inverted_pendulum,inverted_double_pendulum,reacher,swimmer,hopper,walker2d,halfcheetah}"
: "${PRESETS:=table3.4,fig3.6,fig4.2,table3.3}"
T34_S=${2:-600}
B="python3 -m experiments.bench"
mkdir -p "$OUT"
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
phase() { echo "== $1 $(date -u +%FT%TZ)"; }
limits() { echo "max_seconds=$(( $1 - $2 )) hard_seconds=$(( $1 - 10 ))"; }  # soft stop before the timeout
case ",$1," in *,raw,*) phase raw
  timeout -k 5 "$RAW_S" $B raw procs=7 tasks="$TASKS" batches="${RAW_BATCHES:-1,4096}" steps=50 repeats=2 \
    out="$OUT/raw" $(limits "$RAW_S" 35) 2>&1 | tee "$OUT/raw.log" | grep -E "steps/s|ERROR|wrote";; esac
case ",$1," in *,train,*) phase train
  timeout -k 5 "$TRAIN_S" $B train algo=mmpo runs=12 num_envs=16 iterations="${TRAIN_ITERS:-8}" procs=7 \
    tasks="$TASKS" repeats=2 split="${SPLIT:-0}" profile="${PROFILE:-0}" out="$OUT/train" \
    $(limits "$TRAIN_S" 40) 2>&1 | tee "$OUT/train.log" | grep -E "^train|wrote";; esac
case ",$1," in *,ppo,*) phase ppo
  timeout -k 5 "$PPO_S" $B brax_ppo ppo_task=halfcheetah ppo_sides=brax_own,ours brax_evals=3 brax_run_evals=0 \
    ppo_iterations=2 repeats=1 out="$OUT/ppo" $(limits "$PPO_S" 45) 2>&1 | tee "$OUT/ppo.log" | grep -E "env steps/s|ERROR|wrote";; esac
case ",$1," in *,t34,*) phase t34
  timeout -k 5 $(( T34_S + 40 )) $B table3_4 tasks=all presets="$PRESETS" concurrency=7 concurrency_after=14 mps=1 \
    num_envs=16 seeds=6 total_steps=1e6 runs_dir=.t34/runs out="$OUT/table3_4" max_seconds="$T34_S" \
    hard_seconds=$(( T34_S + 30 )) 2>&1 | tee "$OUT/table3_4.log" | grep -E "table3_4|wrote|Error";; esac
python3 -m experiments.bench.latest "$OUT" out="$OUT" | tail -30
# every phase folder in one file as well (a machine that returns only a few files keeps them all)
(cd "$OUT" && tar czf bench.tgz --exclude='.procs*' --exclude=bench.tgz -- *)
