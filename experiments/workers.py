"""`workers=N|auto`: a sweep's pieces (one task x one algorithm group: one compiled program each)
side by side as worker processes on one GPU, into one run directory with one report.

The parent starts up to N children `python -m experiments.worker_child TASK GROUP <the sweep's words>`
for the pieces without parts/<task>__<group>.npz (each runs its piece by `runner.run_sweep(spec,
only=...)`), the longest first, then one child per task without parts/random__<task>.json for its
random-action baseline (GROUP `BASELINE`): those short programs run in the processes the shortest
pieces free, so no piece waits for its task's baseline to compile. Where there are more worker slots
than pieces, the longest piece's runs are split into blocks, one child each (`plan_blocks`; the child
gets MMPO_WORKER_BLOCK=I/K and writes parts/<task>__<group>__hostIofK.npz, which the parent merges
into the piece's part); a resumed piece keeps the split it has on disk. The next child starts as one ends,
and relays their lines (tagged [task/group]; progress lines in place on a terminal, after a count
of pieces done and running). Then `runner.finish` writes the report, as one process would. A
failed or killed piece is named, the others go on, the parent exits non-zero, and the same
command resumes it. A worker whose parent is gone (killed outright, say by `timeout -k`) ends
itself within a second (`worker_child.watch_parent`), so the card is free for that rerun. On a GPU each child gets one device and XLA_PYTHON_CLIENT_MEM_FRACTION = F / N
(F: that variable where set, else 0.9); they share the card through an MPS control daemon (its
folders in a temporary folder under /tmp) where `nvidia-cuda-mps-control` starts and serves a JAX
client (or the daemon of CUDA_MPS_PIPE_DIRECTORY where set and a JAX client computes through it),
else as plain processes.
`workers=auto`: one per piece (at most MAX_AUTO) where the runs use one GPU (one visible, or
devices=1), else 1 (CPU, several GPUs sharded over, several hosts).
Each worker runs at a CPU niceness of its start rank (0 for the longest piece, at most MAX_NICE):
the pieces' programs compile at the same time on the host's cores, and the piece that sets the
sweep's length gets the largest share.

Test hooks: MMPO_SWEEP_STOP_PIECE=TASK/GROUP=N (or N:kill) gives that piece's children alone
runner's MMPO_SWEEP_STOP_AFTER_CHUNKS=N (N:kill); MMPO_SWEEP_BLOCKS=TASK/GROUP=K trains that piece
as K blocks whatever `plan_blocks` says.
"""

from __future__ import annotations

import glob
import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

from mmpo_jax import sharding

from experiments import interrupts, rundir, runner
from experiments.spec import SweepSpec, UsageError
from experiments.worker_child import BLOCK_ENV, NICE_ENV, PARENT_ENV

MAX_AUTO = 8
MAX_NICE = 10  # the niceness of the workers started last (each worker: its start rank, at most this)
BASELINE = "@random"  # the GROUP of a task's random-action baseline piece (no group name starts with @)
PIECE_STOP_ENV = "MMPO_SWEEP_STOP_PIECE"
BLOCKS_ENV = "MMPO_SWEEP_BLOCKS"
MEM_FRACTION_ENV = "XLA_PYTHON_CLIENT_MEM_FRACTION"
CUDA_PLUGINS = ("jax_cuda12_plugin", "jax_cuda13_plugin")


# ------------------------------------------------------------------------------------- planning

def pieces(spec: SweepSpec) -> list[tuple[str, str]]:
    """(task, group name) of every piece, in the order one process runs them."""
    return [(task, group.name) for task in spec.tasks for group in spec.groups]


# Training seconds per piece relative to Reacher's, for ordering only: the plain `preset=table3.4` on
# one H100 (benchmarks/nvidia-h100-2026-12-24-table3_4-one-command/: seven pieces of 12 runs x 16 envs
# sharing the card; HalfCheetah and Walker2d from their rates when the run was stopped).
TASK_WEIGHT = {"reacher": 1.0, "inverted_pendulum": 1.6, "swimmer": 2.4, "inverted_double_pendulum": 2.5,
               "hopper": 3.4, "walker2d": 6.7, "halfcheetah": 8.3}


def longest_first(spec: SweepSpec, todo: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """`todo` in the order the workers start the pieces: the longest first (task weight x sequential
    env steps per run, total_steps / num_envs), ties in sweep order, so that with fewer workers than
    pieces the long pieces do not start last (fig3.6: 21 pieces, 8 workers)."""
    return sorted(todo, key=lambda piece: -piece_cost(spec, piece))  # sorted is stable: ties keep their order


def _group(spec: SweepSpec, name: str):
    return next(g for g in spec.groups if g.name == name)


def piece_cost(spec: SweepSpec, piece: tuple[str, str]) -> float:
    """A piece's training time in TASK_WEIGHT units: task weight x sequential env steps per run."""
    task, group = piece
    st = spec.static_config(_group(spec, group), task)
    return TASK_WEIGHT.get(task, 0.1) * st.total_steps / st.num_envs


def _runs(spec: SweepSpec, group: str) -> int:
    return len(_group(spec, group).points) * len(spec.seeds)


def plan_blocks(spec: SweepSpec, todo: list[tuple[str, str]], slots: int) -> dict[tuple[str, str], int]:
    """How many blocks of its runs each piece of `todo` trains in, as workers of its own (1: whole).

    With more worker slots than pieces, the longest piece (`piece_cost` per block) is split one block
    further while a slot is free, it has a run for each block, and it alone sets the sweep's length
    (a tie with another piece stops: splitting one of two equal pieces does not end the sweep
    sooner). A block's env batch is smaller, and an MJX step's latency grows with the batch, so the
    blocks side by side finish sooner than the whole piece. One piece is never split (its runs
    stay one program)."""
    blocks = dict.fromkeys(todo, 1)
    if len(todo) < 2:
        return blocks
    while sum(blocks.values()) < slots:
        per_block = sorted(((piece_cost(spec, p) / k, p) for p, k in blocks.items()), reverse=True)
        (top, piece), second = per_block[0], per_block[1][0]
        if top <= second or blocks[piece] + 1 > _runs(spec, piece[1]):
            break
        blocks[piece] += 1
    return blocks


def missing_baselines(spec: SweepSpec) -> list[tuple[str, str]]:
    """(task, BASELINE) for each task without parts/random__<task>.json, the shortest task first:
    short pieces end first, and a task enters a partial report (`report --partial`) once its
    baseline exists."""
    shortest = dict.fromkeys(t for t, _ in reversed(longest_first(spec, pieces(spec))))
    return [(task, BASELINE) for task in shortest if not os.path.exists(rundir.random_path(spec.out, task))]


def gpu_count(environ=os.environ) -> int:
    """GPUs JAX would use, found without starting a JAX backend (which would take GPU memory from
    the workers): 0 when JAX_PLATFORMS excludes CUDA or no JAX CUDA plugin is installed, else the
    NVIDIA device nodes, limited by CUDA_VISIBLE_DEVICES."""
    platforms = environ.get("JAX_PLATFORMS", "").lower()
    if platforms and not any(p in platforms for p in ("cuda", "gpu")):
        return 0
    if not any(importlib.util.find_spec(name) for name in CUDA_PLUGINS):
        return 0
    n = len(glob.glob("/dev/nvidia[0-9]*"))
    visible = environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        n = min(n, len([v for v in visible.split(",") if v.strip() and not v.strip().startswith("-")]))
    return n


def _several_processes(spec: SweepSpec, environ) -> bool:
    return bool(environ.get(runner.PROCESS_ENV)) or sharding.distributed_requested(spec.distributed, environ)


def resolve(spec: SweepSpec, environ=os.environ) -> int:
    """The number of worker processes for `spec.workers` (1: the sweep runs in this process).
    UsageError for an explicit N > 1 on several hosts (jax.distributed)."""
    n_pieces = len(pieces(spec))
    if spec.workers == "auto":
        gpus = gpu_count(environ)
        one_gpu = gpus == 1 or (gpus > 1 and spec.devices == 1)
        if n_pieces <= 1 or not one_gpu or _several_processes(spec, environ):
            return 1
        return min(MAX_AUTO, sum(plan_blocks(spec, pieces(spec), MAX_AUTO).values()))
    count = int(spec.workers)
    if count > 1 and _several_processes(spec, environ):
        raise UsageError(f"workers={count}: the workers share one host's GPU, but this launch runs on "
                         f"several processes (distributed={spec.distributed}); use workers=1")
    return max(1, min(count, sum(plan_blocks(spec, pieces(spec), count).values())))


# ---------------------------------------------------------------------------------- environment

def child_env(count: int, gpu: bool, mps: dict | None, environ=os.environ) -> dict[str, str]:
    """The children's environment: unbuffered output, on a GPU the memory share and the MPS variables
    of `mps` (`_start_mps`; a None value removes that variable)."""
    env = dict(environ, PYTHONUNBUFFERED="1")
    env.pop(PIECE_STOP_ENV, None)
    env.pop(BLOCKS_ENV, None)
    if gpu:
        total = float(environ.get(MEM_FRACTION_ENV) or 0.9)
        env[MEM_FRACTION_ENV] = f"{total / count:.3f}"
        for k, v in (mps or {}).items():  # None: the variable is dropped (an MPS daemon not to use)
            if v is None:
                env.pop(k, None)
            else:
                env[k] = v
    return env


def _start_mps(gpu: bool, count: int, environ) -> tuple[dict | None, str | None, str]:
    """(MPS environment or None, temporary folder to remove, message). A daemon named by
    CUDA_MPS_PIPE_DIRECTORY is used as it is if a JAX client computes through it; otherwise the
    children drop its variables and time-slice the GPU."""
    if not gpu or count < 2:
        return None, None, "plain processes" + ("" if gpu else " (no GPU)")
    from experiments.bench.procs import mps_client_failure, start_mps

    if environ.get("CUDA_MPS_PIPE_DIRECTORY"):
        daemon = f"the MPS daemon of CUDA_MPS_PIPE_DIRECTORY={environ['CUDA_MPS_PIPE_DIRECTORY']}"
        try:
            failure = mps_client_failure(dict(environ))
        except (OSError, subprocess.TimeoutExpired) as err:
            failure = f"{type(err).__name__}: {err}"
        if failure:  # e.g. a daemon whose earlier clients were killed: the children go without it
            return ({k: None for k in ("CUDA_MPS_PIPE_DIRECTORY", "CUDA_MPS_LOG_DIRECTORY")}, None,
                    f"{daemon} failed a JAX client ({(failure.strip().splitlines() or [failure])[-1]}); "
                    f"plain processes without it")
        return None, None, daemon

    root = tempfile.mkdtemp(prefix="mmpo-mps-")
    extra, msg = start_mps(root)
    if extra is None:
        shutil.rmtree(root, ignore_errors=True)
    return extra, root if extra else None, msg


def _stop_mps(extra: dict | None, root: str | None) -> None:
    from experiments.bench.procs import stop_mps

    stop_mps(extra)
    shutil.rmtree(root, ignore_errors=True)


def _piece_stop(environ) -> tuple[str, str] | None:
    """MMPO_SWEEP_STOP_PIECE=TASK/GROUP=N[:kill] -> ("TASK/GROUP", "N[:kill]")."""
    hook = environ.get(PIECE_STOP_ENV)
    return hook.rpartition("=")[::2] if hook else None


# -------------------------------------------------------------------------------------- console

class Console:
    """The children's lines on this process' console (one lock: lines never interleave)."""

    def __init__(self, progress: runner.Progress, total: int):
        self.progress, self.total, self.done, self.running = progress, total, 0, 0
        self.lock = threading.Lock()

    def say(self, text: str) -> None:
        with self.lock:
            self.progress.say(text)

    def relay(self, tag: str, line: str, is_err: bool) -> None:
        line = line.rstrip("\n")
        with self.lock:
            if line.startswith(runner.RELAY_MARK):
                text = line[len(runner.RELAY_MARK):]
                if self.progress.inplace:
                    text = f"({self.done}/{self.total} done, {self.running} running) {text}"
                self.progress.line(text)
                return
            text = line if line.startswith("[" + tag.split("/")[0]) else f"[{tag}] {line}"
            if not is_err:
                self.progress.say(text)
                return
            if self.progress._open:  # end the in-place line before a message on stderr
                sys.stdout.write("\n")
                self.progress._open = False
            print(text, file=sys.stderr, flush=True)


CUDA_REFUSED = "Unable to initialize backend 'cuda'"  # jax's words when the child gets no GPU


def failure_advice(saw_cuda_refused: bool, how: str) -> str:
    """What to add to a failed piece's error where its child could not open the GPU (`how`: how the
    workers share the card, `_start_mps`'s message); otherwise nothing."""
    if not saw_cuda_refused:
        return ""
    return (f"; its GPU backend did not start ({how}): an MPS daemon whose earlier clients were killed "
            f"can refuse new ones; stop it (echo quit | nvidia-cuda-mps-control) or run with workers=1")


def _pump(pipe, console: Console, worker: "Worker", is_err: bool) -> None:
    for line in iter(pipe.readline, ""):
        if is_err and CUDA_REFUSED in line:
            worker.cuda_refused = True
        console.relay(worker.tag, line, is_err)
    pipe.close()


class Worker:
    """One child process running one piece, and the threads relaying its stdout and stderr."""

    def __init__(self, spec: SweepSpec, task: str, group: str, env: dict, console: Console,
                 block: tuple[int, int] | None = None):
        self.tag, self.cuda_refused = f"{task}/{group}" + (f"#{block[0] + 1}of{block[1]}" if block else ""), False
        if block:
            env = dict(env, **{BLOCK_ENV: f"{block[0]}/{block[1]}"})
        cmd = [sys.executable, "-m", "experiments.worker_child", task, group, *spec.argv]
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     bufsize=1, start_new_session=True)  # Ctrl-C reaches it through us, once
        self.threads = [threading.Thread(target=_pump, args=(pipe, console, self, is_err), daemon=True)
                        for pipe, is_err in ((self.proc.stdout, False), (self.proc.stderr, True))]
        [t.start() for t in self.threads]

    def finished(self) -> bool:
        done = self.proc.poll() is not None
        [t.join() for t in self.threads if done]
        return done


def _why(rc: int) -> str:
    if rc >= 0:
        return f"exit status {rc}"
    return f"killed by {signal.Signals(-rc).name if -rc in signal.valid_signals() else f'signal {-rc}'}"


# ---------------------------------------------------------------------------------------- parent

def block_counts(spec: SweepSpec, unfinished: list[tuple[str, str]], count: int,
                 environ=os.environ) -> dict[tuple[str, str], int]:
    """Each unfinished piece's block count: the one on disk (`runner.split_on_disk`), else `plan_blocks`'
    (test hook MMPO_SWEEP_BLOCKS=TASK/GROUP=K: K for that piece instead)."""
    planned = plan_blocks(spec, unfinished, count)
    hook = environ.get(BLOCKS_ENV)
    if hook:
        piece, _, k = hook.rpartition("=")
        planned.update({p: int(k) for p in unfinished if "/".join(p) == piece})
    return {p: k if (k := runner.split_on_disk(spec.out, *p)) is not None else planned[p] for p in unfinished}


def _block_queue(spec: SweepSpec, split: dict, progress: runner.Progress) -> list[tuple[str, str, tuple | None]]:
    """(task, group, block) for every piece and block still to train, the longest per block first;
    block None: the whole piece, (i, k): block i of k (those whose part exists are skipped)."""
    queue = []
    for (task, group), k in split.items():
        if k == 1:
            queue.append((piece_cost(spec, (task, group)), task, group, None))
            continue
        done = 0
        for i in range(k):
            if not sharding.split_runs(_runs(spec, group), i, k):
                continue
            if os.path.exists(runner.host_part_path(spec.out, task, group, i, k)):
                done += 1
            else:
                queue.append((piece_cost(spec, (task, group)) / k, task, group, (i, k)))
        progress.say(f"[{task}/{group}] runs split into {k} blocks, one worker each"
                     + (f" ({done} already finished)" if done else ""))
    queue.sort(key=lambda item: -item[0])  # stable: ties keep the sweep's order
    return [(task, group, block) for _, task, group, block in queue]


def run(spec: SweepSpec, count: int, environ=os.environ) -> int:
    """Run the sweep's unfinished pieces in up to `count` worker processes, then the report.
    Returns 0, 130 (interrupted), 2 (a worker refused its input or checkpoint) or 1 (a worker failed)."""
    progress = runner.Progress(spec.progress)
    t_start = time.perf_counter()
    fresh = runner.prepare_run_dir(spec)
    unfinished = []
    for task, group in pieces(spec):
        if os.path.exists(os.path.join(spec.out, "parts", f"{task}__{group}.npz")):
            progress.say(f"[{task}/{group}] already finished (parts/{task}__{group}.npz)")
        else:
            unfinished.append((task, group))
    split = block_counts(spec, unfinished, count, environ)
    baselines = missing_baselines(spec)
    todo = _block_queue(spec, split, progress) + [(t, g, None) for t, g in baselines]
    gpu = gpu_count(environ) > 0
    count = min(count, len(todo)) or 1
    mps, root, how = _start_mps(gpu, count, environ) if todo else (None, None, "")
    env = child_env(count, gpu, mps, environ)
    if todo:
        share = f", each with {MEM_FRACTION_ENV}={env[MEM_FRACTION_ENV]}" if gpu else ""
        extra = f" and {len(baselines)} random-action baseline(s)" if baselines else ""
        programs = len(todo) - len(baselines)
        blocks = f" as {programs} programs" if programs != len(unfinished) else ""
        progress.say(f"workers: {len(unfinished)} piece(s){blocks}{extra} in {count} process(es) at a time"
                     f"{share}; {how}")
    if spec.tensorboard:
        progress.say(f"live curves: tensorboard --logdir {os.path.join(spec.out, runner.tensorboard.SUBDIR)}")
    try:
        failed, interrupted = _schedule(spec, todo, count, env, Console(progress, len(todo)), environ)
    finally:
        if root:
            _stop_mps(mps, root)
    for tag, rc, refused in failed:
        print(f"error: piece {tag} failed ({_why(rc)}); rerun the same command to resume it from its "
              f"last checkpoint in {spec.out}{failure_advice(refused, how)}", file=sys.stderr)
    if interrupted:
        progress.say(f"interrupted after {time.perf_counter() - t_start:.1f} s; rerun the same command to resume "
                     f"from the last checkpoints in {spec.out}")
        return 130
    if failed:
        return 2 if any(rc == 2 for _, rc, _ in failed) else 1
    for (task, group), k in split.items():
        if k > 1 and runner.merge_piece(spec, task, _group(spec, group), k, progress):
            print(f"error: piece {task}/{group}: block parts missing after its workers ended; rerun the "
                  f"same command to run them", file=sys.stderr)
            return 1
    for task in spec.tasks:  # normally written by the task's baseline piece
        runner.ensure_random_baseline(spec, task, progress)
    runner.finish(spec, progress, t_start, fresh)
    return 0


def _schedule(spec, todo, count, env, console, environ) -> tuple[list[tuple[str, int, bool]], bool]:
    """Keep up to `count` workers running until `todo` is done; ([(failed piece, rc, whether its GPU
    backend was refused)], interrupted).
    Ctrl-C or SIGTERM: SIGINT to every worker (each finishes and checkpoints its chunk in flight,
    then stops) and no new ones; a second one: SIGKILL."""
    stop_hook = _piece_stop(environ)
    pending, running, failed, signals, started = list(todo), [], [], 0, 0
    main_thread = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, interrupts.raise_interrupt) if main_thread else None
    try:
        while pending or running:
            try:
                while pending and len(running) < count and not signals:
                    task, group, block = pending.pop(0)
                    child = dict(env, **{PARENT_ENV: str(os.getpid()), NICE_ENV: str(min(started, MAX_NICE))})
                    if stop_hook and stop_hook[0] == f"{task}/{group}":
                        child[runner.STOP_ENV] = stop_hook[1]
                    running.append(Worker(spec, task, group, child, console, block))
                    started += 1
                    console.running = len(running)
                for w in [w for w in running if w.finished()]:
                    running.remove(w)
                    console.running = len(running)
                    if w.proc.returncode == 0:
                        console.done += 1
                    elif not signals:
                        failed.append((w.tag, w.proc.returncode, w.cuda_refused))
                        console.say(f"[{w.tag}] worker failed ({_why(w.proc.returncode)}); "
                                    f"the other pieces go on")
                time.sleep(0.05)
            except KeyboardInterrupt:
                signals += 1
                pending = []
                for w in [w for w in running if w.proc.poll() is None]:
                    w.proc.send_signal(signal.SIGINT if signals == 1 else signal.SIGKILL)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, old)
    return failed, signals > 0
