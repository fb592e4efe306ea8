"""Runs a validated `SweepSpec`: per task and group one vmapped program over [configs, seeds],
in jitted chunks of iterations with a checkpoint and a progress line after each, then the final
evaluation, the random baseline, and the run directory's files.

Run directory:
  config.json            the validated sweep (rerun identity, the command, thesis reference numbers)
  checkpoints/<task>__<group>/<iteration>/   orbax checkpoints (state + metrics so far)
  parts/<task>__<group>.npz, parts/random__<task>.json   finished pieces (a rerun skips them)
  metrics.npz, results.json, summary.md, summary.csv, normalized.csv, plots/*.png   (report.py)

Ctrl-C / SIGTERM: the chunk in flight is finished and checkpointed, then the sweep stops (exit 130);
a second one stops at once (experiments/interrupts.py). Test hook: MMPO_SWEEP_STOP_AFTER_CHUNKS=N
stops right after the N-th checkpoint; N:kill instead kills the process (SIGKILL) there, as an
out-of-memory kill would.

`run_sweep(spec, only=(task, group))` runs one piece and writes no report, `run_baseline(spec, task)`
one task's random-action baseline: the worker processes of experiments/workers.py run them side by
side, and their parent calls `finish` once.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import sys
import time
import warnings

import jax
import numpy as np

from experiments import files, interrupts, tensorboard
from experiments.spec import NON_IDENTITY, SweepSpec, UsageError, differences
from mmpo_jax import api, config, sharding
from mmpo_jax.checkpoint import Checkpointer, CheckpointError

STOP_ENV = "MMPO_SWEEP_STOP_AFTER_CHUNKS"
PROCESS_ENV = "MMPO_SWEEP_PROCESS"
MERGE_TIMEOUT_ENV = "MMPO_SWEEP_MERGE_TIMEOUT"


# --------------------------------------------------------------------------------- run directory

def check_outputs(spec: SweepSpec) -> None:
    """Everything the sweep will write can be written (`check_run_dir`, TensorBoard); else UsageError."""
    check_run_dir(spec)
    if spec.tensorboard and tensorboard.missing():
        raise UsageError(tensorboard.missing())


def check_run_dir(spec: SweepSpec) -> None:
    """`out` must be creatable, and an existing `out` a run directory of the same sweep (else
    UsageError naming what is wrong or differs; nothing written)."""
    out = spec.out
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"out={out} exists and is not a directory")
    why = files.creatable(out)
    if why:
        raise UsageError(f"out={out} cannot be used: {why}; choose another out=")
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
    diffs = differences({k: old.get(k) for k in keys}, {k: new[k] for k in keys})
    if diffs:
        raise UsageError(f"out={out} holds a different sweep than this command; to resume it, rerun its "
                         f"command: {old.get('command')}\ndifferences:\n  " + "\n  ".join(diffs[:20])
                         + (f"\n  ... and {len(diffs) - 20} more" if len(diffs) > 20 else ""))


# --------------------------------------------------------------------------------------- helpers

_stack_hparams, _seed_keys = api.stack_hparams, api.seed_keys  # the names tests use


def _fmt_time(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


RELAY_MARK = "\x1e"  # starts a progress line of a worker (progress=relay), for its parent to place


class Progress:
    """Progress lines and messages: mode on, off, auto (in place on a terminal) or relay (each
    progress line on its own line, after RELAY_MARK: a worker's, read by experiments.workers)."""

    def __init__(self, mode: str):
        self.tty = sys.stdout.isatty()
        self.mode = mode
        self.inplace = mode == "auto" and self.tty
        self._open = False

    def line(self, text: str) -> None:
        if self.mode == "off":
            return
        if self.mode == "relay":
            sys.stdout.write(RELAY_MARK + text + "\n")
        elif self.inplace:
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


# ------------------------------------------------------------------------------------ placement

@dataclasses.dataclass
class Placement:
    """This process's place in the sweep: the local devices its runs are sharded over and, with
    several processes (hosts), its index; each group's flat runs axis is split over the processes."""
    devices: list
    process_index: int = 0
    process_count: int = 1

    @property
    def multi(self) -> bool:
        return self.process_count > 1

    def share(self, n: int) -> range:
        return sharding.split_runs(n, self.process_index, self.process_count)

    def host_name(self, index: int | None = None) -> str:
        return f"host{self.process_index if index is None else index}of{self.process_count}"


def make_placement(spec: SweepSpec, environ=None) -> Placement:
    """Start jax.distributed if asked (before any computation) and pick the devices; UsageError if
    that fails. Test hook MMPO_SWEEP_PROCESS=i/n: act as process i of n without jax.distributed."""
    env = os.environ if environ is None else environ
    hook = env.get(PROCESS_ENV)
    if hook:
        try:
            index, count = (int(x) for x in hook.split("/"))
            sharding.split_runs(1, index, count)
        except ValueError:
            raise UsageError(f"{PROCESS_ENV}={hook!r}: expected INDEX/COUNT, e.g. 0/2") from None
    elif sharding.distributed_requested(spec.distributed, env):
        try:
            index, count = sharding.initialize_distributed(env)
        except Exception as e:  # jax raises ValueError/RuntimeError/XlaRuntimeError
            raise UsageError(f"distributed={spec.distributed}: jax.distributed.initialize() failed "
                             f"({type(e).__name__}: {e}); set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES "
                             f"and JAX_PROCESS_ID (docs/MULTI_GPU.md), or distributed=off") from None
    else:
        index, count = 0, 1
    try:
        devices = sharding.resolve_devices(spec.devices)
    except ValueError as e:
        raise UsageError(str(e)) from None
    return Placement(devices, index, count)


def host_part_path(out: str, task: str, group: str, index: int, count: int) -> str:
    return os.path.join(out, "parts", f"{task}__{group}__host{index}of{count}.npz")


def split_on_disk(out: str, task: str, group: str) -> int | None:
    """The block count a piece already has in run directory `out`: K where block parts or
    checkpoints of its runs split K ways exist (`host_part_path`, checkpoints/<task>__<group>__host<i>of<K>),
    1 where the whole piece's checkpoints exist, None for neither. A resumed piece keeps its split,
    so that it ends where the uninterrupted sweep would, whichever worker count resumes it."""
    pattern = re.compile(rf"{re.escape(task)}__{re.escape(group)}__host\d+of(\d+)(\.npz)?")
    for folder in ("parts", "checkpoints"):
        path = os.path.join(out, folder)
        for name in sorted(os.listdir(path)) if os.path.isdir(path) else []:
            m = pattern.fullmatch(name)
            if m:
                return int(m.group(1))
    return 1 if os.path.isdir(os.path.join(out, "checkpoints", f"{task}__{group}")) else None


def fold_part(flat: dict[str, np.ndarray], C: int, S: int) -> dict[str, np.ndarray]:
    """A job's results over the flat runs axis (run i = config i // S, seed i % S) -> [C, S, ...]."""
    return {k: (v.reshape((C, S) + v.shape[1:]) if k.startswith(("m/", "eval/")) else v)
            for k, v in flat.items() if k != "runs"}


def merge_host_parts(parts: list[dict[str, np.ndarray]], C: int, S: int) -> dict[str, np.ndarray]:
    """Host parts (each: its runs' results and their flat indices under "runs") -> one part
    [C, S, ...]. Every run must appear exactly once. Timing: the hosts ran side by side, so
    compile, training and evaluation times are the slowest host's, env steps their sum."""
    runs = np.concatenate([p["runs"] for p in parts])
    if sorted(runs.tolist()) != list(range(C * S)):
        raise ValueError(f"host parts cover runs {sorted(runs.tolist())}, expected 0..{C * S - 1} once each")
    order = np.argsort(runs)
    flat = {k: np.concatenate([p[k] for p in parts])[order]
            for k in parts[0] if k.startswith(("m/", "eval/"))}
    t = np.stack([p["timing"] for p in parts])
    flat["timing"] = np.array([t[:, 0].max(), t[:, 1].max(), t[:, 2].sum(), t[:, 3].max()], np.float64)
    flat["devices"] = np.array([sum(int(p["devices"][0]) for p in parts), len(parts)], np.int64)
    for k in ("device_kind", "static"):  # the same on every host
        if k in parts[0]:
            flat[k] = parts[0][k]
    return fold_part(flat, C, S)


# ------------------------------------------------------------------------------------- one job


def env_identity(env) -> dict:
    """Env settings a run's checkpoints must match besides its StaticConfig: MJX's Cholesky choice
    (`envs.make`'s `cholesky`; rounding-level differences, but a resumed run must end where the
    uninterrupted one would). Stored only when it is not "jax", the choice of every run before
    envs.DEFAULT_CHOLESKY, so those checkpoints still resume with `cholesky="jax"` and, under
    another choice, refuse with an error naming `cholesky`. Likewise MJX's solver iteration cap
    (`envs.DEFAULT_SOLVER_ITERATIONS`, or the sweep key solver_iterations) when it is not brax's:
    IP, Reacher and Swimmer checkpoints written at brax's value before the caps existed refuse to
    resume under them, with an error naming `solver_iterations` (their physics differ)."""
    choice = getattr(env, "cholesky", "jax")
    out = {} if choice == "jax" else {"cholesky": choice}
    brax_iterations = getattr(env, "brax_solver_iterations", None)
    if brax_iterations is not None and int(env.sys.opt.iterations) != brax_iterations:
        out["solver_iterations"] = int(env.sys.opt.iterations)
    return out


def run_job(spec: SweepSpec, task: str, group, runs: range, ck_dir: str, progress: Progress, stop: dict,
            devices: list, tag: str | None = None) -> dict:
    """Train runs `runs` (flat indices into configs x seeds) of one group on one task, evaluate them.

    The runs form one vmapped program whose runs axis is sharded over `devices` (`mmpo_jax.api.plan`;
    padded to a multiple of their count by repeating runs). After each chunk: a checkpoint, the
    TensorBoard events (spec.tensorboard) and a progress line. Checkpoints hold only the real runs,
    as [configs, seeds, ...] when `runs` is the whole group, else as [len(runs), ...].
    `tag` labels its lines (default TASK/GROUP).
    Returns the flat results: m/<metric> [r, iterations], eval/<k> [r], timing, devices.
    """
    static = spec.static_config(group, task)
    program = api.plan(static, group.points, spec.seeds, runs, devices)
    C, S, r = len(group.points), len(spec.seeds), len(runs)
    lead = (C, S) if r == C * S else (r,)
    tag = tag or f"{task}/{group.name}"
    D = program.num_devices

    def to_disk(tree):  # padded, sharded -> the real runs on the host, laid out as in the checkpoint
        return jax.tree.map(lambda x: x.reshape(lead + x.shape[1:]), api.to_host(program, tree))

    meta = {"task": task, "group": group.name, "algo": group.algo, "static": static.identity(),
            "points": files.jsonable([config.point_identity(p) for p in group.points]), "seeds": spec.seeds,
            **env_identity(program.trainer.env)}
    if r != C * S:
        meta["runs"] = [runs.start, runs.stop]
    ck = Checkpointer(ck_dir, metadata=meta)
    tb = None
    seen = {"nan": np.zeros(r, bool), "so_far": {}}

    def restore(prog, fresh):  # the latest checkpoint, if any; then the TensorBoard files from there
        nonlocal tb
        resumed = _restore(ck, prog, fresh, to_disk, lead, r)
        if resumed is not None:
            seen["nan"], seen["so_far"] = resumed.metrics["nan"][:, -1] > 0, dict(resumed.metrics)
            progress.say(f"[{tag}] resumed from checkpoint at iteration {resumed.done}/{static.num_iterations}")
        if spec.tensorboard:
            tb = tensorboard.job_writer(spec.out, task, group, program.config_of, program.seeds,
                                        config.ALGO_HPARAMS[group.algo])
            if resumed is not None:
                tb.write(resumed.metrics)
        return resumed

    where = _placement_words(runs, C * S, D, program.padded)

    def on_compile(n, compiled, seconds):
        stop["request"].check()  # asked to stop while compiling: nothing computed yet to keep
        progress.say(f"[{tag}] compiled a chunk of {n} iterations for {C} config(s) x {S} seed(s) "
                     f"in {seconds:.1f} s{where}")
        split = sharding.check_split(compiled, program.sharding)
        if D > 1 and (not split["outputs_split"] or split["collectives"]):
            progress.say(f"[{tag}] warning: the runs axis is not cleanly split over {D} devices "
                         f"(outputs split: {split['outputs_split']}, collectives: {split['collectives']})")

    def on_chunk(c: api.Chunk):
        so_far = seen["so_far"]
        for k, v in c.metrics.items():
            so_far[k] = np.concatenate([so_far[k], v], axis=1) if k in so_far else v
        t = c.timing
        ck.save(c.done, {"state": to_disk(c.state),
                         "metrics": {k: v.reshape(lead + (c.done,)) for k, v in so_far.items()}},
                info={"timing": {"compile_s": t.compile_s, "run_s": t.run_s, "run_iters": t.run_iters}})
        if tb is not None:
            tb.write(c.metrics)
        _report_chunk(progress, tag, static, group, program.seeds, program.config_of, c.metrics, c.done,
                      c.total, t.run_s, t.run_iters, seen["nan"])
        stop["request"].check()  # asked to stop while this chunk ran: it is checkpointed now
        stop["chunks"] += 1
        if stop["limit"] is not None and stop["chunks"] >= stop["limit"]:
            if stop.get("kill"):
                os.kill(os.getpid(), signal.SIGKILL)
            raise KeyboardInterrupt(f"{STOP_ENV}={stop['limit']}")

    try:
        out = api.run(program, spec.checkpoint_every or api.auto_chunk(static.num_iterations),
                      restore=restore, on_compile=on_compile, on_chunk=on_chunk)
    finally:
        ck.close()
        if tb is not None:
            tb.close()

    t = out.timing
    part = {f"m/{k}": v for k, v in out.metrics.items()}
    part.update({f"eval/{k}": v for k, v in out.evaluation.items()})
    part["timing"] = np.array([t.compile_s, t.run_s, t.run_iters * static.steps_per_iter * r, out.eval_s], np.float64)
    part["devices"] = np.array([D, 1], np.int64)
    part["device_kind"] = np.array(str(devices[0].device_kind))
    part["static"] = np.array(json.dumps(files.jsonable(static.to_dict())))  # resolved, the task's defaults in
    part["runs"] = np.asarray(runs, np.int64)
    sps = t.run_iters * static.steps_per_iter * r / t.run_s if t.run_s > 0 else float("nan")
    progress.say(f"[{tag}] done: {static.num_iterations} iterations, compile {t.compile_s:.1f} s, run {t.run_s:.1f} s "
                 f"({sps:,.0f} env steps/s over {r} runs{f' on {D} devices' if D > 1 else ''}), "
                 f"evaluation {out.eval_s:.1f} s")
    return part


def _restore(ck: Checkpointer, program, fresh, to_disk, lead: tuple, r: int) -> api.Resume | None:
    """The latest checkpoint as an `api.Resume` (None when there is none; CheckpointError when it
    is unreadable or belongs to another run)."""
    last = ck.latest_step()
    if last is None:
        return None
    names = api.metric_names(program, fresh)
    target = {"state": to_disk(fresh), "metrics": {k: np.zeros(lead + (last,), np.float32) for k in names}}
    done, restored = ck.restore(target, last)
    flat = jax.tree.map(lambda x: x.reshape((r,) + x.shape[len(lead):]), restored["state"])
    before = ck.restored_info.get("timing", {})
    timing = api.Timing(float(before.get("compile_s", 0.0)), float(before.get("run_s", 0.0)),
                        int(before.get("run_iters", 0)))
    return api.Resume(done, api.to_device(program, flat), {k: restored["metrics"][k].reshape(r, -1) for k in names},
                      timing)


def _placement_words(runs: range, total: int, D: int, padded: int) -> str:
    share = f" (runs {runs.start}..{runs.stop - 1} of {total})" if len(runs) != total else ""
    if D == 1:
        return share
    pad = f", {padded - len(runs)} padding" if padded != len(runs) else ""
    return f"{share}, sharded over {D} devices ({padded // D} run(s) per device{pad})"


def _report_chunk(progress, tag, static, group, seeds, cfg_of, m, done, n_total, run_s, run_iters, nan_seen):
    ret = m["episode_return"]  # [r, n]
    with warnings.catch_warnings():  # all-NaN slices (no episode finished yet) are expected
        warnings.simplefilter("ignore", RuntimeWarning)
        latest = [np.nanmean(ret[cfg_of == c][:, -max(1, ret.shape[1] // 2):]) for c in np.unique(cfg_of)]
    nan = m["nan"][:, -1] > 0
    for i in np.nonzero(nan & ~nan_seen)[0]:
        first = int(np.argmax(m["nan"][i] > 0)) + done - ret.shape[1] + 1
        progress.say(f"[{tag}] NaN in '{group.labels[cfg_of[i]]}' seed {seeds[i]} (iteration {first}); "
                     f"its results are marked, the other runs go on")
    nan_seen |= nan
    steps = done * static.steps_per_iter
    sps = run_iters * static.steps_per_iter / run_s if run_s > 0 else float("nan")
    eta = (n_total - done) * (run_s / max(run_iters, 1))
    finite = [x for x in latest if math.isfinite(x)]
    rtxt = (f"return {np.mean(finite):.1f}" + (f" (best point {max(finite):.1f})" if len(finite) > 1 else "")
            if finite else "return n/a")
    progress.line(f"[{tag}] {steps:,}/{n_total * static.steps_per_iter:,} steps per run "
                  f"({100 * done / n_total:.0f}%) | {sps:,.0f} steps/s per run, {sps * len(seeds):,.0f} total | "
                  f"{rtxt} | ETA {_fmt_time(eta)}")


def random_baseline(spec: SweepSpec, task: str) -> dict:
    from mmpo_jax.evaluate import make_random_baseline

    static = spec.static_config(spec.groups[0], task)
    fn = jax.jit(jax.vmap(make_random_baseline(static)))
    per_seed = np.asarray(jax.device_get(fn(api.seed_keys(spec.seeds, 2))), np.float64)
    return {"mean": float(np.mean(per_seed)), "per_seed": per_seed.tolist(),
            "episodes": static.eval_episodes}


# ------------------------------------------------------------------------------------ the sweep

def prepare_run_dir(spec: SweepSpec) -> bool:
    """Create the run directory and its config.json (kept when it exists); exit 2 when it cannot be
    written. Returns whether config.json is new: this invocation then computes every piece itself."""
    cfg_path = os.path.join(spec.out, "config.json")
    try:
        os.makedirs(spec.out, exist_ok=True)
        if os.path.exists(cfg_path):
            return False
        files.atomic_write_json(cfg_path, spec.to_json())
        return True
    except OSError as e:
        print(f"error: out={spec.out} cannot be written ({e.strerror or e}); choose another out=", file=sys.stderr)
        raise SystemExit(2)


def run_sweep(spec: SweepSpec, only: tuple[str, str] | None = None,
              block: tuple[int, int] | None = None) -> int:
    """Run every piece (task x group) not yet finished, each task's random-action baseline first, then
    write the report; with `only` (task, group name), that piece alone, without baseline or report;
    with `block` (i, k) as well, block i of its runs split k ways (`host_part_path`), as a worker of
    `workers=N` runs a piece split over several workers (experiments/workers.py merges the blocks)."""
    progress = Progress(spec.progress)
    try:
        place = make_placement(spec)  # before anything is created or computed
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    if block is not None:
        if only is None or place.multi:
            raise ValueError("a block of a piece runs with `only` in a single-process sweep")
        place = Placement(place.devices, *block)
    t_start = time.perf_counter()
    fresh = prepare_run_dir(spec)
    if spec.tensorboard and only is None:
        progress.say(f"live curves: tensorboard --logdir {os.path.join(spec.out, tensorboard.SUBDIR)}")
    with interrupts.deferred(interrupts.StopRequest(progress.say)) as request:
        return _run_sweep(spec, progress, t_start, place, only, fresh, request, block)


def _jobs(spec: SweepSpec):
    for task in spec.tasks:
        for group in spec.groups:
            yield task, group, os.path.join(spec.out, "parts", f"{task}__{group.name}.npz")


def ensure_random_baseline(spec: SweepSpec, task: str, progress: Progress) -> None:
    """parts/random__<task>.json (`rundir.random_path`), computed unless it exists."""
    from experiments import rundir

    rpath = rundir.random_path(spec.out, task)
    if os.path.exists(rpath):
        return
    t0 = time.perf_counter()
    rb = random_baseline(spec, task)
    files.atomic_write_json(rpath, rb)
    progress.say(f"[{task}] random-action baseline: {rb['mean']:.2f} ({rb['episodes']} episodes x "
                 f"{len(spec.seeds)} seeds, {time.perf_counter() - t0:.1f} s with compile)")


def run_baseline(spec: SweepSpec, task: str) -> int:
    """parts/random__<task>.json (`ensure_random_baseline`) alone: 0, or 130 when interrupted (the
    file is written whole or not at all)."""
    try:
        ensure_random_baseline(spec, task, Progress(spec.progress))
    except KeyboardInterrupt:
        return 130
    return 0


def _run_sweep(spec: SweepSpec, progress: Progress, t_start: float, place: Placement, only,
               fresh: bool, request: interrupts.StopRequest, block: tuple[int, int] | None = None) -> int:
    limit = os.environ.get(STOP_ENV)
    stop = {"chunks": 0, "limit": int(limit.split(":")[0]) if limit else None,
            "kill": bool(limit) and limit.endswith(":kill"), "request": request}
    if (place.multi and block is None) or len(place.devices) > 1:
        progress.say(f"process {place.process_index} of {place.process_count}: runs sharded over "
                     f"{len(place.devices)} {place.devices[0].platform} device(s)"
                     + (" (each host trains its block of every group's runs)" if place.multi else ""))
    try:
        for task in spec.tasks:
            if only is not None and task != only[0]:
                continue
            request.check()
            if place.process_index == 0 and only is None:
                ensure_random_baseline(spec, task, progress)
            for group in spec.groups:
                if only is not None and group.name != only[1]:
                    continue
                part_path = os.path.join(spec.out, "parts", f"{task}__{group.name}.npz")
                if os.path.exists(part_path):
                    progress.say(f"[{task}/{group.name}] already finished (parts/{os.path.basename(part_path)})")
                    continue
                request.check()
                _run_share(spec, task, group, part_path, place, progress, stop, block is not None)
        if only is not None:
            return 0
        if place.multi:
            if place.process_index != 0:
                progress.say(f"{place.host_name()}: this host's runs are done; process 0 merges the parts "
                             f"and writes the report in {spec.out}")
                return 0
            merge_parts(spec, place, progress, check=request.check)
    except KeyboardInterrupt:
        progress.say(f"interrupted after {time.perf_counter() - t_start:.1f} s; rerun the same command to resume "
                     f"from the last checkpoint in {spec.out}")
        return 130
    except CheckpointError as e:
        progress.say("")
        print(f"error: {e}\nmove {spec.out}/checkpoints away (or choose another out=) to start over",
              file=sys.stderr)
        raise SystemExit(2)
    except TimeoutError as e:
        print(f"error: {e}; rerun the same command on process 0 once the other hosts are done", file=sys.stderr)
        return 1
    finish(spec, progress, t_start, fresh)
    return 0


def finish(spec: SweepSpec, progress: Progress, t_start: float, fresh: bool = False) -> None:
    """Every piece is finished: metrics.npz, results.json, the report and its summary on the console.
    results.json's "wall": this invocation's seconds up to the report, and whether it ran every piece
    itself (`fresh`: its run directory was new), i.e. whether they are the whole sweep's wall time."""
    from experiments import report, rundir

    wall = {"wall_s": round(time.perf_counter() - t_start, 1), "one_invocation": bool(fresh)}
    rundir.assemble(spec.out, fallback_device=str(jax.devices()[0].device_kind), wall=wall)
    paths = report.write_report(spec.out)
    progress.say(f"total wall time {time.perf_counter() - t_start:.1f} s")
    progress.say(report.console_summary(spec.out))
    tables = [p for p in paths if not p.endswith(".png")]
    plots = [p for p in paths if p.endswith(".png")]
    progress.say(f"summary: {tables[0]}  (also {', '.join(os.path.basename(p) for p in tables[1:])})\n"
                 f"plots:   {', '.join(plots)}\n"
                 f"regenerate with: python -m experiments.report {spec.out}")


def _run_share(spec, task, group, part_path, place: Placement, progress, stop, worker_block: bool = False) -> None:
    """This process's runs of one job: the whole group (one process) -> parts/<task>__<group>.npz;
    a block of it (several hosts, or a worker's block) -> parts/<task>__<group>__host<i>of<n>.npz,
    merged by process 0 (`merge_parts`) or by the workers' parent (`merge_piece`). A worker's block
    labels its lines TASK/GROUP#<i+1>of<n>."""
    C, S = len(group.points), len(spec.seeds)
    ck_dir = os.path.join(spec.out, "checkpoints", f"{task}__{group.name}")
    if not place.multi:
        k = split_on_disk(spec.out, task, group.name) or 1
        if k > 1:  # begun as blocks by workers: resume them one after another, then merge
            for i in range(k):
                _run_share(spec, task, group, part_path, Placement(place.devices, i, k), progress, stop, True)
            merge_piece(spec, task, group, k, progress)
            return
        part = run_job(spec, task, group, range(C * S), ck_dir, progress, stop, place.devices)
        files.atomic_savez(part_path, fold_part(part, C, S))
        return
    runs = place.share(C * S)
    host_path = host_part_path(spec.out, task, group.name, place.process_index, place.process_count)
    if not runs:
        progress.say(f"[{task}/{group.name}] {C * S} run(s) for {place.process_count} hosts: none for "
                     f"{place.host_name()}")
    elif os.path.exists(host_path):
        progress.say(f"[{task}/{group.name}] {place.host_name()}'s runs already finished "
                     f"(parts/{os.path.basename(host_path)})")
    else:
        tag = f"{task}/{group.name}#{place.process_index + 1}of{place.process_count}" if worker_block else None
        part = run_job(spec, task, group, runs, f"{ck_dir}__{place.host_name()}", progress, stop, place.devices,
                       tag)
        files.atomic_savez(host_path, part)


def block_paths(spec: SweepSpec, task: str, group, count: int) -> list[str]:
    """The block parts of a piece whose runs are split `count` ways (`sharding.split_runs`; a block
    without runs has none)."""
    n = len(group.points) * len(spec.seeds)
    return [host_part_path(spec.out, task, group.name, i, count)
            for i in range(count) if len(sharding.split_runs(n, i, count))]


def merge_piece(spec: SweepSpec, task: str, group, count: int, progress: Progress, what: str = "block(s)"
                ) -> list[str]:
    """parts/<task>__<group>.npz from the piece's `count` block parts (`merge_host_parts`), written
    atomically once all exist; returns the block parts still missing (nothing written then)."""
    paths = block_paths(spec, task, group, count)
    absent = [p for p in paths if not os.path.exists(p)]
    if absent:
        return absent
    merged = merge_host_parts([files.load_npz(p) for p in paths], len(group.points), len(spec.seeds))
    files.atomic_savez(os.path.join(spec.out, "parts", f"{task}__{group.name}.npz"), merged)
    progress.say(f"[{task}/{group.name}] merged the parts of {len(paths)} {what}")
    return []


def merge_parts(spec: SweepSpec, place: Placement, progress: Progress, poll_s: float = 5.0,
                check=lambda: None) -> None:
    """Process 0: wait until every host's part of every job exists, then merge each job's parts into
    parts/<task>__<group>.npz (what `rundir.assemble` reads). MMPO_SWEEP_MERGE_TIMEOUT=seconds gives up
    (TimeoutError) instead of waiting for ever; `check` is called between polls (a stop request
    raises there)."""
    timeout = float(os.environ.get(MERGE_TIMEOUT_ENV) or "inf")
    t0, told = time.perf_counter(), -math.inf
    while True:
        missing = []
        for task, group, part_path in _jobs(spec):
            if not os.path.exists(part_path):
                missing += merge_piece(spec, task, group, place.process_count, progress, "host(s)")
        if not missing:
            return
        waited = time.perf_counter() - t0
        if waited > timeout:
            raise TimeoutError(f"after {waited:.0f} s still missing: {', '.join(missing)}")
        if waited - told >= 60:
            told = waited
            progress.say(f"waiting for {len(missing)} part(s) of other hosts: "
                         + ", ".join(os.path.relpath(p, spec.out) for p in missing[:4])
                         + (" ..." if len(missing) > 4 else ""))
        time.sleep(poll_s)
        check()
