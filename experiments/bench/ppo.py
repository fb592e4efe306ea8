"""The brax peer: brax's PPO trainer and this library's `ppo` on the same work, training env steps/s
with compile and evaluation excluded.

- `brax` / `brax_own`: `brax.training.agents.ppo.train` with brax's standard halfcheetah configuration
  (num_evals small). Its `progress_fn` reports `training/sps` per epoch; the first epoch holds the
  compile, so the last one is the steady rate, and compile_s = first epoch's time - last epoch's
  (same work). `brax` gets this benchmark's ls_iterations (the same physics as ours), `brax_own`
  brax's own solver settings.
- `ours`: this library's ppo on the data and SGD work of one brax training step (`ours_ppo_static`),
  timed as the train mode times its training program.
Sections: brax_ppo, brax_ppo_brax_solver, ours_ppo_same_config.
"""

from __future__ import annotations

import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.common import compiles_between, env_opt, error_text, make_env
from experiments.bench.flags import cholesky_choice, one_setting
from experiments.bench.train_mode import background_compiles, free_memory, train_static
from experiments.bench.training import run_hparams, time_training
from mmpo_jax import envs

PPO_SECTIONS = {"brax": "brax_ppo", "brax_own": "brax_ppo_brax_solver", "ours": "ours_ppo_same_config"}


def device_put_replicated(x, devices, axis_name="i"):
    """Every leaf stacked len(devices) times along a new leading axis, one slice on each device (the
    layout `jax.pmap` takes), sharded as pmap shards its outputs: NamedSharding over a mesh whose
    axis is brax's pmap axis name 'i', so feeding the result to brax's pmapped epoch again does not
    compile it again."""
    devices = list(devices)
    mesh = jax.sharding.Mesh(np.array(devices), (axis_name,))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(axis_name))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


def ensure_device_put_replicated():
    """Install `device_put_replicated` as jax.device_put_replicated where jax lacks it (brax 0.14's
    trainers call it). Returns True when it was installed."""
    try:
        getattr(jax, "device_put_replicated")
        return False
    except AttributeError:
        jax.device_put_replicated = device_put_replicated
        return True


def brax_ppo_config(flags):
    """brax's PPO keyword arguments: its halfcheetah configuration with num_evals = brax_evals;
    num_timesteps = one training step per epoch after the first unless brax_steps is set."""
    n_envs, unroll = int(flags["ppo_envs"]), int(flags["ppo_unroll"])
    mb, bs, epochs = int(flags["ppo_minibatches"]), int(flags["ppo_batch"]), int(flags["ppo_epochs"])
    evals = max(int(flags["brax_evals"]), 1)
    steps = int(float(flags["brax_steps"])) or bs * unroll * mb * max(evals - 1, 1)
    return dict(num_timesteps=steps, num_evals=evals, run_evals=flags["brax_run_evals"] == "1", reward_scaling=1.0,
                episode_length=1000, normalize_observations=True, action_repeat=1, unroll_length=unroll,
                num_minibatches=mb, num_updates_per_batch=epochs, discounting=0.95, learning_rate=3e-4,
                entropy_cost=1e-3, num_envs=n_envs, batch_size=bs, seed=3)


def ours_ppo_static(flags, task):
    """This library's ppo on one brax PPO training step's work: brax collects batch_size *
    num_minibatches / num_envs unrolls of `unroll` steps per env (2048 envs: 8 x 20 = 160 steps), then
    runs `epochs` passes of `minibatches` SGD steps of batch_size x unroll transitions. Ours: T =
    batch_size * minibatches * unroll, K = T / minibatches, the same epochs."""
    n_envs, unroll = int(flags["ppo_envs"]), int(flags["ppo_unroll"])
    mb, bs = int(flags["ppo_minibatches"]), int(flags["ppo_batch"])
    if (bs * mb) % n_envs:
        raise ValueError(f"ppo_batch * ppo_minibatches = {bs * mb} must divide into ppo_envs = {n_envs}")
    t = bs * mb * unroll
    return train_static(flags, task, algo="ppo", num_envs=n_envs, steps_per_iter=t, minibatch_size=t // mb,
                        epochs=int(flags["ppo_epochs"]), normalize_obs=True, scale_reward=False,
                        total_steps=max(t * int(flags["ppo_iterations"]) * 10, t))


def brax_rates(progress, cfg, t_start):
    """The row keys of brax's progress_fn calls ([{t_s, step, metrics...}], in call order): sps of
    the last training epoch, its first epoch's, compile_s (first epoch - last, same work) and the
    time to the first metrics and to the first evaluation."""
    row = {}
    trained = [c for c in progress if "training/sps" in c]
    if trained:
        row["sps"] = trained[-1]["training/sps"]
        row["sps_first_epoch"] = trained[0]["training/sps"]
        row["steady_epochs"] = len(trained) - 1
        per_epoch = cfg["num_timesteps"] / max(cfg["num_evals"] - 1, 1)
        if len(trained) > 1:
            t_end = trained[-1]["t_s"] + t_start
            t_begin = t_end - trained[-1]["training/walltime"] + trained[-2]["training/walltime"]
            row["compiles_in_last_epoch"] = compiles_between(t_begin, t_end)
            row["compile_s"] = per_epoch / trained[0]["training/sps"] - per_epoch / row["sps"]
            row["compile_s_method"] = "first training epoch's time - last epoch's (same work)"
        else:
            row["note"] = "one training epoch: its sps includes compile (use brax_evals >= 3)"
        row["time_to_first_training_metrics_s"] = trained[0]["t_s"]
    if progress:
        row["time_to_first_eval_s"] = progress[0]["t_s"]
        evals = [c for c in progress if "eval/episode_reward" in c]
        if evals:
            row["eval_episode_reward"] = evals[-1]["eval/episode_reward"]
    return row


def bench_brax_ppo(flags, task, own_solver=False):
    """brax's PPO trainer on brax's env (`own_solver`: brax's solver settings unchanged)."""
    from brax import envs as brax_envs
    from brax.training.agents.ppo import train as brax_ppo_train

    cfg = brax_ppo_config(flags)
    row = {"config": dict(cfg), "num_envs": cfg["num_envs"], "shim_installed": ensure_device_put_replicated()}
    progress, t_start = [], time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = brax_envs.get_environment(task, backend="mjx")
        envs._set_solver_options(env, None, None if own_solver else one_setting(flags))
        row["opt"] = env_opt(env)
        t_start = time.perf_counter()

        def report(step, metrics):
            progress.append({"t_s": time.perf_counter() - t_start, "step": int(step),
                             **{k: float(np.asarray(v)) for k, v in metrics.items() if np.asarray(v).size == 1}})

        brax_ppo_train.train(environment=env, progress_fn=report, **cfg)
        row["wall_s"] = time.perf_counter() - t_start
    except Exception as err:
        row["error"] = error_text(err)
    return {**row, "progress": progress, **brax_rates(progress, cfg, t_start)}


def bench_ours_ppo(flags, task):
    static = ours_ppo_static(flags, task)
    ls = one_setting(flags)
    row = {"num_envs": static.num_envs, "steps_per_iter": static.steps_per_iter,
           "minibatch_size": static.minibatch_size, "epochs": static.epochs,
           "iterations": int(flags["ppo_iterations"]), "normalize_obs": static.normalize_obs,
           "scale_reward": static.scale_reward, "ls_iterations": ls}
    t_start = time.perf_counter()
    try:
        env = make_env(task, ls, cholesky=cholesky_choice(flags))
        row["opt"] = env_opt(env)
        tr = time_training(static, env, run_hparams("ppo", 1), int(flags["ppo_iterations"]), int(flags["repeats"]))
        row.update({k: tr[k] for k in ("sps", "compile_s", "lower_s", "init_s", "first_call_s", "steady_s",
                                        "nan_runs", "compiles_in_steady_calls")})
        row["time_to_first_chunk_s"] = tr["init_s"] + tr["compile_s"] + tr["first_call_s"]
    except Exception as err:
        row["error"] = error_text(err)
    row["wall_s"] = time.perf_counter() - t_start
    return row


def run_ppo(flags, doc, budget, sides=None):
    """The sides of `ppo_sides` (or `sides`) in order, each into its section of `doc`."""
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
        free_memory()
        if "error" in row:
            print(f"{section} {task} ERROR {row['error'][:300]}", flush=True)
        else:
            print(f"{section:22s} {task} {row.get('sps', float('nan')):12,.0f} env steps/s  compile "
                  f"{row.get('compile_s', float('nan')):.1f} s  wall {row.get('wall_s', float('nan')):.0f} s", flush=True)
