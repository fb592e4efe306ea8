"""Probe (twelfth session): MJX's solver iterations per physics step under uniform vs clip(N(0, 1)) actions.

    PYTHONPATH=. python benchmarks/cpu-2026-12-16-solver-iters/probe.py TASK BATCH STEPS

MJX keeps its iteration count in the solver's loop state, not in `Data` (`solver_niter` reads 0), so
this wraps `jax.lax.while_loop` for the solver's loop only (its cond is `solve.<locals>.cond`) with a
counter, and reports each env's count through a debug callback (under vmap: one call per env and
physics step). Same env states, same keys, only the action distribution differs. A probe, not a test.
"""
import sys, collections
import numpy as np
import jax, jax.numpy as jnp
REC = collections.defaultdict(list)
_orig = jax.lax.while_loop
def counting_while(cond, body, init):
    if "solve" not in getattr(cond, "__qualname__", ""):
        return _orig(cond, body, init)
    c2 = lambda s: cond(s[0])
    b2 = lambda s: (body(s[0]), s[1] + 1)
    out, n = _orig(c2, b2, (init, jnp.zeros((), jnp.int32)))
    jax.debug.callback(lambda v: REC["n"].append(np.asarray(v)), n)
    return out
jax.lax.while_loop = counting_while  # MJX's solver reads it from the jax package at trace time
from mmpo_jax import envs
from experiments.bench import random_actions
task, batch, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
env = envs.make(task)
step = jax.jit(jax.vmap(env.step))
for kind in ("uniform", "normal"):
    REC.clear()
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    k = jax.random.PRNGKey(1)
    for t in range(steps):
        k, a = jax.random.split(k)
        s = step(s, random_actions(a, (batch, env.action_size), kind))[0]
    jax.block_until_ready(s)
    arr = np.concatenate([np.ravel(x) for x in REC["n"]])  # one count per env and physics step
    print(f"{task} {kind:7s} batch {batch} steps {steps}: {arr.size} solver calls, iterations per call: "
          f"mean {arr.mean():.3f}, max {arr.max()}, histogram {np.bincount(arr).tolist()}", flush=True)
