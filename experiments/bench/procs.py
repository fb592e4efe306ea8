"""Child processes: procs=K benchmark children that compile together and time alone, and an MPS
daemon for concurrent sweeps.

procs=K (raw and train): the tasks split over K children (`tasks[i::K]`), started together, each
with XLA_PYTHON_CLIENT_MEM_FRACTION = 0.9 / K. XLA compiles on the host (threads do not help:
tracing holds the GIL), so K processes compile K tasks at once; once all have compiled they take
turns on the device in child order under a file lock (`GpuTurn`), so every timing runs alone. A
row's compile_s is then a compile beside K-1 others, an upper bound of the compile alone. The
parent merges the children's rows into its own results file.

MPS (`start_mps`): CUDA kernels of several processes share the GPU at once instead of
time-slicing; the daemon's pipe and log folders live under the run folder, and a JAX client is
checked to compute through it before the sweeps start.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

from experiments.bench.common import now
from experiments.bench.flags import task_list

CHILD_MARGIN_S = 8.0
"""A child's hard_seconds is the parent's less this, and the parent stops waiting for the children
half of it before its own watchdog, so the parent still merges what the children finished."""


class GpuTurn:
    """A procs=K child's side: `compiled()` marks this child compiled and waits (at most wait_s) until
    every child has compiled or exited; `with turn:` waits for children 0..i-1 to have timed or exited
    (at most wait_s), then holds the device lock (fcntl on <sync>/device.lock). Marks are files
    `compiled-i`, `timed-i` and `exited-i` in the sync folder."""

    def __init__(self, sync_dir, n, index, wait_s):
        self.sync, self.n, self.index, self.wait_s = sync_dir, int(n), int(index), float(wait_s)
        self.note = f"compiled in one of {self.n} processes compiling at the same time; timed alone"
        self._lock_file = None
        atexit.register(self.mark, "exited")

    def mark(self, what):
        with open(os.path.join(self.sync, f"{what}-{self.index}"), "w") as f:
            f.write(now())

    def _count(self):
        names = os.listdir(self.sync)
        return len({n.split("-", 1)[1] for n in names if n.startswith(("compiled-", "exited-"))})

    def _wait_until(self, ready):
        t0 = time.time()
        while not ready() and time.time() - t0 < self.wait_s:
            time.sleep(0.05)

    def compiled(self):
        self.mark("compiled")
        self._wait_until(lambda: self._count() >= self.n)

    def _earlier_done(self):
        names = set(os.listdir(self.sync))
        return all(f"timed-{j}" in names or f"exited-{j}" in names for j in range(self.index))

    def __enter__(self):
        import fcntl

        self._wait_until(self._earlier_done)
        self._lock_file = open(os.path.join(self.sync, "device.lock"), "w")
        fcntl.flock(self._lock_file, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        import fcntl

        self.mark("timed")
        fcntl.flock(self._lock_file, fcntl.LOCK_UN)
        self._lock_file.close()
        return False


_TURN = []  # the GpuTurn of a procs=K child, once set


def set_turn(turn):
    _TURN[:] = [turn]


def current_turn():
    """This child's GpuTurn, or None outside a procs=K child."""
    return _TURN[0] if _TURN else None


def device_turn():
    """The device lock in a procs=K child, else nothing."""
    return current_turn() or contextlib.nullcontext()


def child_words(mode, argv, group, out, sync, k, index, hard):
    """One child's command line: the parent's words less its own (tasks, out, procs, tag,
    hard_seconds), plus the child's task group, folder and hard_seconds (the parent's less
    CHILD_MARGIN_S; 0 for none)."""
    keep = [w for w in argv[1:] if w.partition("=")[0] not in ("tasks", "out", "procs", "tag", "hard_seconds")]
    child_hard = max(hard - CHILD_MARGIN_S, 1.0) if hard > 0 else 0
    return [sys.executable, "-m", "experiments.bench", mode, *keep, f"tasks={','.join(group)}",
            f"out={out}", "procs=1", f"hard_seconds={child_hard:g}", f"_sync={sync}", f"_procs={k}",
            f"_index={index}"]


def run_children(mode, flags, argv):
    """Start the K children together and wait for them (limit: hard_seconds less CHILD_MARGIN_S / 2,
    else max_seconds + 120 s, else none); ([(group, out folder, returncode)], sync folder)."""
    tasks = task_list(flags["tasks"])
    k = max(1, min(int(flags["procs"]), len(tasks)))
    os.makedirs(flags["out"], exist_ok=True)
    sync = tempfile.mkdtemp(prefix=".procs-", dir=flags["out"])
    env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / k:.3f}")
    children, hard, soft = [], float(flags["hard_seconds"]), float(flags["max_seconds"])
    for i, group in enumerate(tasks[i::k] for i in range(k)):
        out = os.path.join(sync, f"w{i}")
        log = open(os.path.join(sync, f"w{i}.log"), "w")
        cmd = child_words(mode, argv, group, out, sync, k, i, hard)
        children.append((group, out, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), log))
    wait_s = hard - CHILD_MARGIN_S / 2 if hard else (soft + 120 if soft else 0)
    t0, done = time.time(), []
    for group, out, proc, log in children:
        try:
            proc.wait(timeout=max(wait_s - (time.time() - t0), 1.0) if wait_s else None)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        done.append((group, out, proc.returncode))
        with open(log.name) as f:
            lines = [ln for ln in f.read().splitlines() if "steps/s" in ln or "ERROR" in ln or "max_seconds" in ln]
        print("\n".join(lines), flush=True)
    return done, sync


def _child_files(out, suffix):
    if not os.path.isdir(out):
        return []
    return [os.path.join(out, n) for n in sorted(os.listdir(out)) if n.endswith(suffix) and n != "latest.json"]


def merge_raw_children(done, rec):
    """The children's raw rows into `rec` (each with its child's return code); a child that wrote
    nothing gets one error row per task."""
    for group, out, rc in done:
        rows = []
        for path in _child_files(out, ".json"):
            with open(path) as f:
                rows += json.load(f)["results"]
        rec.doc["results"] += [dict(row, procs_child_returncode=rc) for row in rows]
        if not rows:
            rec.doc["results"] += [{"task": task, "batch": 0, "ls_iterations": None, "solver_iterations": None,
                                    "error": f"child process ended (rc {rc}) before any result"} for task in group]
    rec.write()


def merge_train_children(done, doc):
    """The children's train rows and notes into `doc`; a task no child measured gets an error row."""
    for group, out, rc in done:
        seen = set()
        for path in _child_files(out, "-throughput.json"):
            with open(path) as f:
                child = json.load(f)
            for task, entry in child.get("train", {}).items():
                doc.set("train", task, dict(entry, procs_child_returncode=rc))
                seen.add(task)
            for inv in child.get("invocations", []):
                for text in inv.get("notes", []):
                    doc.note(f"child {group}: {text}")
        for task in sorted(set(group) - seen):
            doc.set("train", task, {"error": f"not measured: child process ended (rc {rc}) first"})


# --------------------------------------------------------------------------- MPS

def _mps_exe():
    return shutil.which("nvidia-cuda-mps-control")


def mps_client_failure(env):
    """'' when a JAX client computes through the MPS daemon of `env`, else the tail of its stderr."""
    check = subprocess.run([sys.executable, "-c", "import jax.numpy as j; print(float(j.ones(2).sum()))"],
                           env=dict(env, XLA_PYTHON_CLIENT_PREALLOCATE="false"), capture_output=True,
                           text=True, timeout=120)
    ok = check.returncode == 0 and "2.0" in check.stdout
    return "" if ok else (check.stderr[-300:] or f"exit {check.returncode}")


def start_mps(root):
    """Start an MPS control daemon with its pipe and log folders under root and check that a JAX
    client runs through it. A daemon already serving that pipe folder (`-d` fails) is kept if a client
    computes through it, else quit and started afresh once. Returns (environment additions or None,
    message); None means the processes time-slice the GPU."""
    exe = _mps_exe()
    if exe is None:
        return None, "mps: nvidia-cuda-mps-control not found; processes time-slice the GPU"
    extra = {"CUDA_MPS_PIPE_DIRECTORY": os.path.join(root, "mps-pipe"),
             "CUDA_MPS_LOG_DIRECTORY": os.path.join(root, "mps-log")}
    for d in extra.values():
        os.makedirs(d, exist_ok=True)
    env = dict(os.environ, **extra)
    how = "daemon running"
    try:
        for attempt in (1, 2):
            started = subprocess.run([exe, "-d"], env=env, capture_output=True, text=True, timeout=30)
            running = started.returncode != 0
            if running and subprocess.run([exe], input="get_server_list\n", env=env, capture_output=True,
                                          text=True, timeout=30).returncode:
                return None, f"mps: daemon did not start (rc {started.returncode}: {started.stderr[-300:]})"
            failure = mps_client_failure(env)
            if not failure:
                break
            stop_mps(extra)
            if not running or attempt == 2:
                return None, f"mps: a JAX client failed through it ({failure}); processes time-slice the GPU"
            how = "a daemon already running failed a client, so it was replaced"
    except (OSError, subprocess.TimeoutExpired) as err:
        stop_mps(extra)
        return None, f"mps: {type(err).__name__}: {err}; processes time-slice the GPU"
    if running:
        how = "a daemon already running on this pipe folder reused"
    return extra, f"mps: {how} ({extra['CUDA_MPS_PIPE_DIRECTORY']}); sweeps share the GPU"


def stop_mps(extra):
    exe = _mps_exe()
    if exe:
        try:
            subprocess.run([exe], input="quit\n", env=dict(os.environ, **extra), text=True,
                           capture_output=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            pass
