"""`warp` mode: MJX on MuJoCo Warp (`impl="warp"`) against MJX's JAX implementation (`impl="jax"`,
what `envs.make` builds): step latency at the presets' batches and trajectory agreement.

Per task and batch, three jitted, vmapped step loops of `steps` control steps, each compiled from
its inputs (`lower().compile()`, compile_s) and then called once (first_call_s) and `repeats` times
(the best is the steady figure: ms per control step of the batch and env steps/s):

- jax / env: the library's env step as the raw mode times it (`raw.compile_raw`, `raw.bench_raw_one`:
  reward, observation, time limit and auto-reset included; random actions drawn in the loop).
- jax / physics: `mjx.step` on the env's own model (`env.sys`), traced under the env's Cholesky
  routing: ctrl = action, then the task's n_frames physics steps (`warp_sim.physics_runner`).
- warp / physics: the same loop on MJX's Warp implementation, built from the env's MjModel with the
  env's MJX options carried over (`warp_sim.warp_mjmodel`).

The two physics loops start from the same library reset states and take the same fixed actions
(`solver.fixed_actions`); the Warp row records max |d qpos| and max |d qvel| over the window against
the JAX loop (`solver.agreement`, whose first step with |dq| > 1e-6 it keeps too). The JAX physics
row holds the yardstick: the same loop with every action moved by `perturb`, i.e. how far a
rounding-sized change carries in that task (the cholesky and integrator modes' yardstick row). The
verdict (`verdict`): "agrees" within AGREE_ATOL, SPREAD past it but within the yardstick, "differs"
beyond both.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import importlib.util
import time

import numpy as np

from experiments.bench import raw, solver, warp_sim
from experiments.bench.common import env_opt, error_text, make_env, raw_key
from experiments.bench.flags import cholesky_choice, settings, task_list
from mmpo_jax import envs

REQUIRED = {"warp": "warp-lang==1.20.1", "mujoco_warp": "mujoco-warp==4.2.0"}
"""Module -> the pip requirement that provides it (also pyproject's `warp` extra)."""

INSTALL = "pip install " + " ".join(REQUIRED.values())

AGREE_ATOL = 1e-4
"""Max |d qpos| and max |d qvel| over the window at which the Warp trajectory agrees with the JAX one:
the tolerance of the library's solver-setting checks (tests/test_envs.py, ls_iterations=8 against
brax's 50; tests/test_small_linalg.py, the two Cholesky routes)."""


def missing_packages(find=importlib.util.find_spec):
    """The pip requirements (REQUIRED) whose module `find` cannot locate, in REQUIRED's order."""
    return [req for module, req in REQUIRED.items() if find(module) is None]


def require_warp(find=importlib.util.find_spec):
    """SystemExit naming the missing packages and the install command, if any is missing."""
    missing = missing_packages(find)
    if missing:
        raise SystemExit(f"the warp mode needs {', '.join(missing)}, not installed; "
                         f"install with: {INSTALL} (or pip install -e '.[warp]')")


def package_versions():
    """{distribution: version or None} of mujoco, mujoco-mjx and REQUIRED's distributions."""
    out = {}
    for dist in ("mujoco", "mujoco-mjx", *(r.split("==")[0] for r in REQUIRED.values())):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _positive_ints(flags, key):
    vals = [v for v in flags[key].split(",") if v]
    if not vals or not all(v.isdigit() and int(v) >= 1 for v in vals):
        raise SystemExit(f"bad {key}={flags[key]!r}; comma list of integers >= 1")
    return [int(v) for v in vals]


def _one(flags, key):
    vals = settings(flags[key], key)
    if len(vals) != 1:
        raise SystemExit(f"the warp mode takes one {key} value; got {flags[key]!r}")
    return vals[0]


def warp_plan(flags):
    """Checked flags -> {"cells": [(task, batch)] tasks outermost, steps, repeats, seed, perturb,
    ls_iterations, solver_iterations}. A toy or unknown task, a bad size or a second solver value is
    a SystemExit naming the valid choices."""
    tasks = task_list(flags["tasks"])
    bad = [t for t in tasks if t not in envs.NAMES]
    if bad or not tasks:
        raise SystemExit(f"the warp mode compares MJX tasks; {bad or flags['tasks']!r} not in envs.NAMES={envs.NAMES}")
    batches = _positive_ints(flags, "batches")
    (steps,), (repeats,) = _positive_ints(flags, "steps"), _positive_ints(flags, "repeats")
    try:
        perturb = float(flags["perturb"])
    except ValueError:
        raise SystemExit(f"bad perturb={flags['perturb']!r}; a number") from None
    if not flags["seed"].isdigit():
        raise SystemExit(f"bad seed={flags['seed']!r}; an integer >= 0")
    return {"cells": [(t, b) for t in tasks for b in batches], "steps": steps, "repeats": repeats,
            "seed": int(flags["seed"]), "perturb": perturb, "ls_iterations": _one(flags, "ls_iterations"),
            "solver_iterations": _one(flags, "solver_iterations")}


def check(flags):
    """Everything that can refuse the run before anything is written: the flags, then the packages."""
    warp_plan(flags)
    require_warp()


# --------------------------------------------------------------------------- agreement

def compare(traj, ref):
    """traj, ref: (qpos [T, B, nq], qvel [T, B, nv]). -> max_abs_dqpos, max_abs_dqvel, bit_identical
    and first_step_diverging (the first step either differs by > 1e-6, None if neither), from
    `solver.agreement` on each (with zero returns: the physics loops have no reward)."""
    zeros = np.zeros(ref[0].shape[1])
    pos, vel = (solver.agreement(a, zeros, (b, zeros)) for a, b in zip(traj, ref))
    firsts = [s for s in (pos["first_step_diverging"], vel["first_step_diverging"]) if s is not None]
    return {"max_abs_dqpos": pos["max_abs_dq"], "max_abs_dqvel": vel["max_abs_dq"],
            "bit_identical": pos["bit_identical"] and vel["bit_identical"],
            "first_step_diverging": min(firsts) if firsts else None}


SPREAD = "within jax's +perturb spread"
"""The verdict of a trajectory past AGREE_ATOL that stays within the yardstick's (every action moved by
`perturb` on the JAX side): a rounding-sized change carries as far in that task."""


def verdict(row, yard=None, atol=AGREE_ATOL):
    """'agrees' when both max |d qpos| and max |d qvel| are <= atol; else SPREAD when `yard` (the
    yardstick's (dqpos, dqvel)) is given and neither exceeds its own; else 'differs'. None for a row
    without a comparison."""
    pos, vel = row.get("max_abs_dqpos"), row.get("max_abs_dqvel")
    if pos is None or vel is None:
        return None
    if max(pos, vel) <= atol:
        return "agrees"
    return SPREAD if yard is not None and pos <= yard[0] and vel <= yard[1] else "differs"


def yardstick(row):
    """(dqpos, dqvel) of a jax physics row's perturbed run, None for a row without it."""
    if row is None or "yard_dqpos" not in row:
        return None
    return row["yard_dqpos"], row["yard_dqvel"]


# --------------------------------------------------------------------------- tables

def _key(r):
    return r["task"], r["batch"]


def speedups(rows):
    """{(task, batch, impl, loop): jax env-step time / this row's time} (> 1: faster than the library's env
    step) for every error-free row whose cell has an error-free jax/env row."""
    base = {_key(r): r["best_s"] for r in rows if (r["impl"], r["loop"]) == ("jax", "env") and "error" not in r}
    return {(*_key(r), r["impl"], r["loop"]): base[_key(r)] / r["best_s"]
            for r in rows if "error" not in r and _key(r) in base}


def _line(cells):
    return "| " + " | ".join(str(c) for c in cells) + " |"


def latency_lines(rows):
    """Markdown lines: one per row, its steady ms/step, env steps/s, speed against the cell's jax env
    step, compile and first-call seconds (or its error)."""
    fast = speedups(rows)
    lines = ["| task | batch | impl | loop | ms/step | env steps/s | speed vs jax env step | compile s "
             "| first call s |", "|---|---:|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        head = [r["task"], r["batch"], r["impl"], r["loop"]]
        if "error" in r:
            lines.append(_line(head + [f"error: {r['error'][:80]}", "", "", "", ""]))
            continue
        ratio = fast.get((*_key(r), r["impl"], r["loop"]))
        lines.append(_line(head + [f"{r['step_latency_ms']:.3f}", f"{r['steps_per_s']:,.0f}",
                                   "" if ratio is None else f"{ratio:.3f}", f"{r['compile_s']:.1f}",
                                   f"{r['first_call_s']:.1f}"]))
    return lines


def agreement_lines(rows, atol=AGREE_ATOL):
    """Markdown lines: one per warp row, its max |d qpos| and |d qvel| against the jax physics loop,
    the first step past 1e-6, the jax yardstick under `perturb`, the verdict and Warp's overflow bits."""
    yard = {_key(r): r for r in rows if (r["impl"], r["loop"]) == ("jax", "physics") and "error" not in r}
    lines = [f"| task | batch | steps | max abs dqpos | max abs dqvel | first step with dq > 1e-6 | "
             f"jax under +perturb: dqpos / dqvel | verdict (atol {atol:g}) | warp overflow |",
             "|---|---:|---:|---:|---:|---:|---|---|---|"]
    for r in (r for r in rows if r["impl"] == "warp"):
        y = yard.get(_key(r))
        ys = "" if y is None else f"{y['yard_dqpos']:.3g} / {y['yard_dqvel']:.3g} (+{y['perturb']:g})"
        y = yardstick(y)
        head = [r["task"], r["batch"], r["steps"]]
        if r.get("max_abs_dqpos") is None:
            lines.append(_line(head + ["", "", "", ys, "no comparison", ""]))
            continue
        first = r.get("first_step_diverging")
        lines.append(_line(head + [f"{r['max_abs_dqpos']:.3g}", f"{r['max_abs_dqvel']:.3g}",
                                   "" if first is None else first, ys, verdict(r, y, atol),
                                   ", ".join(r.get("overflow", [])) or "none"]))
    return lines


def warp_table(rows):
    """The markdown of a warp run: step latency per (task, batch, impl, loop), then agreement."""
    return "\n".join(["## Step latency (one control step of the whole batch)", "", *latency_lines(rows), "",
                      "## Trajectory agreement: warp against jax, physics loops, same states and actions",
                      "", *agreement_lines(rows)])


# --------------------------------------------------------------------------- measuring

def _timed(row, batch, steps, compile_s, first_s, times):
    row.update(raw.raw_rates(batch, steps, first_s, times), compile_s=compile_s)
    return row


def jax_env_row(env, batch, plan, flags):
    """The library's env step, timed as the raw mode does."""
    steps, repeats, seed, acts = plan["steps"], plan["repeats"], plan["seed"], flags["raw_actions"]
    compiled, compile_s = raw.compile_raw(env, batch, steps, seed, acts)
    row = raw.bench_raw_one(env, batch, steps, repeats, seed, compiled, acts)
    return dict(row, compile_s=compile_s, opt=env_opt(env))


def jax_physics_row(env, batch, plan, qs, actions, moved):
    """The JAX physics loop, its reference trajectory and the yardstick: (row, (qpos, qvel))."""
    data = warp_sim.initial_data(warp_sim.jax_template(env), *qs)
    compiled, compile_s = warp_sim.compile_physics(
        warp_sim.physics_runner(env.sys, warp_sim.n_frames(env)), data, actions, env._linalg())
    first_s, times, out = warp_sim.time_physics(compiled, data, actions, plan["repeats"])
    ref = warp_sim.trajectory(out)
    yard = compare(warp_sim.trajectory(compiled(data, moved)), ref)
    row = _timed({"opt": env_opt(env), "perturb": plan["perturb"]}, batch, plan["steps"], compile_s, first_s, times)
    return dict(row, yard_dqpos=yard["max_abs_dqpos"], yard_dqvel=yard["max_abs_dqvel"]), ref


def warp_physics_row(env, batch, plan, qs, actions, ref, yard=None):
    """The Warp physics loop from the same states and actions, compared with `ref` (None: no
    comparison); `yard`: the JAX yardstick's (dqpos, dqvel) for the verdict."""
    mj, changed, skipped = warp_sim.warp_mjmodel(env)
    model, template, sizes = warp_sim.warp_model_and_template(mj, batch)
    data = warp_sim.initial_data(template, *qs)
    compiled, compile_s = warp_sim.compile_physics(
        warp_sim.physics_runner(model, warp_sim.n_frames(env)), data, actions, contextlib.nullcontext())
    first_s, times, out = warp_sim.time_physics(compiled, data, actions, plan["repeats"])
    row = _timed({"carried_options": changed, "options_not_carried": skipped,
                  "cholesky_not_carried": getattr(env, "cholesky", None), **sizes},
                 batch, plan["steps"], compile_s, first_s, times)
    row["opt"] = warp_sim.mj_opt(mj)
    row["overflow"] = warp_sim.overflow_names(warp_sim.overflow_bits(out[0]))
    if ref is not None:
        row.update(compare(warp_sim.trajectory(out), ref))
        row["verdict"] = verdict(row, yard)
    return row


def _inputs(env, batch, plan):
    """(reset (qpos, qvel), actions [T, B, A], actions moved by perturb) of one cell."""
    steps, seed = plan["steps"], plan["seed"]
    return (warp_sim.reset_qs(env, batch, raw_key(seed)), solver.fixed_actions(env, batch, steps, seed),
            solver.fixed_actions(env, batch, steps, seed, plan["perturb"]))


SIDES = (("jax", "env"), ("jax", "physics"), ("warp", "physics"))
"""(impl, loop) of a cell's rows, in measuring order (the JAX physics loop gives Warp its reference)."""


def _measure_side(impl, loop, env, batch, plan, flags, state):
    """One row's figures; `state` carries the cell's inputs and reference trajectory between sides."""
    if loop == "env":
        return jax_env_row(env, batch, plan, flags)
    if "inputs" not in state:
        state["inputs"] = _inputs(env, batch, plan)
    qs, actions, moved = state["inputs"]
    if impl == "jax":
        state["jax"], state["ref"] = jax_physics_row(env, batch, plan, qs, actions, moved)
        return state["jax"]
    return warp_physics_row(env, batch, plan, qs, actions, state.get("ref"), yardstick(state.get("jax")))


def measure_cell(env, task, batch, plan, flags):
    """Yield the rows of one (task, batch) as each is measured, one per SIDES entry, each with its
    error instead of figures if it fails."""
    common = {"task": task, "batch": batch, "steps": plan["steps"], "repeats": plan["repeats"]}
    state = {}
    for impl, loop in SIDES:
        row = dict(common, impl=impl, loop=loop)
        try:
            row.update(_measure_side(impl, loop, env, batch, plan, flags, state))
        except Exception as err:  # one failing side must not lose the others
            row["error"] = error_text(err)
        yield row


def _print_row(r):
    what = f"{r['task']:26s} batch {r['batch']:5d}  {r['impl']:4s} {r['loop']:7s}"
    if "error" in r:
        print(f"{what}  ERROR {r['error'][:200]}", flush=True)
        return
    agree = f"  max|dqpos| {r['max_abs_dqpos']:.3g} max|dqvel| {r['max_abs_dqvel']:.3g}" if "max_abs_dqpos" in r else ""
    print(f"{what}  {r['step_latency_ms']:9.3f} ms/step  {r['steps_per_s']:10,.0f} steps/s  "
          f"compile {r['compile_s']:5.1f} s  first {r['first_call_s']:5.1f} s{agree}", flush=True)


def run_warp(flags, rec):
    """Measure every (task, batch) of warp_plan into `rec` (call `check` first)."""
    plan = warp_plan(flags)
    rec.doc["env"]["packages"] = package_versions()
    start, limit, built = time.time(), float(flags["max_seconds"]), {}
    for task, batch in plan["cells"]:
        if limit and time.time() - start > limit:
            print(f"max_seconds reached; skipping {task} batch {batch}", flush=True)
            continue
        if task not in built:
            built[task] = make_env(task, plan["ls_iterations"], plan["solver_iterations"],
                                   cholesky=cholesky_choice(flags), integrator=None)
        for row in measure_cell(built[task], task, batch, plan, flags):
            rec.add(row)
            _print_row(row)
