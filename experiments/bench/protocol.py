"""The `table3_4` mode: the Table 3.4 protocol end to end, compile included.

One `python -m experiments.sweep preset=table3.4 env=<task>` subprocess per task, `concurrency` at a
time on one device (each with XLA_PYTHON_CLIENT_MEM_FRACTION = 0.9 / the most at a time, optionally
sharing the GPU through MPS). Every other preset of `presets` adds one sweep per task and algorithm
group (`preset=P env=T algo=A`), queued behind Table 3.4's so the device never holds more than
`concurrency` sweeps until Table 3.4's last task ended (then `concurrency_after`): Table 3.4's wall
is measured under the same load as without them. Per sweep: wall, returncode, and the compile, run
and evaluation seconds its part files record. `_total` is Table 3.4's wall: measured when all seven
tasks ran 1e6 steps from scratch in this invocation; below 1e6 steps a projection, labelled so; with
any task resumed from checkpoints in runs_dir no figure (this invocation's wall holds only the rest).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from experiments import files
from experiments.bench.flags import task_list
from experiments.bench.procs import start_mps, stop_mps
from mmpo_jax import envs

FULL_TOTAL_STEPS = 1_000_000


def sweep_command(flags, task, out, preset="table3.4", algo=None):
    words = [f"preset={preset}", f"env={task}", f"total_steps={int(float(flags['total_steps']))}",
             f"num_envs={int(flags['num_envs'])}", f"seeds={int(flags['seeds'])}", f"out={out}", "progress=on"]
    words += [f"algo={algo}"] if algo else []
    words += [w for w in flags["sweep_args"].split(";") if w]
    return [sys.executable, "-m", "experiments.sweep", *words]


def protocol_jobs(flags, root):
    """The sweeps in start order: Table 3.4's tasks (section `table3_4`, key = task, run folder
    <root>/<task>), then per other preset, task and group (section `presets`, key =
    `<preset>/<task>/<algo>`, run folder <root>/<preset>/<task>__<algo>)."""
    from experiments import presets as presets_lib

    entries = [p for p in flags["presets"].split(",") if p]
    names = [p.split("@")[0] for p in entries]
    bad = [p for p in names if p not in presets_lib.PRESETS]
    if bad or not names:
        raise SystemExit(f"bad presets={flags['presets']!r}; valid choices: {', '.join(presets_lib.PRESETS)}"
                         " (each optionally @task+task)")
    tasks, valid, jobs = task_list(flags["tasks"]), (*envs.NAMES, *envs.TOY_NAMES), []
    for entry, name in zip(entries, names):
        preset = presets_lib.PRESETS[name]
        own = entry.split("@")[1].split("+") if "@" in entry else None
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


def sweep_timing(out, task):
    """(compile_s, run_s, env_steps, eval_s) summed over the groups' part files of one task."""
    parts = os.path.join(out, "parts")
    tot = np.zeros(4)
    for name in sorted(os.listdir(parts)):
        if name.startswith(f"{task}__") and name.endswith(".npz"):
            tot += np.asarray(files.load_npz(os.path.join(parts, name))["timing"], np.float64)
    return tot.tolist()


def resumed_lines(log_path):
    """The lines of a sweep's log that say it resumed from a checkpoint or found a group finished."""
    with open(log_path) as fh:
        return [ln for ln in fh.read().splitlines() if "resumed from checkpoint" in ln or "already finished" in ln]


def job_row(job, returncode, wall, over, conc, total_steps, log_path):
    """The results row of one finished (or stopped) sweep subprocess."""
    row = {"task": job["task"], "wall_s": wall, "total_steps": total_steps, "returncode": returncode,
           "command": " ".join(job["cmd"][1:]), "concurrency": conc, "log": log_path, "run_dir": job["out"]}
    resumed = resumed_lines(log_path)
    if resumed:
        row["resumed"] = resumed
        row["note"] = "resumed from checkpoints in runs_dir: the wall holds only the rest of the protocol"
    if returncode == 0:
        try:
            c, r, steps, e = sweep_timing(job["out"], job["task"])
            row.update({"compile_s": c, "run_s": r, "env_steps": steps, "eval_s": e})
            row["projected_wall_s"] = wall + r * (FULL_TOTAL_STEPS / total_steps - 1.0)
            row["projected"] = total_steps != FULL_TOTAL_STEPS
        except Exception as err:
            row["error"] = f"timing unreadable: {type(err).__name__}: {err}"
    else:
        with open(log_path) as fh:
            tail = fh.read()[-600:]
        row["error"] = ("killed at max_seconds" if over else f"exit {returncode}") + f": {tail}"
    return row


def table3_4_total(flags, done, planned, conc, total_steps, wall, mps_on, root):
    """Table 3.4's `_total` from the finished rows `done`: measured (all seven tasks, 1e6 steps, none
    resumed), no figure (some resumed), or a projection: the wall so far + sum(run_s) x
    (1e6 / total_steps - 1) / concurrency + the missing tasks x their mean projected wall / concurrency."""
    resumed = [r["task"] for r in done if r.get("resumed")]
    complete = total_steps == FULL_TOTAL_STEPS and len(done) == planned == len(envs.NAMES)
    total = {"measured_wall_s": wall, "tasks_planned": planned, "tasks_done": len(done), "concurrency": conc,
             "total_steps": total_steps, "seeds": int(flags["seeds"]), "num_envs": int(flags["num_envs"]),
             "measured": complete and not resumed, "mps": mps_on, "runs_dir": root, "resumed_tasks": resumed}
    if resumed:
        total["table3_4_wall_s"] = None
        total["note"] = "some tasks resumed from checkpoints in runs_dir: this invocation's wall is not the protocol's"
    elif complete:
        total["table3_4_wall_s"] = wall
    elif done:
        extra = sum(r["run_s"] for r in done) * (FULL_TOTAL_STEPS / total_steps - 1.0) / conc
        missing = len([t for t in envs.NAMES if t not in {r["task"] for r in done}])
        mean_proj = float(np.mean([r["projected_wall_s"] for r in done]))
        total.update(table3_4_wall_s=wall + extra + missing * mean_proj / conc, projected=True,
                     projection=("PROJECTED, not measured: measured walls + sum(run_s) x (1e6/total_steps - 1) / "
                                 "concurrency + missing tasks x mean projected task wall / concurrency"))
    return total


def run_table3_4(flags, doc, budget):
    """The protocol's sweeps into `doc`'s sections table3_4 and presets (module docstring)."""
    conc = max(1, int(flags["concurrency"]))
    root = flags["runs_dir"] or tempfile.mkdtemp(prefix="table3_4-")
    jobs = protocol_jobs(flags, root)
    os.makedirs(root, exist_ok=True)
    logs = os.path.join(flags["out"], "table3_4-logs")
    os.makedirs(logs, exist_ok=True)
    env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / max(conc, int(flags['concurrency_after'])):.3f}")
    mps = None
    if flags["mps"] == "1":
        mps, msg = start_mps(root)
        doc.note(msg)
        print(f"table3_4: {msg}", flush=True)
        env.update(mps or {})
    try:
        table3_4_loop(flags, doc, budget, jobs, conc, root, logs, env, mps is not None)
    finally:
        if mps:
            stop_mps(mps)


def _stop(proc):
    """Wait for a sweep signalled once at the limit (a second SIGTERM would interrupt its last
    checkpoint), killing it after 30 s."""
    if proc.poll() is None:
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def table3_4_loop(flags, doc, budget, jobs, conc, root, logs, env, mps_on):
    """Start jobs while fewer than the cap run; at max_seconds signal every running sweep at once
    (their shutdowns overlap), then record each; `_total` is written as soon as Table 3.4's last task
    ended (a later kill cannot lose it)."""
    total_steps = int(float(flags["total_steps"]))
    limit = float(flags["max_seconds"]) or float("inf")
    pending, running, done = list(jobs), {}, []
    t_start, t34_end = time.perf_counter(), None
    t34_keys = {j["key"] for j in jobs if j["section"] == "table3_4"}
    conc_after, stopping = int(flags["concurrency_after"]) or conc, False

    def total(wall):
        rows = [r for j, r in done if j["section"] == "table3_4"]
        doc.set("table3_4", "_total", table3_4_total(flags, rows, len(t34_keys), conc, total_steps, wall, mps_on, root))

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
        over = budget.elapsed() > limit
        if over and running and not stopping:
            stopping = True
            for _, proc, *_ in running.values():
                if proc.poll() is None:
                    proc.terminate()
        for key in list(running):
            job, proc, t0, log, log_path = running[key]
            if proc.poll() is None and not over:
                continue
            _stop(proc)
            log.close()
            wall = time.perf_counter() - t0
            del running[key]
            row = job_row(job, proc.returncode, wall, over, conc, total_steps, log_path)
            doc.set(job["section"], key, row)
            print(f"table3_4: {key} finished in {wall:.0f} s (rc {proc.returncode})", flush=True)
            if "error" not in row:
                done.append((job, row))
            if (t34_end is None and key in t34_keys and not any(k in t34_keys for k in running)
                    and not any(j["key"] in t34_keys for j in pending)):
                t34_end = time.perf_counter()
                total(t34_end - t_start)
    wall = time.perf_counter() - t_start
    if t34_keys and t34_end is None:  # stopped before Table 3.4 ended: the partial total / projection
        total(wall)
    others = [r for j, r in done if j["section"] == "presets"]
    if len(jobs) > len(t34_keys):
        doc.set("presets", "_total", {"measured_wall_s": wall, "jobs_planned": len(jobs) - len(t34_keys),
                                      "jobs_done": len(others), "concurrency": conc, "presets": flags["presets"],
                                      "resumed_jobs": [r["task"] for r in others if r.get("resumed")],
                                      "note": "wall of the whole invocation, Table 3.4's tasks included"})
