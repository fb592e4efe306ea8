"""Twenty-seventh session: Swimmer's solver cap of 2 against caps of 3 and 4 and brax's 8, each with the
library's ls_iterations=8, against a 1e-6 change of the actions under brax's setting (the yardstick of a
rounding-sized change). `PYTHONPATH=. python benchmarks/cpu-2026-12-20-swimmer-caps-yardstick/probe.py` (CPU).

As the twenty-sixth session's yardstick probe: an MMPO policy trained for 16 iterations records 32 envs
x 1000 steps closed-loop (`bench.policy_actions`); the actions are replayed open-loop under brax's
solver (its iterations and ls), under brax's with every action moved by +1e-6, and under ls 8 with
each cap (None: brax's iterations)."""
import warnings

warnings.filterwarnings("ignore")

from experiments import bench  # noqa: E402
from mmpo_jax import envs  # noqa: E402

TASK, BATCH, STEPS, SEED, TRAIN_ITERS = "swimmer", 32, 1000, 0, 16

actions = bench.policy_actions(TASK, BATCH, STEPS, SEED, TRAIN_ITERS)
base_row, base = bench._compare_row(bench.make_env(TASK, None, None), BATCH, STEPS, SEED, 1, actions=actions)
print(f"{TASK}: {BATCH} envs x {STEPS} steps, policy trained {TRAIN_ITERS} iterations; vs brax's solver "
      f"(mean return {base_row['mean_return']:.2f})", flush=True)
cases = [("brax + 1e-6 actions", (None, None), 1e-6)] + [
    (f"ls=8, it={cap or 'brax (8)'}", (envs.DEFAULT_LS_ITERATIONS, cap), 0.0) for cap in (None, 4, 3, 2)]
for name, (ls, cap), perturb in cases:
    r = bench._compare_row(bench.make_env(TASK, ls, cap), BATCH, STEPS, SEED, 1, base, perturb=perturb,
                           actions=actions)[0]
    print(f"  {name:22s} max|dq| {r['max_abs_dq']:.3g}  max|d return| {r['max_abs_dreturn']:.3g}  "
          f"mean return {r['mean_return']:.3f}  bit-identical {r['bit_identical']}  "
          f"first step |dq| > 1e-6: {r['first_step_diverging']}", flush=True)
