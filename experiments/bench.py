"""Throughput benchmarks of the environments (first version: raw env stepping).

Usage (key=value flags after a mode word):

    python -m experiments.bench raw tasks=halfcheetah,hopper batches=1,64,256,1024,4096 steps=100
    python -m experiments.bench raw tasks=all batches=1,4096 steps=50 repeats=2 out=$OUT
    python -m experiments.bench raw tasks=hopper batches=1024 ls_iterations=8,default
    python -m experiments.bench solver tasks=hopper,halfcheetah ls_iterations=8 batch=8 steps=150
    python -m experiments.bench cholesky tasks=all batch=8 steps=300

Modes
- `raw`: per task, solver setting and batch size, a jitted `lax.scan` of `vmap(env.step)` over
  `steps` steps with uniform random actions (drawn inside the scan). The first call (compile +
  one run) is timed apart from `repeats` steady-state calls, each ended by `block_until_ready`.
  Reports env steps/s = batch * steps / best steady time, and per-step latency = that time / steps.
- `solver`: trajectory agreement of a solver setting with brax's default (max |dq| over a rollout of
  the same random actions) and CPU/GPU step latency of both: the check behind using
  `ls_iterations=8`.
- `cholesky`: the same check for MJX's Cholesky factor / solves: per task, `jax` (the baseline),
  `unrolled`, and `jax` again with every action moved by `perturb` (default 1e-6), the yardstick of
  how far rounding-level changes carry in that task (chaotic tasks drift apart under either).
- `train`: per task, env steps/s of this library's training loop (`jit(vmap(trainer.run))` over a
  chunk of `iterations` iterations for `runs` runs of `num_envs` envs) vs raw MJX stepping (random
  actions, `scan` of `vmap(env.step)`) at the same batch runs x num_envs and the same number of
  sequential steps, in the same process. `lower().compile()` is timed apart; steady state is a
  later call timed with `block_until_ready`. Keys per task: raw_sps, train_sps, ratio, batch,
  compile_s, step_latency_ms (issue 6 target: ratio >= 0.85).
- `brax_ppo`: brax's own PPO trainer (`brax.training.agents.ppo.train`, its standard halfcheetah
  configuration) and this library's `ppo` at the same sizes (`ours_ppo_same_config`): training
  env steps/s with compile and evaluation excluded (issue 6 target: ours >= 2 x brax).
  `ppo_sides=brax,ours` picks and orders the two; `ours_ppo` is the mode of `ours` alone. Side
  `brax_own` is brax's trainer on brax's env with brax's own solver settings unchanged (section
  `brax_ppo_brax_solver`); `brax` gets the same `ls_iterations` as ours (same physics).
- `table3_4`: the Table 3.4 protocol end to end (compile included), one
  `python -m experiments.sweep preset=table3.4 env=<task>` subprocess per task, `concurrency` at a
  time on one device; with total_steps < 1e6 the full-protocol time is *projected* (labelled so).
Modes join with commas (`train,brax_ppo`): one process, one time budget, one results file.

Flags
- tasks: comma list of envs.NAMES / TOY_NAMES, or `all` (the seven thesis tasks).
- batches: comma list of batch sizes. With order=batch_outer (default) the loop is batch-outer
  (every task gets the first batch size before any task gets the second), so put the sizes that
  matter most first; order=task_outer loops tasks outermost.
- steps (default 100), repeats (default 3), seed (0).
- perturb (cholesky mode; 1e-6): the action change of its yardstick row.
- solver_actions (solver mode; `uniform`): `policy` replays, under every setting, the actions an MMPO
  policy trained for solver_train_iters (4) iterations took closed-loop from the same reset states
  (`policy_actions`): the states a learning policy reaches, where MJX's solver needs more iterations
  than under random actions. A capped solver must keep the task there too.
- raw_actions (uniform): the raw runner's random actions (raw, train and the split): `uniform` in
  [-1, 1] (issue 6's definition) or `normal`, clip(N(0, 1), -1, 1), the initial policy's actions
  (mean ~0, std 1, StaticConfig.action_bounds "clip"): whether the solver's work per step, and so
  a raw step's time, depends on the action distribution.
- ls_iterations (default 8, the library's envs.DEFAULT_LS_ITERATIONS), solver_iterations (default:
  the library's, envs.DEFAULT_SOLVER_ITERATIONS where a task has one, else brax's): comma lists;
  `brax` = brax's unchanged setting; `default` is the library's for solver_iterations (e.g.
  `solver_iterations=brax,default,1`), but for ls_iterations an older spelling of `brax` (write 8).
  Every combination is measured. train takes one value of each (its env and its raw peer alike).
- command_buffers (1): XLA_FLAGS gets mmpo_jax.xla_flags.LOOP_COMMAND_BUFFERS (GPU while loops as
  CUDA-graph conditionals) before JAX starts, as experiments.sweep does; 0 leaves XLA_FLAGS alone.
- async_copies (1): 0 adds mmpo_jax.xla_flags.NO_ASYNC_COPIES to XLA_FLAGS before JAX starts (XLA
  then leaves dynamic-(update-)slice copies synchronous; see hlo_loops); children inherit it.
- opaque_copies (1): 0 sets $MMPO_JAX_OPAQUE_COPIES=0 (mmpo_jax.device_loops off: the training
  loops' slices and stacked outputs are plain copies again, as before the tenth session); the peer.
- cholesky (`default`): MJX's dense Cholesky factor / solves, `jax` (jax.scipy.linalg: cuSOLVER /
  cuBLAS batched calls on a GPU) or `unrolled` (mmpo_jax.small_linalg, fused elementwise arithmetic)
  for every task, set for the whole process and its children through $MMPO_JAX_CHOLESKY
  (envs.CHOLESKY_ENV_VAR); `default` leaves the environment alone: envs.DEFAULT_CHOLESKY per task
  unless $MMPO_JAX_CHOLESKY is set. Rows record each env's choice under `opt`.
- disable (raw mode; `none`): comma list of MJX DisableBit sets ('+'-joined), e.g.
  `disable=none,contact,constraint`: where a step's latency goes (collision and contacts, the
  constraint solver). Diagnostic only: with parts switched off it is not the task.
- procs (1; raw and train modes): K > 1 splits the tasks over K child processes that compile at the
  same time (XLA compiles on the host; threads do not help, Python tracing holds the GIL) and then,
  once all have compiled, take turns on the device (a file lock): every timing runs alone. Their
  results merge into this run's files; compile_s is then a compile beside K-1 others (an upper
  bound of the compile alone). Each child gets XLA_PYTHON_CLIENT_MEM_FRACTION = 0.9 / K.
- out: output directory (default benchmarks/); files `<card>-<date>[-tag].json` and `.md`, where
  card is `jax.devices()[0].device_kind` sanitised ("cpu" on CPU). tag: optional file suffix.
- max_seconds: skip remaining measurements once this wall time is exceeded (0 = no limit).

Flags of train / brax_ppo / table3_4
- algo (mmpo), runs (12 = 2 configs x 6 seeds; mmpo alternates Table 3.4's two points),
  num_envs (16), iterations (2, per timed chunk), total_steps (1e6: sets the iteration count the
  trainer anneals over; table3_4: steps per run), steps_per_iter / epochs / minibatch_size /
  learner_unroll (default: the algorithm's; learner_unroll is StaticConfig.learner_unroll, the
  minibatch scan's unroll), repeats (steady calls, best taken), ls_iterations (one value or
  default), inner (1: also time brax's own env.step without our time limit / auto-reset),
  split (1: also time an iteration's two halves apart, collect + GAE and the algorithm's update, each
  its own compiled program over the same R runs, and count the update program's kernels; see
  `prepare_split`; timed from the states the train row's calls reached), profile (1: one steady
  training call under jax.profiler.trace, its perfetto trace kept in <out>/profile-<task>/ and
  summarised per process with its costliest kernels, `profile_call`; `raw_profile`: the same for
  one raw call from the same env states, in <out>/profile-raw-<task>/),
  compile_workers (0: compile then time, task by task; K: K threads compile the train tasks
  while the main thread times what is ready: far shorter wall time; every row then records
  `background_compiles`, the compiles running beside its timing), early_compiles (1: start
  those compiles with the process, so they also overlap modes listed before train).
- ppo_task (halfcheetah), ppo_envs (2048), ppo_unroll (20), ppo_minibatches (32), ppo_batch
  (512), ppo_epochs (8), brax_evals (brax's num_evals, 3: its first training epoch holds the
  compile, the second is the steady one), brax_run_evals (1; 0: brax's progress_fn still gets the
  training metrics, no evaluation runs), brax_steps (0 = one brax training step per epoch),
  ppo_iterations (4, per timed chunk of ours).
- concurrency (1), sweep_args (extra sweep words, `;`-separated), seeds (6).
- presets (table3_4 mode; `table3.4`): comma list of experiments.presets names. Table 3.4's tasks come
  first; every other preset adds one sweep per task and algorithm group (`preset=P env=T algo=A`,
  run directory <runs_dir>/<P>/<T>__<A>), queued behind them at the same concurrency, so the GPU
  never holds more than `concurrency` sweeps: Table 3.4's wall (the time its last task ended) is
  measured under the same load as without them. Their rows go to the `presets` section.
  An entry `P@T1+T2` runs preset P on those tasks only (instead of `tasks`), e.g.
  `presets=table3.3,fig4.2@inverted_double_pendulum`.
  concurrency_after (0 = concurrency): the number of sweeps at a time once Table 3.4's have all ended.
- runs_dir: where the sweeps' run directories go (default: a temporary folder); a later call with the
  same runs_dir resumes them from their checkpoints. mps (0): 1 starts an MPS daemon for the sweeps
  (kernels of the concurrent processes share the GPU instead of time-slicing), falling back to plain
  processes (noted in the results) when it cannot start.
- max_seconds: no measurement starts after this wall time, nor one whose expected length
  (the longest of its kind so far) would pass it; hard_seconds: a watchdog records what was
  running and ends the process (exit 3) at this wall time (0 = off).
New modes write <out>/<card>-throughput.{json,md} (merged with what is there) and <out>/latest.json.

Results are rewritten after every measurement, so a run killed by a time limit keeps what it did.
"""

from __future__ import annotations

import datetime
import glob
import itertools
import json
import math
import os
import platform
import re
import sys
import threading
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from experiments import files
from mmpo_jax import device_loops, envs, xla_flags

DEFAULTS = {
    "tasks": "halfcheetah,hopper",
    "batches": "1,64,256,1024,4096,16384",
    "steps": "100",
    "repeats": "3",
    "seed": "0",
    "ls_iterations": "8",
    "command_buffers": "1",
    "cholesky": "default",
    "async_copies": "1",
    "opaque_copies": "1",
    "perturb": "1e-6",
    "raw_actions": "uniform",
    "procs": "1",
    "disable": "none",
    "mps": "0",
    "runs_dir": "",
    "_sync": "",
    "_procs": "0",
    "_index": "0",
    "solver_iterations": "default",
    "solver_actions": "uniform",
    "solver_train_iters": "4",
    "out": "benchmarks",
    "tag": "",
    "order": "batch_outer",
    "max_seconds": "0",
    "batch": "8",
    # train / brax_ppo / table3_4
    "algo": "mmpo",
    "runs": "12",
    "num_envs": "16",
    "iterations": "2",
    "total_steps": "1000000",
    "steps_per_iter": "",
    "epochs": "",
    "minibatch_size": "",
    "learner_unroll": "",
    "inner": "0",
    "split": "0",
    "profile": "0",
    "ppo_task": "halfcheetah",
    "ppo_envs": "2048",
    "ppo_unroll": "20",
    "ppo_minibatches": "32",
    "ppo_batch": "512",
    "ppo_epochs": "8",
    "ppo_iterations": "4",
    "ppo_sides": "brax,ours",
    "brax_evals": "3",
    "brax_run_evals": "1",
    "brax_steps": "0",
    "concurrency": "1",
    "presets": "table3.4",
    "concurrency_after": "0",
    "seeds": "6",
    "sweep_args": "",
    "hard_seconds": "0",
    "compile_workers": "0",
    "early_compiles": "0",
}


MODES = ("raw", "solver", "cholesky", "train", "brax_ppo", "ours_ppo", "table3_4")


RAW_ACTIONS = ("uniform", "normal")
FLAG_CHOICES = {"async_copies": ("0", "1"), "opaque_copies": ("0", "1"), "raw_actions": RAW_ACTIONS,
                "solver_actions": ("uniform", "policy"),
                "cholesky": ("default", *envs.CHOLESKY_CHOICES)}
"""Flags with a fixed set of values; `parse_flags` rejects any other, naming the choices."""


def parse_flags(argv):
    """['raw', 'k=v', ...] -> (mode, dict of str); unknown keys and values outside FLAG_CHOICES are
    an error."""
    if not argv or "=" in argv[0]:
        raise SystemExit(__doc__)
    mode, flags = argv[0], dict(DEFAULTS)
    for word in argv[1:]:
        key, sep, value = word.partition("=")
        if not sep or key not in DEFAULTS:
            raise SystemExit(f"bad flag {word!r}; known: {sorted(DEFAULTS)}")
        flags[key] = value
    for key, choices in FLAG_CHOICES.items():
        if flags[key] not in choices:
            raise SystemExit(f"bad {key}={flags[key]!r}; choices: {choices}")
    return mode, flags


def _ints_or_default(text, key="ls_iterations"):
    """'8,brax' -> [8, None]: None keeps brax's own solver setting. `default`: "default" for
    solver_iterations (envs.make's per-task DEFAULT_SOLVER_ITERATIONS, else brax's); for
    ls_iterations None, brax's 50, as the word meant before the caps existed (the flag's own
    default, 8, is the library's)."""
    lib = "default" if key == "solver_iterations" else None
    return [None if v == "brax" else lib if v == "default" else int(v) for v in text.split(",") if v]


def task_list(text):
    return list(envs.NAMES) if text == "all" else [t for t in text.split(",") if t]


def card_name():
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return "cpu"
    return files.card_slug(dev.device_kind)


def environment_info():
    dev = jax.devices()[0]
    return {
        "jax": jax.__version__,
        "python": platform.python_version(),
        "platform": dev.platform,
        "device_kind": dev.device_kind,
        "device_count": jax.device_count(),
        "host": platform.node(),
        "argv": sys.argv[1:],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "cholesky": os.environ.get(envs.CHOLESKY_ENV_VAR) or "per task (envs.DEFAULT_CHOLESKY)",
        "opaque_copies": device_loops.enabled(),
        "raw_actions": _RAW_ACTIONS,
    }


def make_env(task, ls_iterations=None, solver_iterations="default", disable="none", cholesky=None):
    """envs.make with solver options; `disable` ('none' or '+'-joined MJX DisableBit names, e.g.
    'contact' or 'constraint') switches physics parts off: a diagnostic of where a step's time goes,
    not the task any more. cholesky: None = envs.make's default."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = envs.make(task, ls_iterations=ls_iterations, solver_iterations=solver_iterations,
                        cholesky=cholesky)
    if disable != "none":
        from mujoco import mjx

        bits = 0
        for name in disable.split("+"):
            if not hasattr(mjx.DisableBit, name.upper()):
                raise SystemExit(f"bad disable={name!r}; MJX DisableBit names: "
                                 f"{[n.lower() for n in dir(mjx.DisableBit) if n.isupper()]}")
            bits |= int(getattr(mjx.DisableBit, name.upper()))
        sys_ = env.brax_env.sys
        env.brax_env.sys = sys_.replace(opt=sys_.opt.replace(disableflags=int(sys_.opt.disableflags) | bits))
    return env


def _opt(env):
    """The MJX solver options of an env (ours or brax's) and, for ours, its Cholesky choice; None for
    the toy."""
    if hasattr(env, "sys"):
        o = env.sys.opt
        out = {"iterations": int(o.iterations), "ls_iterations": int(o.ls_iterations),
               "disableflags": int(o.disableflags)}
        if getattr(env, "cholesky", None):
            out["cholesky"] = env.cholesky
        return out
    return None


_RAW_ACTIONS = "uniform"  # main() sets it from the raw_actions flag before anything is traced


def random_actions(key, shape, kind: str = "uniform"):
    """[batch, action_size] random actions: uniform in [-1, 1], or clip(N(0, 1), -1, 1) ("normal")."""
    if kind == "normal":
        return jnp.clip(jax.random.normal(key, shape), -1.0, 1.0)
    return jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)


def make_raw_runner(env, batch, steps, actions=None, donate=True):
    """jit((state, key) -> (state, reward sum)): scan `steps` vmapped steps with random actions of
    kind `actions` (None: the raw_actions flag's). donate: the input state's buffers are reused (the
    caller threads the state through its calls)."""
    step = jax.vmap(env.step)

    def body(state, key):
        kind = actions or _RAW_ACTIONS  # read at trace time
        state, res = step(state, random_actions(key, (batch, env.action_size), kind))
        return state, res.reward

    def run(state, key):
        state, rewards = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, jnp.sum(rewards)

    return jax.jit(run, donate_argnums=0 if donate else ())


_RESET_CACHE = {}


def initial_batch(env, batch, key):
    """`batch` copies of one jitted reset, each with its own PRNG key.

    One reset executable per task serves every batch size (a vmapped reset would compile again
    per size); the envs start from the same physics state and diverge under their own random
    actions and fresh-key auto-resets, which is all a throughput measurement needs.
    """
    if id(env) not in _RESET_CACHE:
        _RESET_CACHE[id(env)] = (env, jax.jit(env.reset))
    state = _RESET_CACHE[id(env)][1](key)
    state = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), state)
    return state.replace(key=jax.random.split(key, batch))


def _key(seed):
    """A raw uint32[2] threefry key derived from seed (brax envs expect raw keys)."""
    return jax.random.fold_in(jnp.zeros((2,), jnp.uint32), seed)


def _block(x):
    return jax.block_until_ready(x)


def compile_raw(env, batch, steps, seed):
    """Lower and compile the raw runner of (env, batch) from abstract shapes, without touching the
    device: (compiled runner, seconds of `lower().compile()`)."""
    run = make_raw_runner(env, batch, steps)
    state = jax.eval_shape(lambda k: initial_batch(env, batch, k), _key(seed))
    t0 = time.perf_counter()
    compiled = run.lower(state, jax.ShapeDtypeStruct((2,), jnp.uint32)).compile()
    return compiled, time.perf_counter() - t0


def _time_calls(run, state, key, repeats):
    """One first call, then `repeats` steady calls of run(state, key_i), each blocked on:
    (first_s, [steady seconds], final reward sum)."""
    t0 = time.perf_counter()
    state, total = _block(run(state, jax.random.fold_in(key, 0)))
    first_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state, total = _block(run(state, jax.random.fold_in(key, i + 1)))
        times.append(time.perf_counter() - t0)
    return first_s, times, total


def bench_raw_one(env, batch, steps, repeats, seed, compiled=None):
    """Time compile+first run and steady-state runs of one (env, batch). With `compiled` (from
    compile_raw, timed there), the first call holds no compile."""
    key = _key(seed)
    run = compiled if compiled is not None else make_raw_runner(env, batch, steps)
    window = [time.time()]
    t0 = time.perf_counter()
    state = _block(initial_batch(env, batch, key))
    reset_s = time.perf_counter() - t0
    first_s, times, total = _time_calls(run, state, key, repeats)
    best = min(times) if times else first_s
    window.append(time.time())
    return {
        "device_window": window,  # wall-clock [start, end] of this measurement's device use
        "reset_s": reset_s,
        "first_call_s": first_s,
        "compile_s_est": max(first_s - best, 0.0),
        "steady_s": times,
        "best_s": best,
        "steps_per_s": batch * steps / best,
        "step_latency_ms": 1e3 * best / steps,
        "finite": bool(np.isfinite(float(total))),
    }


class Recorder:
    """Keeps results and rewrites <out>/<card>-<date>[-tag].{json,md} after every measurement."""

    def __init__(self, out, mode, flags):
        os.makedirs(out, exist_ok=True)
        date = datetime.date.today().isoformat()
        tag = f"-{flags['tag']}" if flags["tag"] else ""
        stem = f"{card_name()}-{date}{tag}" if mode == "raw" else f"{card_name()}-{date}-{mode}{tag}"
        self.json_path = os.path.join(out, stem + ".json")
        self.md_path = os.path.join(out, stem + ".md")
        self.doc = {"mode": mode, "flags": flags, "env": environment_info(), "results": []}

    def add(self, row):
        self.doc["results"].append(row)
        self.write()

    def write(self):
        with open(self.json_path + ".tmp", "w") as f:
            json.dump(self.doc, f, indent=1)
        os.replace(self.json_path + ".tmp", self.json_path)
        with open(self.md_path, "w") as f:
            f.write(self.markdown())

    def markdown(self):
        e = self.doc["env"]
        head = f"# {self.doc['mode']} benchmark on {e['device_kind']} (jax {e['jax']})\n\n"
        head += f"`python -m experiments.bench {' '.join(e['argv'])}`\n\n"
        if self.doc["mode"] == "raw":
            return head + raw_table(self.doc["results"]) + "\n"
        if self.doc["mode"] == "cholesky":
            return head + cholesky_table(self.doc["results"]) + "\n"
        return head + solver_table(self.doc["results"]) + "\n"


def _setting(row):
    ls = row["ls_iterations"] if row["ls_iterations"] is not None else "brax"
    it = row["solver_iterations"] if row["solver_iterations"] is not None else "brax"
    text = f"it={it} ls={ls}" if it != "default" else f"ls={ls}"  # default: envs.make's per-task cap
    off = row.get("disable", "none")
    return text if off == "none" else f"{text} -{off}"


def raw_table(rows):
    lines = [
        "| task | solver | batch | steps/s | ms/step | compile s | first call s |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    key = lambda r: (r["task"], _setting(r), r["batch"])  # noqa: E731
    for r in sorted(rows, key=key):
        if "error" in r:
            lines.append(f"| {r['task']} | {_setting(r)} | {r['batch']} | error: {r['error'][:60]} | | | |")
            continue
        lines.append(
            f"| {r['task']} | {_setting(r)} | {r['batch']} | {r['steps_per_s']:,.0f} | "
            f"{r['step_latency_ms']:.2f} | {r['compile_s_est']:.1f} | {r['first_call_s']:.1f} |"
        )
    return "\n".join(lines)


def run_raw(flags, rec):
    tasks = task_list(flags["tasks"])
    batches = [int(b) for b in flags["batches"].split(",")]
    settings = list(itertools.product(_ints_or_default(flags["solver_iterations"], "solver_iterations"),
                                      _ints_or_default(flags["ls_iterations"]),
                                      [d for d in flags["disable"].split(",") if d]))
    steps, repeats, seed = int(flags["steps"]), int(flags["repeats"]), int(flags["seed"])
    if flags["order"] == "task_outer":
        plan = [(t, s, b) for t in tasks for s in settings for b in batches]
    else:
        plan = [(t, s, b) for b in batches for t in tasks for s in settings]
    start, limit = time.time(), float(flags["max_seconds"])
    cache, compiled = {}, {}

    def env_of(task, it, ls, off):
        if (task, it, ls, off) not in cache:
            try:
                cache[(task, it, ls, off)] = make_env(task, ls, it, off)
            except Exception as err:  # recorded in each of its rows
                cache[(task, it, ls, off)] = err
        return cache[(task, it, ls, off)]

    if _TURN is not None:  # a procs=K child: compile everything first, then time alone on the device
        for task, (it, ls, off), batch in plan:
            env = env_of(task, it, ls, off)
            if limit and time.time() - start > limit:
                break
            if not isinstance(env, Exception):
                try:
                    compiled[(task, it, ls, off, batch)] = compile_raw(env, batch, steps, seed)
                except Exception as err:
                    compiled[(task, it, ls, off, batch)] = err
        _TURN.compiled()
    with gpu_turn():
        for task, (it, ls, off), batch in plan:
            if limit and time.time() - start > limit:
                print(f"max_seconds reached; skipping {task} batch {batch}", flush=True)
                continue
            row = {"task": task, "batch": batch, "steps": steps, "repeats": repeats,
                   "ls_iterations": ls, "solver_iterations": it, "disable": off}
            try:
                env = env_of(task, it, ls, off)
                if isinstance(env, Exception):
                    raise env
                pre = compiled.get((task, it, ls, off, batch))
                if isinstance(pre, Exception):
                    raise pre
                row.update(bench_raw_one(env, batch, steps, repeats, seed, pre[0] if pre else None))
                if pre:
                    row["compile_s_est"] = row["compile_s"] = pre[1]
                    row["compile_note"] = _TURN.note
                if hasattr(env, "sys"):
                    row["opt"] = _opt(env)
            except Exception as err:  # keep going: one failing size must not lose the others
                row["error"] = f"{type(err).__name__}: {err}"
            rec.add(row)
            if "error" in row:
                print(f"{task:26s} {_setting(row):10s} batch {batch:6d}  ERROR {row['error'][:200]}", flush=True)
            else:
                print(f"{task:26s} {_setting(row):10s} batch {batch:6d}  {row['steps_per_s']:12,.0f} steps/s"
                      f"  {row['step_latency_ms']:8.2f} ms/step  compile {row['compile_s_est']:6.1f} s",
                      flush=True)


def _rollout_q(env, batch, steps, seed, perturb=0.0, actions=None):
    """jit rollout of fixed actions -> (runner: (keys, actions) -> (q [T, B, nq], rewards [T, B]),
    keys, actions). actions: [T, B, A] given (e.g. `policy_actions`), else uniform random draws.
    perturb: every action moves by +perturb (then clipped to [-1, 1]): a rounding-sized change."""
    if actions is None:
        actions = np.random.default_rng(seed).uniform(-1, 1, (steps, batch, env.action_size))
    actions = jnp.asarray(np.clip(np.asarray(actions) + perturb, -1.0, 1.0), jnp.float32)
    keys = jax.random.split(_key(seed), batch)

    @jax.jit
    def run(keys, actions):
        state = jax.vmap(env.reset)(keys)

        def body(s, a):
            s, res = jax.vmap(env.step)(s, a)
            return s, (s.inner.pipeline_state.q, res.reward)

        return jax.lax.scan(body, state, actions)[1]

    return run, keys, actions


def policy_actions(task, batch, steps, seed, train_iters):
    """[steps, batch, A] actions of an MMPO policy (Table 3.4's first point, library defaults, one run
    of `batch` envs) after `train_iters` training iterations, recorded closed-loop from the reset
    states the comparison starts from (`_rollout_q`'s keys) with the library's default env: sampled,
    clipped to [-1, 1], the trained observation statistics frozen. Replayed open-loop under another
    solver setting, they reach the states a learning policy reaches, where MJX's solver may need more
    iterations than under random actions (benchmarks/README.md, twenty-fifth session)."""
    from mmpo_jax import normalization as norm
    from mmpo_jax.config import default_hparams, default_static
    from mmpo_jax.networks import gaussian_sample
    from mmpo_jax.train import make_trainer

    static = default_static("mmpo", task, num_envs=batch, total_steps=int(1e6))
    env = make_env(task, envs.DEFAULT_LS_ITERATIONS)
    trainer = make_trainer(static, env)
    hp = default_hparams("mmpo", eps=0.015, beta=None).as_arrays()
    state = jax.jit(trainer.init)(hp, jax.random.PRNGKey(seed))  # eager MJX reset: ~30 s on a CPU
    if train_iters > 0:
        state = _block(jax.jit(lambda st: trainer.run(st, hp, train_iters)[0])(state))
    policy, rms = state.algo.policy, state.collector.obs_rms

    @jax.jit
    def record(keys, key):
        def body(s, k):
            obs = norm.rms_normalize(rms, s.obs) if static.normalize_obs else s.obs
            mean, log_std = trainer.nets.policy(policy, obs)
            a = jnp.clip(gaussian_sample(k, mean, log_std), -1.0, 1.0)
            return jax.vmap(env.step)(s, a)[0], a

        return jax.lax.scan(body, jax.vmap(env.reset)(keys), jax.random.split(key, steps))[1]

    return np.asarray(record(jax.random.split(_key(seed), batch), jax.random.PRNGKey(seed + 1)))


def _compare_row(env, batch, steps, seed, repeats, base=None, perturb=0.0, actions=None):
    """Roll `env` over the comparison's fixed actions; (row, (q, returns)). Against base = (q, returns)
    of the baseline the row gets max |dq|, max |d return| (absolute and relative), bit_identical and
    the first step where |dq| > 1e-6; the episode limit (1000) exceeds `steps` unless the task's is
    shorter (reacher: 50), whose auto-resets then fall inside the window for both sides alike."""
    run, keys, actions = _rollout_q(env, batch, steps, seed, perturb, actions)
    t0 = time.perf_counter()
    q, rew = (np.asarray(x) for x in _block(run(keys, actions)))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(run(keys, actions))
        times.append(time.perf_counter() - t0)
    ret = rew.sum(0)  # [B] return of each env over the window
    row = {"batch": batch, "steps": steps, "first_call_s": first, "best_s": min(times),
           "step_latency_ms": 1e3 * min(times) / steps, "opt": _opt(env),
           "mean_return": float(ret.mean())}
    if base is None:
        row.update(max_abs_dq=0.0, max_abs_dreturn=0.0)
    else:
        dq = np.abs(q - base[0])
        row["max_abs_dreturn"] = float(np.abs(ret - base[1]).max())
        row["max_rel_dreturn"] = float((np.abs(ret - base[1]) / np.maximum(np.abs(base[1]), 1e-6)).max())
        row["max_abs_dq"] = float(dq.max())
        row["bit_identical"] = bool(np.array_equal(q, base[0]))
        row["first_step_diverging"] = int(np.argmax(dq.reshape(steps, -1).max(1) > 1e-6)) \
            if dq.max() > 1e-6 else None
    return row, (q, ret)


def run_solver(flags, rec):
    """Compare solver settings with brax's default on the same actions and initial states."""
    tasks = task_list(flags["tasks"])
    batch, steps, seed = int(flags["batch"]), int(flags["steps"]), int(flags["seed"])
    repeats = int(flags["repeats"])
    variants = [s for s in itertools.product(_ints_or_default(flags["solver_iterations"], "solver_iterations"),
                                             _ints_or_default(flags["ls_iterations"]))
                if s != (None, None)]
    if not flags["solver_train_iters"].isdigit():
        raise SystemExit(f"bad solver_train_iters={flags['solver_train_iters']!r}; an integer >= 0")
    for task in tasks:
        base, actions = None, None
        if flags["solver_actions"] == "policy":
            actions = policy_actions(task, batch, steps, seed, int(flags["solver_train_iters"]))
        for it, ls in [(None, None)] + variants:
            row, out = _compare_row(make_env(task, ls, it), batch, steps, seed, repeats, base, actions=actions)
            base = out if base is None else base
            row.update(task=task, ls_iterations=ls, solver_iterations=it, actions=flags["solver_actions"],
                       train_iters=int(flags["solver_train_iters"]) if actions is not None else None)
            rec.add(row)
            print(f"{task:26s} {_setting(row):14s} {row['step_latency_ms']:8.3f} ms/step  "
                  f"max|dq| {row['max_abs_dq']:.3g}", flush=True)


def run_cholesky(flags, rec):
    """envs.make's two Cholesky choices on the same actions and initial states (library solver
    defaults), and the `jax` choice under a `perturb`-sized change of the actions as the yardstick."""
    tasks = task_list(flags["tasks"])
    batch, steps, seed = int(flags["batch"]), int(flags["steps"]), int(flags["seed"])
    repeats, perturb = int(flags["repeats"]), float(flags["perturb"])
    toys = [t for t in tasks if t not in envs.NAMES]
    if toys:
        raise SystemExit(f"cholesky mode compares MJX tasks; {toys} not in envs.NAMES={envs.NAMES}")
    for task in tasks:
        base = None
        for chol, dx in (("jax", 0.0), ("unrolled", 0.0), ("jax", perturb)):
            row, out = _compare_row(make_env(task, envs.DEFAULT_LS_ITERATIONS, cholesky=chol),
                                    batch, steps, seed, repeats, base, dx)
            base = out if base is None else base
            row.update(task=task, cholesky=chol, perturb=dx, default=envs.DEFAULT_CHOLESKY[task])
            rec.add(row)
            print(f"{task:26s} {chol:9s} perturb {dx:<7g} {row['step_latency_ms']:8.3f} ms/step  "
                  f"max|dq| {row['max_abs_dq']:.3g}  max|dR| {row['max_abs_dreturn']:.3g}", flush=True)


def cholesky_table(rows):
    lines = ["| task | cholesky | actions | ms/step | mean return | max abs dq vs jax | max abs d(return) "
             "| max rel d(return) | first step with dq > 1e-6 | default |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        acts = "same" if not r["perturb"] else f"+{r['perturb']:g}"
        rel = r.get("max_rel_dreturn")
        first = r.get("first_step_diverging")
        lines.append(f"| {r['task']} | {r['cholesky']} | {acts} | {r['step_latency_ms']:.3f} | "
                     f"{r['mean_return']:.3f} | {r['max_abs_dq']:.3g} | {r['max_abs_dreturn']:.3g} | "
                     f"{'(baseline)' if rel is None else f'{rel:.3g}'} | {'' if first is None else first} | "
                     f"{r['default']} |")
    return "\n".join(lines)


def solver_table(rows):
    lines = ["| task | actions | solver (opt) | ms/step | max abs dq vs brax's | max abs d(return) | bit-identical |",
             "|---|---|---|---:|---:|---:|---|"]
    for r in rows:
        o = r["opt"]
        dret = r.get("max_abs_dreturn")
        acts = "uniform" if r.get("actions", "uniform") == "uniform" else f"policy ({r['train_iters']} it.)"
        lines.append(f"| {r['task']} | {acts} | it={o['iterations']} ls={o['ls_iterations']} | "
                     f"{r['step_latency_ms']:.3f} | {r['max_abs_dq']:.3g} | "
                     f"{'' if dret is None else f'{dret:.3g}'} | {r.get('bit_identical', '(baseline)')} |")
    return "\n".join(lines)


# =========================================================================== results file (new modes)

SECTIONS = ("train", "brax_ppo", "brax_ppo_brax_solver", "ours_ppo_same_config", "table3_4", "presets")


def _jsonable(x):
    """numpy / jax scalars and arrays -> plain JSON values (non-finite floats -> None)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        a = np.asarray(x)
        return _jsonable(a.item() if a.ndim == 0 else a.tolist())
    return x


class ResultsDoc:
    """<out>/<card>-throughput.json (+ .md, + latest.json), merged with what the directory holds.

    Top level: device (device_kind), date, jax_version, env, runs (one line per invocation) and one
    dict per section {task: entry}. `set()` replaces one task's entry and rewrites all three files
    at once (under a lock: the watchdog thread may write too).
    """

    def __init__(self, out, flags):
        os.makedirs(out, exist_ok=True)
        self.out = out
        self.json_path = os.path.join(out, f"{card_name()}-throughput.json")
        self.md_path = os.path.join(out, f"{card_name()}-throughput.md")
        self.latest_path = os.path.join(out, "latest.json")
        self.lock = threading.RLock()
        doc = {}
        if os.path.exists(self.json_path):
            try:
                with open(self.json_path) as f:
                    doc = json.load(f)
            except (OSError, ValueError) as err:  # keep the unreadable file aside, start anew
                os.replace(self.json_path, self.json_path + ".unreadable")
                print(f"warning: {self.json_path} unreadable ({err}); moved aside", flush=True)
        env = environment_info()
        doc.update({"device": env["device_kind"], "date": datetime.date.today().isoformat(),
                    "jax_version": jax.__version__, "env": env})
        doc.setdefault("invocations", []).append({"argv": sys.argv[1:], "flags": flags,
                                                  "started": _now()})
        self.doc = doc

    def set(self, section, task, entry):
        with self.lock:
            entry = dict(entry, measured_at=_now())
            self.doc.setdefault(section, {})[task] = _jsonable(entry)
            self.write()

    def note(self, text):
        with self.lock:
            self.doc["invocations"][-1].setdefault("notes", []).append(text)
            self.write()

    def write(self):
        with self.lock:
            text = json.dumps(self.doc, indent=1, allow_nan=False)
            for path in (self.json_path, self.latest_path):
                with open(path + ".tmp", "w") as f:
                    f.write(text)
                os.replace(path + ".tmp", path)
            with open(self.md_path + ".tmp", "w") as f:
                f.write(throughput_markdown(self.doc))
            os.replace(self.md_path + ".tmp", self.md_path)


def _now():
    return datetime.datetime.now().isoformat(timespec="seconds")


def _f(x, fmt):
    return "" if x is None else format(x, fmt)


def _sweep_cells(r):
    """The markdown cells total_steps | wall s | compile s | run s | eval s of one sweep job's row."""
    return (f"{r.get('total_steps', '')} | {_f(r.get('wall_s'), '.1f')} | {_f(r.get('compile_s'), '.1f')} | "
            f"{_f(r.get('run_s'), '.1f')} | {_f(r.get('eval_s'), '.1f')}")


def throughput_markdown(doc):
    """The results file as markdown tables, one per section present."""
    out = [f"# Throughput on {doc['device']} (jax {doc['jax_version']}, {doc['date']})\n"]
    for inv in doc.get("invocations", [])[-3:]:
        out.append(f"- `python -m experiments.bench {' '.join(inv['argv'])}` ({inv['started']})")
    tr = doc.get("train", {})
    if tr:
        out += ["", "## train: training loop vs raw MJX stepping at the same batch", "",
                "| task | algo | runs x envs = batch | raw steps/s | train steps/s | ratio | raw ms/step | "
                "train compile s | raw compile s | note |", "|---|---|---|---:|---:|---:|---:|---:|---:|---|"]
        for task, r in tr.items():
            out.append(f"| {task} | {r.get('algo', '')} | {r.get('runs', '')} x {r.get('num_envs', '')} = "
                       f"{r.get('batch', '')} | {_f(r.get('raw_sps'), ',.0f')} | {_f(r.get('train_sps'), ',.0f')} | "
                       f"{_f(r.get('ratio'), '.2f')} | {_f(r.get('step_latency_ms'), '.2f')} | "
                       f"{_f(r.get('compile_s'), '.1f')} | {_f(r.get('raw_compile_s'), '.1f')} | "
                       f"{(r.get('error') or _loops_note(r.get('train_loops')))[:80]} |")
        split = {t: r for t, r in tr.items() if "split_update_s" in r}
        if split:
            out += ["", "### an iteration's halves, timed apart (split=1)", "",
                    "(from the train row's steady states when `from steady` says yes; raw step: the raw runner from "
                    "those env states, random actions)", "",
                    "| task | from steady | train ms/iteration | one iteration alone ms | rollout ms | collect + GAE ms | "
                    "update ms | update share | rollout ms/step | raw ms/step | "
                    "update kernels (fusions / custom calls; per minibatch step) | update compile s | profiled train call |",
                    "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---|"]
            for task, r in split.items():
                k = r.get("split_update_kernels", {})
                prof = r.get("train_profile") or {}
                steps = r.get("rollout_length") or float("nan")
                dev = [(n, v) for n, v in prof.items() if isinstance(v, dict) and ("GPU" in n or "device" in n)]
                prof_txt = prof.get("error", "")[:60] if "error" in prof else "; ".join(
                    f"{n}: {v['events']} events, busy {v['busy_ms']:.1f} of {v['span_ms']:.1f} ms"
                    for n, v in (dev or list(prof.items()))[:2])
                nan = float("nan")
                out.append(f"| {task} | {'yes' if r.get('split_from_steady_states') else 'no'} | "
                           f"{_f(1e3 * r.get('train_s_per_iteration', nan), '.1f')} | "
                           f"{_f(1e3 * r.get('split_iteration_s', nan), '.1f')} | "
                           f"{_f(1e3 * r.get('split_rollout_s', nan), '.1f')} | "
                           f"{_f(1e3 * r['split_collect_s'], '.1f')} | {_f(1e3 * r['split_update_s'], '.1f')} | "
                           f"{_f(r.get('split_update_share'), '.2f')} | "
                           f"{_f(1e3 * r.get('split_rollout_s', nan) / steps, '.3f')} | "
                           f"{_f(r.get('split_raw_from_steady_step_ms', nan), '.3f')} | {k.get('fusions', '')} / "
                           f"{k.get('custom_calls', '')}; {k.get('step_fusions', '')} / {k.get('step_custom_calls', '')} | {_f(r.get('split_update_compile_s'), '.1f')} | {prof_txt} |")
    ppo = [(sec, t, r) for sec in ("brax_ppo", "brax_ppo_brax_solver", "ours_ppo_same_config")
           for t, r in doc.get(sec, {}).items()]
    if ppo:
        out += ["", "## PPO at brax's halfcheetah sizes (training env steps/s, compile and evaluation excluded)",
                "", "| trainer | task | envs | steps/s | compile s | to first eval / first chunk s | note |",
                "|---|---|---:|---:|---:|---:|---|"]
        for side, task, r in ppo:
            first = r.get("time_to_first_eval_s", r.get("time_to_first_chunk_s"))
            out.append(f"| {side} | {task} | {r.get('num_envs', '')} | {_f(r.get('sps'), ',.0f')} | "
                       f"{_f(r.get('compile_s'), '.1f')} | {_f(first, '.1f')} | {(r.get('error') or '')[:80]} |")
        b = doc.get("brax_ppo", {}).get("halfcheetah", {}).get("sps")
        o = doc.get("ours_ppo_same_config", {}).get("halfcheetah", {}).get("sps")
        bo = doc.get("brax_ppo_brax_solver", {}).get("halfcheetah", {}).get("sps")
        if b and o:
            out.append(f"\nours / brax on halfcheetah, same solver settings: {o / b:.2f} (target >= 2)")
        if bo and o:
            out.append(f"\nours / brax with brax's own solver settings on halfcheetah: {o / bo:.2f} (target >= 2)")
    t34 = doc.get("table3_4", {})
    if t34:
        out += ["", "## table3_4: the Table 3.4 protocol end to end (subprocesses, compile included)", "",
                "| task | total_steps | wall s | compile s | run s | eval s | projected wall s (1e6 steps) | note |",
                "|---|---:|---:|---:|---:|---:|---:|---|"]
        for task, r in t34.items():
            if task.startswith("_"):  # _total, _calls
                continue
            out.append(f"| {task} | {_sweep_cells(r)} | {_f(r.get('projected_wall_s'), '.1f')} | "
                       f"{(r.get('error') or '')[:80]} |")
        tot = t34.get("_total")
        if tot:
            kind = "MEASURED" if tot.get("measured") else "PROJECTED (not measured)"
            kind += f" over {tot['calls']} calls, an upper bound" if tot.get("calls") else ""
            if "wall_lower_bound_s" in tot:
                kind = "UNKNOWN: the earlier calls' walls are not on record; this call's is a lower bound"
            out.append(f"\ntable3_4_wall_s = {_f(tot.get('table3_4_wall_s'), '.1f')} s ({kind}; "
                       f"{tot.get('tasks_done')}/{tot.get('tasks_planned')} tasks, concurrency "
                       f"{tot.get('concurrency')}, total_steps {tot.get('total_steps')}); measured wall of this "
                       f"invocation {_f(tot.get('measured_wall_s'), '.1f')} s")
    pre = doc.get("presets", {})
    if pre:
        out += ["", "## presets run beside Table 3.4 (same queue, same concurrency)", "",
                "| preset/task/algo | total_steps | wall s | compile s | run s | eval s | note |",
                "|---|---:|---:|---:|---:|---:|---|"]
        for key, r in pre.items():
            if key == "_total":
                continue
            note = r.get("error") or ("resumed" if r.get("resumed") else "")
            out.append(f"| {key} | {_sweep_cells(r)} | {note[:80]} |")
    return "\n".join(out) + "\n"


# =========================================================================== compile counter

_COMPILES = []  # (perf_counter at the end, seconds) of every XLA backend compile in this process


def _on_event(event, duration, **_):
    if event.endswith("backend_compile_duration"):
        _COMPILES.append((time.perf_counter(), float(duration)))


def install_compile_counter():
    """Count XLA compiles (jax.monitoring): a timed call that compiled is not steady state."""
    if not getattr(install_compile_counter, "done", False):
        jax.monitoring.register_event_duration_secs_listener(_on_event)
        install_compile_counter.done = True


def compiles_between(t0, t1):
    return sum(1 for t, _ in _COMPILES if t0 <= t <= t1)


# =========================================================================== procs=K children

class GpuTurn:
    """A procs=K child's side of the coordination: `compiled()` marks this child compiled and waits
    (at most wait_s) until every child has compiled or exited; `with turn:` holds the device lock
    (fcntl on <sync>/device.lock), so timings run one child at a time."""

    def __init__(self, sync_dir, n, index, wait_s):
        self.sync, self.n, self.index, self.wait_s = sync_dir, int(n), int(index), float(wait_s)
        self.note = f"compiled in one of {self.n} processes compiling at the same time; timed alone"
        self._lock_file = None
        import atexit

        atexit.register(self._mark, "exited")

    def _mark(self, what):
        with open(os.path.join(self.sync, f"{what}-{self.index}"), "w") as f:
            f.write(_now())

    def _count(self):
        names = os.listdir(self.sync)
        return len({n.split("-", 1)[1] for n in names if n.startswith(("compiled-", "exited-"))})

    def _wait_until(self, ready):
        t0 = time.time()
        while not ready() and time.time() - t0 < self.wait_s:
            time.sleep(0.2)

    def compiled(self):
        self._mark("compiled")
        self._wait_until(lambda: self._count() >= self.n)

    def _earlier_done(self):
        names = set(os.listdir(self.sync))
        return all(f"timed-{j}" in names or f"exited-{j}" in names for j in range(self.index))

    def __enter__(self):
        """Turns go in child order (child i after children 0..i-1 have timed or exited, at most
        wait_s), so the order of `tasks=` is the order of the timings: put the cheap tasks first
        and one slow task cannot hold the device while the others wait to the limit."""
        import fcntl

        self._wait_until(self._earlier_done)
        self._lock_file = open(os.path.join(self.sync, "device.lock"), "w")
        fcntl.flock(self._lock_file, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        import fcntl

        self._mark("timed")
        fcntl.flock(self._lock_file, fcntl.LOCK_UN)
        self._lock_file.close()
        return False


_TURN = None  # set in a procs=K child


def gpu_turn():
    """The device lock in a procs=K child, else nothing."""
    import contextlib

    return _TURN if _TURN is not None else contextlib.nullcontext()


CHILD_MARGIN_S = 8.0
"""procs=K: a child's hard_seconds is the parent's less this, and the parent stops waiting for the
children half of it before its own watchdog: the parent then still merges what the children
finished (its watchdog used to fire together with theirs, and the merged file lost every row)."""


def child_words(mode, argv, group, out, sync, k, index, hard):
    """One child's command line: the parent's words less its own (tasks, out, procs, tag,
    hard_seconds), plus the child's group, folder and `hard` (the parent's hard_seconds, 0 for none)
    less CHILD_MARGIN_S."""
    keep = [w for w in argv[1:] if w.partition("=")[0] not in ("tasks", "out", "procs", "tag", "hard_seconds")]
    child_hard = max(hard - CHILD_MARGIN_S, 1.0) if hard > 0 else 0
    return [sys.executable, "-m", "experiments.bench", mode, *keep, f"tasks={','.join(group)}",
            f"out={out}", "procs=1", f"hard_seconds={child_hard:g}", f"_sync={sync}", f"_procs={k}",
            f"_index={index}"]


def run_children(mode, flags, argv):
    """procs=K: the tasks split over K children (`tasks[i::K]`), started together, waited for (hard
    limit: hard_seconds less CHILD_MARGIN_S / 2, else max_seconds + 120 s, else none); returns
    [(group, out dir, returncode)]."""
    import subprocess
    import tempfile

    tasks = task_list(flags["tasks"])
    k = max(1, min(int(flags["procs"]), len(tasks)))
    groups = [tasks[i::k] for i in range(k)]
    os.makedirs(flags["out"], exist_ok=True)
    sync = tempfile.mkdtemp(prefix=".procs-", dir=flags["out"])
    env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / k:.3f}")
    procs, hard = [], float(flags["hard_seconds"])
    for i, group in enumerate(groups):
        out = os.path.join(sync, f"w{i}")
        log = open(os.path.join(sync, f"w{i}.log"), "w")
        cmd = child_words(mode, argv, group, out, sync, k, i, hard)
        procs.append((group, out, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log))
    wait_s = hard - CHILD_MARGIN_S / 2 if hard else (float(flags["max_seconds"]) + 120 if float(flags["max_seconds"]) else 0)
    t0, done = time.time(), []
    for group, out, proc, log in procs:
        try:
            proc.wait(timeout=max(wait_s - (time.time() - t0), 1.0) if wait_s else None)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        done.append((group, out, proc.returncode))
        with open(log.name) as f:
            lines = [ln for ln in f.read().splitlines() if "steps/s" in ln or "ERROR" in ln or "max_seconds" in ln]
        print("\n".join(lines), flush=True)
    return done, sync


def _child_files(out, suffix):
    if not os.path.isdir(out):
        return []
    return [os.path.join(out, n) for n in sorted(os.listdir(out)) if n.endswith(suffix)]


def merge_raw_children(done, rec):
    for group, out, rc in done:
        rows = []
        for path in _child_files(out, ".json"):
            with open(path) as f:
                rows += json.load(f)["results"]
        for row in rows:
            rec.doc["results"].append(dict(row, procs_child_returncode=rc))
        if not rows:
            for task in group:
                rec.doc["results"].append({"task": task, "batch": 0, "ls_iterations": None,
                                           "solver_iterations": None,
                                           "error": f"child process ended (rc {rc}) before any result"})
    rec.write()


def merge_train_children(done, doc):
    for group, out, rc in done:
        seen = set()
        for path in _child_files(out, "-throughput.json"):
            with open(path) as f:
                child = json.load(f)
            for task, entry in child.get("train", {}).items():
                doc.set("train", task, dict(entry, procs_child_returncode=rc))
                seen.add(task)
            for inv in child.get("invocations", []):
                for text in inv.get("notes", []):
                    doc.note(f"child {group}: {text}")
        for task in set(group) - seen:
            doc.set("train", task, {"error": f"not measured: child process ended (rc {rc}) first"})


# =========================================================================== time budget

class Budget:
    """Soft limit: `allows(kind)` is False once max_seconds passed, or when the longest measurement of
    `kind` so far would end past it. Hard limit: a watchdog thread records the running measurement in
    the results file and ends the process with exit status 3."""

    def __init__(self, max_seconds, hard_seconds=0.0, doc=None):
        self.start = time.time()
        self.limit = float(max_seconds)
        self.longest = {}
        self.current = None
        self.doc = doc
        if hard_seconds and float(hard_seconds) > 0:
            timer = threading.Timer(float(hard_seconds), self._abort)
            timer.daemon = True
            timer.start()

    def elapsed(self):
        return time.time() - self.start

    def allows(self, kind):
        if not self.limit:
            return True
        return self.elapsed() + self.longest.get(kind, 0.0) <= self.limit

    def begin(self, kind, what):
        self.current = (kind, what, time.time())

    def end(self):
        kind, _, t0 = self.current
        self.longest[kind] = max(self.longest.get(kind, 0.0), time.time() - t0)
        self.current = None

    def _abort(self):
        what = self.current[1] if self.current else "nothing"
        msg = f"hard_seconds reached at {self.elapsed():.0f} s while running {what}; process ended"
        print(msg, flush=True)
        try:
            if self.doc is not None:
                self.doc.note(msg)
        finally:
            os._exit(3)


# =========================================================================== train mode

def _one_setting(flags, key="ls_iterations"):
    vals = _ints_or_default(flags[key], key)
    if len(vals) != 1:
        raise SystemExit(f"train / brax_ppo / table3_4 take one {key} value (or default); got {flags[key]!r}")
    return vals[0]


def run_hparams(algo, runs):
    """[runs] stacked Hyperparams: mmpo alternates Table 3.4's two points (2 configs x runs/2 seeds)."""
    from mmpo_jax.config import default_hparams

    if algo == "mmpo":
        points = [default_hparams("mmpo", eps=0.015, beta=None), default_hparams("mmpo", eps=0.02, beta=-0.003)]
    else:
        points = [default_hparams(algo)]
    hps = [points[i % len(points)].as_arrays() for i in range(runs)]
    return jax.tree.map(lambda *x: jnp.stack(x), *hps)


def _init_states(trainer, hps, seed=0):
    """The R runs' initial TrainStates (hps has a leading axis R; run i gets PRNGKey(seed + i))."""
    runs = int(jax.tree.leaves(hps)[0].shape[0])
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(seed, seed + runs))
    return _block(jax.jit(jax.vmap(trainer.init))(hps, keys))


def prepare_training(static, env, hps, iterations, seed=0):
    """Init states and the compiled `jit(vmap(trainer.run))` over R runs (hps has a leading axis R).

    Timings: init_s (jit of the vmapped init, its compile included), lower_s (tracing) and
    compile_s (lower + XLA compile, `lower().compile()`).
    """
    from mmpo_jax.train import make_trainer

    runs = int(jax.tree.leaves(hps)[0].shape[0])
    trainer = make_trainer(static, env)
    t0 = time.perf_counter()
    states = _init_states(trainer, hps, seed)
    init_s = time.perf_counter() - t0
    run = jax.jit(jax.vmap(trainer.run, (0, 0, None)), static_argnums=2)
    t0 = time.perf_counter()
    lowered = run.lower(states, hps, iterations)
    lower_s = time.perf_counter() - t0
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    return {"compiled": compiled, "states": states, "hps": hps, "runs": runs, "iterations": iterations,
            "steps_per_iter": static.steps_per_iter,
            "timing": {"init_s": init_s, "lower_s": lower_s, "compile_s": compile_s}}


def measure_training(prep, repeats):
    """First call, then `repeats` steady calls (best taken); sps = R * T * iterations / best_s."""
    compiled, states, hps = prep.pop("compiled"), prep.pop("states"), prep["hps"]
    t0 = time.perf_counter()
    states, metrics = _block(compiled(states, hps))
    first_s = time.perf_counter() - t0
    times, t_steady = [], time.perf_counter()
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        states, metrics = _block(compiled(states, hps))
        times.append(time.perf_counter() - t0)
    best = min(times)
    nan = np.asarray(metrics["nan"])
    prep["steady_states"], prep["steady_compiled"] = states, compiled  # for the split and the profile
    return {**prep["timing"], "first_call_s": first_s, "steady_s": times, "best_s": best,
            "compiles_in_steady_calls": compiles_between(t_steady, time.perf_counter()),
            "sps": prep["runs"] * prep["steps_per_iter"] * prep["iterations"] / best,
            "nan_runs": int(np.sum(nan[:, -1] > 0)), "runs": prep["runs"]}


def time_training(static, env, hps, iterations, repeats, seed=0):
    """prepare_training then measure_training."""
    return measure_training(prepare_training(static, env, hps, iterations, seed), repeats)


_FUSION = re.compile(r"= [^=]*\bfusion\(")
_CUSTOM = re.compile(r"\bcustom-call\(")
_ASYNC = re.compile(r"= [^=]*\b[\w-]+-start\(")  # fusion-start, async-start, copy-start, ...
_WHILE = re.compile(r"\bwhile\(")


def _hlo_computations(text: str) -> dict[str, str]:
    """Optimised HLO text -> {computation name: its body's text}."""
    comps, name, lines = {}, None, []
    for line in text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head:
            name, lines = head.group(1), []
        elif line.startswith("}") and name:
            comps[name], name = "\n".join(lines), None
        elif name:
            lines.append(line)
    return comps


def _while_loops(text: str) -> list[tuple[str, int | None]]:
    """(body computation name, known trip count or None) of every while instruction in HLO text."""
    out = []
    for m in re.finditer(r"while\(.*?body=%([\w.\-]+).*", text):
        trips = re.search(r'known_trip_count":\{"n":"(\d+)"', m.group(0))
        out.append((m.group(1), int(trips.group(1)) if trips else None))
    return out


def hlo_kernel_count(compiled) -> dict[str, int]:
    """Fusion and custom-call instructions (e.g. cuBLAS gemms) and while loops in a compiled program's
    optimised HLO text, each counted once (a while body's kernels once, not per trip); other
    instructions are not counted. `step_fusions` / `step_custom_calls`: those in the body of the while
    loop with the most trips (for an update, the minibatch step's own kernels, launched once per
    minibatch; -1 when no loop states its trip count). A proxy for the per-step launch cost on a GPU;
    on a CPU the fusion decisions differ."""
    text = compiled.as_text() or ""
    loops = [(n, body) for body, n in _while_loops(text) if n is not None]
    step = _hlo_computations(text).get(max(loops)[1], "") if loops else None
    return {"fusions": len(_FUSION.findall(text)), "custom_calls": len(_CUSTOM.findall(text)),
            "while_loops": len(_WHILE.findall(text)),
            "async_starts": len(_ASYNC.findall(text)),
            "step_fusions": len(_FUSION.findall(step)) if step is not None else -1,
            "step_custom_calls": len(_CUSTOM.findall(step)) if step is not None else -1}


def _loops_note(loops) -> str:
    """The train table's note on `hlo_loops` rows: which loops hold async copies (host-driven on a GPU
    with loop command buffers, see `mmpo_jax.device_loops`); '' when none do or nothing was recorded."""
    held = [f"{lp['trips'] if lp['trips'] is not None else '?'} trips" for lp in loops or () if lp["async_starts"]]
    return f"async copies in the loops of {', '.join(held)}" if held else ""


def hlo_loops(compiled) -> list[dict]:
    """Every while loop of a compiled program's optimised HLO: its known trip count (None when not
    stated), the fusions and async starts (`fusion-start`, `async-start`, ...) in its body itself,
    and its nested loops. On a GPU with loop command buffers, a loop whose body (or a nested body)
    holds an async start ran host-driven in jax 0.11.2: the host launches the body's CUDA graph and
    reads the condition back every trip (benchmarks/README.md, ninth session)."""
    text = compiled.as_text() or ""
    comps = _hlo_computations(text)
    return [{"body": body, "trips": trips, "fusions": len(_FUSION.findall(code)),
             "async_starts": len(_ASYNC.findall(code)), "nested_loops": len(_WHILE.findall(code))}
            for body, trips in _while_loops(text) for code in [comps.get(body, "")]]


def prepare_split(static, env, hps, seed=0):
    """An iteration's two halves as separate compiled programs over R runs (hps has a leading axis R):
    `collect` (T env steps with pi_old, GAE, the Batch) and `update` (the algorithm's M epochs of
    minibatch steps on that Batch), and `iteration` (one whole training iteration, metrics included,
    as its own program: no scan over iterations around it). collect + update add up to about one
    iteration minus the metrics; `update_s` is the learner's fixed cost that issue 6's target 1 is
    about, and `iteration_s` against the train row's ms/iteration isolates the cost of the training
    program's outer scan and of returning the whole TrainState."""
    from mmpo_jax.train import make_trainer

    trainer = make_trainer(static, env)
    states = _init_states(trainer, hps, seed)
    collect = jax.jit(jax.vmap(lambda st, hp: trainer.collect(st, hp, st.key)[2]))
    rollout_only = jax.jit(jax.vmap(lambda st, hp: trainer.collect(st, hp, st.key)[1]))
    update = jax.jit(jax.vmap(lambda st, b, hp: trainer.algorithm.update(st.algo, b, hp, st.key, 0.0)[0]))
    iteration = jax.jit(jax.vmap(trainer.iteration))
    t0 = time.perf_counter()
    collect_c = collect.lower(states, hps).compile()
    collect_compile_s = time.perf_counter() - t0
    batch = _block(collect_c(states, hps))
    t0 = time.perf_counter()
    update_c = update.lower(states, batch, hps).compile()
    update_compile_s = time.perf_counter() - t0
    iteration_c = iteration.lower(states, hps).compile()
    rollout_c = rollout_only.lower(states, hps).compile()
    return {"collect": collect_c, "update": update_c, "iteration": iteration_c, "rollout": rollout_c,
            "states": states, "batch": batch,
            "hps": hps, "collect_compile_s": collect_compile_s, "update_compile_s": update_compile_s,
            "update_kernels": hlo_kernel_count(update_c), "rollout_kernels": hlo_kernel_count(rollout_c)}


def flat_env_states(states):
    """The R runs' collector env states [R, N, ...] as one raw-benchmark batch [R * N, ...] (copies)."""
    return jax.tree.map(lambda x: jnp.array(x, copy=True), envs.merge_batch_axes(states.collector.env))


def measure_split(prep, repeats, steady=None, raw=None):
    """Best of `repeats` steady calls of each program (rollout alone, collect = rollout + GAE + Batch,
    update, iteration; after one warm-up call each), in seconds.

    steady: TrainStates [R] reached by training (the train row's calls): every program then starts
    from them rather than from the initial states. MJX's solver loops run until the batch's slowest
    env converges, so a step's cost depends on the states; the split is then comparable with the train
    row. raw: (compiled raw runner, its steps): `raw_from_steady_step_ms` times it from the same
    steady env states (random actions), the peer of `rollout_s` per step."""
    states = steady if steady is not None else prep["states"]
    out = {"collect_compile_s": prep["collect_compile_s"], "update_compile_s": prep["update_compile_s"],
           "update_kernels": prep["update_kernels"], "rollout_kernels": prep["rollout_kernels"],
           "from_steady_states": steady is not None}
    batch = _block(prep["collect"](states, prep["hps"])) if steady is not None else prep["batch"]
    for name, args in (("rollout", (states, prep["hps"])), ("collect", (states, prep["hps"])),
                       ("update", (states, batch, prep["hps"])), ("iteration", (states, prep["hps"]))):
        out[f"{name}_s"] = min(_steady_times(lambda _: prep[name](*args), repeats))
    if raw is not None and steady is not None:
        compiled, steps = raw
        out["raw_kernels"] = hlo_kernel_count(compiled)  # the rollout's peer, kernel for kernel
        times = _steady_times(lambda i, start: compiled(start, jax.random.fold_in(_key(1), i)), repeats,
                              setup=lambda i: flat_env_states(steady))  # the runner donates its input
        out["raw_from_steady_step_ms"] = 1e3 * min(times) / steps
    return out


def profile_call(fn, args, trace_dir: str) -> dict:
    """One call of `fn(*args)` under `jax.profiler.trace` (perfetto JSON kept in `trace_dir`),
    summarised per profiled process: events, busy time (union of the events' intervals) and span
    (first start to last end), in ms. On a GPU the device process's events are its kernels, so
    busy / span says whether the call is bound by kernel work or by the gaps between launches."""
    import gzip

    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        _block(fn(*args))
    paths = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    if not paths:
        return {"error": f"no perfetto trace under {trace_dir}"}
    path = max(paths, key=os.path.getmtime)
    with gzip.open(path) as f:
        doc = json.load(f)
    for other in glob.glob(os.path.join(os.path.dirname(path), "*")):  # keep the perfetto trace only
        if other != path:
            os.remove(other)
    return summarize_trace(doc["traceEvents"] if isinstance(doc, dict) else doc)


def summarize_trace(events: list[dict], top: int = 25) -> dict:
    """Chrome/perfetto trace events -> {process name: {events, busy_ms, span_ms, top, arg_keys}} ('X'
    events only). top: the `top` event names by total duration, each [name, count, total ms] (on a
    GPU, the kernels that take the time and how often they run); arg_keys: the argument names the
    process's events carry (what else the trace can be grouped by)."""
    names = {e["pid"]: e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name" and "pid" in e}
    spans: dict[str, list[tuple[float, float]]] = {}
    by_name: dict[str, dict[str, list[float]]] = {}
    arg_keys: dict[str, set] = {}
    for e in events:
        if e.get("ph") == "X" and "ts" in e:
            proc = names.get(e.get("pid"), str(e.get("pid")))
            dur = float(e.get("dur", 0.0))
            spans.setdefault(proc, []).append((float(e["ts"]), float(e["ts"]) + dur))
            by_name.setdefault(proc, {}).setdefault(str(e.get("name", "?"))[:120], []).append(dur)
            arg_keys.setdefault(proc, set()).update((e.get("args") or {}).keys())
    out = {}
    for proc, iv in spans.items():
        iv.sort()
        busy, end = 0.0, -math.inf
        for a, b in iv:
            if b > end:
                busy += b - max(a, end)
                end = b
        ranked = sorted(by_name[proc].items(), key=lambda kv: -sum(kv[1]))[:top]
        out[proc] = {"events": len(iv), "busy_ms": busy / 1e3, "span_ms": (end - iv[0][0]) / 1e3,
                     "top": [[n, len(d), round(sum(d) / 1e3, 4)] for n, d in ranked],
                     "arg_keys": sorted(arg_keys[proc])[:40]}
    return out


def prepare_raw(env, batch, steps, seed=0):
    """Initial batch and the compiled raw runner; `lower().compile()` timed as compile_s."""
    key = _key(seed)
    compiled, compile_s = compile_raw(env, batch, steps, seed)
    state = _block(initial_batch(env, batch, key))
    return {"compiled": compiled, "state": state, "key": key, "batch": batch, "steps": steps,
            "compile_s": compile_s}


def measure_raw(prep, repeats):
    compiled, state, key = prep["compiled"], prep.pop("state"), prep["key"]
    first_s, times, total = _time_calls(compiled, state, key, max(repeats, 1))
    best = min(times)
    return {"compile_s": prep["compile_s"], "first_call_s": first_s, "steady_s": times, "best_s": best,
            "sps": prep["batch"] * prep["steps"] / best, "step_latency_ms": 1e3 * best / prep["steps"],
            "finite": bool(np.isfinite(float(total)))}


def time_raw(env, batch, steps, repeats, seed=0):
    """bench_raw_one with `lower().compile()` timed apart (compile_s) from the calls."""
    return measure_raw(prepare_raw(env, batch, steps, seed), repeats)


def prepare_inner_raw(env, batch, steps, seed=0):
    """brax's own `env.step` (no time limit, no auto-reset), compiled: what our wrapper's reset per
    step costs is 1 - raw_sps / inner_sps."""
    benv = env.brax_env
    step = jax.vmap(benv.step)

    def run(state, key):
        def body(s, k):
            s = step(s, random_actions(k, (batch, env.action_size), _RAW_ACTIONS))
            return s, s.reward
        state, rewards = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, jnp.sum(rewards)

    key = _key(seed)
    one = jax.jit(benv.reset)(key)
    state = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), one)
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(state, key).compile()
    return {"compiled": compiled, "state": state, "key": key, "batch": batch, "steps": steps,
            "compile_s": time.perf_counter() - t0}


def _steady_times(call, repeats, setup=None):
    """One warm-up `call(0)`, then the seconds of `repeats` (at least 1) blocked calls `call(i)`, i = 1..
    setup: if given, `setup(i)` runs (blocked) before each call, untimed, and the call is `call(i, setup(i))`
    (e.g. a fresh copy of a donated input)."""
    times = []
    for i in range(max(repeats, 1) + 1):
        args = (_block(setup(i)),) if setup is not None else ()
        t0 = time.perf_counter()
        _block(call(i, *args))
        if i:
            times.append(time.perf_counter() - t0)
    return times


def measure_inner_raw(prep, repeats):
    compiled, state, key = prep.pop("compiled"), prep.pop("state"), prep["key"]
    best = min(_steady_times(lambda i: compiled(state, key if i == 0 else jax.random.fold_in(key, i)), repeats))
    return {"inner_sps": prep["batch"] * prep["steps"] / best,
            "inner_step_latency_ms": 1e3 * best / prep["steps"], "inner_compile_s": prep["compile_s"]}


def train_static(flags, task, algo=None, **over):
    from mmpo_jax.config import default_static

    algo = algo or flags["algo"]
    kw = {"num_envs": int(flags["num_envs"]), "total_steps": int(float(flags["total_steps"]))}
    for k in ("steps_per_iter", "epochs", "minibatch_size", "learner_unroll"):
        if flags[k]:
            kw[k] = int(flags[k])
    kw.update(over)
    return default_static(algo, task, **kw)


def _train_row(flags, static):
    runs, iterations = int(flags["runs"]), int(flags["iterations"])
    return {"algo": static.algo, "runs": runs, "num_envs": static.num_envs, "batch": runs * static.num_envs,
            "iterations": iterations, "steps_per_iter": static.steps_per_iter,
            "rollout_length": static.rollout_length, "epochs": static.epochs,
            "minibatch_size": static.minibatch_size,
            "sequential_env_steps": static.rollout_length * iterations,
            "ls_iterations": _one_setting(flags), "repeats": int(flags["repeats"]),
            "solver_iterations": _one_setting(flags, "solver_iterations"),
            "learner_unroll": static.learner_unroll}


def prepare_train_task(flags, task):
    """Everything of one `train` task that compiles: env, raw runner, inner runner, training program.
    Returns (row so far, prepared programs or None after an error); never raises."""
    row, t0 = {}, time.perf_counter()
    try:
        static = train_static(flags, task)
        row = _train_row(flags, static)
        if task == "point_mass":
            env = envs.make(task, episode_length=static.episode_length)
        else:
            env = envs.make(task, episode_length=static.episode_length, ls_iterations=row["ls_iterations"],
                            solver_iterations=row["solver_iterations"])  # None: brax's
        row["opt"] = _opt(env)
        hps = run_hparams(static.algo, row["runs"])
        prep = {"env": env, "task": task,
                "raw": prepare_raw(env, row["batch"], row["sequential_env_steps"]),
                "train": prepare_training(static, env, hps, row["iterations"])}
        if flags["inner"] == "1" and hasattr(env, "brax_env"):
            prep["inner"] = prepare_inner_raw(env, row["batch"], row["sequential_env_steps"])
        row["train_loops"] = hlo_loops(prep["train"]["compiled"])  # which loops hold async copies
        row["raw_loops"] = hlo_loops(prep["raw"]["compiled"])
        if flags["split"] == "1":
            prep["split"] = prepare_split(static, env, hps)
        row["prepare_s"] = time.perf_counter() - t0
        return row, prep
    except Exception as err:  # recorded; the other tasks go on
        row["error"] = f"{type(err).__name__}: {err}"[:2000]
        row["prepare_s"] = time.perf_counter() - t0
        return row, None


def measure_train_task(flags, row, prep):
    """Time the prepared programs of one task into `row` (raw first, then the training loop)."""
    repeats = row["repeats"]
    try:
        t0 = time.perf_counter()
        raw = measure_raw(prep["raw"], repeats)
        print(f"  raw measured in {time.perf_counter() - t0:.1f} s; timing the training chunk", flush=True)
        row.update({"raw_sps": raw["sps"], "step_latency_ms": raw["step_latency_ms"],
                    "raw_compile_s": raw["compile_s"], "raw_first_call_s": raw["first_call_s"],
                    "raw_steady_s": raw["steady_s"], "raw_finite": raw["finite"]})
        if "inner" in prep:
            row.update(measure_inner_raw(prep["inner"], repeats))
            row["auto_reset_cost"] = 1.0 - raw["sps"] / row["inner_sps"]
        tr = measure_training(prep["train"], repeats)
        print(f"  training chunk: first call {tr['first_call_s']:.1f} s, best {tr['best_s']:.2f} s", flush=True)
        n = row["iterations"]
        row.update({"train_sps": tr["sps"], "compile_s": tr["compile_s"], "lower_s": tr["lower_s"],
                    "init_s": tr["init_s"], "train_first_call_s": tr["first_call_s"],
                    "train_steady_s": tr["steady_s"], "nan_runs": tr["nan_runs"],
                    "compiles_in_steady_calls": tr["compiles_in_steady_calls"],
                    "ratio": tr["sps"] / raw["sps"], "train_s_per_iteration": tr["best_s"] / n,
                    "env_share_est": min(1.0, raw["best_s"] / tr["best_s"])})
        steady = prep["train"].pop("steady_states", None)
        train_c = prep["train"].pop("steady_compiled", None)
        if "split" in prep:
            sp = measure_split(prep["split"], repeats, steady, (prep["raw"]["compiled"], row["sequential_env_steps"]))
            row.update({f"split_{k}": v for k, v in sp.items()})
            row["split_update_share"] = sp["update_s"] / (sp["collect_s"] + sp["update_s"])
        if flags["profile"] == "1" and train_c is not None:
            try:  # one steady training call (the train row's program) under the profiler
                row["train_profile"] = profile_call(train_c, (steady, prep["train"]["hps"]),
                                                    os.path.join(flags["out"], f"profile-{prep['task']}"))
            except Exception as err:  # the profile is extra: its failure must not lose the timings
                row["train_profile"] = {"error": f"{type(err).__name__}: {err}"[:500]}
            try:  # its peer: one raw call (same sequential steps) from the same env states
                row["raw_profile"] = profile_call(prep["raw"]["compiled"], (flat_env_states(steady), _key(2)),
                                                  os.path.join(flags["out"], f"profile-raw-{prep['task']}"))
            except Exception as err:
                row["raw_profile"] = {"error": f"{type(err).__name__}: {err}"[:500]}
        prep["raw"].pop("compiled", None)
    except Exception as err:
        row["error"] = f"{type(err).__name__}: {err}"[:2000]
    return row


def bench_train_task(flags, task):
    """One task of `train`, serially: prepare (compile) then measure."""
    row, prep = prepare_train_task(flags, task)
    return row if prep is None else measure_train_task(flags, row, prep)


_PIPELINE = {}  # the train mode's compile pool, once started: {"pool", "futures"}


def _free_memory(clear=True):
    import gc

    gc.collect()
    if clear and not _PIPELINE:  # never clear jax's caches under a compiling thread
        jax.clear_caches()


def start_train_compiles(flags):
    """Submit every train task's compile to `compile_workers` threads (started early, the compiles
    overlap whatever runs before the train mode's turn: e.g. `brax_ppo,train`)."""
    from concurrent.futures import ThreadPoolExecutor

    if not _PIPELINE:
        pool = ThreadPoolExecutor(int(flags["compile_workers"]), thread_name_prefix="bench-compile")
        _PIPELINE.update(pool=pool, futures={t: pool.submit(prepare_train_task, flags, t)
                                             for t in task_list(flags["tasks"])})
    return _PIPELINE


def background_compiles():
    return sum(f.running() for f in _PIPELINE.get("futures", {}).values())


def _print_train(task, row):
    if "error" in row:
        print(f"train {task:26s} ERROR {row['error'][:300]}", flush=True)
    else:
        print(f"train {task:26s} batch {row['batch']:6d}  raw {row['raw_sps']:12,.0f}  train "
              f"{row['train_sps']:12,.0f} steps/s  ratio {row['ratio']:.2f}  compile {row['compile_s']:.1f} s"
              f"  ({row['wall_s']:.0f} s)", flush=True)


def run_train(flags, doc, budget):
    """Serial (compile_workers=0): per task compile then time. Pipelined (compile_workers=K): K threads
    compile the tasks in order while the main thread times each one as soon as it is ready; the row
    then says how many compiles ran beside its timing (background_compiles) -- XLA compiles on the
    host, the timed programs run on the device."""
    tasks = task_list(flags["tasks"])
    workers = int(flags["compile_workers"])
    if _TURN is not None:  # a procs=K child: compile all its tasks, then time them alone on the device
        prepared = []
        for task in tasks:
            if budget.allows("train"):
                budget.begin("train", f"train {task} (compile)")
                prepared.append((task, *prepare_train_task(flags, task)))
                budget.end()
            else:
                doc.set("train", task, {"error": f"not compiled: max_seconds ({budget.elapsed():.0f} s)"})
        _TURN.compiled()
        with gpu_turn():
            for task, row, prep in prepared:
                budget.begin("train_measure", f"train {task}")
                t0 = time.perf_counter()
                if prep is not None:
                    row = measure_train_task(flags, row, prep)
                row["wall_s"] = row.get("prepare_s", 0.0) + time.perf_counter() - t0
                row["compile_note"] = _TURN.note
                budget.end()
                del prep
                doc.set("train", task, row)
                _free_memory(clear=False)
                _print_train(task, row)
        return
    if workers <= 0:
        for task in tasks:
            if not budget.allows("train"):
                print(f"max_seconds: train {task} not started ({budget.elapsed():.0f} s elapsed)", flush=True)
                doc.note(f"train {task} skipped by max_seconds at {budget.elapsed():.0f} s")
                continue
            budget.begin("train", f"train {task}")
            t0 = time.perf_counter()
            row = bench_train_task(flags, task)
            row["wall_s"] = time.perf_counter() - t0
            row["compile_workers"] = 0
            budget.end()
            doc.set("train", task, row)
            _free_memory()
            _print_train(task, row)
        return
    from concurrent.futures import FIRST_COMPLETED, wait

    pipe = start_train_compiles(flags)
    remaining = dict(pipe["futures"])
    limit = float(flags["max_seconds"])
    while remaining:  # time tasks as their compiles finish (in task order among the finished ones)
        timeout = None if not limit else max(limit - budget.elapsed(), 0.0)
        budget.current = ("wait", "train (waiting for compiles)", time.time())
        ready, _ = wait(list(remaining.values()), timeout=timeout, return_when=FIRST_COMPLETED)
        budget.current = None
        if not ready:
            for task, fut in remaining.items():
                fut.cancel()
                doc.set("train", task, {"error": f"not measured: still compiling at max_seconds ({budget.elapsed():.0f} s)"})
                print(f"max_seconds: train {task} not measured (compile unfinished)", flush=True)
            break
        for task in [t for t in tasks if t in remaining and remaining[t].done()]:
            row, prep = remaining.pop(task).result()
            if prep is not None and not budget.allows("train_measure"):
                doc.set("train", task, {**row, "error": f"compiled but not timed: max_seconds ({budget.elapsed():.0f} s)"})
                print(f"max_seconds: train {task} compiled, not timed", flush=True)
                continue
            budget.begin("train_measure", f"train {task}")
            t0 = time.perf_counter()
            row["background_compiles"] = background_compiles()
            if prep is not None:
                row = measure_train_task(flags, row, prep)
            row["background_compiles_after"] = background_compiles()
            row["compile_workers"] = workers
            row["wall_s"] = row.get("prepare_s", 0.0) + time.perf_counter() - t0
            budget.end()
            del prep
            doc.set("train", task, row)
            _free_memory(clear=False)
            _print_train(task, row)
    pipe["pool"].shutdown(wait=False, cancel_futures=True)
    _PIPELINE.clear()


# =========================================================================== brax PPO vs ours

def _device_put_replicated(x, devices, axis_name="i"):
    """What jax.device_put_replicated did (removed in jax 0.11): every leaf stacked len(devices)
    times along a new leading axis, one slice on each device (the layout `jax.pmap` takes).

    The sharding is the one jax's pmap gives its outputs, NamedSharding over a mesh whose axis is
    the pmap's axis name: brax pmaps with axis_name 'i', and an input laid out under another axis
    name makes its pmapped training epoch compile again on the second call (seen on jax 0.10).
    """
    devices = list(devices)
    mesh = jax.sharding.Mesh(np.array(devices), (axis_name,))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(axis_name))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


def ensure_device_put_replicated():
    """Install `_device_put_replicated` as jax.device_put_replicated where jax lacks it (brax 0.14's
    trainers call it). Returns True when the shim was installed."""
    try:
        getattr(jax, "device_put_replicated")
        return False
    except AttributeError:
        jax.device_put_replicated = _device_put_replicated
        return True


def brax_ppo_config(flags):
    """brax's PPO keyword arguments: its halfcheetah configuration (brax training notebook) with
    num_evals small; num_timesteps = 2 epochs of one training step each unless brax_steps is set."""
    n_envs, unroll = int(flags["ppo_envs"]), int(flags["ppo_unroll"])
    mb, bs, epochs = int(flags["ppo_minibatches"]), int(flags["ppo_batch"]), int(flags["ppo_epochs"])
    evals = max(int(flags["brax_evals"]), 1)
    per_training_step = bs * unroll * mb
    epochs_after_init = max(evals - 1, 1)
    steps = int(float(flags["brax_steps"])) or per_training_step * epochs_after_init
    return dict(num_timesteps=steps, num_evals=evals, run_evals=flags["brax_run_evals"] == "1", reward_scaling=1.0,
                episode_length=1000, normalize_observations=True, action_repeat=1, unroll_length=unroll,
                num_minibatches=mb, num_updates_per_batch=epochs, discounting=0.95, learning_rate=3e-4,
                entropy_cost=1e-3, num_envs=n_envs, batch_size=bs, seed=3)


def ours_ppo_static(flags, task):
    """This library's ppo on the data and SGD work of one brax PPO training step: brax collects
    batch_size * num_minibatches / num_envs unrolls of `unroll` steps per env (2048 envs: 8 x 20 = 160
    steps), then runs `epochs` passes of `minibatches` SGD steps of batch_size x unroll transitions.
    Ours: T = batch_size * minibatches * unroll, K = batch_size * unroll (T / minibatches), same epochs."""
    n_envs, unroll = int(flags["ppo_envs"]), int(flags["ppo_unroll"])
    mb, bs = int(flags["ppo_minibatches"]), int(flags["ppo_batch"])
    if (bs * mb) % n_envs:
        raise ValueError(f"ppo_batch * ppo_minibatches = {bs * mb} must divide into ppo_envs = {n_envs}")
    t = bs * mb * unroll
    iters = int(flags["ppo_iterations"])
    return train_static(flags, task, algo="ppo", num_envs=n_envs, steps_per_iter=t,
                        minibatch_size=t // mb, epochs=int(flags["ppo_epochs"]),
                        normalize_obs=True, scale_reward=False, total_steps=max(t * iters * 10, t))


def bench_brax_ppo(flags, task, own_solver=False):
    """brax's PPO trainer on brax's env; `own_solver`: brax's solver settings unchanged, else the
    bench's `ls_iterations` (the same physics as our side)."""
    from brax import envs as brax_envs
    from brax.training.agents.ppo import train as brax_ppo_train

    cfg = brax_ppo_config(flags)
    row = {"config": dict(cfg), "num_envs": cfg["num_envs"],
           "shim_installed": ensure_device_put_replicated()}
    ls = None if own_solver else _one_setting(flags)
    calls = []
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = brax_envs.get_environment(task, backend="mjx")
        envs._set_solver_options(env, None, ls)
        row["opt"] = _opt(env)
        t_start = time.perf_counter()

        def progress(step, metrics):
            calls.append({"t_s": time.perf_counter() - t_start, "step": int(step),
                          **{k: float(np.asarray(v)) for k, v in metrics.items() if np.asarray(v).size == 1}})

        brax_ppo_train.train(environment=env, progress_fn=progress, **cfg)
        row["wall_s"] = time.perf_counter() - t_start
    except Exception as err:
        row["error"] = f"{type(err).__name__}: {err}"[:2000]
    row["progress"] = calls
    trained = [c for c in calls if "training/sps" in c]
    if trained:
        row["sps"] = trained[-1]["training/sps"]  # the last epoch: compile is in the first
        if len(trained) > 1:  # XLA compiles inside the last epoch (0 = steady); evaluation excluded
            t_end = trained[-1]["t_s"] + t_start
            t_begin = t_end - trained[-1]["training/walltime"] + trained[-2]["training/walltime"]
            row["compiles_in_last_epoch"] = compiles_between(t_begin, t_end)
        row["sps_first_epoch"] = trained[0]["training/sps"]
        row["steady_epochs"] = len(trained) - 1
        per_epoch = cfg["num_timesteps"] / max(cfg["num_evals"] - 1, 1)
        if len(trained) > 1:
            row["compile_s"] = per_epoch / trained[0]["training/sps"] - per_epoch / row["sps"]
            row["compile_s_method"] = "first training epoch's time - last epoch's (same work)"
        else:
            row["note"] = "one training epoch: its sps includes compile (use brax_evals >= 3)"
        row["time_to_first_training_metrics_s"] = trained[0]["t_s"]
    if calls:
        row["time_to_first_eval_s"] = calls[0]["t_s"]
        evals = [c for c in calls if "eval/episode_reward" in c]
        if evals:
            row["eval_episode_reward"] = evals[-1]["eval/episode_reward"]
    return row


def bench_ours_ppo(flags, task):
    static = ours_ppo_static(flags, task)
    ls = _one_setting(flags)
    row = {"num_envs": static.num_envs, "steps_per_iter": static.steps_per_iter,
           "minibatch_size": static.minibatch_size, "epochs": static.epochs,
           "iterations": int(flags["ppo_iterations"]), "normalize_obs": static.normalize_obs,
           "scale_reward": static.scale_reward, "ls_iterations": ls}
    t_start = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = envs.make(task, ls_iterations=ls) if task != "point_mass" else envs.make(task)
        row["opt"] = _opt(env)
        tr = time_training(static, env, run_hparams("ppo", 1), int(flags["ppo_iterations"]),
                           int(flags["repeats"]))
        row.update({"sps": tr["sps"], "compile_s": tr["compile_s"], "lower_s": tr["lower_s"],
                    "init_s": tr["init_s"], "first_call_s": tr["first_call_s"], "steady_s": tr["steady_s"],
                    "nan_runs": tr["nan_runs"], "compiles_in_steady_calls": tr["compiles_in_steady_calls"],
                    "time_to_first_chunk_s": tr["init_s"] + tr["compile_s"] + tr["first_call_s"]})
    except Exception as err:
        row["error"] = f"{type(err).__name__}: {err}"[:2000]
    row["wall_s"] = time.perf_counter() - t_start
    return row


PPO_SECTIONS = {"brax": "brax_ppo", "brax_own": "brax_ppo_brax_solver", "ours": "ours_ppo_same_config"}


def run_ppo(flags, doc, budget, sides=None):
    task = flags["ppo_task"]
    sides = sides or [s for s in flags["ppo_sides"].split(",") if s]
    bad = [s for s in sides if s not in PPO_SECTIONS]
    if bad:
        raise SystemExit(f"bad ppo_sides={flags['ppo_sides']!r}; valid choices: {', '.join(PPO_SECTIONS)}")
    for side in sides:
        section = PPO_SECTIONS[side]
        if not budget.allows(section):
            print(f"max_seconds: {section} {task} not started", flush=True)
            doc.note(f"{section} {task} skipped by max_seconds at {budget.elapsed():.0f} s")
            continue
        budget.begin(section, f"{section} {task}")
        before = background_compiles()
        row = (bench_ours_ppo(flags, task) if side == "ours"
               else bench_brax_ppo(flags, task, own_solver=side == "brax_own"))
        row["background_compiles"] = [before, background_compiles()]  # train compiles running beside it
        budget.end()
        doc.set(section, task, row)
        _free_memory()
        if "error" in row:
            print(f"{section} {task} ERROR {row['error'][:300]}", flush=True)
        else:
            print(f"{section:22s} {task} {row.get('sps', float('nan')):12,.0f} env steps/s  compile "
                  f"{row.get('compile_s', float('nan')):.1f} s  wall {row.get('wall_s', float('nan')):.0f} s",
                  flush=True)


# =========================================================================== table 3.4 end to end

FULL_TOTAL_STEPS = 1_000_000


def sweep_command(flags, task, out, preset="table3.4", algo=None):
    words = [f"preset={preset}", f"env={task}", f"total_steps={int(float(flags['total_steps']))}",
             f"num_envs={int(flags['num_envs'])}", f"seeds={int(flags['seeds'])}", f"out={out}", "progress=on"]
    words += [f"algo={algo}"] if algo else []
    words += [w for w in flags["sweep_args"].split(";") if w]
    return [sys.executable, "-m", "experiments.sweep", *words]


def protocol_jobs(flags, root):
    """The sweeps of the table3_4 mode, in start order: Table 3.4's tasks (section `table3_4`, key =
    task, run dir <root>/<task>), then per other preset, task and group (section `presets`, key =
    `<preset>/<task>/<algo>`, run dir <root>/<preset>/<task>__<algo>)."""
    from experiments import presets as presets_lib

    entries = [p for p in flags["presets"].split(",") if p]
    names = [p.split("@")[0] for p in entries]
    bad = [p for p in names if p not in presets_lib.PRESETS]
    if bad or not names:
        raise SystemExit(f"bad presets={flags['presets']!r}; valid choices: {', '.join(presets_lib.PRESETS)}"
                         " (each optionally @task+task)")
    tasks = task_list(flags["tasks"])
    jobs = []
    for entry, name in zip(entries, names):
        preset = presets_lib.PRESETS[name]
        own = entry.split("@")[1].split("+") if "@" in entry else None
        valid = (*envs.NAMES, *envs.TOY_NAMES)
        unknown = [t for t in own or () if t not in valid]
        if unknown or own == [""]:
            raise SystemExit(f"bad task {unknown[0] if unknown else ''!r} in presets entry {entry!r}; "
                             f"valid tasks: {', '.join(valid)}")
        for task in own or tasks:
            if name == "table3.4":
                out = os.path.join(root, task)
                jobs.append({"section": "table3_4", "key": task, "task": task, "out": out,
                             "cmd": sweep_command(flags, task, out)})
                continue
            if task not in preset.tasks and task in envs.NAMES:
                continue  # e.g. fig4.2 has no swimmer
            for algo in dict.fromkeys(g.algo for g in preset.groups):
                out = os.path.join(root, name, f"{task}__{algo}")
                jobs.append({"section": "presets", "key": f"{name}/{task}/{algo}", "task": task, "out": out,
                             "cmd": sweep_command(flags, task, out, preset=name, algo=algo)})
    return jobs


def _sweep_timing(out, task):
    """(compile_s, run_s, env_steps, eval_s) summed over the groups' part files of one task."""
    parts = os.path.join(out, "parts")
    tot = np.zeros(4)
    for name in sorted(os.listdir(parts)):
        if name.startswith(f"{task}__") and name.endswith(".npz"):
            tot += np.asarray(files.load_npz(os.path.join(parts, name))["timing"], np.float64)
    return tot.tolist()


def run_table3_4(flags, doc, budget):
    """Sweep subprocesses, `concurrency` at a time; each gets XLA_PYTHON_CLIENT_MEM_FRACTION 0.9/N and a
    hard timeout at the budget's end. Records per-task wall times and the total."""
    import subprocess
    import tempfile

    conc = max(1, int(flags["concurrency"]))
    total_steps = int(float(flags["total_steps"]))
    # run directories (checkpoints): runs_dir (kept, and resumed by a later call) or a temporary one
    root = flags["runs_dir"] or tempfile.mkdtemp(prefix="table3_4-")
    jobs = protocol_jobs(flags, root)
    os.makedirs(root, exist_ok=True)
    logs = os.path.join(flags["out"], "table3_4-logs")
    os.makedirs(logs, exist_ok=True)
    most = max(conc, int(flags["concurrency_after"]))
    env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / most:.3f}")
    mps = None
    if flags["mps"] == "1":
        mps, msg = start_mps(root)
        doc.note(msg)
        print(f"table3_4: {msg}", flush=True)
        env.update(mps or {})
    try:
        _table3_4_loop(flags, doc, budget, jobs, conc, total_steps, root, logs, env, mps is not None)
    finally:
        if mps:
            stop_mps(mps)


def start_mps(root):
    """Start an MPS control daemon (CUDA kernels of several processes then share the GPU at once,
    instead of time-slicing) with its pipe and log folders under root, and check that a JAX client
    runs through it. A daemon of an earlier call (killed at its time limit before stop_mps) that a
    client cannot use is quit and replaced once. Returns (environment additions or None, message)."""
    import shutil
    import subprocess

    exe = shutil.which("nvidia-cuda-mps-control")
    if exe is None:
        return None, "mps: nvidia-cuda-mps-control not found; processes time-slice the GPU"
    extra = {"CUDA_MPS_PIPE_DIRECTORY": os.path.join(root, "mps-pipe"),
             "CUDA_MPS_LOG_DIRECTORY": os.path.join(root, "mps-log")}
    for d in extra.values():
        os.makedirs(d, exist_ok=True)
    env = dict(os.environ, **extra)
    how = "daemon running"
    try:
        for attempt in (1, 2):
            started = subprocess.run([exe, "-d"], env=env, capture_output=True, text=True, timeout=30)
            # rc != 0 with our pipe folder: most often the daemon of an earlier call on this (warm)
            # machine, killed at its time limit before stop_mps; the client check tells whether it serves
            reused = started.returncode != 0
            if reused and subprocess.run([exe], input="get_server_list\n", env=env, capture_output=True,
                                         text=True, timeout=30).returncode:
                return None, f"mps: daemon did not start (rc {started.returncode}: {started.stderr[-300:]})"
            failure = _mps_client_failure(env)
            if not failure:
                break
            stop_mps(extra)
            if not reused or attempt == 2:
                return None, f"mps: a JAX client failed through it ({failure}); processes time-slice the GPU"
            how = "an earlier call's daemon failed a client, so it was replaced"
    except (OSError, subprocess.TimeoutExpired) as err:
        stop_mps(extra)
        return None, f"mps: {type(err).__name__}: {err}; processes time-slice the GPU"
    if reused:
        how = "an earlier call's daemon reused"
    return extra, f"mps: {how} ({extra['CUDA_MPS_PIPE_DIRECTORY']}); sweeps share the GPU"


def _mps_client_failure(env):
    """'' when a JAX client computes through the MPS daemon of `env`, else the tail of its stderr."""
    import subprocess

    check = subprocess.run([sys.executable, "-c", "import jax.numpy as j; print(float(j.ones(2).sum()))"],
                           env=dict(env, XLA_PYTHON_CLIENT_PREALLOCATE="false"), capture_output=True,
                           text=True, timeout=120)
    ok = check.returncode == 0 and "2.0" in check.stdout
    return "" if ok else (check.stderr[-300:] or f"exit {check.returncode}")


def stop_mps(extra):
    import shutil
    import subprocess

    exe = shutil.which("nvidia-cuda-mps-control")
    if exe:
        try:
            subprocess.run([exe], input="quit\n", env=dict(os.environ, **extra), text=True,
                           capture_output=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            pass


def _resumed_lines(log_path):
    """The lines of a sweep's log that say it resumed from a checkpoint or found a group finished."""
    with open(log_path) as fh:
        return [ln for ln in fh.read().splitlines() if "resumed from checkpoint" in ln or "already finished" in ln]


def _job_row(job, proc, wall, over, conc, total_steps, log_path):
    """The results row of one finished (or stopped) sweep subprocess."""
    row = {"task": job["task"], "wall_s": wall, "total_steps": total_steps, "returncode": proc.returncode,
           "command": " ".join(job["cmd"][1:]), "concurrency": conc, "log": log_path, "run_dir": job["out"]}
    resumed = _resumed_lines(log_path)  # a resumed sweep's wall holds only the rest of the protocol
    if resumed:
        row["resumed"] = resumed
        row["note"] = "resumed from a checkpoint of an earlier call: add that call's wall time"
    if proc.returncode == 0:
        try:
            c, r, steps, e = _sweep_timing(job["out"], job["task"])
            row.update({"compile_s": c, "run_s": r, "env_steps": steps, "eval_s": e})
            row["projected_wall_s"] = wall + r * (FULL_TOTAL_STEPS / total_steps - 1.0)
            row["projected"] = total_steps != FULL_TOTAL_STEPS
        except Exception as err:
            row["error"] = f"timing unreadable: {type(err).__name__}: {err}"
    else:
        with open(log_path) as fh:
            tail = fh.read()[-600:]
        row["error"] = ("killed at max_seconds" if over else f"exit {proc.returncode}") + f": {tail}"
    return row


def _table3_4_loop(flags, doc, budget, jobs, conc, total_steps, root, logs, env, mps_on):
    import subprocess

    limit = float(flags["max_seconds"]) or float("inf")
    pending, running, done = list(jobs), {}, []
    t_start = time.perf_counter()
    t34_keys = {j["key"] for j in jobs if j["section"] == "table3_4"}
    t34_end = None
    conc_after = int(flags["concurrency_after"]) or conc
    call = _start_call(doc, flags, root) if t34_keys else None
    stopping = False
    while pending or running:
        cap = conc if t34_end is None and t34_keys else conc_after
        while pending and len(running) < cap and budget.allows("table3_4_none"):
            job = pending.pop(0)
            log_path = os.path.join(logs, job["key"].replace("/", "__") + ".log")
            os.makedirs(os.path.dirname(job["out"]) or ".", exist_ok=True)
            log = open(log_path, "w")
            proc = subprocess.Popen(job["cmd"], stdout=log, stderr=subprocess.STDOUT, env=env)
            running[job["key"]] = (job, proc, time.perf_counter(), log, log_path)
            print(f"table3_4: started {job['key']} ({len(running)} running)", flush=True)
        if pending and not budget.allows("table3_4_none") and not running:
            for job in pending:
                doc.set(job["section"], job["key"], {"error": "not started: max_seconds", "total_steps": total_steps})
            pending = []
        time.sleep(0.5)
        over = budget.elapsed() > limit + 1e-9 and limit < float("inf")
        if over and running and not stopping:
            stopping = True  # stop every sweep at once, so their shutdowns overlap
            if call is not None:  # this call's wall so far, before the shutdowns that hard_seconds may cut
                _record_call_wall(doc, call, time.perf_counter() - t_start,
                                  any(r.get("resumed") or kept for _, r, kept in done) or
                                  any(_resumed_lines(v[4]) for v in running.values()))
            for _, proc, *_ in running.values():
                if proc.poll() is None:
                    proc.terminate()
        for key in list(running):
            job, proc, t0, log, log_path = running[key]
            if proc.poll() is None and not over:
                continue
            if proc.poll() is None:  # signalled once, when the limit was reached: a second SIGTERM
                try:                  # would interrupt the sweep's own shutdown (its last checkpoint)
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            log.close()
            wall = time.perf_counter() - t0
            del running[key]
            row = _job_row(job, proc, wall, over, conc, total_steps, log_path)
            prev = doc.doc.get(job["section"], {}).get(key)
            kept = _nothing_left(row) and prev is not None and "error" not in prev
            if kept:  # finished by an earlier call: its measured row stays, not this call's ~0 s recheck
                row = prev
                print(f"table3_4: {key} was finished by an earlier call; its row is kept", flush=True)
            else:
                doc.set(job["section"], key, row)
                print(f"table3_4: {key} finished in {wall:.0f} s (rc {proc.returncode})", flush=True)
            if "error" not in row:
                done.append((job, row, kept))
            if t34_end is None and key in t34_keys and not any(k in t34_keys for k in running) and \
                    not any(j["key"] in t34_keys for j in pending):
                t34_end = time.perf_counter()  # the total is written now: a later kill cannot lose it
                _set_table3_4_total(flags, doc, done, len(t34_keys), conc, total_steps, t34_end - t_start,
                                    mps_on, root, call=call)
    wall = time.perf_counter() - t_start
    if t34_keys and t34_end is None:  # stopped before Table 3.4 ended: the partial total / projection
        _set_table3_4_total(flags, doc, done, len(t34_keys), conc, total_steps, wall, mps_on, root, call=call)
    done = [(j, r) for j, r, _ in done]
    others = [r for j, r in done if j["section"] == "presets"]
    if len(jobs) > len(t34_keys):
        doc.set("presets", "_total", {"measured_wall_s": wall, "jobs_planned": len(jobs) - len(t34_keys),
                                      "jobs_done": len(others), "concurrency": conc, "presets": flags["presets"],
                                      "resumed_jobs": [r["task"] for r in others if r.get("resumed")],
                                      "note": "wall of the whole invocation, Table 3.4's tasks included"})


def _nothing_left(row):
    """True when a sweep found every group already finished (it ran nothing this call)."""
    lines = row.get("resumed") or []
    return bool(lines) and all("already finished" in ln for ln in lines)


def _call_key(flags, root):
    """What makes two calls parts of one protocol run: the same runs_dir, widths and length."""
    return {"runs_dir": root, "num_envs": int(flags["num_envs"]), "seeds": int(flags["seeds"]),
            "total_steps": int(float(flags["total_steps"])), "tasks": flags["tasks"]}


def _start_call(doc, flags, root):
    """Append this call to table3_4's `_calls["calls"]` (wall unknown until its total is written, so a call
    killed before then breaks the chain of walls) and return its index."""
    calls = list(doc.doc.get("table3_4", {}).get("_calls", {}).get("calls", []))
    calls.append({"protocol": _call_key(flags, root), "started": _now(), "wall_s": None, "resumed": None})
    doc.set("table3_4", "_calls", {"calls": calls})
    return len(calls) - 1


def _record_call_wall(doc, index, wall, resumed):
    """Write call `index`'s wall (and whether it resumed) into table3_4's `_calls` now. Done when
    max_seconds stops the sweeps, before their shutdowns, so a hard_seconds kill during them still
    leaves the wall a later resumed call adds up (the call's total overwrites it with the whole wall)."""
    calls = [dict(c) for c in doc.doc["table3_4"]["_calls"]["calls"]]
    calls[index].update(wall_s=wall, resumed=bool(resumed))
    doc.set("table3_4", "_calls", {"calls": calls})
    return calls


def _earlier_calls(calls, index):
    """(wall_s, n) of the calls this one continues: back to and including the last fresh (not
    resumed) call of the same protocol run; None when that chain is broken (a call killed before it
    wrote its wall, another protocol in between, or no fresh start on record)."""
    wall, n = 0.0, 0
    for c in reversed(calls[:index]):
        if c.get("protocol") != calls[index]["protocol"] or c.get("wall_s") is None:
            return None
        wall, n = wall + c["wall_s"], n + 1
        if not c["resumed"]:
            return wall, n
    return None


def _set_table3_4_total(flags, doc, done, planned, conc, total_steps, wall, mps_on, root, call=None):
    """Write Table 3.4's `_total`, unless every task was finished by an earlier call whose total
    is already there (this call measured nothing new). `call`: this call's index in `_calls`; its
    wall is recorded there, and a resumed call adds the walls of the calls it continues."""
    t34 = [(r, kept) for j, r, kept in done if j["section"] == "table3_4"]
    if t34 and all(kept for _, kept in t34) and "_total" in doc.doc.get("table3_4", {}):
        return
    # a task an earlier call finished did not run in this call's wall: it counts as resumed
    rows = [dict(r, resumed=r.get("resumed") or ["finished by an earlier call"]) if kept else r for r, kept in t34]
    earlier = None
    if call is not None:
        before = doc.doc["table3_4"]["_calls"]["calls"][call].get("resumed")  # as recorded at max_seconds
        calls = _record_call_wall(doc, call, wall, before or any(r.get("resumed") for r in rows))
        earlier = _earlier_calls(calls, call) if calls[call]["resumed"] else None
    doc.set("table3_4", "_total", _table3_4_total(flags, rows, planned, conc, total_steps, wall, mps_on, root,
                                                  earlier=earlier))


def _table3_4_total(flags, done, planned, conc, total_steps, wall, mps_on, root, earlier=None):
    """Table 3.4's total: measured (all seven tasks, 1e6 steps, none resumed), measured over several
    calls (resumed, with `earlier` = (wall_s, n) of the calls before this one: their walls add up to an
    upper bound of one uninterrupted run's), or labelled a projection."""
    f = FULL_TOTAL_STEPS / total_steps
    resumed = [r["task"] for r in done if r.get("resumed")]
    complete = total_steps == FULL_TOTAL_STEPS and len(done) == planned and planned == len(envs.NAMES)
    measured = complete and not resumed
    extra = sum(r["run_s"] for r in done) * (f - 1.0) / conc
    total = {"measured_wall_s": wall, "tasks_planned": planned, "tasks_done": len(done),
             "concurrency": conc, "total_steps": total_steps, "seeds": int(flags["seeds"]),
             "num_envs": int(flags["num_envs"]), "measured": measured, "mps": mps_on, "runs_dir": root,
             "resumed_tasks": resumed}
    if resumed:
        total["note"] = ("some tasks resumed from an earlier call's checkpoints: the protocol's wall time is "
                         "this call's plus the earlier call's")
    if measured:
        total["table3_4_wall_s"] = wall
    elif complete and earlier is not None:
        total.update(table3_4_wall_s=earlier[0] + wall, measured=True, calls=earlier[1] + 1,
                     earlier_calls_wall_s=earlier[0],
                     note=(f"the sum of {earlier[1] + 1} calls' walls on one runs_dir (each later call resumed "
                           "from the checkpoints): an upper bound on one uninterrupted run's wall, since a "
                           "resume reloads its programs and redoes up to one checkpoint chunk"))
    elif resumed and earlier is None:
        # the calls before this one left no chain of walls (one was killed before it wrote its wall):
        # this call's wall is only a lower bound, and no figure is given
        total["table3_4_wall_s"] = None
        total["wall_lower_bound_s"] = wall
        total["note"] = ("some tasks resumed from an earlier call's checkpoints, but the earlier calls' walls "
                         "are not on record (a call killed before it wrote its wall, or another protocol run "
                         "in between): no total; this call's wall is a lower bound")
    elif done:
        # projection: the walls so far (earlier calls of a resumed chain included), run time scaled to
        # 1e6 steps (spread over `conc` slots), and the missing tasks at the mean projected wall of the
        # finished ones, also over `conc` slots
        missing = len([t for t in envs.NAMES if t not in {r["task"] for r in done}])
        mean_proj = float(np.mean([r["projected_wall_s"] for r in done]))
        so_far = wall + (earlier[0] if earlier else 0.0)
        total["table3_4_wall_s"] = so_far + extra + missing * mean_proj / conc
        total["projected"] = True
        total["projection"] = ("PROJECTED, not measured: measured walls + sum(run_s) x (1e6/total_steps - 1) / "
                               "concurrency + missing tasks x mean projected task wall / concurrency")
    return total


def main(argv=None):
    global _TURN, _RAW_ACTIONS
    words = list(sys.argv[1:] if argv is None else argv)
    mode, flags = parse_flags(words)
    if flags["command_buffers"] == "1":  # before the backend starts; subprocesses inherit it
        xla_flags.enable_loop_command_buffers()
    if flags["async_copies"] == "0":
        xla_flags.disable_async_copies()
    _RAW_ACTIONS = flags["raw_actions"]
    if flags["opaque_copies"] == "0":
        os.environ[device_loops.OPT_OUT] = "0"  # read when the training program is traced; children inherit it
    if flags["cholesky"] != "default":
        os.environ[envs.CHOLESKY_ENV_VAR] = flags["cholesky"]  # every envs.make here and in the children
    procs = int(flags["procs"])
    if flags["_sync"]:
        _TURN = GpuTurn(flags["_sync"], flags["_procs"], flags["_index"],
                        wait_s=0.8 * (float(flags["max_seconds"]) or 1500.0))
    elif procs > 1 or "table3_4" in mode.split(","):
        # the children need the device memory; this process only merges (and runs other modes)
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} ({jax.devices()[0].platform})",
          flush=True)
    modes = [m for m in mode.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise SystemExit(f"unknown mode {bad or mode!r}; use one of {', '.join(MODES)} (comma-joined)")
    if modes in (["raw"], ["solver"], ["cholesky"]):
        rec = Recorder(flags["out"], mode, flags)
        if mode == "raw" and procs > 1 and not flags["_sync"]:
            merge_raw_children(run_children("raw", flags, words)[0], rec)
        else:
            {"raw": run_raw, "solver": run_solver, "cholesky": run_cholesky}[mode](flags, rec)
        print(f"\nwrote {rec.json_path} and {rec.md_path}\n")
        print(rec.markdown(), flush=True)
        return
    if {"raw", "solver", "cholesky"} & set(modes):
        raise SystemExit("raw, solver and cholesky run alone (their own files)")
    for cat in (DeprecationWarning, FutureWarning):  # brax / MJX deprecations, also in compile threads
        warnings.filterwarnings("ignore", category=cat)
    install_compile_counter()
    doc = ResultsDoc(flags["out"], flags)
    doc.write()
    budget = Budget(flags["max_seconds"], flags["hard_seconds"], doc)
    if "train" in modes and int(flags["compile_workers"]) > 0 and flags["early_compiles"] == "1":
        start_train_compiles(flags)  # before the other modes: their run overlaps these compiles
    for m in modes:
        if m == "train" and procs > 1 and not flags["_sync"]:
            merge_train_children(run_children("train", flags, words)[0], doc)
        elif m == "train":
            run_train(flags, doc, budget)
        elif m == "brax_ppo":
            run_ppo(flags, doc, budget)
        elif m == "ours_ppo":
            run_ppo(flags, doc, budget, sides=["ours"])
        elif m == "table3_4":
            run_table3_4(flags, doc, budget)
    doc.note(f"finished at {budget.elapsed():.0f} s")
    if _PIPELINE:  # train was not among the modes run to the end: drop unstarted compiles
        _PIPELINE["pool"].shutdown(wait=False, cancel_futures=True)
    stragglers = [t for t in threading.enumerate() if t.name.startswith("bench-compile") and t.is_alive()]
    print(f"\nwrote {doc.json_path}, {doc.md_path} and {doc.latest_path} ({budget.elapsed():.0f} s)\n")
    print(throughput_markdown(doc.doc), flush=True)
    if stragglers and argv is None:  # compiles nobody will time: do not wait for them at exit
        sys.stderr.flush()
        os._exit(0)


def cli():
    """`python -m experiments.bench`: bad input (a SystemExit carrying a message) exits with status 2."""
    from experiments.cli import run

    run(main)


if __name__ == "__main__":
    cli()
