#!/usr/bin/env bash
# The runs behind results/ablation/README.md: one sweep process per task on one GPU, sharing the card
# through MPS where nvidia-cuda-mps-control exists. Rerunning the same command resumes every unfinished
# sweep from its last checkpoint.
#   bash results/ablation/run.sh RUNS_DIR [SECONDS] [TASKS] [grid|variants|integrator|integrator_ab|num_envs|ramp_idle|env_start|precision]
# grid (default): Table 3.4's two configurations x lr_decay 0,1 x kl_direction new_old,old_new on TASKS
#   (default all seven), and f-PPO x lr_decay 0,1 on $FPPO_TASKS;
# variants: data=ppo1 and mean_output=tanh at lr_decay=1 x both KL directions on TASKS (the README used
#   inverted_pendulum,inverted_double_pendulum,reacher,hopper,swimmer);
# integrator: integrator=rk4 (what gym's -v2 XMLs set on every task but halfcheetah) at lr_decay=1,
#   kl_direction=new_old on TASKS (e.g. hopper,walker2d,swimmer,inverted_double_pendulum), against the
#   grid's Euler runs of the same tasks (then: experiments.ablation ... --factor integrator);
# integrator_ab: both integrators in one sweep per task (two groups) at NUM_ENVS, where no Euler arm
#   of that width exists (e.g. NUM_ENVS=16 ... hopper,walker2d,swimmer integrator_ab);
# num_envs: Table 3.4's configurations at 16 and $WIDE (default 64) envs per run, one sweep per task
#   (then: experiments.ablation RUNS/*/ --factor num_envs);
# ramp_idle: MMPO (eps=0.015) with ramp_idle=step,skip, both in one program per task, at NUM_ENVS
#   (then: experiments.ablation RUNS/*/ --factor ramp_idle);
# env_start: MMPO (eps=0.015) with env_start=sync,staggered, both in one program per task, at NUM_ENVS
#   (then: experiments.ablation RUNS/*/ --factor env_start);
# precision: MMPO (eps=0.015) with matmul_precision=default and =highest, one sweep per task and level
#   (a static key: two programs), at NUM_ENVS (then: experiments.ablation RUNS/*/ --factor matmul_precision).
# SECONDS: wall limit per process (default 3600); at the limit a sweep checkpoints the chunk in flight
#   and stops, killed only GRACE seconds later (default 60). Then: python -m experiments.ablation RUNS_DIR/*/ --out DIR
set -u
runs=${1:?RUNS_DIR}; limit=${2:-3600}
tasks=${3:-inverted_pendulum,inverted_double_pendulum,reacher,hopper,swimmer,halfcheetah,walker2d}
mode=${4:-grid}
fppo_tasks=${FPPO_TASKS:-inverted_double_pendulum,reacher,hopper}
common="seeds=${SEEDS:-12} total_steps=${TOTAL_STEPS:-1e6} progress=off"
[ "$mode" = num_envs ] || common="$common num_envs=${NUM_ENVS:-64}"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$runs/.jax-cache}  # a resume skips compiling
. "$(dirname "$0")/../../experiments/bench/gpu/mps.sh"; mps_start
jobs=()  # "name|sweep words"
case $mode in
  grid)
    for t in ${tasks//,/ }; do jobs+=("mmpo-$t|preset=table3.4 env=$t lr_decay=0,1 kl_direction=new_old,old_new"); done
    for t in ${fppo_tasks//,/ }; do jobs+=("fppo-$t|algo=fppo env=$t lr_decay=0,1"); done;;
  variants)
    for t in ${tasks//,/ }; do for v in data=ppo1 mean_output=tanh; do
      jobs+=("mmpo-$t-${v/=/-}|preset=table3.4 env=$t lr_decay=1 kl_direction=new_old,old_new $v"); done; done;;
  integrator)
    for t in ${tasks//,/ }; do jobs+=("mmpo-$t-integrator-rk4|preset=table3.4 env=$t lr_decay=1 integrator=rk4"); done;;
  integrator_ab)
    for t in ${tasks//,/ }; do jobs+=("mmpo-$t-integrator-ab|preset=table3.4 env=$t lr_decay=1 integrator=euler,rk4"); done;;
  num_envs)
    for t in ${tasks//,/ }; do jobs+=("mmpo-$t-num-envs|preset=table3.4 env=$t num_envs=16,${WIDE:-64}"); done;;
  ramp_idle)
    for t in ${tasks//,/ }; do jobs+=("mmpo-$t-ramp-idle|algo=mmpo env=$t eps=0.015 ramp_idle=step,skip"); done;;
  env_start)
    for t in ${tasks//,/ }; do jobs+=("mmpo-$t-env-start|algo=mmpo env=$t eps=0.015 env_start=sync,staggered"); done;;
  precision)
    for t in ${tasks//,/ }; do for p in default highest; do
      jobs+=("mmpo-$t-precision-$p|algo=mmpo env=$t eps=0.015 matmul_precision=$p workers=1"); done; done;;
  *) echo "mode $mode: valid choices: grid, variants, integrator, integrator_ab, num_envs, ramp_idle, env_start, precision" >&2; exit 2;;
esac
mkdir -p "$runs"
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(f'{0.9 / ${#jobs[@]}:.3f}')")
for j in "${jobs[@]}"; do
  name=${j%%|*}; words=${j#*|}
  timeout -k "${GRACE:-60}" "$limit" python3 -m experiments.sweep $words $common out="$runs/$name" > "$runs/$name.log" 2>&1 &
done
wait
mps_stop
for f in "$runs"/*.log; do echo "== $f"; grep -E "done:|error|Error|resumed|finished" "$f" | tail -3; done
