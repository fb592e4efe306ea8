"""Reading compiled programs and profiles: kernel counts and while loops in optimised HLO text, and
per-process busy time in a perfetto trace.

On a GPU each fusion or custom call (cuBLAS, cuSOLVER) is a kernel launch, so the counts are a proxy
for a program's launch cost; a while loop whose body holds an async copy start runs host-driven under
XLA's loop command buffers (see `mmpo_jax.device_loops`), which `hlo_loops` reports per loop.
"""

from __future__ import annotations

import glob
import gzip
import json
import math
import os
import re

import jax

FUSION = re.compile(r"= [^=]*\bfusion\(")
CUSTOM = re.compile(r"\bcustom-call\(")
ASYNC = re.compile(r"= [^=]*\b[\w-]+-start\(")  # fusion-start, async-start, copy-start, ...
WHILE = re.compile(r"\bwhile\(")


def hlo_computations(text: str) -> dict[str, str]:
    """Optimised HLO text -> {computation name: its body's text}."""
    comps, name, lines = {}, None, []
    for line in text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head:
            name, lines = head.group(1), []
        elif line.startswith("}") and name:
            comps[name], name = "\n".join(lines), None
        elif name:
            lines.append(line)
    return comps


def while_loops(text: str) -> list[tuple[str, int | None]]:
    """(body computation name, known trip count or None) of every while instruction in HLO text."""
    out = []
    for m in re.finditer(r"while\(.*?body=%([\w.\-]+).*", text):
        trips = re.search(r'known_trip_count":\{"n":"(\d+)"', m.group(0))
        out.append((m.group(1), int(trips.group(1)) if trips else None))
    return out


def kernel_count(text: str) -> dict[str, int]:
    """Fusions, custom calls, while loops and async starts in HLO text, each counted once (a while
    body's kernels once, not per trip). `step_fusions` / `step_custom_calls`: those in the body of
    the loop with the most trips (for an update, the minibatch step's own kernels); -1 when no loop
    states its trip count."""
    loops = [(n, body) for body, n in while_loops(text) if n is not None]
    step = hlo_computations(text).get(max(loops)[1], "") if loops else None
    return {"fusions": len(FUSION.findall(text)), "custom_calls": len(CUSTOM.findall(text)),
            "while_loops": len(WHILE.findall(text)), "async_starts": len(ASYNC.findall(text)),
            "step_fusions": len(FUSION.findall(step)) if step is not None else -1,
            "step_custom_calls": len(CUSTOM.findall(step)) if step is not None else -1}


def hlo_kernel_count(compiled) -> dict[str, int]:
    """`kernel_count` of a compiled program's optimised HLO (on a CPU the fusion decisions differ)."""
    return kernel_count(compiled.as_text() or "")


def loops_of(text: str) -> list[dict]:
    """Every while loop of HLO text: its known trip count (None when not stated), the fusions and
    async starts in its body itself, and its nested loops."""
    comps = hlo_computations(text)
    return [{"body": body, "trips": trips, "fusions": len(FUSION.findall(code)),
             "async_starts": len(ASYNC.findall(code)), "nested_loops": len(WHILE.findall(code))}
            for body, trips in while_loops(text) for code in [comps.get(body, "")]]


def hlo_loops(compiled) -> list[dict]:
    return loops_of(compiled.as_text() or "")


def loops_note(loops) -> str:
    """The train table's note on `hlo_loops` rows: the loops that hold async copies (host-driven on a
    GPU with loop command buffers), by trip count; '' when none do or nothing was recorded."""
    held = [f"{lp['trips'] if lp['trips'] is not None else '?'} trips" for lp in loops or () if lp["async_starts"]]
    return f"async copies in the loops of {', '.join(held)}" if held else ""


def summarize_trace(events: list[dict], top: int = 25) -> dict:
    """Chrome/perfetto trace events -> {process name: {events, busy_ms, span_ms, top, arg_keys}} ('X'
    events only). busy: the union of the events' intervals; span: first start to last end; top: the
    `top` event names by total duration, each [name, count, total ms]; arg_keys: the argument names
    the process's events carry. On a GPU busy / span says whether a call is bound by kernel work or
    by the gaps between launches."""
    names = {e["pid"]: e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name" and "pid" in e}
    spans: dict[str, list[tuple[float, float]]] = {}
    by_name: dict[str, dict[str, list[float]]] = {}
    arg_keys: dict[str, set] = {}
    for e in events:
        if e.get("ph") == "X" and "ts" in e:
            proc = names.get(e.get("pid"), str(e.get("pid")))
            dur = float(e.get("dur", 0.0))
            spans.setdefault(proc, []).append((float(e["ts"]), float(e["ts"]) + dur))
            by_name.setdefault(proc, {}).setdefault(str(e.get("name", "?"))[:120], []).append(dur)
            arg_keys.setdefault(proc, set()).update((e.get("args") or {}).keys())
    out = {}
    for proc, iv in spans.items():
        iv.sort()
        busy, end = 0.0, -math.inf
        for a, b in iv:
            if b > end:
                busy += b - max(a, end)
                end = b
        ranked = sorted(by_name[proc].items(), key=lambda kv: -sum(kv[1]))[:top]
        out[proc] = {"events": len(iv), "busy_ms": busy / 1e3, "span_ms": (end - iv[0][0]) / 1e3,
                     "top": [[n, len(d), round(sum(d) / 1e3, 4)] for n, d in ranked],
                     "arg_keys": sorted(arg_keys[proc])[:40]}
    return out


def profile_call(fn, args, trace_dir: str) -> dict:
    """One call of `fn(*args)` under `jax.profiler.trace`, its perfetto trace kept in `trace_dir` (the
    other profiler files removed), summarised by `summarize_trace`."""
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        jax.block_until_ready(fn(*args))
    paths = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    if not paths:
        return {"error": f"no perfetto trace under {trace_dir}"}
    path = max(paths, key=os.path.getmtime)
    with gzip.open(path) as f:
        doc = json.load(f)
    for other in glob.glob(os.path.join(os.path.dirname(path), "*")):
        if other != path:
            os.remove(other)
    return summarize_trace(doc["traceEvents"] if isinstance(doc, dict) else doc)
