"""Session fixtures and xdist grouping shared by the test files (conventions: tests/README.md).

- `jax_compilation_cache` (autouse, session): JAX's persistent compilation cache in
  .pytest_cache (kept between runs, shared by the xdist workers), so a program compiled once, by
  any test, worker or earlier run, is loaded instead of compiled again.
- `mjx` (session): each MJX task built once and its rollout program compiled once per process;
  `mjx.env(name, **make_kwargs)` and `mjx.rollout(name, keys, actions, resets="always", **make_kwargs)`.
- `child_env` (session): the environment for a child process (`python -m experiments.sweep`, a
  script): this checkout first on the path and the same compilation cache, so a child loads the
  programs the tests (or earlier children) compiled.
- Fast compiles: before JAX starts, XLA_FLAGS gets `mmpo_jax.xla_flags.FAST_CPU_COMPILE` (several
  times shorter CPU compiles, slower steps: a test suite's trade), where this jaxlib accepts them;
  the xdist workers and every child process inherit them. `MMPO_TEST_FAST_COMPILE=0` leaves
  XLA_FLAGS alone.
- Grouping for `--dist loadgroup`: tests that use `mjx` for one task run on that task's worker
  (group "mjx-<task>", taken from the test's `name` parameter or an explicit
  `@pytest.mark.xdist_group("mjx-<task>")`), so the task compiles once per run, whatever file the
  test is in; the files that share tests/toy.py's programs run in one group each (FILE_GROUPS);
  any other test runs on the worker of its file.
"""

import functools
import os
import subprocess
import sys
import warnings
from typing import NamedTuple

import pytest

MJX_GROUP = "mjx-"
# files whose tests build the same toy programs (tests/toy.py) run on one worker, one after the
# other, so each program is compiled once and then loaded from the compilation cache
FILE_GROUPS = {f"tests/test_{name}.py": group for group, names in {
    "toy-train": ("train", "device_loops", "thesis_choices"),
    "toy-sweep": ("sweep", "run_failures", "tensorboard", "api", "workers"),
}.items() for name in names}


# -------------------------------------------------------------------------------- fast compiles

FAST_COMPILE_OPT_OUT = "MMPO_TEST_FAST_COMPILE"


def _accepted(xla_flags: str) -> bool:
    """Whether a JAX process starts with these XLA_FLAGS (XLA aborts on a flag it does not know)."""
    env = dict(os.environ, XLA_FLAGS=xla_flags, JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], env=env, capture_output=True,
                       timeout=120, check=False)
    return p.returncode == 0


def _use_fast_compiles(environ=os.environ) -> None:
    """Add FAST_CPU_COMPILE to environ["XLA_FLAGS"] once per run: the first pytest process (the xdist
    controller) checks them in a child and sets them; workers and children inherit the result."""
    from mmpo_jax import xla_flags

    if environ.get(FAST_COMPILE_OPT_OUT, "1") == "0":
        return
    old = environ.get("XLA_FLAGS", "")
    flags = xla_flags.with_flags(old, xla_flags.FAST_CPU_COMPILE)
    if flags == old:  # set already: by the controller, or by hand
        return
    if _accepted(flags):
        environ["XLA_FLAGS"] = flags
    else:
        environ[FAST_COMPILE_OPT_OUT] = "0"  # workers and children do not check again


_use_fast_compiles()


# --------------------------------------------------------------------------------- xdist groups

def _group(item) -> str:
    """The xdist group of a test without an explicit one: "mjx-<task>" for a test that uses `mjx`
    with a `name` parameter, else its file's (FILE_GROUPS, or the file: module-level caches stay on
    one worker)."""
    if "mjx" in getattr(item, "fixturenames", ()):
        name = getattr(getattr(item, "callspec", None), "params", {}).get("name")
        if isinstance(name, str):
            return MJX_GROUP + name
    path = item.nodeid.split("::", 1)[0]
    return FILE_GROUPS.get(path, path)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Give tests their xdist group (`_group`) unless they name one, and put the slow tests first
    (xdist's loadgroup hands out whole groups, larger ones first; within a group this order holds)."""
    for item in items:
        if not any(item.iter_markers("xdist_group")):
            item.add_marker(pytest.mark.xdist_group(_group(item)))
    items.sort(key=lambda it: not any(it.iter_markers("slow")))


# ----------------------------------------------------------------------------- compilation cache

def _cache_dir(config, tmp_path_factory):
    """.pytest_cache/d/jax_compilation_cache (kept between runs; `--cache-clear` empties it), or a
    directory of this run only where pytest's cache is off (`-p no:cacheprovider`)."""
    cache = getattr(config, "cache", None)
    if cache is not None:
        return cache.mkdir("jax_compilation_cache")
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the workers' base directories share this parent
    path = base / "jax_compilation_cache"
    path.mkdir(exist_ok=True)
    return path


@pytest.fixture(scope="session", autouse=True)
def jax_compilation_cache(pytestconfig, tmp_path_factory):
    """JAX's persistent compilation cache for every test process (xdist workers share it)."""
    import jax

    path = _cache_dir(pytestconfig, tmp_path_factory)
    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes")
    old = {n: getattr(jax.config, n) for n in names}
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    yield path
    for n, v in old.items():
        jax.config.update(n, v)


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def subprocess_env(cache_dir, extra=None) -> dict:
    """os.environ for a child: this checkout first on PYTHONPATH, JAX's persistent compilation cache
    at `cache_dir` for every program (no minimum compile time or size), no sweep test hooks, then
    `extra`."""
    from experiments import runner, workers

    hooks = (runner.STOP_ENV, runner.PROCESS_ENV, workers.PIECE_STOP_ENV, workers.BLOCKS_ENV)
    env = {k: v for k, v in os.environ.items() if k not in hooks}
    env.update(PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
               JAX_COMPILATION_CACHE_DIR=str(cache_dir), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env.update(extra or {})
    return env


@pytest.fixture(scope="session")
def child_env(jax_compilation_cache):
    """`child_env(extra=None)`: `subprocess_env` with the session's compilation cache."""
    return lambda extra=None: subprocess_env(jax_compilation_cache, extra)


# ------------------------------------------------------------------------------------ MJX tasks

class Rollout(NamedTuple):
    """`MJX.rollout`'s result (numpy): N envs reset from `keys`, then T vmapped steps."""
    init_obs: object  # [N, obs]
    init_steps: object  # [N]
    init_q: object  # [N, nq] (MJX tasks) or [N, 2]
    init_qd: object
    reward: object  # [T, N]
    terminated: object
    truncated: object
    final_obs: object  # [T, N, obs] the pre-reset observation
    obs: object  # [T, N, obs] state.obs after each step
    steps: object  # [T, N] state.steps after each step
    q: object  # [T, N, nq] inner q after each step (the reset one where done)


def _qs(inner):
    import jax.numpy as jnp

    from mmpo_jax import envs

    if isinstance(inner, envs.PointMassState):
        return inner.pos, jnp.zeros_like(inner.pos)
    return inner.pipeline_state.q, inner.pipeline_state.qd


def _rollout(env, resets, keys, actions):
    import jax

    state = jax.vmap(env.reset)(keys)

    def body(s, a):
        s, r = env.step_batch(s, a, resets)
        return s, (r, s.obs, s.steps, _qs(s.inner)[0])

    _, (res, obs, steps, q) = jax.lax.scan(body, state, actions)
    q0, qd0 = _qs(state.inner)
    return (state.obs, state.steps, q0, qd0, res.reward, res.terminated, res.truncated,
            res.final_obs, obs, steps, q)


class MJX:
    """Envs and compiled rollouts, each built once per test process (see the module docstring)."""

    @functools.lru_cache(maxsize=None)
    def _env(self, name, kwargs):
        from mmpo_jax import envs

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return envs.make(name, **dict(kwargs))

    @functools.lru_cache(maxsize=None)
    def _rollout_fn(self, name, kwargs, resets):
        import jax

        return jax.jit(functools.partial(_rollout, self._env(name, kwargs), resets))

    def env(self, name, **make_kwargs):
        """`envs.make(name, **make_kwargs)`, built once (treat it as read-only)."""
        return self._env(name, tuple(sorted(make_kwargs.items())))

    def rollout(self, name, keys, actions, resets="always", **make_kwargs) -> Rollout:
        """Reset len(keys) envs and step them with actions [T, N, A] in one compiled scan
        (`env.step_batch(..., resets)`; "always" is vmap(env.step)); the program is compiled once per
        (task, make_kwargs, resets, shapes)."""
        import jax.numpy as jnp
        import numpy as np

        fn = self._rollout_fn(name, tuple(sorted(make_kwargs.items())), resets)
        out = fn(keys, jnp.asarray(actions, jnp.float32))
        return Rollout(*[np.asarray(x) for x in out])


@pytest.fixture(scope="session")
def mjx():
    return MJX()
