"""Train a grid of hyperparameters x seeds for one task and algorithm from Python: `train_grid`.

    import mmpo_jax
    result = mmpo_jax.train_grid("mmpo", "point_mass", grid={"eps": [0.01, 0.02]}, seeds=[0, 1],
                                 total_steps=4096, steps_per_iter=512)
    result.metrics["episode_return"]      # [configs, seeds, iterations]
    result.evaluation["sampled_return"]   # [configs, seeds]: the final-score protocol
    result.params["policy"]               # leaves [configs, seeds, ...]

Every configuration x seed pair is one run; all runs form one vmapped program whose runs axis is
sharded over the local devices (padded by repeating runs, `mmpo_jax.sharding`), compiled once per
chunk length and run in chunks of iterations. The sweep (`python -m experiments.sweep`) drives the
same pieces, `plan` and `run`, adding checkpoints, progress lines and TensorBoard files through
`run`'s callbacks.
"""

from __future__ import annotations

import itertools
import math
import os
import threading
import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mmpo_jax import config, sharding
from mmpo_jax.config import ConfigError, Hyperparams, StaticConfig

__all__ = ["GridResult", "GridProgram", "Timing", "Chunk", "Resume", "train_grid", "grid_points", "plan", "run",
           "auto_chunk"]


class Timing(NamedTuple):
    """Seconds spent compiling and running chunks, and the iterations those runs covered."""
    compile_s: float = 0.0
    run_s: float = 0.0
    run_iters: int = 0


class GridProgram(NamedTuple):
    """What `run` needs: the trainer, the runs' hyperparameters and seed keys, laid out on devices.

    Run i of `runs` is configuration `config_of[i]` with seed `seeds[i]`; the device arrays hold
    `padded` rows (a multiple of the device count), the first `len(runs)` of them real."""
    trainer: Any                    # mmpo_jax.train.Trainer
    points: list[dict[str, float]]  # [C] full hyperparameters per configuration
    runs: range                     # flat run indices into configurations x seeds
    config_of: np.ndarray           # [r] configuration index of each run
    seeds: list[int]                # [r] seed of each run
    hparams: Hyperparams            # [padded] on devices
    sharding: Any                   # NamedSharding of the runs axis
    num_devices: int
    padded: int


class Chunk(NamedTuple):
    """What `run`'s `on_chunk` callback receives after each chunk of iterations."""
    done: int                       # iterations finished so far
    total: int                      # iterations of the whole run
    state: Any                      # TrainState, padded and on devices
    metrics: dict[str, np.ndarray]  # this chunk's metrics, [r, chunk iterations] on the host
    timing: Timing


class Resume(NamedTuple):
    """Where a run picks up (what `run`'s `restore` callback returns): iterations done, the state
    (padded, on devices), the metrics so far [r, done] and the timing so far."""
    done: int
    state: Any
    metrics: dict[str, np.ndarray]
    timing: Timing


class GridResult(NamedTuple):
    """The outcome of `train_grid`; array leaves have the leading axes [configs, seeds].

    metrics: per-iteration float32 metrics (see `mmpo_jax.train`): env_steps, episode_return (NaN
      in an iteration in which no episode finished), entropy, kl, nan, and the algorithm's own.
    evaluation: sampled_return and mean_action_return (means over `eval_episodes` episodes of the
      final policy) and their stds over episodes; empty when `evaluate=False`.
    state: the whole final TrainState (parameters, optimizer states, normalisation statistics).
    """
    static: StaticConfig
    points: list[dict[str, float]]
    seeds: list[int]
    state: Any
    metrics: dict[str, np.ndarray]
    evaluation: dict[str, np.ndarray]
    timing: dict[str, float]

    @property
    def params(self) -> dict[str, Any]:
        """The final policy and value parameters and the observation statistics the policy expects."""
        return {"policy": self.state.algo.policy, "value": self.state.algo.value,
                "obs_rms": self.state.collector.obs_rms}


# ------------------------------------------------------------------------------------------ pieces

def grid_points(algo: str, grid: dict[str, Sequence[float]] | Sequence[dict[str, float]] | None = None
                ) -> list[dict[str, float]]:
    """Full hyperparameter dicts of a grid: a dict of value lists (their product, in order), a list
    of per-point overrides, or None (the algorithm's defaults). Keys must be the algorithm's own
    hyperparameters (`config.ALGO_HPARAMS`); `beta=None` is MMPO without the entropy term."""
    if grid is None:
        overrides: list[dict[str, Any]] = [{}]
    elif isinstance(grid, dict):
        keys = list(grid)
        values = [list(v) if isinstance(v, (list, tuple, np.ndarray)) else [v] for v in grid.values()]
        overrides = [dict(zip(keys, combo)) for combo in itertools.product(*values)]
    else:
        overrides = [dict(p) for p in grid]
    config.default_hparams(algo)  # an unknown algo fails here, naming the valid ones
    own = config.ALGO_HPARAMS[algo]
    for over in overrides:
        foreign = sorted(set(over) - set(own))
        if foreign:
            raise ConfigError(f"{', '.join(foreign)} is not a hyperparameter of {algo}; valid: {', '.join(own)}")
    if not overrides:
        raise ConfigError("the grid has no point; give at least one value per key")
    return [config.default_hparams(algo, **over).to_dict() for over in overrides]


def stack_hparams(points: list[dict[str, float]]) -> Hyperparams:
    """[len(points)] float32 Hyperparams."""
    hps = [Hyperparams(**p).as_arrays() for p in points]
    return jax.tree.map(lambda *x: jnp.stack(x), *hps)


def seed_keys(seeds: Sequence[int], stream: int) -> jax.Array:
    """One PRNG key per seed; stream 0 trains, 1 evaluates, 2 draws the random baseline."""
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), stream) if stream else jax.random.PRNGKey(s)
                      for s in seeds])


def host_rows(x: Any, r: int) -> Any:
    """The first r rows of a (possibly sharded) array, copied to the host shard by shard.

    Slicing a sharded array on the device would run an all-gather across the devices; on CPU the
    simulated devices are threads of one pool, and that collective can wait forever for a thread.
    Typed PRNG keys go through their key data and come back as typed keys on the default device."""
    if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        data = np.asarray(jax.device_get(jax.random.key_data(x)))[:r]
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    return np.asarray(jax.device_get(x))[:r]


def auto_chunk(n: int) -> int:
    """Iterations per chunk: a divisor of n giving 8..50 chunks, closest to 20 (one compile), else ceil(n/20)."""
    cands = [d for d in range(1, n + 1) if n % d == 0 and 8 <= n // d <= 50]
    if cands:
        return min(cands, key=lambda d: abs(n // d - 20))
    return max(1, math.ceil(n / 20))


def plan(static: StaticConfig, points: list[dict[str, float]], seeds: Sequence[int], runs: range | None = None,
         devices: Sequence[Any] | None = None, trainer: Any = None) -> GridProgram:
    """Lay out runs `runs` (default: all len(points) x len(seeds)) of one static configuration on
    `devices` (default: every local device; fewer runs than devices use one device per run). On one
    device the rollout resets lazily; split over several it resets every step (`make_trainer`)."""
    from mmpo_jax.train import make_trainer

    C, S = len(points), len(seeds)
    runs = range(C * S) if runs is None else runs
    cfg_of = np.array([i // S for i in runs])
    devs = list(jax.local_devices() if devices is None else devices)[:max(1, len(runs))]
    D = len(devs)
    trainer = trainer if trainer is not None else make_trainer(static, resets="lazy" if D == 1 else "always")
    sh = sharding.runs_sharding(sharding.runs_mesh(devs))
    hps = jax.device_put(sharding.pad(jax.tree.map(lambda x: x[cfg_of], stack_hparams(points)), D), sh)
    return GridProgram(trainer=trainer, points=list(points), runs=runs, config_of=cfg_of,
                       seeds=[seeds[i % S] for i in runs], hparams=hps, sharding=sh, num_devices=D,
                       padded=sharding.padded_size(len(runs), D))


def to_device(program: GridProgram, tree: Any) -> Any:
    """Host arrays [r, ...] -> padded and sharded over the program's devices."""
    return jax.device_put(sharding.pad(tree, program.num_devices), program.sharding)


def to_host(program: GridProgram, tree: Any) -> Any:
    """Padded device arrays -> the real runs' rows [r, ...] on the host."""
    return jax.tree.map(lambda x: host_rows(x, len(program.runs)), tree)


def init_state(program: GridProgram) -> Any:
    """Fresh TrainStates of every run. Initialised on one device, then spread over the program's."""
    keys = sharding.pad(seed_keys(program.seeds, 0), program.num_devices)
    host = jax.device_get((program.hparams, jax.device_put(keys, program.sharding)))
    return jax.device_put(jax.jit(jax.vmap(program.trainer.init))(*host), program.sharding)


def _chunk_fn(program: GridProgram, n: int) -> Callable:
    run_n = jax.vmap(lambda s, h: program.trainer.run(s, h, n))
    return jax.jit(run_n, in_shardings=(program.sharding, program.sharding), out_shardings=program.sharding)


def metric_names(program: GridProgram, state: Any) -> list[str]:
    """The names of the per-iteration metrics, without running anything."""
    return sorted(jax.eval_shape(lambda s, h: jax.vmap(lambda a, b: program.trainer.run(a, b, 1))(s, h)[1],
                                 state, program.hparams))


def _evaluate_fn(program: GridProgram) -> Callable:
    from mmpo_jax.evaluate import make_evaluate

    return jax.jit(jax.vmap(make_evaluate(program.trainer.static, program.trainer.env)),
                   in_shardings=(program.sharding, program.sharding), out_shardings=program.sharding)


def _eval_keys(program: GridProgram) -> jax.Array:
    return to_device(program, seed_keys(program.seeds, 1))


def compile_evaluation(program: GridProgram, state: Any) -> Any:
    """The compiled final-score program for `program`'s runs; `state` may be abstract
    (jax.ShapeDtypeStruct leaves with the runs sharding): nothing runs on the devices."""
    return _evaluate_fn(program).lower(state, _abstract(_eval_keys(program))).compile()


def evaluate_state(program: GridProgram, state: Any, compiled: Any = None) -> dict[str, np.ndarray]:
    """The final-score protocol (`mmpo_jax.evaluate`) for every run -> {name: [r]}; `compiled`: the
    program from `compile_evaluation` (else compiled here)."""
    ev = compiled if compiled is not None else _evaluate_fn(program)
    out = jax.device_get(ev(state, _eval_keys(program)))
    return {k: np.asarray(v, np.float32)[:len(program.runs)] for k, v in out.items()}


def _abstract(tree: Any) -> Any:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


def abstract_state(program: GridProgram) -> Any:
    """The shapes, dtypes and sharding of `init_state(program)`, computed without running it (what
    a program needs to compile against before the state exists)."""
    keys = sharding.pad(seed_keys(program.seeds, 0), program.num_devices)
    shapes = jax.eval_shape(jax.vmap(program.trainer.init), program.hparams, keys)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=program.sharding,
                                                       weak_type=x.weak_type), shapes)


LOW_PRIORITY_NICE = 19
"""The CPU niceness of a compile that may wait for others (the evaluation's, compiled ahead): on a
Linux host shared by several worker processes it takes only the cores the training compiles leave."""


class _Background:
    """`work()` on a daemon thread (XLA compiles without the GIL); `result()` joins it, raises its
    error in the caller's thread, and returns its value and its own duration in seconds. With `nice`
    the thread first lowers its own CPU priority to that niceness (Linux: per thread; elsewhere a
    no-op)."""

    def __init__(self, work: Callable[[], Any], name: str, nice: int | None = None):
        self.out: dict[str, Any] = {}

        def target():
            if nice is not None:
                _lower_thread_priority(nice)
            t0 = time.perf_counter()
            try:
                self.out["value"] = work()
            except BaseException as err:  # raised again, in the caller's thread, by `result`
                self.out["error"] = err
            self.out["seconds"] = time.perf_counter() - t0

        self.thread = threading.Thread(target=target, name=name, daemon=True)
        self.thread.start()

    def result(self) -> tuple[Any, float]:
        self.thread.join()
        if "error" in self.out:
            raise self.out["error"]
        return self.out["value"], self.out["seconds"]


def _lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's niceness to `nice` (never lower it); ignored where the OS has no
    per-thread priorities or refuses."""
    try:
        tid = threading.get_native_id()
        if os.getpriority(os.PRIO_PROCESS, tid) < nice:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
    except (AttributeError, OSError):
        pass


class _AheadCompile:
    """The evaluation program compiled on a background thread at the lowest CPU priority while
    training runs on an accelerator (the devices train meanwhile); on a CPU, where the compile would
    take cores from training, `result` compiles it in place."""

    def __init__(self, program: GridProgram, state: Any, background: bool | None = None):
        self.program, self.abstract, self.job = program, _abstract(state), None
        on_cpu = program.sharding.mesh.devices.flat[0].platform == "cpu"
        self.background = not on_cpu if background is None else background

    @property
    def thread(self) -> threading.Thread | None:
        return None if self.job is None else self.job.thread

    def start(self) -> None:
        if self.job is None and self.background:
            self.job = _Background(lambda: compile_evaluation(self.program, self.abstract), "compile-evaluation",
                                   nice=LOW_PRIORITY_NICE)

    def result(self) -> Any:
        if self.job is None:
            return compile_evaluation(self.program, self.abstract)
        return self.job.result()[0]


def _compile_chunk(program: GridProgram, n: int, state: Any) -> Any:
    """The compiled call of `n` iterations; `state` may be abstract (`abstract_state`)."""
    return _chunk_fn(program, n).lower(state, program.hparams).compile()


# --------------------------------------------------------------------------------------------- run

class RunOutput(NamedTuple):
    """`run`'s result over the flat runs axis: state padded on devices, metrics [r, iterations]."""
    state: Any
    metrics: dict[str, np.ndarray]
    evaluation: dict[str, np.ndarray]
    timing: Timing
    eval_s: float


def run(program: GridProgram, chunk: int | None = None, *, restore: Callable | None = None,
        on_compile: Callable | None = None, on_chunk: Callable | None = None, evaluate: bool = True) -> RunOutput:
    """Train every run of `program` to `static.num_iterations`, `chunk` iterations per jitted call
    (default: all at once), then evaluate the final policies. The first chunk compiles on a background
    thread while the fresh state is built and `restore` reads a checkpoint (its compile time, reported
    to `on_compile` and in `timing`, is the compile's own). On an accelerator the evaluation program
    compiles on a background thread, at the lowest CPU priority, once training's first chunk is
    compiled (`eval_s` then holds only what is left of its compile, and the evaluation itself).

    restore(program, fresh_state) -> Resume | None: where to start (e.g. a checkpoint).
    on_compile(n, compiled, seconds): after a chunk length is compiled.
    on_chunk(Chunk): after every chunk (may raise, e.g. KeyboardInterrupt, to stop).
    Chunks of n and m iterations give the state and metrics of one call of n + m (every key lives
    in the state), so results do not depend on `chunk` or on where a restored run stopped.
    """
    n_total = program.trainer.static.num_iterations
    r = len(program.runs)
    chunk = chunk or n_total
    # the first chunk compiles against the state's shapes while the state itself is built (its own
    # program: the env batch's reset, the networks' init) and any checkpoint is read
    first = _Background(lambda: _compile_chunk(program, chunk, abstract_state(program)), "compile-chunk")
    ahead = None
    try:
        state = init_state(program)
        done, timing, chunks = 0, Timing(), []
        if restore is not None:
            resumed = restore(program, state)
            if resumed is not None:
                done, state, timing = resumed.done, resumed.state, resumed.timing
                chunks.append(resumed.metrics)
        compiled: dict[int, Any] = {}
        ahead = _AheadCompile(program, state) if evaluate else None
        while done < n_total:
            n = min(chunk, n_total - done)
            if n not in compiled:
                if n == chunk and first is not None:
                    compiled[n], dt = first.result()  # dt: the compile's own seconds, overlap included
                    first = None
                else:
                    t0 = time.perf_counter()
                    compiled[n] = _compile_chunk(program, n, state)
                    dt = time.perf_counter() - t0
                timing = timing._replace(compile_s=timing.compile_s + dt)
                if on_compile is not None:
                    on_compile(n, compiled[n], dt)
                if ahead is not None:
                    ahead.start()
            t0 = time.perf_counter()
            state, m = compiled[n](state, program.hparams)
            m = {k: np.asarray(v, np.float32)[:r] for k, v in jax.device_get(m).items()}
            timing = timing._replace(run_s=timing.run_s + time.perf_counter() - t0, run_iters=timing.run_iters + n)
            done += n
            chunks.append(m)
            if on_chunk is not None:
                on_chunk(Chunk(done, n_total, state, m, timing))
    finally:  # the first chunk's compile unused (restored at the end of training), or an error or interrupt
        # came first: a compile still running when the interpreter exits aborts it, so wait it out
        for job in (first, ahead and ahead.job):
            if job is not None:
                job.thread.join()
    metrics = {k: np.concatenate([c[k] for c in chunks], axis=1) for k in chunks[0]} if chunks else {}
    t0 = time.perf_counter()
    evaluation = evaluate_state(program, state, ahead.result()) if evaluate else {}
    return RunOutput(state, metrics, evaluation, timing, time.perf_counter() - t0)


def train_grid(algo: str = "mmpo", task: str = "inverted_pendulum",
               grid: dict[str, Sequence[float]] | Sequence[dict[str, float]] | None = None,
               seeds: Sequence[int] | int = (0,), *, chunk: int | None = None, devices: Sequence[Any] | None = None,
               on_chunk: Callable[[Chunk], None] | None = None, evaluate: bool = True, **static: Any) -> GridResult:
    """Train `algo` on `task` for every grid point x seed and return the final state, the
    per-iteration metrics and the final evaluation, each with leading axes [configs, seeds].

    Args:
      algo: one of `config.ALGOS`. task: an `envs.NAMES` or `envs.TOY_NAMES` entry.
      grid: {name: [values]} (the product of the lists), a list of {name: value} points, or None
        (the algorithm's defaults); names from `config.ALGO_HPARAMS[algo]`.
      seeds: a list of integer seeds, or a count n (seeds 0..n-1).
      chunk: iterations per jitted call (default: all; `auto_chunk` when `on_chunk` is given).
      devices: the devices the runs axis is sharded over (default: every local device).
      on_chunk: called with a `Chunk` after each chunk, e.g. to log or plot live.
      evaluate: run the final-score protocol (`static.eval_episodes` episodes per run).
      **static: `StaticConfig` fields (total_steps, num_envs, steps_per_iter, ...).
    Raises `ConfigError` for a bad value, naming it and the valid choices.
    """
    cfg = config.default_static(algo, task, **static)
    seeds = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds={seeds} must be a non-empty list without repeats (or a count >= 1)")
    points = grid_points(algo, grid)
    program = plan(cfg, points, seeds, devices=devices)
    if chunk is None and on_chunk is not None:
        chunk = auto_chunk(cfg.num_iterations)
    out = run(program, chunk, on_chunk=on_chunk, evaluate=evaluate)
    C, S = len(points), len(seeds)
    fold = lambda x: x.reshape((C, S) + x.shape[1:])  # noqa: E731
    state = jax.tree.map(fold, to_host(program, out.state))
    return GridResult(static=cfg, points=points, seeds=seeds, state=state,
                      metrics={k: fold(v) for k, v in out.metrics.items()},
                      evaluation={k: fold(v) for k, v in out.evaluation.items()},
                      timing={**out.timing._asdict(), "eval_s": out.eval_s})
