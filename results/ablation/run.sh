#!/usr/bin/env bash
# The ablation of results/ablation/README.md: one sweep process per task (and per f-PPO task) on one GPU,
# sharing the card through MPS where nvidia-cuda-mps-control exists. Rerunning the same command resumes
# every unfinished sweep from its last checkpoint.
#   bash results/ablation/run.sh RUNS_DIR [SECONDS] [TASKS]
# RUNS_DIR: where the run directories go; SECONDS: wall limit per process (default 3600); TASKS: comma
# list (default all seven). Then: python -m results.ablation.analyse RUNS_DIR  (tables, README figures).
set -u
runs=${1:?RUNS_DIR}; limit=${2:-3600}
tasks=${3:-inverted_pendulum,inverted_double_pendulum,reacher,hopper,swimmer,halfcheetah,walker2d}
fppo_tasks=${FPPO_TASKS:-inverted_double_pendulum,reacher,hopper}
common="seeds=${SEEDS:-12} num_envs=${NUM_ENVS:-64} total_steps=${TOTAL_STEPS:-1e6} progress=off"
mkdir -p "$runs"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$runs/.jax-cache}  # a resume skips compiling
if command -v nvidia-cuda-mps-control >/dev/null; then
  export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps-pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps-log
  mkdir -p $CUDA_MPS_PIPE_DIRECTORY $CUDA_MPS_LOG_DIRECTORY; nvidia-cuda-mps-control -d 2>/dev/null || true
fi
n=$(( $(echo "$tasks,$fppo_tasks" | tr ',' '\n' | grep -c .) ))
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(f'{0.9 / $n:.3f}')")
for t in ${tasks//,/ }; do
  timeout -k 5 "$limit" python3 -m experiments.sweep preset=table3.4 env=$t $common \
    lr_decay=0,1 kl_direction=new_old,old_new out="$runs/mmpo-$t" > "$runs/mmpo-$t.log" 2>&1 &
done
for t in ${fppo_tasks//,/ }; do
  [ -n "$t" ] || continue
  timeout -k 5 "$limit" python3 -m experiments.sweep algo=fppo env=$t $common \
    lr_decay=0,1 out="$runs/fppo-$t" > "$runs/fppo-$t.log" 2>&1 &
done
wait
for f in "$runs"/*.log; do echo "== $f"; grep -E "done:|error|Error|resumed|finished" "$f" | tail -3; done
