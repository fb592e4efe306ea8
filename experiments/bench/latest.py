"""One card's benchmark figures in one file: `<out>/latest.json`, plus a dated copy
`latest-<card>-<date>.json` and its markdown table `.md`.

    python -m experiments.bench.latest FOLDER_OR_FILE... [out=benchmarks] [device="NVIDIA H100 80GB HBM3"]
        [t34_log=LOG] [t34_run=RUN_DIR] [summary=yes|no]

Reads every `experiments.bench` results file under the given folders (`<card>-throughput.json` of
the train / brax_ppo / table3_4 modes, `<card>-<date>.json` of the raw mode) and keeps, per task and
section, the newest error-free entry measured at the library's defaults (solver settings, integrator,
command buffers, lazy resets: a raw or train row that records no `resets` reset every step):

    device, date, jax_version, sources
    tasks.<task>: batch, raw_sps, train_sps, ratio, compile_s, step_latency_ms (+ first-call times)
    raw.<task>.<batch>: sps, step_latency_ms, compile_s
    brax_ppo.halfcheetah.sps            brax's PPO trainer, brax's own solver settings
    brax_ppo_ls8.halfcheetah.sps        brax's PPO trainer, this library's ls_iterations=8 on its env
    ours_ppo_same_config.halfcheetah.sps
    table3_4_wall_s (+ table3_4: the bench's total row, measured or labelled a projection)
    default_shape_ratio (+ default_shape): train over raw for MMPO at the shape of the mission's command,
        6 runs x 16 envs on inverted_pendulum (`experiments.bench train runs=6 num_envs=16`)
    table3_4_one_command_wall_s: the plain `python -m experiments.sweep preset=table3.4` at 16 envs,
        compile included, from t34_run= (+ table3_4_one_command)
    missing: the keys no source provided (never filled in by hand)

t34_log: an `experiments.bench table3_4` log whose results file is not among the sources; Table
3.4's wall is then read from its printed lines (`table3_4_from_log`) unless a source has a measured
`_total`. t34_run: the run directory of that plain command, finished by one invocation that
started it (results.json's "wall"; `one_command_from_run`). summary=no writes only the dated copy and its table, leaving latest.json (another card's)
as it is. Files from different cards are never mixed: several cards among the sources is an error
unless `device=` picks one. Writes are atomic.
"""

from __future__ import annotations

import datetime
import glob
import json
import os
import re
import sys

from experiments.files import atomic_write_text, card_slug

REQUIRED_TASK_KEYS = ("raw_sps", "train_sps", "batch", "compile_s", "step_latency_ms")
TASK_KEYS = REQUIRED_TASK_KEYS + ("ratio", "raw_compile_s", "raw_first_call_s", "train_first_call_s",
                                  "train_s_per_iteration", "num_envs", "runs", "algo", "measured_at")
PPO_SECTIONS = {"brax_ppo_brax_solver": "brax_ppo", "brax_ppo": "brax_ppo_ls8",
                "ours_ppo_same_config": "ours_ppo_same_config"}
DEFAULT_SHAPE = {"task": "inverted_pendulum", "algo": "mmpo", "runs": 6, "num_envs": 16}
SEVEN = ("inverted_pendulum", "inverted_double_pendulum", "reacher", "swimmer", "hopper", "walker2d",
         "halfcheetah")


def load_sources(paths):
    """[(path, doc)] of every readable bench JSON under `paths` (folders or files); latest.json and
    files this module wrote are skipped (they are derived)."""
    files = []
    for p in paths:
        if os.path.isdir(p):
            files += sorted(glob.glob(os.path.join(p, "**", "*.json"), recursive=True))
        elif os.path.isfile(p):
            files.append(p)
        else:
            raise SystemExit(f"no such benchmark folder or file: {p!r}")
    docs = []
    for f in files:
        if os.path.basename(f) == "latest.json":
            continue
        try:
            with open(f) as fh:
                doc = json.load(fh)
        except (OSError, ValueError) as err:
            raise SystemExit(f"unreadable benchmark file {f!r}: {err}")
        if isinstance(doc, dict) and not doc.get("collected_by"):
            docs.append((f, doc))
    return docs


def device_of(doc) -> str | None:
    if "device" in doc:
        return doc["device"]
    return (doc.get("env") or {}).get("device_kind")


def _newer(entry, old):
    return old is None or str(entry.get("measured_at", "")) >= str(old.get("measured_at", ""))


def _default_solver(task, row) -> bool:
    """The row's env had the library's current solver settings: the cap of
    envs.DEFAULT_SOLVER_ITERATIONS (read from the row's recorded `opt`) on the tasks that have one,
    brax's (no explicit value) on the others; and the task's integrator (envs.resolve_integrator;
    a row that records none ran Euler, every task's integrator before per-task defaults)."""
    from mmpo_jax.envs import DEFAULT_SOLVER_ITERATIONS, resolve_integrator

    opt = row.get("opt") or {}
    if task in envs_names() and opt.get("integrator", "euler") != resolve_integrator(task):
        return False
    if task in DEFAULT_SOLVER_ITERATIONS:
        return opt.get("iterations") == DEFAULT_SOLVER_ITERATIONS[task]
    return row.get("solver_iterations") in (None, "default")


def envs_names():
    from mmpo_jax.envs import NAMES

    return NAMES


def _lazy_resets(row) -> bool:
    """The row's env batch reset lazily (`Env.step_batch`'s default, what training on one device
    does); a row that records no `resets` reset every step (the only way before lazy resets)."""
    return row.get("resets", "always") == "lazy"


def _raw_default(row) -> bool:
    """A raw row at the library's defaults: envs' line search and solver iterations, nothing off,
    lazy resets."""
    from_default = _default_solver(row.get("task"), row) and row.get("disable", "none") == "none"
    return from_default and row.get("ls_iterations") in (8, None) and "error" not in row and _lazy_resets(row)


def _default_flags(doc) -> bool:
    """False for files measured with loop command buffers off (a lever, not the library's default)."""
    flags = [inv.get("flags", {}) for inv in doc.get("invocations", [])] + [doc.get("flags") or {}]
    return not any(f.get("command_buffers") == "0" for f in flags)


def collect(docs, device=None):
    """The latest.json dict from [(path, doc)] of one card (see the module docstring)."""
    cards = sorted({device_of(d) for _, d in docs if device_of(d)})
    if device is not None:
        if device not in cards:
            raise SystemExit(f"device={device!r} is in none of the sources; they hold: {', '.join(cards)}")
        cards = [device]
    if len(cards) != 1:
        raise SystemExit(f"sources hold {len(cards)} cards ({', '.join(cards) or 'none'}); pick one with device=")
    card = cards[0]
    docs = [(p, d) for p, d in docs if device_of(d) == card]
    out = {"device": card, "collected_by": "experiments.bench.latest", "sources": [p for p, _ in docs],
           "tasks": {}, "raw": {}}
    jax_versions, dates = set(), set()
    for path, doc in docs:
        env = doc.get("env") or {}
        jax_versions.add(doc.get("jax_version") or env.get("jax"))
        if doc.get("date"):
            dates.add(doc["date"])
        if not _default_flags(doc):
            out.setdefault("skipped_sources", []).append(f"{path}: command_buffers=0 (not the library's default)")
            continue
        if doc.get("mode") == "raw":
            for row in doc.get("results", []):
                if _raw_default(row):
                    when = (row.get("device_window") or [0.0])[0]
                    entry = {"sps": row["steps_per_s"], "step_latency_ms": row["step_latency_ms"],
                             "compile_s": row.get("compile_s_est"), "first_call_s": row.get("first_call_s"),
                             "device_window_start": when, "source": path}
                    cell = out["raw"].setdefault(row["task"], {})
                    old = cell.get(str(row["batch"]))
                    if old is None or when >= old["device_window_start"]:
                        cell[str(row["batch"])] = entry
            continue
        for task, row in (doc.get("train") or {}).items():
            if ("error" in row or "train_sps" not in row or row.get("learner_unroll", 1) != 1
                    or not _default_solver(task, row) or not _lazy_resets(row)):
                continue  # failed, or a lever's measurement (not the library's default)
            entry = {k: row[k] for k in TASK_KEYS if k in row}
            if all(dict(row, task=task).get(k) == v for k, v in DEFAULT_SHAPE.items()):
                if _newer(entry, out.get("default_shape")):  # the mission's shape: its own key, not tasks.<task>
                    out["default_shape"] = dict(entry, task=task, source=path)
                continue
            if _newer(entry, out["tasks"].get(task)):
                out["tasks"][task] = dict(entry, source=path)
        for section, name in PPO_SECTIONS.items():
            for task, row in (doc.get(section) or {}).items():
                if "sps" in row and _newer(row, out.get(name, {}).get(task)):
                    keep = {k: row[k] for k in ("sps", "compile_s", "num_envs", "opt", "measured_at") if k in row}
                    out.setdefault(name, {})[task] = dict(keep, source=path)
        total = (doc.get("table3_4") or {}).get("_total")
        if total and _newer(total, out.get("table3_4")):
            out["table3_4"] = dict(total, source=path)
    out["jax_version"] = ", ".join(sorted(v for v in jax_versions if v))
    out["date"] = max(dates) if dates else datetime.date.today().isoformat()
    if "table3_4" in out and out["table3_4"].get("table3_4_wall_s") is not None:  # None: no figure (bench)
        out["table3_4_wall_s"] = out["table3_4"]["table3_4_wall_s"]
        out["table3_4_wall_s_measured"] = bool(out["table3_4"].get("measured"))
    if out.get("default_shape", {}).get("ratio") is not None:
        out["default_shape_ratio"] = out["default_shape"]["ratio"]
    b, o = out.get("brax_ppo", {}).get("halfcheetah"), out.get("ours_ppo_same_config", {}).get("halfcheetah")
    if b and o:
        out["ppo_speedup_vs_brax"] = o["sps"] / b["sps"]
    out["missing"] = missing_keys(out)
    return out


_STARTED = re.compile(r"^table3_4: started (\S+) ")
_FINISHED = re.compile(r"^table3_4: (\S+) finished in ([0-9.]+) s \(rc (-?\d+)\)")


def _finished_in(text, tasks):
    """{task: (wall_s, rc)} of `tasks` in one bench log; SystemExit when one of them started after
    another task had finished (they did not all run at once, so the longest wall is not the protocol's)."""
    started, finished, first_finish = [], {}, None
    for i, line in enumerate(text.splitlines()):
        if m := _STARTED.match(line):
            started.append((i, m.group(1)))
        elif m := _FINISHED.match(line):
            first_finish = i if first_finish is None else first_finish
            finished.setdefault(m.group(1), (float(m.group(2)), int(m.group(3))))
    late = [t for i, t in started if t in tasks and first_finish is not None and i > first_finish]
    if late:
        raise SystemExit(f"log does not give Table 3.4's wall: started late {late}")
    return {t: finished[t] for t in tasks if t in finished}


def table3_4_from_log(text, tasks=SEVEN):
    """Table 3.4's wall time from an `experiments.bench table3_4` log (its printed lines), for a run
    whose results file is not among the sources. Only when every Table 3.4 task started before any sweep
    finished (all ran at once) is the longest task's wall the protocol's wall; else SystemExit.
    Returns the `_total`-like dict (measured from the first sweep's start)."""
    finished = _finished_in(text, tasks)
    lacking = [t for t in tasks if t not in finished or finished[t][1] != 0]
    if lacking:
        raise SystemExit(f"log does not give Table 3.4's wall: unfinished or failed {lacking}")
    return {"table3_4_wall_s": max(finished[t][0] for t in tasks), "measured": True,
            "tasks_done": len(tasks), "per_task_wall_s": {t: finished[t][0] for t in tasks},
            "basis": ("the bench log's per-task walls; all tasks started together before any finished, so "
                      "the longest is the protocol's wall from the first sweep's start (compile included; "
                      "the bench's own MPS setup before it not included)")}


def missing_keys(out):
    """The required keys the collected sources did not provide."""
    miss = []
    for t in SEVEN:
        lack = [k for k in REQUIRED_TASK_KEYS if k not in out["tasks"].get(t, {})]
        miss += [f"tasks.{t}"] if len(lack) == len(REQUIRED_TASK_KEYS) else [f"tasks.{t}.{k}" for k in lack]
    miss += [f"raw.{t}.{b}" for t in SEVEN for b in ("1", "4096") if b not in out["raw"].get(t, {})]
    for name in ("brax_ppo", "ours_ppo_same_config"):
        if "halfcheetah" not in out.get(name, {}):
            miss.append(f"{name}.halfcheetah.sps")
    miss += [k for k in ("table3_4_wall_s", "default_shape_ratio", "table3_4_one_command_wall_s") if k not in out]
    return miss


def _cell(x, fmt):
    return "" if x is None else format(x, fmt)


def markdown(out):
    """Short tables of the collected figures. Ratios get three decimals (0.848 does not print as 0.85)."""
    lines = [f"# Benchmarks on {out['device']} (jax {out['jax_version']}, {out['date']})", "",
             "Training vs raw MJX stepping (same batch of environments, same card):", "",
             "| task | batch | raw steps/s | train steps/s | ratio | ms/step | train compile s |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for t in SEVEN:
        r = out["tasks"].get(t)
        if r:
            lines.append(f"| {t} | {r.get('batch', '')} | {_cell(r.get('raw_sps'), ',.0f')} | "
                         f"{_cell(r.get('train_sps'), ',.0f')} | {_cell(r.get('ratio'), '.3f')} | "
                         f"{_cell(r.get('step_latency_ms'), '.2f')} | {_cell(r.get('compile_s'), '.1f')} |")
        else:
            lines.append(f"| {t} | not measured | | | | | |")
    lines += ["", "Raw stepping at the library's defaults (random actions, `lax.scan` of vmapped step):", "",
              "| task | batch | steps/s | ms/step | compile s |", "|---|---:|---:|---:|---:|"]
    for t in SEVEN:
        for bs, r in sorted(out["raw"].get(t, {}).items(), key=lambda kv: int(kv[0])):
            lines.append(f"| {t} | {bs} | {r['sps']:,.0f} | {r['step_latency_ms']:.2f} | {_cell(r['compile_s'], '.1f')} |")
    lines += ["", "PPO on halfcheetah, brax's standard configuration (training env steps/s):", ""]
    for name, what in (("brax_ppo", "brax's PPO trainer, brax's solver settings"),
                       ("brax_ppo_ls8", "brax's PPO trainer, ls_iterations=8"),
                       ("ours_ppo_same_config", "this library's PPO")):
        r = out.get(name, {}).get("halfcheetah")
        lines.append(f"- {what}: " + (f"{r['sps']:,.0f} (compile {_cell(r.get('compile_s'), '.1f')} s)"
                                      if r else "not measured"))
    if "ppo_speedup_vs_brax" in out:
        lines.append(f"- ratio ours / brax: {out['ppo_speedup_vs_brax']:.2f}")
    t34 = out.get("table3_4")
    lines += ["", "Table 3.4 protocol wall time: " + (
        f"{out['table3_4_wall_s']:.0f} s ({'measured' if out.get('table3_4_wall_s_measured') else 'PROJECTED'})"
        if "table3_4_wall_s" in out else "not measured") + (f"; {t34.get('note')}" if t34 and t34.get("note") else "")
        + (f"; from {t34['source']}" if t34 and t34.get("source") else "")]
    one = out.get("table3_4_one_command")
    lines += ["", "`python -m experiments.sweep preset=table3.4` (16 envs, compile included): " + (
        f"{one['table3_4_one_command_wall_s']:.0f} s; from {one['source']}" if one else "not measured")]
    d = out.get("default_shape")
    lines += ["", "MMPO at the mission's shape (6 runs x 16 envs, inverted_pendulum): " + (
        f"train {d['train_sps']:,.0f} / raw {d['raw_sps']:,.0f} steps/s = {d['ratio']:.3f}" if d else "not measured")]
    lines += ["", "Missing: " + (", ".join(out["missing"]) if out["missing"] else "nothing"), ""]
    return "\n".join(lines)


def write(out, folder, summary=True):
    """latest-<card>-<date>.json and .md in `folder`, and latest.json beside them unless `summary` is
    False (a second card's file that should not replace the summary); returns the paths written."""
    os.makedirs(folder, exist_ok=True)
    text = json.dumps(out, indent=1, allow_nan=False)
    stem = os.path.join(folder, f"latest-{card_slug(out['device'])}-{out['date']}")
    paths = ((os.path.join(folder, "latest.json"),) if summary else ()) + (stem + ".json", stem + ".md")
    for path in paths[:-1]:
        atomic_write_text(path, text)
    atomic_write_text(paths[-1], markdown(out))
    return paths


def one_command_from_run(run_dir, card):
    """table3_4_one_command from the run directory of `python -m experiments.sweep preset=table3.4`:
    its results.json's wall time, when one invocation ran the whole sweep, on `card`, at 16 envs per
    run on the seven tasks; SystemExit saying which condition fails otherwise."""
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            cfg = json.load(f)
        with open(os.path.join(run_dir, "results.json")) as f:
            res = json.load(f)
    except FileNotFoundError as e:
        raise SystemExit(f"t34_run={run_dir}: {e.filename} is missing (a finished sweep's run directory?)")
    envs = {g.get("static", {}).get("num_envs", 16) for g in cfg.get("groups", [])}
    wall = res.get("wall") or {}
    why = [w for w, bad in ((f"preset {cfg.get('preset')!r}, not 'table3.4'", cfg.get("preset") != "table3.4"),
                            (f"tasks {cfg.get('tasks')}, not the seven", set(cfg.get("tasks", [])) != set(SEVEN)),
                            (f"num_envs {sorted(envs)}, not 16", envs != {16}),
                            (f"device {res.get('device')!r}, not {card!r}", res.get("device") != card),
                            ("resumed or finished by a later invocation (wall.one_invocation is not true)",
                             not wall.get("one_invocation")))
           if bad]
    if why:
        raise SystemExit(f"t34_run={run_dir} is not one uninterrupted Table 3.4 command: " + "; ".join(why))
    return {"table3_4_one_command_wall_s": float(wall["wall_s"]), "command": cfg.get("command", ""),
            "source": run_dir}


def _read_log(path):
    """The text of one `t34_log=` file; SystemExit naming it when it is not there."""
    if not os.path.isfile(path):
        raise SystemExit(f"t34_log: no such log file {path!r}")
    with open(path) as f:
        return f.read()


def main(argv=None):
    args = list(sys.argv[1:] if argv is None else argv)
    opts = dict(a.split("=", 1) for a in args if "=" in a and not os.path.exists(a))
    bad = sorted(set(opts) - {"out", "device", "t34_log", "t34_run", "summary"})
    if bad:
        raise SystemExit(f"unknown option(s) {', '.join(bad)}; valid: out=, device=, t34_log=, t34_run=, summary=")
    if opts.get("summary", "yes") not in ("yes", "no"):
        raise SystemExit(f"summary={opts['summary']!r} is not one of: yes, no")
    sources = [a for a in args if a.split("=", 1)[0] not in opts]
    if not sources:
        raise SystemExit("give one or more benchmark folders or files")
    out = collect(load_sources(sources), opts.get("device"))
    if "t34_log" in opts and not out.get("table3_4_wall_s_measured"):  # a measured figure beats a projection
        out["table3_4"] = dict(table3_4_from_log(_read_log(opts["t34_log"])), source=opts["t34_log"])
        out["table3_4_wall_s"] = out["table3_4"]["table3_4_wall_s"]
        out["table3_4_wall_s_measured"] = True
        out["missing"] = missing_keys(out)
    if "t34_run" in opts:
        out["table3_4_one_command"] = one_command_from_run(opts["t34_run"], out["device"])
        out["table3_4_one_command_wall_s"] = out["table3_4_one_command"]["table3_4_one_command_wall_s"]
        out["missing"] = missing_keys(out)
    paths = write(out, opts.get("out", "benchmarks"), summary=opts.get("summary", "yes") == "yes")
    print(markdown(out))
    print("wrote " + ", ".join(paths))


def cli():
    """Bad input exits with status 2 (experiments.cli)."""
    from experiments.cli import run

    run(main)


if __name__ == "__main__":
    cli()
