"""Throughput benchmarks of the environments and the training loop.

    python -m experiments.bench MODE[,MODE...] key=value ...
    python -m experiments.bench.latest FOLDER... [out=benchmarks] [device=...] [t34_log=LOG] [summary=yes|no]

Modes (the flags of each: `experiments.bench.flags`):

- `raw` (`raw`): a jitted `lax.scan` of `vmap(env.step)` with random actions, per task, solver
  setting and batch size: env steps/s and per-step latency.
- `solver`, `cholesky` (`solver`): trajectory agreement of a physics-solver setting (or of the two
  Cholesky factorisations) with a baseline over the same actions, and the step latency of each.
- `warp` (`warp_mode`, programs in `warp_sim`): MJX on MuJoCo Warp against MJX's JAX implementation
  at the presets' batches: the library's env step, and one physics loop on each implementation
  (compile time, ms/step, env steps/s) with the two trajectories' agreement. Needs the `warp` extra.
- `train` (`train_mode`, programs in `training`): env steps/s of the training loop against raw
  stepping at the same batch, compile time, optionally an iteration's halves timed apart
  (`split=1`) and a profiled call (`profile=1`; HLO and trace parsing in `hlo`).
- `brax_ppo`, `ours_ppo` (`ppo`): brax's PPO trainer and this library's PPO at brax's halfcheetah
  sizes.
- `table3_4` (`protocol`): the Table 3.4 protocol end to end, one `experiments.sweep` subprocess per
  task, optionally with other presets queued behind it and an MPS daemon (`procs`).

Shared parts: `common` (timing, the environment record, the time budget), `results` (the results
files and markdown tables), `procs` (procs=K child processes, MPS), `latest` (the one-card summary
`latest.json`). GPU-machine scripts: `experiments/bench/gpu/`.
"""
