"""The `train` mode: env steps/s of this library's training loop against raw MJX stepping at the
same batch and the same number of sequential steps, in the same process.

Per task: R = runs runs of N = num_envs envs (batch R * N); the raw peer steps that batch for
rollout_length * iterations steps with random actions, the training program runs `iterations`
iterations of every run (`experiments.bench.training`). Row keys: raw_sps, train_sps, ratio =
train_sps / raw_sps, batch, compile_s (the training program's), raw_compile_s, step_latency_ms (the
raw step's), first-call and steady times, the HLO loops of both programs, and with split=1 /
profile=1 / inner=1 the split's times, the profiles and brax's own step rate.

Serial (compile_workers=0): per task compile, then time. Pipelined (compile_workers=K): K threads
compile the tasks in order while the main thread times each as soon as it is ready; each row then
records how many compiles ran beside its timing (background_compiles). In a procs=K child every task
compiles first, then all are timed on the child's turn.
"""

from __future__ import annotations

import gc
import os
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

import jax

from experiments.bench import procs
from experiments.bench.common import env_opt, error_text, make_env, raw_key
from experiments.bench.flags import cholesky_choice, one_setting, task_list
from experiments.bench.hlo import hlo_loops, profile_call
from experiments.bench.raw import measure_raw, prepare_raw
from experiments.bench.training import (flat_env_states, measure_inner_raw, measure_split, measure_training,
                                        prepare_inner_raw, prepare_split, prepare_training, run_hparams)


def train_static(flags, task, algo=None, **over):
    """The StaticConfig of a train row: the algorithm's defaults with the flags' sizes."""
    from mmpo_jax.config import default_static

    kw = {"num_envs": int(flags["num_envs"]), "total_steps": int(float(flags["total_steps"]))}
    for k in ("steps_per_iter", "epochs", "minibatch_size", "learner_unroll"):
        if flags[k]:
            kw[k] = int(flags[k])
    return default_static(algo or flags["algo"], task, **{**kw, **over})


def train_row(flags, static):
    """The sizes and settings a train row starts with."""
    runs, iterations = int(flags["runs"]), int(flags["iterations"])
    return {"algo": static.algo, "runs": runs, "num_envs": static.num_envs, "batch": runs * static.num_envs,
            "iterations": iterations, "steps_per_iter": static.steps_per_iter,
            "rollout_length": static.rollout_length, "epochs": static.epochs,
            "minibatch_size": static.minibatch_size, "sequential_env_steps": static.rollout_length * iterations,
            "ls_iterations": one_setting(flags), "solver_iterations": one_setting(flags, "solver_iterations"),
            "repeats": int(flags["repeats"]), "learner_unroll": static.learner_unroll, "resets": flags["resets"]}


def train_rates(raw, tr, iterations):
    """The row keys of one raw measurement and one training measurement (their dicts from
    measure_raw / measure_training): ratio = train sps / raw sps, env_share_est = the raw time's
    share of the training time (at most 1)."""
    return {"raw_sps": raw["sps"], "step_latency_ms": raw["step_latency_ms"], "raw_compile_s": raw["compile_s"],
            "raw_first_call_s": raw["first_call_s"], "raw_steady_s": raw["steady_s"], "raw_finite": raw["finite"],
            "train_sps": tr["sps"], "compile_s": tr["compile_s"], "lower_s": tr["lower_s"], "init_s": tr["init_s"],
            "train_first_call_s": tr["first_call_s"], "train_steady_s": tr["steady_s"],
            "nan_runs": tr["nan_runs"], "compiles_in_steady_calls": tr["compiles_in_steady_calls"],
            "ratio": tr["sps"] / raw["sps"], "train_s_per_iteration": tr["best_s"] / iterations,
            "env_share_est": min(1.0, raw["best_s"] / tr["best_s"])}


def split_keys(split):
    """A train row's keys of `measure_split`'s dict: each prefixed `split_`, plus split_update_share =
    update / (collect + update), the learner's share of an iteration."""
    return {**{f"split_{k}": v for k, v in split.items()},
            "split_update_share": split["update_s"] / (split["collect_s"] + split["update_s"])}


def prepare_train_task(flags, task):
    """Everything of one task that compiles: env, raw peer, training program (and the split's and
    inner peer's programs when asked). (row so far, prepared programs or None after an error)."""
    row, t0 = {}, time.perf_counter()
    try:
        static = train_static(flags, task)
        row = train_row(flags, static)
        env = make_env(task, row["ls_iterations"], row["solver_iterations"], cholesky=cholesky_choice(flags),
                       episode_length=static.episode_length)
        row["opt"] = env_opt(env)
        hps = run_hparams(static.algo, row["runs"])
        prep = {"env": env, "task": task,
                "raw": prepare_raw(env, row["batch"], row["sequential_env_steps"], actions=flags["raw_actions"],
                                   resets=flags["resets"]),
                "train": prepare_training(static, env, hps, row["iterations"], resets=flags["resets"])}
        if flags["inner"] == "1" and hasattr(env, "brax_env"):
            prep["inner"] = prepare_inner_raw(env, row["batch"], row["sequential_env_steps"],
                                              actions=flags["raw_actions"])
        row["train_loops"] = hlo_loops(prep["train"]["compiled"])
        row["raw_loops"] = hlo_loops(prep["raw"]["compiled"])
        if flags["split"] == "1":
            prep["split"] = prepare_split(static, env, hps, resets=flags["resets"])
        row["prepare_s"] = time.perf_counter() - t0
        return row, prep
    except Exception as err:  # recorded; the other tasks go on
        row.update(error=error_text(err), prepare_s=time.perf_counter() - t0)
        return row, None


def _profile(flags, row, prep, steady, train_c):
    """One steady training call and one raw call from the same env states under the profiler."""
    for key, fn, args, folder in (("train_profile", train_c, (steady, prep["train"]["hps"]), "profile"),
                                  ("raw_profile", prep["raw"]["compiled"], (flat_env_states(steady), raw_key(2)),
                                   "profile-raw")):
        try:
            row[key] = profile_call(fn, args, os.path.join(flags["out"], f"{folder}-{prep['task']}"))
        except Exception as err:  # a profile is extra: its failure must not lose the timings
            row[key] = {"error": error_text(err, 500)}


def measure_train_task(flags, row, prep):
    """Time the prepared programs of one task into `row` (raw first, then the training loop)."""
    repeats = row["repeats"]
    try:
        raw = measure_raw(prep["raw"], repeats)
        if "inner" in prep:
            row.update(measure_inner_raw(prep["inner"], repeats))
            row["auto_reset_cost"] = 1.0 - raw["sps"] / row["inner_sps"]
        tr = measure_training(prep["train"], repeats)
        row.update(train_rates(raw, tr, row["iterations"]))
        steady = prep["train"].pop("steady_states", None)
        train_c = prep["train"].pop("steady_compiled", None)
        if "split" in prep:
            raw_peer = (prep["raw"]["compiled"], row["sequential_env_steps"])
            row.update(split_keys(measure_split(prep["split"], repeats, steady, raw_peer)))
        if flags["profile"] == "1" and train_c is not None:
            _profile(flags, row, prep, steady, train_c)
        prep["raw"].pop("compiled", None)
    except Exception as err:
        row["error"] = error_text(err)
    return row


_PIPELINE = {}  # the compile pool once started: {"pool", "futures"}


def free_memory(clear=True):
    gc.collect()
    if clear and not _PIPELINE:  # never clear jax's caches under a compiling thread
        jax.clear_caches()


def start_train_compiles(flags):
    """Submit every task's compile to `compile_workers` threads (started early, they overlap the
    modes that run before train)."""
    if not _PIPELINE:
        pool = ThreadPoolExecutor(int(flags["compile_workers"]), thread_name_prefix="bench-compile")
        _PIPELINE.update(pool=pool, futures={t: pool.submit(prepare_train_task, flags, t)
                                             for t in task_list(flags["tasks"])})
    return _PIPELINE


def stop_train_compiles():
    """Drop the compiles not started yet (train was not run to the end)."""
    if _PIPELINE:
        _PIPELINE["pool"].shutdown(wait=False, cancel_futures=True)
        _PIPELINE.clear()


def background_compiles():
    return sum(f.running() for f in _PIPELINE.get("futures", {}).values())


def _print_train(task, row):
    if "error" in row:
        print(f"train {task:26s} ERROR {row['error'][:300]}", flush=True)
    else:
        print(f"train {task:26s} batch {row['batch']:6d}  raw {row['raw_sps']:12,.0f}  train "
              f"{row['train_sps']:12,.0f} steps/s  ratio {row['ratio']:.3f}  compile {row['compile_s']:.1f} s"
              f"  ({row['wall_s']:.0f} s)", flush=True)


def _timed(flags, doc, budget, task, row, prep, **extra):
    """Measure one prepared task, record and print its row."""
    budget.begin("train_measure", f"train {task}")
    t0 = time.perf_counter()
    if "background_compiles" in extra:
        extra["background_compiles"] = background_compiles()
    if prep is not None:
        row = measure_train_task(flags, row, prep)
    row.update(extra, wall_s=row.get("prepare_s", 0.0) + time.perf_counter() - t0)
    if "background_compiles" in extra:
        row["background_compiles_after"] = background_compiles()
    budget.end()
    doc.set("train", task, row)
    free_memory(clear=False)
    _print_train(task, row)


def _run_child(flags, doc, budget, turn):
    prepared = []
    for task in task_list(flags["tasks"]):
        if budget.allows("train"):
            budget.begin("train", f"train {task} (compile)")
            prepared.append((task, *prepare_train_task(flags, task)))
            budget.end()
        else:
            doc.set("train", task, {"error": f"not compiled: max_seconds ({budget.elapsed():.0f} s)"})
    turn.compiled()
    with procs.device_turn():
        for task, row, prep in prepared:
            _timed(flags, doc, budget, task, row, prep, compile_note=turn.note)


def _run_serial(flags, doc, budget):
    for task in task_list(flags["tasks"]):
        if not budget.allows("train"):
            print(f"max_seconds: train {task} not started ({budget.elapsed():.0f} s elapsed)", flush=True)
            doc.note(f"train {task} skipped by max_seconds at {budget.elapsed():.0f} s")
            continue
        budget.begin("train", f"train {task}")
        t0 = time.perf_counter()
        row, prep = prepare_train_task(flags, task)
        row = row if prep is None else measure_train_task(flags, row, prep)
        row.update(wall_s=time.perf_counter() - t0, compile_workers=0)
        budget.end()
        doc.set("train", task, row)
        del prep
        free_memory()
        _print_train(task, row)


def _run_pipelined(flags, doc, budget):
    tasks, workers, limit = task_list(flags["tasks"]), int(flags["compile_workers"]), float(flags["max_seconds"])
    remaining = dict(start_train_compiles(flags)["futures"])
    while remaining:  # time tasks as their compiles finish (in task order among the finished ones)
        budget.current = ("wait", "train (waiting for compiles)", time.time())
        ready, _ = wait(list(remaining.values()), timeout=max(limit - budget.elapsed(), 0.0) if limit else None,
                        return_when=FIRST_COMPLETED)
        budget.current = None
        if not ready:
            for task, fut in remaining.items():
                fut.cancel()
                doc.set("train", task, {"error": f"not measured: still compiling at max_seconds "
                                                 f"({budget.elapsed():.0f} s)"})
            break
        for task in [t for t in tasks if t in remaining and remaining[t].done()]:
            row, prep = remaining.pop(task).result()
            if prep is not None and not budget.allows("train_measure"):
                doc.set("train", task, {**row, "error": f"compiled but not timed: max_seconds ({budget.elapsed():.0f} s)"})
                continue
            _timed(flags, doc, budget, task, row, prep, background_compiles=0, compile_workers=workers)
            del prep
    stop_train_compiles()


def run_train(flags, doc, budget):
    """The train mode into `doc` (a ResultsDoc), serial, pipelined or as a procs=K child."""
    turn = procs.current_turn()
    if turn is not None:
        _run_child(flags, doc, budget, turn)
    elif int(flags["compile_workers"]) <= 0:
        _run_serial(flags, doc, budget)
    else:
        _run_pipelined(flags, doc, budget)
