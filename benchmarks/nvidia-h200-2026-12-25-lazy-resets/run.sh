#!/bin/bash
# The figures of this folder: raw stepping of the seven tasks at batch 192 and MMPO training at the
# mission's shape (6 runs x 16 envs, InvertedPendulum), each with the env batch resetting every step
# (resets=always) and only in steps where an episode ended (resets=lazy, the library's default on one
# device). One process at a time on the card. Usage: bash run.sh OUT_DIR
set -u
D=${1:?output folder}
mkdir -p "$D"
for R in always lazy; do
  python -m experiments.bench raw procs=7 tasks=all batches=192 steps=100 repeats=3 resets=$R out="$D" tag=-$R
done
for R in always lazy; do
  python -m experiments.bench train algo=mmpo runs=6 num_envs=16 iterations=8 procs=1 tasks=inverted_pendulum \
      repeats=2 resets=$R out="$D/train-6x16-$R"
done
