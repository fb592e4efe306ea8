"""Throughput benchmarks of the environments (first version: raw env stepping).

Usage (key=value flags after a mode word):

    python -m experiments.bench raw tasks=halfcheetah,hopper batches=1,64,256,1024,4096 steps=100
    python -m experiments.bench raw tasks=all batches=1,4096 steps=50 repeats=2 out=$OUT
    python -m experiments.bench raw tasks=hopper batches=1024 ls_iterations=8,default
    python -m experiments.bench solver tasks=hopper,halfcheetah ls_iterations=8 batch=8 steps=150

Modes
- `raw`: per task, solver setting and batch size, a jitted `lax.scan` of `vmap(env.step)` over
  `steps` steps with uniform random actions (drawn inside the scan). The first call (compile +
  one run) is timed apart from `repeats` steady-state calls, each ended by `block_until_ready`.
  Reports env steps/s = batch * steps / best steady time, and per-step latency = that time / steps.
- `solver`: trajectory agreement of a solver setting with brax's default (max |dq| over a rollout of
  the same random actions) and CPU/GPU step latency of both: the check behind using
  `ls_iterations=8`.

Flags
- tasks: comma list of envs.NAMES / TOY_NAMES, or `all` (the seven thesis tasks).
- batches: comma list of batch sizes. With order=batch_outer (default) the loop is batch-outer
  (every task gets the first batch size before any task gets the second), so put the sizes that
  matter most first; order=task_outer loops tasks outermost.
- steps (default 100), repeats (default 3), seed (0).
- ls_iterations, solver_iterations: comma lists; `default` = brax's unchanged setting (e.g.
  `ls_iterations=default,8`). Every combination is measured.
- out: output directory (default benchmarks/); files `<card>-<date>[-tag].json` and `.md`, where
  card is `jax.devices()[0].device_kind` sanitised ("cpu" on CPU). tag: optional file suffix.
- max_seconds: skip remaining measurements once this wall time is exceeded (0 = no limit).

Results are rewritten after every measurement, so a run killed by a time limit keeps what it did.
"""

from __future__ import annotations

import datetime
import itertools
import json
import os
import platform
import re
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from mmpo_jax import envs

DEFAULTS = {
    "tasks": "halfcheetah,hopper",
    "batches": "1,64,256,1024,4096,16384",
    "steps": "100",
    "repeats": "3",
    "seed": "0",
    "ls_iterations": "default",
    "solver_iterations": "default",
    "out": "benchmarks",
    "tag": "",
    "order": "batch_outer",
    "max_seconds": "0",
    "batch": "8",
}


def parse_flags(argv):
    """['raw', 'k=v', ...] -> (mode, dict of str); unknown keys are an error."""
    if not argv or "=" in argv[0]:
        raise SystemExit(__doc__)
    mode, flags = argv[0], dict(DEFAULTS)
    for word in argv[1:]:
        key, sep, value = word.partition("=")
        if not sep or key not in DEFAULTS:
            raise SystemExit(f"bad flag {word!r}; known: {sorted(DEFAULTS)}")
        flags[key] = value
    return mode, flags


def _ints_or_default(text):
    return [None if v == "default" else int(v) for v in text.split(",") if v]


def task_list(text):
    return list(envs.NAMES) if text == "all" else [t for t in text.split(",") if t]


def card_name():
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return "cpu"
    return re.sub(r"[^A-Za-z0-9]+", "-", dev.device_kind).strip("-").lower()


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
    }


def make_env(task, ls_iterations=None, solver_iterations=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return envs.make(task, ls_iterations=ls_iterations, solver_iterations=solver_iterations)


def make_raw_runner(env, batch, steps):
    """jit((state, key) -> (state, reward sum)): scan `steps` vmapped steps with random actions."""
    step = jax.vmap(env.step)

    def body(state, key):
        a = jax.random.uniform(key, (batch, env.action_size), minval=-1.0, maxval=1.0)
        state, res = step(state, a)
        return state, res.reward

    def run(state, key):
        state, rewards = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, jnp.sum(rewards)

    return jax.jit(run, donate_argnums=0)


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


def bench_raw_one(env, batch, steps, repeats, seed):
    """Time compile+first run and steady-state runs of one (env, batch)."""
    key = _key(seed)
    run = make_raw_runner(env, batch, steps)
    t0 = time.perf_counter()
    state = _block(initial_batch(env, batch, key))
    reset_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, total = _block(run(state, jax.random.fold_in(key, 0)))
    first_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state, total = _block(run(state, jax.random.fold_in(key, i + 1)))
        times.append(time.perf_counter() - t0)
    best = min(times) if times else first_s
    return {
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
        return head + solver_table(self.doc["results"]) + "\n"


def _setting(row):
    ls = row["ls_iterations"] if row["ls_iterations"] is not None else "default"
    it = row["solver_iterations"] if row["solver_iterations"] is not None else "default"
    return f"it={it} ls={ls}" if it != "default" else f"ls={ls}"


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
    settings = list(itertools.product(_ints_or_default(flags["solver_iterations"]),
                                      _ints_or_default(flags["ls_iterations"])))
    steps, repeats, seed = int(flags["steps"]), int(flags["repeats"]), int(flags["seed"])
    if flags["order"] == "task_outer":
        plan = [(t, s, b) for t in tasks for s in settings for b in batches]
    else:
        plan = [(t, s, b) for b in batches for t in tasks for s in settings]
    start, limit = time.time(), float(flags["max_seconds"])
    cache = {}
    for task, (it, ls), batch in plan:
        if limit and time.time() - start > limit:
            print(f"max_seconds reached; skipping {task} batch {batch}", flush=True)
            continue
        row = {"task": task, "batch": batch, "steps": steps, "repeats": repeats,
               "ls_iterations": ls, "solver_iterations": it}
        try:
            if (task, it, ls) not in cache:
                cache[(task, it, ls)] = make_env(task, ls, it)
            env = cache[(task, it, ls)]
            row.update(bench_raw_one(env, batch, steps, repeats, seed))
            if hasattr(env, "sys"):
                row["opt"] = {"iterations": int(env.sys.opt.iterations),
                              "ls_iterations": int(env.sys.opt.ls_iterations)}
        except Exception as err:  # keep going: one failing size must not lose the others
            row["error"] = f"{type(err).__name__}: {err}"
        rec.add(row)
        if "error" in row:
            print(f"{task:26s} {_setting(row):10s} batch {batch:6d}  ERROR {row['error'][:200]}", flush=True)
        else:
            print(f"{task:26s} {_setting(row):10s} batch {batch:6d}  {row['steps_per_s']:12,.0f} steps/s"
                  f"  {row['step_latency_ms']:8.2f} ms/step  compile {row['compile_s_est']:6.1f} s",
                  flush=True)


def _rollout_q(env, batch, steps, seed):
    """jit rollout of fixed random actions -> (q trajectory [T, B, nq], runner)."""
    rng = np.random.default_rng(seed)
    actions = jnp.asarray(rng.uniform(-1, 1, (steps, batch, env.action_size)), jnp.float32)
    keys = jax.random.split(_key(seed), batch)

    @jax.jit
    def run(keys, actions):
        state = jax.vmap(env.reset)(keys)

        def body(s, a):
            s, _ = jax.vmap(env.step)(s, a)
            return s, s.inner.pipeline_state.q

        return jax.lax.scan(body, state, actions)[1]

    return run, keys, actions


def run_solver(flags, rec):
    """Compare solver settings with brax's default on the same actions and initial states."""
    tasks = task_list(flags["tasks"])
    batch, steps, seed = int(flags["batch"]), int(flags["steps"]), int(flags["seed"])
    repeats = int(flags["repeats"])
    variants = [s for s in itertools.product(_ints_or_default(flags["solver_iterations"]),
                                             _ints_or_default(flags["ls_iterations"]))
                if s != (None, None)]
    for task in tasks:
        base = None
        for it, ls in [(None, None)] + variants:
            env = make_env(task, ls, it)
            # episode limit 1000 > steps: no auto-reset inside the comparison window
            run, keys, actions = _rollout_q(env, batch, steps, seed)
            t0 = time.perf_counter()
            q = np.asarray(_block(run(keys, actions)))
            first = time.perf_counter() - t0
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                _block(run(keys, actions))
                times.append(time.perf_counter() - t0)
            row = {"task": task, "ls_iterations": ls, "solver_iterations": it, "batch": batch,
                   "steps": steps, "first_call_s": first, "best_s": min(times),
                   "step_latency_ms": 1e3 * min(times) / steps,
                   "opt": {"iterations": int(env.sys.opt.iterations),
                           "ls_iterations": int(env.sys.opt.ls_iterations)}}
            if base is None:
                base = q
                row["max_abs_dq"] = 0.0
            else:
                dq = np.abs(q - base)
                row["max_abs_dq"] = float(dq.max())
                row["bit_identical"] = bool(np.array_equal(q, base))
                row["first_step_diverging"] = int(np.argmax(dq.reshape(steps, -1).max(1) > 1e-6)) \
                    if dq.max() > 1e-6 else None
            rec.add(row)
            print(f"{task:26s} {_setting(row):14s} {row['step_latency_ms']:8.3f} ms/step  "
                  f"max|dq| {row['max_abs_dq']:.3g}", flush=True)


def solver_table(rows):
    lines = ["| task | solver (opt) | ms/step | max abs dq vs default | bit-identical |",
             "|---|---|---:|---:|---|"]
    for r in rows:
        o = r["opt"]
        lines.append(f"| {r['task']} | it={o['iterations']} ls={o['ls_iterations']} | "
                     f"{r['step_latency_ms']:.3f} | {r['max_abs_dq']:.3g} | {r.get('bit_identical', '(baseline)')} |")
    return "\n".join(lines)


def main(argv=None):
    mode, flags = parse_flags(sys.argv[1:] if argv is None else argv)
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} ({jax.devices()[0].platform})",
          flush=True)
    rec = Recorder(flags["out"], mode, flags)
    if mode == "raw":
        run_raw(flags, rec)
    elif mode == "solver":
        run_solver(flags, rec)
    else:
        raise SystemExit(f"unknown mode {mode!r}; use raw or solver")
    print(f"\nwrote {rec.json_path} and {rec.md_path}\n")
    print(rec.markdown(), flush=True)


if __name__ == "__main__":
    main()
