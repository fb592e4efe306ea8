"""Probe (twenty-fifth session): MJX solver iterations per physics step under K-iteration-trained MMPO
policies vs uniform random actions, from the same env states (48 runs x 4 envs = 192).

    PYTHONPATH=. python benchmarks/cpu-2026-12-20-solver-iters-trained/probe.py TASK K STEPS

As the twelfth session's probe (`cpu-2026-12-16-solver-iters/`), it wraps MJX's solver while loop
with a counter reported per env through a debug callback. Under vmap a batched while loop runs until
its slowest env converges, so the batch's cost per solver call is the max over its 192 envs: printed
as "batch max per solver call". The policy side is `rollout.collect` with each run's trained policy;
the uniform side steps the same env states with uniform random actions (the raw runner's). A probe,
not a test."""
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
jax.lax.while_loop = counting_while
from experiments import bench
from mmpo_jax import envs, rollout
from mmpo_jax.config import default_static
from mmpo_jax.train import make_trainer
task, K, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
R, N = 48, 4
static = default_static("mmpo", task, num_envs=N, total_steps=int(1e6))
env = envs.make(task, episode_length=static.episode_length)
hps = bench.run_hparams("mmpo", R)
tr = make_trainer(static, env)
st = bench._init_states(tr, hps)
REC.clear()
if K:
    st = jax.block_until_ready(jax.jit(jax.vmap(lambda s, h: tr.run(s, h, K)[0]))(st, hps))
REC.clear()
def roll(s, h):
    return rollout.collect(env, tr.nets, s.algo.policy, s.collector, s.key, h.gamma, steps)[1]
traj = jax.block_until_ready(jax.jit(jax.vmap(roll))(st, hps))
pol = np.concatenate([np.ravel(x) for x in REC["n"]]); REC.clear()
flat = bench.flat_env_states(st)
step = jax.jit(jax.vmap(env.step))
s = flat; k = jax.random.PRNGKey(1)
for t in range(steps):
    k, a = jax.random.split(k)
    s = step(s, bench.random_actions(a, (R * N, env.action_size), "uniform"))[0]
jax.block_until_ready(s)
uni = np.concatenate([np.ravel(x) for x in REC["n"]])
ep = float(jnp.sum(traj.episode_done))
for name, arr in (("policy", pol), ("uniform", uni)):
    print(f"{task} K={K} {name:8s}: {arr.size} solver calls, mean {arr.mean():.3f}, max {arr.max()}, "
          f"share >1: {np.mean(arr > 1):.4f}, hist {np.bincount(arr).tolist()[:12]}", flush=True)
    bm = arr.reshape(-1, R * N).max(axis=1)
    print(f"   batch max per solver call: mean {bm.mean():.3f}, hist {np.bincount(bm).tolist()[:12]}", flush=True)
print("episodes ended in the policy rollout:", ep, "mean action |a|:", float(jnp.mean(jnp.abs(jnp.clip(traj.action, -1, 1)))))
