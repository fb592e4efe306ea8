"""Runs a validated `SweepSpec`: per task and group one vmapped program over [configs, seeds],
in jitted chunks of iterations with a checkpoint and a progress line after each, then the final
evaluation, the random baseline, and the run directory's files.

Run directory:
  config.json            the validated sweep (rerun identity, the command, thesis reference numbers)
  checkpoints/<task>__<group>/<iteration>/   orbax checkpoints (state + metrics so far)
  parts/<task>__<group>.npz, parts/random__<task>.json   finished pieces (a rerun skips them)
  metrics.npz, results.json, summary.md, summary.csv, normalized.csv, plots/*.png   (report.py)

Test hook: MMPO_SWEEP_STOP_AFTER_CHUNKS=N acts like Ctrl-C right after the N-th checkpoint.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmpo_jax.checkpoint import CheckpointError, Checkpointer
from mmpo_jax.config import Hyperparams

from experiments import files
from experiments.sweep import NON_IDENTITY, SweepSpec, UsageError

STOP_ENV = "MMPO_SWEEP_STOP_AFTER_CHUNKS"


# --------------------------------------------------------------------------------- run directory

def _diff_json(a: Any, b: Any, path: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}{k}: {'absent' if k not in a else json.dumps(a[k])[:80]} (run dir) vs "
                           f"{'absent' if k not in b else json.dumps(b[k])[:80]} (command)")
            else:
                out += _diff_json(a[k], b[k], f"{path}{k}.")
        return out
    if a != b:
        return [f"{path.rstrip('.')}: {json.dumps(a)[:120]} (run dir) vs {json.dumps(b)[:120]} (command)"]
    return []


def check_run_dir(spec: SweepSpec) -> None:
    """An existing `out` must be a run directory of the same sweep (else UsageError, nothing written)."""
    out = spec.out
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"out={out} exists and is not a directory")
    if not os.path.isdir(out) or not os.listdir(out):
        return
    path = os.path.join(out, "config.json")
    if not os.path.exists(path):
        raise UsageError(f"out={out} exists, is not empty and has no config.json: not a run directory; "
                         f"choose another out=")
    try:
        with open(path) as f:
            old = json.load(f)
    except (OSError, ValueError) as e:
        raise UsageError(f"{path} is unreadable ({e}); move the directory away or choose another out=") from None
    new = json.loads(json.dumps(files.jsonable(spec.to_json())))
    keys = [k for k in new if k not in NON_IDENTITY and k not in ("command", "version", "reference")]
    diffs = _diff_json({k: old.get(k) for k in keys}, {k: new[k] for k in keys})
    if diffs:
        raise UsageError(f"out={out} holds a different sweep than this command (to resume, rerun its "
                         f"command: {old.get('command')}); differences:\n  " + "\n  ".join(diffs[:10]))


# --------------------------------------------------------------------------------------- helpers

def _stack_hparams(points: list[dict[str, float]]) -> Hyperparams:
    hps = [Hyperparams(**p).as_arrays() for p in points]
    return jax.tree.map(lambda *x: jnp.stack(x), *hps)


def _seed_keys(seeds: list[int], stream: int) -> jax.Array:
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), stream) if stream else jax.random.PRNGKey(s)
                      for s in seeds])


def _auto_chunk(n: int) -> int:
    """Iterations per chunk: a divisor of n giving 8..50 chunks, closest to 20 (one compile), else ceil(n/20)."""
    cands = [d for d in range(1, n + 1) if n % d == 0 and 8 <= n // d <= 50]
    if cands:
        return min(cands, key=lambda d: abs(n // d - 20))
    return max(1, math.ceil(n / 20))


def _fmt_time(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    def __init__(self, mode: str):
        self.tty = sys.stdout.isatty()
        self.mode = mode
        self.inplace = mode == "auto" and self.tty
        self._open = False

    def line(self, text: str) -> None:
        if self.mode == "off":
            return
        if self.inplace:
            sys.stdout.write("\r\033[K" + text)
            self._open = True
        else:
            sys.stdout.write(text + "\n")
        sys.stdout.flush()

    def say(self, text: str) -> None:
        """A message that stays (always printed, also with progress=off)."""
        if self._open:
            sys.stdout.write("\n")
            self._open = False
        print(text, flush=True)


# ------------------------------------------------------------------------------------- one job

def run_job(spec: SweepSpec, task: str, group, part_path: str, progress: Progress, stop: dict) -> dict:
    """Train one group on one task ([configs, seeds] in one program), evaluate, write its part file."""
    from mmpo_jax.evaluate import make_evaluate
    from mmpo_jax.train import make_trainer

    static = spec.static_config(group, task)
    trainer = make_trainer(static)
    C, S = len(group.points), len(spec.seeds)
    hps = _stack_hparams(group.points)
    keys = _seed_keys(spec.seeds, 0)
    tag = f"{task}/{group.name}"

    init = jax.jit(jax.vmap(jax.vmap(trainer.init, (None, 0)), (0, None)))
    run = jax.jit(jax.vmap(jax.vmap(trainer.run, (0, None, None)), (0, 0, None)), static_argnums=2)
    states = init(hps, keys)
    metric_shapes = jax.eval_shape(lambda s, h: run(s, h, 1)[1], states, hps)
    names = sorted(metric_shapes)

    ck = Checkpointer(os.path.join(spec.out, "checkpoints", f"{task}__{group.name}"),
                      metadata={"task": task, "group": group.name, "algo": group.algo,
                                "static": static.to_dict(), "points": files.jsonable(group.points),
                                "seeds": spec.seeds})
    try:
        n_total = static.num_iterations
        done, chunks = 0, {k: [] for k in names}
        last = ck.latest_step()
        if last is not None:
            target = {"state": states, "metrics": {k: np.zeros((C, S, last), np.float32) for k in names}}
            done, restored = ck.restore(target, last)
            states = restored["state"]
            for k in names:
                chunks[k].append(restored["metrics"][k])
            progress.say(f"[{tag}] resumed from checkpoint at iteration {done}/{n_total}")

        chunk = spec.checkpoint_every or _auto_chunk(n_total)
        compiled: dict[int, Any] = {}
        compile_s, run_s, run_iters = 0.0, 0.0, 0
        nan_seen = (chunks["nan"][0][:, :, -1] > 0) if done else np.zeros((C, S), bool)
        while done < n_total:
            n = min(chunk, n_total - done)
            if n not in compiled:
                t0 = time.perf_counter()
                compiled[n] = run.lower(states, hps, n).compile()
                dt = time.perf_counter() - t0
                compile_s += dt
                progress.say(f"[{tag}] compiled a chunk of {n} iterations for {C} config(s) x {S} seed(s) in {dt:.1f} s")
            t0 = time.perf_counter()
            states, m = compiled[n](states, hps)
            m = jax.device_get(m)
            dt = time.perf_counter() - t0
            run_s, run_iters = run_s + dt, run_iters + n
            for k in names:
                chunks[k].append(np.asarray(m[k], np.float32))
            done += n
            ck.save(done, {"state": states, "metrics": {k: np.concatenate(chunks[k], axis=2) for k in names}})
            _report_chunk(progress, tag, static, group, spec, m, done, n_total, run_s, run_iters, C, S, nan_seen)
            stop["chunks"] += 1
            if stop["limit"] is not None and stop["chunks"] >= stop["limit"]:
                raise KeyboardInterrupt(f"{STOP_ENV}={stop['limit']}")
    finally:
        ck.close()
    metrics = {k: np.concatenate(chunks[k], axis=2) for k in names}

    evaluate = make_evaluate(static, trainer.env)
    ev = jax.jit(jax.vmap(jax.vmap(evaluate, (0, 0)), (0, None)))
    t0 = time.perf_counter()
    ev_out = jax.device_get(ev(states, _seed_keys(spec.seeds, 1)))
    eval_s = time.perf_counter() - t0

    part = {f"m/{k}": v for k, v in metrics.items()}
    part.update({f"eval/{k}": np.asarray(v, np.float32) for k, v in ev_out.items()})
    part["timing"] = np.array([compile_s, run_s, run_iters * static.steps_per_iter * C * S, eval_s], np.float64)
    files.atomic_savez(part_path, part)
    sps = run_iters * static.steps_per_iter * C * S / run_s if run_s > 0 else float("nan")
    progress.say(f"[{tag}] done: {n_total} iterations, compile {compile_s:.1f} s, run {run_s:.1f} s "
                 f"({sps:,.0f} env steps/s over {C * S} runs), evaluation {eval_s:.1f} s")
    return part


def _report_chunk(progress, tag, static, group, spec, m, done, n_total, run_s, run_iters, C, S, nan_seen):
    ret = np.asarray(m["episode_return"])  # [C, S, n]
    with warnings.catch_warnings():  # all-NaN slices (no episode finished yet) are expected
        warnings.simplefilter("ignore", RuntimeWarning)
        latest = [np.nanmean(ret[c][:, -max(1, ret.shape[2] // 2):]) for c in range(C)]
    nan = np.asarray(m["nan"])[:, :, -1] > 0
    for c, s in zip(*np.nonzero(nan & ~nan_seen)):
        first = int(np.argmax(np.asarray(m["nan"])[c, s] > 0)) + done - ret.shape[2] + 1
        progress.say(f"[{tag}] NaN in '{group.labels[c]}' seed {spec.seeds[s]} (iteration {first}); "
                     f"its results are marked, the other runs go on")
    nan_seen |= nan
    steps = done * static.steps_per_iter
    sps = run_iters * static.steps_per_iter / run_s if run_s > 0 else float("nan")
    eta = (n_total - done) * (run_s / max(run_iters, 1))
    finite = [x for x in latest if math.isfinite(x)]
    rtxt = (f"return {np.mean(finite):.1f}" + (f" (best point {max(finite):.1f})" if len(finite) > 1 else "")
            if finite else "return n/a")
    progress.line(f"[{tag}] {steps:,}/{n_total * static.steps_per_iter:,} steps per run "
                  f"({100 * done / n_total:.0f}%) | {sps:,.0f} steps/s per run, {sps * C * S:,.0f} total | "
                  f"{rtxt} | ETA {_fmt_time(eta)}")


def random_baseline(spec: SweepSpec, task: str) -> dict:
    from mmpo_jax.evaluate import make_random_baseline

    static = spec.static_config(spec.groups[0], task)
    fn = jax.jit(jax.vmap(make_random_baseline(static)))
    per_seed = np.asarray(jax.device_get(fn(_seed_keys(spec.seeds, 2))), np.float64)
    return {"mean": float(np.mean(per_seed)), "per_seed": per_seed.tolist(),
            "episodes": static.eval_episodes}


# ------------------------------------------------------------------------------------ the sweep

def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def run_sweep(spec: SweepSpec) -> int:
    progress = Progress(spec.progress)
    os.makedirs(spec.out, exist_ok=True)
    t_start = time.perf_counter()
    cfg_path = os.path.join(spec.out, "config.json")
    if not os.path.exists(cfg_path):
        files.atomic_write_json(cfg_path, spec.to_json())
    main_thread = threading.current_thread() is threading.main_thread()
    old_handler = signal.signal(signal.SIGTERM, _raise_interrupt) if main_thread else None  # kill = Ctrl-C
    try:
        return _run_sweep(spec, progress, t_start)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, old_handler)


def _run_sweep(spec: SweepSpec, progress: Progress, t_start: float) -> int:
    from experiments import report

    limit = os.environ.get(STOP_ENV)
    stop = {"chunks": 0, "limit": int(limit) if limit else None}
    try:
        for task in spec.tasks:
            rpath = os.path.join(spec.out, "parts", f"random__{task}.json")
            if not os.path.exists(rpath):
                t0 = time.perf_counter()
                rb = random_baseline(spec, task)
                files.atomic_write_json(rpath, rb)
                progress.say(f"[{task}] random-action baseline: {rb['mean']:.2f} ({rb['episodes']} episodes x "
                             f"{len(spec.seeds)} seeds, {time.perf_counter() - t0:.1f} s with compile)")
            for group in spec.groups:
                part_path = os.path.join(spec.out, "parts", f"{task}__{group.name}.npz")
                if os.path.exists(part_path):
                    progress.say(f"[{task}/{group.name}] already finished (parts/{os.path.basename(part_path)})")
                    continue
                run_job(spec, task, group, part_path, progress, stop)
    except KeyboardInterrupt:
        progress.say(f"interrupted; rerun the same command to resume from the last checkpoint in {spec.out}")
        return 130
    except CheckpointError as e:
        progress.say("")
        print(f"error: {e}\nmove {spec.out}/checkpoints away (or choose another out=) to start over",
              file=sys.stderr)
        raise SystemExit(2)
    assemble(spec.out)
    paths = report.write_report(spec.out)
    progress.say(f"total wall time {time.perf_counter() - t_start:.1f} s")
    progress.say(report.console_summary(spec.out))
    tables = [p for p in paths if not p.endswith(".png")]
    plots = [p for p in paths if p.endswith(".png")]
    progress.say(f"summary: {tables[0]}  (also {', '.join(os.path.basename(p) for p in tables[1:])})\n"
                 f"plots:   {', '.join(plots)}\n"
                 f"regenerate with: python -m experiments.report {spec.out}")
    return 0


def assemble(out: str) -> None:
    """parts/* -> metrics.npz and results.json (what report.py reads)."""
    with open(os.path.join(out, "config.json")) as f:
        cfg = json.load(f)
    metrics: dict[str, np.ndarray] = {}
    groups, random = [], {}
    for task in cfg["tasks"]:
        with open(os.path.join(out, "parts", f"random__{task}.json")) as f:
            random[task] = json.load(f)
        for g in cfg["groups"]:
            part = files.load_npz(os.path.join(out, "parts", f"{task}__{g['name']}.npz"))
            for k, v in part.items():
                if k.startswith("m/"):
                    metrics[f"{task}/{g['name']}/{k[2:]}"] = v
            nan = part["m/nan"][:, :, -1] > 0
            ev_bad = ~np.isfinite(part["eval/sampled_return"]) | ~np.isfinite(part["eval/mean_action_return"])
            first = np.where(nan, np.argmax(part["m/nan"] > 0, axis=2) + 1, -1)
            compile_s, run_s, steps, eval_s = part["timing"].tolist()
            groups.append({"task": task, "group": g["name"], "algo": g["algo"], "labels": g["labels"],
                           "points": g["points"], "seeds": cfg["seeds"],
                           "sampled": part["eval/sampled_return"], "mean_action": part["eval/mean_action_return"],
                           "nan": nan | ev_bad, "nan_iteration": first,
                           "timing": {"compile_s": compile_s, "run_s": run_s, "env_steps": steps,
                                      "eval_s": eval_s}})
    files.atomic_savez(os.path.join(out, "metrics.npz"), metrics)
    files.atomic_write_json(os.path.join(out, "results.json"), {
        "preset": cfg.get("preset"), "tasks": cfg["tasks"], "seeds": cfg["seeds"], "random": random,
        "groups": groups, "device": str(jax.devices()[0].device_kind), "reference": cfg.get("reference", {})})
