"""Parts every benchmark mode shares: the card's name and environment record, building an env with
solver options, random actions, blocked timing, the XLA compile counter and the time budget."""

from __future__ import annotations

import datetime
import os
import platform
import sys
import threading
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from experiments import files
from mmpo_jax import envs


def card_name():
    """"cpu" on a CPU, else the sanitised device kind ("nvidia-h100-80gb-hbm3")."""
    dev = jax.devices()[0]
    return "cpu" if dev.platform == "cpu" else files.card_slug(dev.device_kind)


def environment_info(flags):
    """What a results file records about where and how it was measured."""
    dev = jax.devices()[0]
    return {"jax": jax.__version__, "python": platform.python_version(), "platform": dev.platform,
            "device_kind": dev.device_kind, "device_count": jax.device_count(), "host": platform.node(),
            "argv": sys.argv[1:], "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "cholesky": ("per task (envs.DEFAULT_CHOLESKY)" if flags["cholesky"] == "default"
                         else flags["cholesky"]),
            "raw_actions": flags["raw_actions"]}


def make_env(task, ls_iterations=envs.DEFAULT_LS_ITERATIONS, solver_iterations="default", disable="none",
             cholesky=None, episode_length=None, integrator=None, contacts="brax"):
    """envs.make with solver options (the toy takes none). `disable` ('none' or '+'-joined MJX
    DisableBit names, e.g. 'contact' or 'constraint') switches physics parts off: a diagnostic of
    where a step's time goes, no longer the task. integrator None: the task's default
    (`envs.resolve_integrator`), what a sweep of the task runs. contacts: `envs.make`'s."""
    if task == "point_mass":
        return envs.make(task, episode_length=episode_length)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = envs.make(task, episode_length=episode_length, ls_iterations=ls_iterations,
                        solver_iterations=solver_iterations, cholesky=cholesky, integrator=integrator,
                        contacts=contacts)
    if disable != "none":
        from mujoco import mjx

        bits = 0
        for name in disable.split("+"):
            if not hasattr(mjx.DisableBit, name.upper()):
                raise SystemExit(f"bad disable={name!r}; MJX DisableBit names: "
                                 f"{[n.lower() for n in dir(mjx.DisableBit) if n.isupper()]}")
            bits |= int(getattr(mjx.DisableBit, name.upper()))
        sys_ = env.brax_env.sys
        env.brax_env.sys = sys_.replace(opt=sys_.opt.replace(disableflags=int(sys_.opt.disableflags) | bits))
    return env


def env_opt(env):
    """The MJX solver options of an env (ours or brax's: iterations, line search, disabled parts,
    integrator) and, for ours, its Cholesky choice; None for the toy."""
    if not hasattr(env, "sys"):
        return None
    o = env.sys.opt
    from mujoco import mjx

    out = {"iterations": int(o.iterations), "ls_iterations": int(o.ls_iterations),
           "disableflags": int(o.disableflags),
           "integrator": "rk4" if int(o.integrator) == int(mjx.IntegratorType.RK4) else "euler"}
    if getattr(env, "cholesky", None):
        out["cholesky"] = env.cholesky
    return out


def random_actions(key, shape, kind="uniform"):
    """[batch, action_size] random actions: uniform in [-1, 1], or clip(N(0, 1), -1, 1) ("normal")."""
    if kind == "normal":
        return jnp.clip(jax.random.normal(key, shape), -1.0, 1.0)
    return jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)


def raw_key(seed):
    """A raw uint32[2] threefry key derived from seed (brax envs expect raw keys)."""
    return jax.random.fold_in(jnp.zeros((2,), jnp.uint32), seed)


def block(x):
    return jax.block_until_ready(x)


def steady_times(call, repeats, setup=None):
    """One warm-up `call(0)`, then the seconds of `repeats` (at least 1) blocked calls `call(i)`.
    setup: if given, `setup(i)` runs (blocked, untimed) before each call, which is then
    `call(i, setup(i))` (e.g. a fresh copy of a donated input)."""
    times = []
    for i in range(max(repeats, 1) + 1):
        args = (block(setup(i)),) if setup is not None else ()
        t0 = time.perf_counter()
        block(call(i, *args))
        if i:
            times.append(time.perf_counter() - t0)
    return times


def first_and_steady(call, repeats):
    """A first `call()`, kept, then `repeats` steady calls, each blocked on:
    (first_s, [steady seconds], the first call's output)."""
    t0 = time.perf_counter()
    out = block(call())
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(call())
        times.append(time.perf_counter() - t0)
    return first_s, times, out


def error_text(err, limit=2000):
    return f"{type(err).__name__}: {err}"[:limit]


def now():
    return datetime.datetime.now().isoformat(timespec="seconds")


def jsonable(x):
    """numpy / jax scalars and arrays -> plain JSON values (non-finite floats -> None)."""
    if hasattr(x, "shape") and hasattr(x, "dtype") and not isinstance(x, np.ndarray):
        x = np.asarray(x)
    if isinstance(x, np.ndarray) and x.ndim == 0:
        x = x.item()
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    return files.jsonable(x)


# --------------------------------------------------------------------------- compile counter

COMPILES = []
"""(perf_counter at the end, seconds) of every XLA backend compile in this process."""


def _on_event(event, duration, **_):
    if event.endswith("backend_compile_duration"):
        COMPILES.append((time.perf_counter(), float(duration)))


def install_compile_counter():
    """Count XLA compiles (jax.monitoring): a timed call that compiled is not steady state."""
    if not getattr(install_compile_counter, "done", False):
        jax.monitoring.register_event_duration_secs_listener(_on_event)
        install_compile_counter.done = True


def compiles_between(t0, t1):
    return sum(1 for t, _ in COMPILES if t0 <= t <= t1)


# --------------------------------------------------------------------------- time budget

class Budget:
    """Soft limit: `allows(kind)` is False once max_seconds passed, or when the longest measurement of
    `kind` so far would end past it (0 = no limit). Hard limit: a watchdog thread notes the running
    measurement in `doc` and ends the process with exit status 3."""

    def __init__(self, max_seconds, hard_seconds=0.0, doc=None):
        self.start = time.time()
        self.limit = float(max_seconds)
        self.longest = {}
        self.current = None
        self.doc = doc
        if hard_seconds and float(hard_seconds) > 0:
            timer = threading.Timer(float(hard_seconds), self._abort)
            timer.daemon = True
            timer.start()

    def elapsed(self):
        return time.time() - self.start

    def allows(self, kind):
        return not self.limit or self.elapsed() + self.longest.get(kind, 0.0) <= self.limit

    def begin(self, kind, what):
        self.current = (kind, what, time.time())

    def end(self):
        kind, _, t0 = self.current
        self.longest[kind] = max(self.longest.get(kind, 0.0), time.time() - t0)
        self.current = None

    def _abort(self):
        what = self.current[1] if self.current else "nothing"
        msg = f"hard_seconds reached at {self.elapsed():.0f} s while running {what}; process ended"
        print(msg, flush=True)
        try:
            if self.doc is not None:
                self.doc.note(msg)
        finally:
            os._exit(3)
