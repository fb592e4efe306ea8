"""The benchmark's results files, rewritten after every measurement (a run stopped by a time limit
keeps what it measured), and `latest.json` beside them.

- raw / solver / cholesky / integrator / warp: `<out>/<card>-<date>[-mode][-tag].json` and `.md` (`Recorder`): the
  mode, its flags, the environment record and one row per measurement.
- train / brax_ppo / ours_ppo / table3_4: `<out>/<card>-throughput.json` and `.md` (`ResultsDoc`),
  merged with the file already there: device, date, jax_version, env, invocations (argv, flags,
  start, notes) and one dict per section {task: entry}.
- `<out>/latest.json`: `experiments.bench.latest`'s summary of this card's files under `out`.
All writes are atomic.
"""

from __future__ import annotations

import datetime
import json
import os
import sys
import threading

import jax

from experiments import files
from experiments.bench import latest
from experiments.bench.common import environment_info, jsonable, now
from experiments.bench.hlo import loops_note

SECTIONS = ("train", "brax_ppo", "brax_ppo_brax_solver", "ours_ppo_same_config", "table3_4", "presets")


def refresh_latest(out, device_kind):
    """Rewrite <out>/latest.json from this card's results files under `out`; a folder that cannot be
    summarised (an unreadable file) is reported, not fatal."""
    try:
        summary = latest.collect(latest.load_sources([out]), device_kind)
    except SystemExit as err:
        print(f"warning: {out}/latest.json not rewritten: {err}", flush=True)
        return None
    path = os.path.join(out, "latest.json")
    files.atomic_write_text(path, json.dumps(summary, indent=1, allow_nan=False))
    return path


class Recorder:
    """Rows of one raw / solver / cholesky / integrator / warp run; `table(rows)` renders them as markdown."""

    def __init__(self, out, mode, flags, card, table):
        os.makedirs(out, exist_ok=True)
        date = datetime.date.today().isoformat()
        tag = f"-{flags['tag']}" if flags["tag"] else ""
        stem = f"{card}-{date}{tag}" if mode == "raw" else f"{card}-{date}-{mode}{tag}"
        self.out, self.table = out, table
        self.json_path = os.path.join(out, stem + ".json")
        self.md_path = os.path.join(out, stem + ".md")
        self.doc = {"mode": mode, "flags": flags, "env": environment_info(flags), "results": []}

    def add(self, row):
        self.doc["results"].append(jsonable(row))
        self.write()

    def write(self):
        files.atomic_write_text(self.json_path, json.dumps(self.doc, indent=1))
        files.atomic_write_text(self.md_path, self.markdown())
        if self.doc["mode"] == "raw":
            refresh_latest(self.out, self.doc["env"]["device_kind"])

    def markdown(self):
        e = self.doc["env"]
        return (f"# {self.doc['mode']} benchmark on {e['device_kind']} (jax {e['jax']})\n\n"
                f"`python -m experiments.bench {' '.join(e['argv'])}`\n\n{self.table(self.doc['results'])}\n")


class ResultsDoc:
    """<out>/<card>-throughput.json (+ .md, + latest.json), merged with what the folder holds.
    `set()` replaces one entry and rewrites the files (under a lock: the watchdog may write too)."""

    def __init__(self, out, flags, card):
        os.makedirs(out, exist_ok=True)
        self.out = out
        self.json_path = os.path.join(out, f"{card}-throughput.json")
        self.md_path = os.path.join(out, f"{card}-throughput.md")
        self.latest_path = os.path.join(out, "latest.json")
        self.lock = threading.RLock()
        doc = {}
        if os.path.exists(self.json_path):
            try:
                with open(self.json_path) as f:
                    doc = json.load(f)
            except (OSError, ValueError) as err:  # keep the unreadable file aside, start anew
                os.replace(self.json_path, self.json_path + ".unreadable")
                print(f"warning: {self.json_path} unreadable ({err}); moved aside", flush=True)
        env = environment_info(flags)
        doc.update({"device": env["device_kind"], "date": datetime.date.today().isoformat(),
                    "jax_version": jax.__version__, "env": env})
        doc.setdefault("invocations", []).append({"argv": sys.argv[1:], "flags": flags, "started": now()})
        self.doc = doc

    def set(self, section, task, entry):
        with self.lock:
            self.doc.setdefault(section, {})[task] = jsonable(dict(entry, measured_at=now()))
            self.write()

    def note(self, text):
        with self.lock:
            self.doc["invocations"][-1].setdefault("notes", []).append(text)
            self.write()

    def write(self):
        with self.lock:
            files.atomic_write_text(self.json_path, json.dumps(self.doc, indent=1, allow_nan=False))
            files.atomic_write_text(self.md_path, throughput_markdown(self.doc))
            refresh_latest(self.out, self.doc["device"])


def _f(x, fmt):
    return "" if x is None else format(x, fmt)


def _sweep_cells(r):
    """The markdown cells total_steps | wall s | compile s | run s | eval s of one sweep's row."""
    return (f"{r.get('total_steps', '')} | {_f(r.get('wall_s'), '.1f')} | {_f(r.get('compile_s'), '.1f')} | "
            f"{_f(r.get('run_s'), '.1f')} | {_f(r.get('eval_s'), '.1f')}")


def _split_line(task, r):
    k, prof = r.get("split_update_kernels", {}), r.get("train_profile") or {}
    steps, nan = r.get("rollout_length") or float("nan"), float("nan")
    dev = [(n, v) for n, v in prof.items() if isinstance(v, dict) and ("GPU" in n or "device" in n)]
    prof_txt = prof.get("error", "")[:60] if "error" in prof else "; ".join(
        f"{n}: {v['events']} events, busy {v['busy_ms']:.1f} of {v['span_ms']:.1f} ms"
        for n, v in (dev or list(prof.items()))[:2])
    ms = lambda key: _f(1e3 * r.get(key, nan), ".1f")  # noqa: E731
    return (f"| {task} | {'yes' if r.get('split_from_steady_states') else 'no'} | {ms('train_s_per_iteration')} | "
            f"{ms('split_iteration_s')} | {ms('split_rollout_s')} | {ms('split_collect_s')} | "
            f"{ms('split_update_s')} | {_f(r.get('split_update_share'), '.2f')} | "
            f"{_f(1e3 * r.get('split_rollout_s', nan) / steps, '.3f')} | "
            f"{_f(r.get('split_raw_from_steady_step_ms', nan), '.3f')} | {k.get('fusions', '')} / "
            f"{k.get('custom_calls', '')}; {k.get('step_fusions', '')} / {k.get('step_custom_calls', '')} | "
            f"{_f(r.get('split_update_compile_s'), '.1f')} | {prof_txt} |")


def _train_lines(tr):
    out = ["", "## train: training loop vs raw MJX stepping at the same batch", "",
           "| task | algo | runs x envs = batch | raw steps/s | train steps/s | ratio | raw ms/step | "
           "train compile s | raw compile s | note |", "|---|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for task, r in tr.items():
        out.append(f"| {task} | {r.get('algo', '')} | {r.get('runs', '')} x {r.get('num_envs', '')} = "
                   f"{r.get('batch', '')} | {_f(r.get('raw_sps'), ',.0f')} | {_f(r.get('train_sps'), ',.0f')} | "
                   f"{_f(r.get('ratio'), '.3f')} | {_f(r.get('step_latency_ms'), '.2f')} | "
                   f"{_f(r.get('compile_s'), '.1f')} | {_f(r.get('raw_compile_s'), '.1f')} | "
                   f"{(r.get('error') or loops_note(r.get('train_loops')))[:80]} |")
    split = {t: r for t, r in tr.items() if "split_update_s" in r}
    if split:
        out += ["", "### an iteration's halves, timed apart (split=1)", "",
                "(from the train row's steady states when `from steady` says yes; raw step: the raw runner from "
                "those env states, random actions)", "",
                "| task | from steady | train ms/iteration | one iteration alone ms | rollout ms | collect + GAE ms | "
                "update ms | update share | rollout ms/step | raw ms/step | "
                "update kernels (fusions / custom calls; per minibatch step) | update compile s | profiled train call |",
                "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---|"]
        out += [_split_line(task, r) for task, r in split.items()]
    return out


def _ppo_lines(doc):
    ppo = [(sec, t, r) for sec in SECTIONS[1:4] for t, r in doc.get(sec, {}).items()]
    if not ppo:
        return []
    out = ["", "## PPO at brax's halfcheetah sizes (training env steps/s, compile and evaluation excluded)",
           "", "| trainer | task | envs | steps/s | compile s | to first eval / first chunk s | note |",
           "|---|---|---:|---:|---:|---:|---|"]
    for side, task, r in ppo:
        first = r.get("time_to_first_eval_s", r.get("time_to_first_chunk_s"))
        out.append(f"| {side} | {task} | {r.get('num_envs', '')} | {_f(r.get('sps'), ',.0f')} | "
                   f"{_f(r.get('compile_s'), '.1f')} | {_f(first, '.1f')} | {(r.get('error') or '')[:80]} |")
    o = doc.get("ours_ppo_same_config", {}).get("halfcheetah", {}).get("sps")
    for sec, what in (("brax_ppo", "same solver settings"), ("brax_ppo_brax_solver", "brax's own solver settings")):
        b = doc.get(sec, {}).get("halfcheetah", {}).get("sps")
        if b and o:
            out.append(f"\nours / brax on halfcheetah, {what}: {o / b:.2f}")
    return out


def _protocol_lines(doc):
    out, t34, pre = [], doc.get("table3_4", {}), doc.get("presets", {})
    if t34:
        out += ["", "## table3_4: the Table 3.4 protocol end to end (subprocesses, compile included)", "",
                "| task | total_steps | wall s | compile s | run s | eval s | projected wall s (1e6 steps) | note |",
                "|---|---:|---:|---:|---:|---:|---:|---|"]
        for task, r in t34.items():
            if not task.startswith("_"):
                note = r.get("error") or ("resumed" if r.get("resumed") else "")
                out.append(f"| {task} | {_sweep_cells(r)} | {_f(r.get('projected_wall_s'), '.1f')} | {note[:80]} |")
        tot = t34.get("_total")
        if tot:
            kind = "MEASURED" if tot.get("measured") else "PROJECTED (not measured)"
            if tot.get("table3_4_wall_s") is None:
                kind = "no figure: some tasks resumed from checkpoints"
            out.append(f"\ntable3_4_wall_s = {_f(tot.get('table3_4_wall_s'), '.1f')} s ({kind}; "
                       f"{tot.get('tasks_done')}/{tot.get('tasks_planned')} tasks, concurrency "
                       f"{tot.get('concurrency')}, total_steps {tot.get('total_steps')}); measured wall of this "
                       f"invocation {_f(tot.get('measured_wall_s'), '.1f')} s")
    if pre:
        out += ["", "## presets run beside Table 3.4 (same queue, same concurrency)", "",
                "| preset/task/algo | total_steps | wall s | compile s | run s | eval s | note |",
                "|---|---:|---:|---:|---:|---:|---|"]
        for key, r in pre.items():
            if key != "_total":
                note = r.get("error") or ("resumed" if r.get("resumed") else "")
                out.append(f"| {key} | {_sweep_cells(r)} | {note[:80]} |")
    return out


def throughput_markdown(doc):
    """The throughput file as markdown tables, one per section present."""
    out = [f"# Throughput on {doc['device']} (jax {doc['jax_version']}, {doc['date']})\n"]
    for inv in doc.get("invocations", [])[-3:]:
        out.append(f"- `python -m experiments.bench {' '.join(inv['argv'])}` ({inv['started']})")
    if doc.get("train"):
        out += _train_lines(doc["train"])
    return "\n".join(out + _ppo_lines(doc) + _protocol_lines(doc)) + "\n"
