"""Raw stepping: env steps/s of a jitted `lax.scan` of `env.step_batch` (the `resets` flag: lazy,
as training on one device, or always, vmap(env.step)) with random actions.

Per task, solver setting and batch size, the runner is lowered and compiled from abstract shapes
(`lower().compile()` timed as compile_s), then one first call and `repeats` steady calls run from
one batch of reset states, each ended by `block_until_ready`. Reported: env steps/s = batch * steps
/ best steady time, and per-step latency = that time / steps. The actions are drawn inside the scan
(`raw_actions`), so the program holds the env step and little else.
"""

from __future__ import annotations

import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench import procs
from experiments.bench.common import block, env_opt, error_text, make_env, random_actions, raw_key
from experiments.bench.flags import cholesky_choice, settings, task_list


def make_raw_runner(env, batch, steps, actions="uniform", donate=True, resets="lazy"):
    """jit((state [batch], key) -> (state, reward sum)): `steps` batch steps (`env.step_batch` with
    `resets`, envs.RESETS: "lazy" as training steps on one device, "always" vmap(env.step)) with
    random actions of kind `actions`. donate: the input state's buffers are reused (callers thread
    the state)."""
    def step(state, action):
        return env.step_batch(state, action, resets)

    def body(state, key):
        state, res = step(state, random_actions(key, (batch, env.action_size), actions))
        return state, res.reward

    def run(state, key):
        state, rewards = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, jnp.sum(rewards)

    return jax.jit(run, donate_argnums=0 if donate else ())


_RESET_CACHE = {}


def initial_batch(env, batch, key):
    """`batch` copies of one jitted reset, each with its own PRNG key. One reset executable per task
    serves every batch size; the envs diverge under their own random actions and fresh-key
    auto-resets, which is all a throughput measurement needs."""
    if id(env) not in _RESET_CACHE:
        _RESET_CACHE[id(env)] = (env, jax.jit(env.reset))
    state = _RESET_CACHE[id(env)][1](key)
    state = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), state)
    return state.replace(key=jax.random.split(key, batch))


def compile_raw(env, batch, steps, seed, actions="uniform", resets="lazy"):
    """(compiled raw runner, seconds of `lower().compile()`), from abstract shapes (no device work)."""
    run = make_raw_runner(env, batch, steps, actions, resets=resets)
    state = jax.eval_shape(lambda k: initial_batch(env, batch, k), raw_key(seed))
    t0 = time.perf_counter()
    compiled = run.lower(state, jax.ShapeDtypeStruct((2,), jnp.uint32)).compile()
    return compiled, time.perf_counter() - t0


def time_calls(run, state, key, repeats):
    """One first call, then `repeats` steady calls of run(state, key_i), each blocked on:
    (first_s, [steady seconds], final reward sum)."""
    t0 = time.perf_counter()
    state, total = block(run(state, jax.random.fold_in(key, 0)))
    first_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state, total = block(run(state, jax.random.fold_in(key, i + 1)))
        times.append(time.perf_counter() - t0)
    return first_s, times, total


def raw_rates(batch, steps, first_s, times):
    """The rates of one raw measurement: steps/s = batch * steps / best, latency = best / steps (ms),
    and compile_s_est = first call - best (the compile a first call held)."""
    best = min(times) if times else first_s
    return {"first_call_s": first_s, "steady_s": list(times), "best_s": best,
            "compile_s_est": max(first_s - best, 0.0), "steps_per_s": batch * steps / best,
            "step_latency_ms": 1e3 * best / steps}


def bench_raw_one(env, batch, steps, repeats, seed, compiled=None, actions="uniform", resets="lazy"):
    """One (env, batch): reset, first call, steady calls; `compiled` (from compile_raw) keeps the
    compile out of the first call. `device_window`: the wall-clock [start, end] of its device use."""
    key = raw_key(seed)
    run = compiled if compiled is not None else make_raw_runner(env, batch, steps, actions, resets=resets)
    window = [time.time()]
    t0 = time.perf_counter()
    state = block(initial_batch(env, batch, key))
    reset_s = time.perf_counter() - t0
    first_s, times, total = time_calls(run, state, key, repeats)
    window.append(time.time())
    return {"device_window": window, "reset_s": reset_s, **raw_rates(batch, steps, first_s, times),
            "finite": bool(np.isfinite(float(total)))}


def prepare_raw(env, batch, steps, seed=0, actions="uniform", resets="lazy"):
    """The compiled raw runner and its initial batch (the train mode's raw peer)."""
    key = raw_key(seed)
    compiled, compile_s = compile_raw(env, batch, steps, seed, actions, resets)
    return {"compiled": compiled, "state": block(initial_batch(env, batch, key)), "key": key,
            "batch": batch, "steps": steps, "compile_s": compile_s}


def measure_raw(prep, repeats):
    first_s, times, total = time_calls(prep["compiled"], prep.pop("state"), prep["key"], max(repeats, 1))
    rates = raw_rates(prep["batch"], prep["steps"], first_s, times)
    return {"compile_s": prep["compile_s"], "first_call_s": first_s, "steady_s": times, "best_s": rates["best_s"],
            "sps": rates["steps_per_s"], "step_latency_ms": rates["step_latency_ms"],
            "finite": bool(np.isfinite(float(total)))}


def setting_label(row):
    """'ls=8', 'it=2 ls=8', '... -contact': a row's solver setting as the tables print it."""
    ls = row["ls_iterations"] if row["ls_iterations"] is not None else "brax"
    it = row["solver_iterations"] if row["solver_iterations"] is not None else "brax"
    text = f"it={it} ls={ls}" if it != "default" else f"ls={ls}"
    off = row.get("disable", "none")
    return text if off == "none" else f"{text} -{off}"


def raw_table(rows):
    lines = ["| task | solver | batch | steps/s | ms/step | compile s | first call s |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for r in sorted(rows, key=lambda r: (r["task"], setting_label(r), r["batch"])):
        if "error" in r:
            lines.append(f"| {r['task']} | {setting_label(r)} | {r['batch']} | error: {r['error'][:60]} | | | |")
            continue
        lines.append(f"| {r['task']} | {setting_label(r)} | {r['batch']} | {r['steps_per_s']:,.0f} | "
                     f"{r['step_latency_ms']:.2f} | {r['compile_s_est']:.1f} | {r['first_call_s']:.1f} |")
    return "\n".join(lines)


def raw_plan(flags):
    """[(task, (solver_iterations, ls_iterations, disable), batch)] in measuring order."""
    tasks = task_list(flags["tasks"])
    batches = [int(b) for b in flags["batches"].split(",") if b]
    combos = list(itertools.product(settings(flags["solver_iterations"], "solver_iterations"),
                                    settings(flags["ls_iterations"]),
                                    [d for d in flags["disable"].split(",") if d]))
    if flags["order"] == "task_outer":
        return [(t, s, b) for t in tasks for s in combos for b in batches]
    return [(t, s, b) for b in batches for t in tasks for s in combos]


def run_raw(flags, rec):
    """Measure every (task, setting, batch) of raw_plan into `rec`; in a procs=K child, compile them
    all first, then time alone on the device."""
    plan = raw_plan(flags)
    steps, repeats, seed = int(flags["steps"]), int(flags["repeats"]), int(flags["seed"])
    start, limit, actions, resets = time.time(), float(flags["max_seconds"]), flags["raw_actions"], flags["resets"]
    cache, compiled = {}, {}

    def env_of(task, it, ls, off):
        if (task, it, ls, off) not in cache:
            try:
                cache[(task, it, ls, off)] = make_env(task, ls, it, off, cholesky_choice(flags))
            except Exception as err:  # recorded in each of its rows (a bad disable name exits)
                cache[(task, it, ls, off)] = err
        return cache[(task, it, ls, off)]

    turn = procs.current_turn()
    if turn is not None:
        for task, (it, ls, off), batch in plan:
            env = env_of(task, it, ls, off)
            if limit and time.time() - start > limit:
                break
            if not isinstance(env, Exception):
                try:
                    compiled[(task, it, ls, off, batch)] = compile_raw(env, batch, steps, seed, actions, resets)
                except Exception as err:
                    compiled[(task, it, ls, off, batch)] = err
        turn.compiled()
    with procs.device_turn():
        for task, (it, ls, off), batch in plan:
            if limit and time.time() - start > limit:
                print(f"max_seconds reached; skipping {task} batch {batch}", flush=True)
                continue
            row = {"task": task, "batch": batch, "steps": steps, "repeats": repeats,
                   "ls_iterations": ls, "solver_iterations": it, "disable": off, "resets": resets}
            try:
                env = env_of(task, it, ls, off)
                pre = compiled.get((task, it, ls, off, batch))
                for err in (env, pre):
                    if isinstance(err, Exception):
                        raise err
                row.update(bench_raw_one(env, batch, steps, repeats, seed, pre[0] if pre else None, actions,
                                         resets))
                if pre:
                    row["compile_s_est"] = row["compile_s"] = pre[1]
                    row["compile_note"] = turn.note
                if hasattr(env, "sys"):
                    row["opt"] = env_opt(env)
            except Exception as err:  # one failing size must not lose the others
                row["error"] = error_text(err)
            rec.add(row)
            if "error" in row:
                print(f"{task:26s} {setting_label(row):10s} batch {batch:6d}  ERROR {row['error'][:200]}", flush=True)
            else:
                print(f"{task:26s} {setting_label(row):10s} batch {batch:6d}  {row['steps_per_s']:12,.0f} steps/s"
                      f"  {row['step_latency_ms']:8.2f} ms/step  compile {row['compile_s_est']:6.1f} s", flush=True)
