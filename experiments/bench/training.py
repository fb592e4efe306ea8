"""The compiled programs the `train` mode times: the training loop over R runs, an iteration's
halves, and brax's own env step.

- training (`prepare_training`, `measure_training`): `jit(vmap(trainer.run))` over a chunk of
  `iterations` iterations for R runs (hps with a leading axis R), `lower().compile()` timed as
  compile_s; a first call, then `repeats` steady calls (best taken): sps = R * T * iterations / best.
- the split (`prepare_split`, `measure_split`): `rollout` (T env steps with pi_old), `collect`
  (rollout + GAE + the Batch), `update` (the algorithm's epochs of minibatch steps on that Batch) and
  `iteration` (one whole iteration as its own program, no scan over iterations around it), each its
  own compiled program over the same R runs. collect + update is about one iteration less its
  metrics; `iteration` against the train row's time per iteration isolates the outer scan's cost.
- the inner raw peer (`prepare_inner_raw`): brax's own `env.step` without this library's time limit
  and auto-reset; 1 - raw_sps / inner_sps is what that wrapper costs per step.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.common import block, compiles_between, random_actions, raw_key, steady_times
from experiments.bench.hlo import hlo_kernel_count
from mmpo_jax import envs


def run_hparams(algo, runs):
    """[runs] stacked Hyperparams: mmpo alternates Table 3.4's two points (eps 0.015 without beta,
    eps 0.02 with beta -0.003); the other algorithms take their defaults."""
    from mmpo_jax.config import default_hparams

    if algo == "mmpo":
        points = [default_hparams("mmpo", eps=0.015, beta=None), default_hparams("mmpo", eps=0.02, beta=-0.003)]
    else:
        points = [default_hparams(algo)]
    hps = [points[i % len(points)].as_arrays() for i in range(runs)]
    return jax.tree.map(lambda *x: jnp.stack(x), *hps)


def init_states(trainer, hps, seed=0):
    """The R runs' initial TrainStates (run i gets PRNGKey(seed + i))."""
    runs = int(jax.tree.leaves(hps)[0].shape[0])
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(seed, seed + runs))
    return block(jax.jit(jax.vmap(trainer.init))(hps, keys))


def prepare_training(static, env, hps, iterations, seed=0, resets="lazy"):
    """Init states and the compiled `jit(vmap(trainer.run))` (`make_trainer`'s `resets`). timing:
    init_s (the vmapped init, its compile included), lower_s (tracing), compile_s (lower + XLA compile)."""
    from mmpo_jax.train import make_trainer

    trainer = make_trainer(static, env, resets=resets)
    t0 = time.perf_counter()
    states = init_states(trainer, hps, seed)
    init_s = time.perf_counter() - t0
    run = jax.jit(jax.vmap(trainer.run, (0, 0, None)), static_argnums=2)
    t0 = time.perf_counter()
    lowered = run.lower(states, hps, iterations)
    lower_s = time.perf_counter() - t0
    compiled = lowered.compile()
    return {"compiled": compiled, "states": states, "hps": hps, "runs": int(jax.tree.leaves(hps)[0].shape[0]),
            "iterations": iterations, "steps_per_iter": static.steps_per_iter,
            "timing": {"init_s": init_s, "lower_s": lower_s, "compile_s": time.perf_counter() - t0}}


def measure_training(prep, repeats):
    """First call, then `repeats` steady calls (best taken); sps = R * T * iterations / best_s. The
    states the steady calls reached stay in `prep` (steady_states) for the split and the profile."""
    compiled, states, hps = prep.pop("compiled"), prep.pop("states"), prep["hps"]
    t0 = time.perf_counter()
    states, metrics = block(compiled(states, hps))
    first_s = time.perf_counter() - t0
    times, t_steady = [], time.perf_counter()
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        states, metrics = block(compiled(states, hps))
        times.append(time.perf_counter() - t0)
    best = min(times)
    prep["steady_states"], prep["steady_compiled"] = states, compiled
    return {**prep["timing"], "first_call_s": first_s, "steady_s": times, "best_s": best,
            "compiles_in_steady_calls": compiles_between(t_steady, time.perf_counter()),
            "sps": prep["runs"] * prep["steps_per_iter"] * prep["iterations"] / best,
            "nan_runs": int(np.sum(np.asarray(metrics["nan"])[:, -1] > 0)), "runs": prep["runs"]}


def time_training(static, env, hps, iterations, repeats, seed=0):
    """prepare_training then measure_training."""
    return measure_training(prepare_training(static, env, hps, iterations, seed), repeats)


def prepare_split(static, env, hps, seed=0, resets="lazy"):
    """The split's four compiled programs (module docstring) from the R runs' initial states, with the
    compile times of collect and update and the kernel counts of update and rollout."""
    from mmpo_jax.train import make_trainer

    trainer = make_trainer(static, env, resets=resets)
    states = init_states(trainer, hps, seed)
    collect = jax.jit(jax.vmap(lambda st, hp: trainer.collect(st, hp, st.key)[2]))
    rollout_only = jax.jit(jax.vmap(lambda st, hp: trainer.collect(st, hp, st.key)[1]))
    update = jax.jit(jax.vmap(lambda st, b, hp: trainer.update(st, b, hp, st.key)[0]))
    iteration = jax.jit(jax.vmap(trainer.iteration))
    t0 = time.perf_counter()
    collect_c = collect.lower(states, hps).compile()
    collect_compile_s = time.perf_counter() - t0
    batch = block(collect_c(states, hps))
    t0 = time.perf_counter()
    update_c = update.lower(states, batch, hps).compile()
    update_compile_s = time.perf_counter() - t0
    rollout_c = rollout_only.lower(states, hps).compile()
    return {"collect": collect_c, "update": update_c, "iteration": iteration.lower(states, hps).compile(),
            "rollout": rollout_c, "states": states, "batch": batch, "hps": hps,
            "collect_compile_s": collect_compile_s, "update_compile_s": update_compile_s,
            "update_kernels": hlo_kernel_count(update_c), "rollout_kernels": hlo_kernel_count(rollout_c)}


def flat_env_states(states):
    """The R runs' collector env states [R, N, ...] as one raw batch [R * N, ...] (copies)."""
    return jax.tree.map(lambda x: jnp.array(x, copy=True), envs.merge_batch_axes(states.collector.env))


def measure_split(prep, repeats, steady=None, raw=None):
    """Best of `repeats` steady calls of each split program, in seconds (`<name>_s`).

    steady: TrainStates [R] reached by training (the train row's calls); every program then starts
    from them. MJX's solver loops run until the batch's slowest env converges, so a step's cost
    depends on the states, and the split is then comparable with the train row. raw: (compiled raw
    runner, its steps): `raw_from_steady_step_ms` times it from the same steady env states."""
    states = steady if steady is not None else prep["states"]
    out = {"collect_compile_s": prep["collect_compile_s"], "update_compile_s": prep["update_compile_s"],
           "update_kernels": prep["update_kernels"], "rollout_kernels": prep["rollout_kernels"],
           "from_steady_states": steady is not None}
    batch = block(prep["collect"](states, prep["hps"])) if steady is not None else prep["batch"]
    for name, args in (("rollout", (states, prep["hps"])), ("collect", (states, prep["hps"])),
                       ("update", (states, batch, prep["hps"])), ("iteration", (states, prep["hps"]))):
        out[f"{name}_s"] = min(steady_times(lambda _, f=prep[name], a=args: f(*a), repeats))
    if raw is not None and steady is not None:
        compiled, steps = raw
        out["raw_kernels"] = hlo_kernel_count(compiled)
        times = steady_times(lambda i, start: compiled(start, jax.random.fold_in(raw_key(1), i)), repeats,
                             setup=lambda i: flat_env_states(steady))  # the runner donates its input
        out["raw_from_steady_step_ms"] = 1e3 * min(times) / steps
    return out


def prepare_inner_raw(env, batch, steps, seed=0, actions="uniform"):
    """brax's own `env.step` (no time limit, no auto-reset) in the raw runner's scan, compiled."""
    benv = env.brax_env
    step = jax.vmap(benv.step)

    def run(state, key):
        def body(s, k):
            s = step(s, random_actions(k, (batch, env.action_size), actions))
            return s, s.reward

        state, rewards = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, jnp.sum(rewards)

    key = raw_key(seed)
    one = jax.jit(benv.reset)(key)
    state = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), one)
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(state, key).compile()
    return {"compiled": compiled, "state": state, "key": key, "batch": batch, "steps": steps,
            "compile_s": time.perf_counter() - t0}


def measure_inner_raw(prep, repeats):
    compiled, state, key = prep.pop("compiled"), prep.pop("state"), prep["key"]
    best = min(steady_times(lambda i: compiled(state, key if i == 0 else jax.random.fold_in(key, i)), repeats))
    return {"inner_sps": prep["batch"] * prep["steps"] / best,
            "inner_step_latency_ms": 1e3 * best / prep["steps"], "inner_compile_s": prep["compile_s"]}
