"""Twenty-sixth session: how far do the library's solver caps move a trained policy's fixed actions,
against a 1e-6 change of those actions under brax's setting (the yardstick of a rounding-sized
change)? `python benchmarks/cpu-2026-12-20-solver-policy-yardstick/probe.py TASK...` (CPU).

For each task: an MMPO policy trained for 16 iterations records 32 envs x 1000 steps closed-loop
(`bench.policy_actions`); the actions are replayed open-loop under brax's solver (it and ls), under
brax's with every action moved by +1e-6, and under the library's defaults (ls 8, the task's cap)."""
import sys
import warnings

warnings.filterwarnings("ignore")

from experiments import bench  # noqa: E402
from mmpo_jax import envs  # noqa: E402

BATCH, STEPS, SEED, TRAIN_ITERS = 32, 1000, 0, 16

for task in sys.argv[1:]:
    actions = bench.policy_actions(task, BATCH, STEPS, SEED, TRAIN_ITERS)
    base_row, base = bench._compare_row(bench.make_env(task, None, None), BATCH, STEPS, SEED, 1, actions=actions)
    rows = {"brax + 1e-6 actions": bench._compare_row(bench.make_env(task, None, None), BATCH, STEPS, SEED, 1,
                                                      base, perturb=1e-6, actions=actions)[0],
            f"library default (it={envs.DEFAULT_SOLVER_ITERATIONS.get(task, 'brax')}, ls=8)":
                bench._compare_row(bench.make_env(task, envs.DEFAULT_LS_ITERATIONS), BATCH, STEPS, SEED, 1,
                                   base, actions=actions)[0]}
    print(f"{task}: {BATCH} envs x {STEPS} steps, policy trained {TRAIN_ITERS} iterations; vs brax's solver "
          f"(mean return {base_row['mean_return']:.2f})")
    for name, r in rows.items():
        print(f"  {name:34s} max|dq| {r['max_abs_dq']:.3g}  max|d return| {r['max_abs_dreturn']:.3g}  "
              f"bit-identical {r['bit_identical']}  first step |dq| > 1e-6: {r['first_step_diverging']}",
              flush=True)
