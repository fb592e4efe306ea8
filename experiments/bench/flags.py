"""The benchmark's command line: `MODE[,MODE...] key=value ...` -> (mode, flags of str).

Flags of every mode
- tasks: comma list of `envs.NAMES` / `envs.TOY_NAMES`, or `all` (the seven thesis tasks).
- steps (100), repeats (3: steady calls, the best taken), seed (0).
- ls_iterations (8), solver_iterations (`default`): MJX line-search and solver iterations, comma
  lists in raw / solver mode (every combination is measured), one value elsewhere. `brax` keeps
  brax's value; `default` is the library's (`envs.DEFAULT_LS_ITERATIONS`, and
  `envs.DEFAULT_SOLVER_ITERATIONS` where a task has one).
- cholesky (`default`): MJX's dense Cholesky factor and solves for every env the benchmark builds,
  `jax` or `unrolled` (`envs.make`'s `cholesky`); `default` is `envs.make`'s per-task choice.
- raw_actions (`uniform`): the raw runner's random actions, uniform in [-1, 1] or `normal`,
  clip(N(0, 1), -1, 1) (the initial policy's distribution).
- command_buffers (1): add `xla_flags.LOOP_COMMAND_BUFFERS` to XLA_FLAGS before JAX starts (as
  `experiments.sweep` does); 0 leaves XLA_FLAGS alone. async_copies (1): 0 adds
  `xla_flags.NO_ASYNC_COPIES`. Child processes inherit both.
- out (`benchmarks`): output folder; tag: a suffix of the raw / solver / cholesky file names.
- max_seconds (0 = none): no measurement starts after this wall time, nor one whose expected length
  (the longest of its kind so far) would pass it. hard_seconds (0 = off): a watchdog records what
  was running and ends the process with exit status 3.
- resets (`lazy`; raw and train): the env batch's auto-reset, `envs.RESETS`: `lazy` (resets computed
  only in steps where an episode ended, as training on one device) or `always` (every step: vmap of
  `Env.step`, as training split over several devices).
- procs (1; raw and train): K > 1 splits the tasks over K child processes that compile at the same
  time and then take turns on the device (`experiments.bench.procs`).

raw: batches (comma list; with order=batch_outer every task gets the first size before any task
  gets the second, order=task_outer loops tasks outermost), disable (`none`; comma list of '+'-joined
  MJX DisableBit names, e.g. `none,contact,constraint`: a diagnostic of where a step's time goes).
warp: tasks (`all`), batches (PRESET_BATCHES: 96,192), steps, repeats, seed, perturb (1e-6: the action
  change of the JAX yardstick), ls_iterations / solver_iterations / cholesky (one value each, as
  envs.make takes them), raw_actions (the env-step loop's), max_seconds; every task at its default
  integrator (`experiments.bench.warp_mode`). Needs the `warp` extra.
solver / cholesky / integrator / contacts: batch (8), perturb (cholesky, integrator, contacts; 1e-6: the action
  change of its yardstick row),
  solver_actions (`uniform`, or `policy`: the actions an MMPO policy trained for solver_train_iters
  (4) iterations took closed-loop, replayed under every setting).
train: algo (mmpo), runs (12; mmpo alternates Table 3.4's two points), num_envs (16), iterations
  (2 per timed call), total_steps (1e6: the iteration count the trainer anneals over),
  steps_per_iter / epochs / minibatch_size / learner_unroll (default: the algorithm's), inner (1:
  also time brax's own env.step without time limit and auto-reset), split (1: an iteration's halves
  timed apart), profile (1: one steady call under jax.profiler), compile_workers (0; K: K threads
  compile while the main thread times what is ready), early_compiles (1: start those compiles with
  the process, before the modes listed first).
brax_ppo / ours_ppo: ppo_task (halfcheetah), ppo_envs (2048), ppo_unroll (20), ppo_minibatches
  (32), ppo_batch (512), ppo_epochs (8), ppo_iterations (4 per timed call of ours), ppo_sides
  (`brax,ours`; `brax_own` is brax's trainer with brax's own solver settings), brax_evals (3: the
  first training epoch holds the compile), brax_run_evals (1), brax_steps (0 = one training step per
  epoch).
table3_4: concurrency (1), concurrency_after (0 = concurrency; sweeps at a time once Table 3.4's
  have ended), seeds (6), num_envs, total_steps (steps per run; below 1e6 the protocol's wall is
  projected and labelled so), sweep_args (`;`-separated sweep words), presets (`table3.4`; comma list
  of `experiments.presets` names, each optionally `P@T1+T2`), runs_dir (kept run directories: a later
  call resumes them), mps (1: share the GPU between the sweeps through an MPS daemon).
"""

from __future__ import annotations

from mmpo_jax import envs

DEFAULTS = {
    "tasks": "halfcheetah,hopper", "batches": "1,64,256,1024,4096,16384", "steps": "100", "repeats": "3",
    "seed": "0", "ls_iterations": "8", "solver_iterations": "default", "command_buffers": "1",
    "async_copies": "1", "cholesky": "default", "raw_actions": "uniform", "perturb": "1e-6",
    "procs": "1", "disable": "none", "mps": "0", "runs_dir": "", "solver_actions": "uniform",
    "solver_train_iters": "4", "out": "benchmarks", "tag": "", "order": "batch_outer",
    "max_seconds": "0", "hard_seconds": "0", "batch": "8", "resets": "lazy",
    # train
    "algo": "mmpo", "runs": "12", "num_envs": "16", "iterations": "2", "total_steps": "1000000",
    "steps_per_iter": "", "epochs": "", "minibatch_size": "", "learner_unroll": "", "inner": "0",
    "split": "0", "profile": "0", "compile_workers": "0", "early_compiles": "0",
    # brax_ppo / ours_ppo
    "ppo_task": "halfcheetah", "ppo_envs": "2048", "ppo_unroll": "20", "ppo_minibatches": "32",
    "ppo_batch": "512", "ppo_epochs": "8", "ppo_iterations": "4", "ppo_sides": "brax,ours",
    "brax_evals": "3", "brax_run_evals": "1", "brax_steps": "0",
    # table3_4
    "concurrency": "1", "presets": "table3.4", "concurrency_after": "0", "seeds": "6", "sweep_args": "",
    # set by a procs=K parent for its children
    "_sync": "", "_procs": "0", "_index": "0",
}

PRESET_BATCHES = "96,192"
"""The warp mode's default batches: the presets' vmapped programs at 6 seeds x 16 envs, one grid point
(fig3.6's groups) and two (table3.4's)."""

MODE_DEFAULTS = {"warp": {"tasks": "all", "batches": PRESET_BATCHES}}
"""Defaults a mode sets over DEFAULTS (the command's words still override them)."""

MODES = ("raw", "solver", "cholesky", "integrator", "contacts", "warp", "train", "brax_ppo", "ours_ppo", "table3_4")
ALONE = ("raw", "solver", "cholesky", "integrator", "contacts", "warp")
"""Modes that run alone (their own results file); the others join with commas in one process."""
COMPARE_MODES = ("solver", "cholesky", "integrator", "contacts")
"""Modes that compare physics settings: MJX tasks only (parse_flags refuses the toy)."""

RAW_ACTIONS = ("uniform", "normal")
FLAG_CHOICES = {"async_copies": ("0", "1"), "command_buffers": ("0", "1"), "raw_actions": RAW_ACTIONS,
                "solver_actions": ("uniform", "policy"), "order": ("batch_outer", "task_outer"),
                "cholesky": ("default", *envs.CHOLESKY_CHOICES), "resets": tuple(r for r in envs.RESETS if r != "none")}
"""Flags with a fixed set of values; `parse_flags` rejects any other, naming the choices."""


def parse_flags(argv):
    """['raw', 'k=v', ...] -> (mode, dict of str). An unknown key, a value outside FLAG_CHOICES or an
    unknown mode is a SystemExit naming it and the valid choices."""
    if not argv or "=" in argv[0]:
        raise SystemExit(f"give a mode first: one of {', '.join(MODES)} (comma-joined), then key=value flags")
    mode, flags = argv[0], dict(DEFAULTS, **MODE_DEFAULTS.get(argv[0], {}))
    for word in argv[1:]:
        key, sep, value = word.partition("=")
        if not sep or key not in DEFAULTS:
            raise SystemExit(f"bad flag {word!r}; known: {sorted(k for k in DEFAULTS if not k.startswith('_'))}")
        flags[key] = value
    for key, choices in FLAG_CHOICES.items():
        if flags[key] not in choices:
            raise SystemExit(f"bad {key}={flags[key]!r}; choices: {choices}")
    modes = [m for m in mode.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise SystemExit(f"unknown mode {', '.join(map(repr, bad)) or repr(mode)}; use one of {', '.join(MODES)} (comma-joined)")
    if len(modes) > 1 and set(ALONE) & set(modes):
        raise SystemExit(f"{', '.join(ALONE)} run alone (their own files); got {mode!r}")
    if mode in COMPARE_MODES and flags["tasks"] != "all":
        toys = [t for t in flags["tasks"].split(",") if t not in envs.NAMES]
        if toys:
            raise SystemExit(f"{mode} mode compares MJX tasks; {toys} not in envs.NAMES={envs.NAMES}")
    return mode, flags


def settings(text, key="ls_iterations"):
    """'8,brax,default' -> [8, None, default]: None keeps brax's value; `default` is the library's
    (envs.DEFAULT_LS_ITERATIONS for ls_iterations, "default" for solver_iterations: envs.make's
    per-task cap)."""
    lib = "default" if key == "solver_iterations" else envs.DEFAULT_LS_ITERATIONS
    out = []
    for v in (v for v in text.split(",") if v):
        if v in ("brax", "default"):
            out.append(None if v == "brax" else lib)
        elif v.isdigit() and int(v) >= 1:
            out.append(int(v))
        else:
            raise SystemExit(f"bad {key} value {v!r} in {text!r}; choices: brax, default or an integer >= 1")
    return out


def one_setting(flags, key="ls_iterations"):
    """The single value of a solver flag that train / brax_ppo / ours_ppo take."""
    vals = settings(flags[key], key)
    if len(vals) != 1:
        raise SystemExit(f"train / brax_ppo / ours_ppo take one {key} value (or default); got {flags[key]!r}")
    return vals[0]


def task_list(text):
    """'all' -> envs.NAMES; else the comma list as given (checked where an env is built)."""
    return list(envs.NAMES) if text == "all" else [t for t in text.split(",") if t]


def cholesky_choice(flags):
    """The `cholesky=` argument of every envs.make the benchmark calls: None for `default`."""
    return None if flags["cholesky"] == "default" else flags["cholesky"]
