"""The MJX programs of the `warp` mode: a task's MjModel with the library's solver options for MJX's
Warp implementation, batched initial data for either implementation, and one jitted, vmapped physics
loop that both run.

brax's pipeline builds its System with the JAX implementation, and Warp's `make_data` needs the
MjModel, so both sides here step `mujoco.mjx` directly: per control step ctrl = action, then the
env's `n_frames` calls of `mjx.step`, as brax's `PipelineEnv.pipeline_step` does; no reward,
observation, time limit or auto-reset. Nothing here imports mujoco or warp before it is called.
"""

from __future__ import annotations

import copy
import time

import jax
import numpy as np

from experiments.bench.common import first_and_steady


def carry_options(target, source, names):
    """Set each of `names` on `target` (a mujoco.MjOption) to its value on `source` (an mjx.Option)
    where the two differ beyond float32 rounding (the MjModel keeps its double otherwise).

    Returns (changed {name: [old, new]}, skipped [names `target` lacks or holds in another shape])."""
    changed, skipped = {}, []
    for name in names:
        if not hasattr(target, name) or not hasattr(source, name):
            skipped.append(name)
            continue
        old, new = np.asarray(getattr(target, name)), np.asarray(getattr(source, name))
        if old.shape != new.shape:
            skipped.append(name)
            continue
        if np.array_equal(old.astype(np.float32), new.astype(np.float32)):
            continue
        if old.ndim:
            getattr(target, name)[:] = new.astype(old.dtype)
        else:
            setattr(target, name, new.astype(old.dtype).item())
        changed[name] = [old.tolist(), new.tolist()]
    return changed, skipped


def n_frames(env):
    """Physics steps per control step of a library env (brax's PipelineEnv._n_frames)."""
    return int(env.brax_env._n_frames)


def warp_mjmodel(env):
    """A copy of the env's MjModel (brax's `System.mj_model`) carrying the env's MJX options
    (`env.sys.opt`: solver and line-search iterations, integrator, timestep, ...):
    (MjModel, changed {field: [MjModel's, env's]}, skipped [mjx.Option fields not carried])."""
    from mujoco import mjx

    mj = copy.deepcopy(env.sys.mj_model)
    names = [f.name for f in mjx.Option.fields() if not f.name.startswith("_")]
    changed, skipped = carry_options(mj.opt, env.sys.opt, names)
    return mj, changed, skipped


def quiet_warp():
    """Warp's kernel-load messages off (warnings still print)."""
    import warp

    warp.config.log_level = warp.LOG_WARNING


def contacts_per_env(mj):
    """mujoco_warp's own per-world contact budget for this model (its make_data default)."""
    from mujoco.mjx.third_party.mujoco_warp._src import io as mjwp_io

    return int(mjwp_io._default_nconmax(mj))


def warp_model_and_template(mj, batch):
    """(mjx.Model, one mjx.Data, sizes) for impl="warp" on the default device. The contact buffer is
    shared by the batch's worlds: naconmax = batch x `contacts_per_env`; njmax (constraint rows per
    world) is Warp's default. Overflow messages are off in the model (the Data's `overflow` bits still
    record them)."""
    from mujoco import mjx

    quiet_warp()
    m = mjx.put_model(mj, impl="warp")
    m = m.replace(opt=m.opt.replace(_impl=m.opt._impl.replace(warn_overflow=0)))
    naconmax = batch * contacts_per_env(mj)
    data = mjx.make_data(mj, impl="warp", naconmax=naconmax)
    return m, data, {"naconmax": naconmax, "njmax": int(data._impl.njmax)}


def jax_template(env):
    """One mjx.Data of the env's own (JAX) model."""
    from mujoco import mjx

    return mjx.make_data(env.sys)


def reset_qs(env, batch, key):
    """(qpos [batch, nq], qvel [batch, nv]) of `batch` library resets, one key each."""
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key, batch))
    ps = state.inner.pipeline_state
    return ps.qpos, ps.qvel


def initial_data(template, qpos, qvel):
    """[batch] mjx.Data: `template` with each env's qpos [batch, nq] and qvel [batch, nv]."""
    return jax.jit(jax.vmap(lambda q, qd: template.replace(qpos=q, qvel=qd)))(qpos, qvel)


def physics_runner(model, frames):
    """jit((data [B], actions [T, B, A]) -> (final data [B], (qpos [T, B, nq], qvel [T, B, nv]))): T
    control steps of vmap(ctrl = action, then `frames` mjx.step calls on `model`)."""
    from mujoco import mjx

    def one(d, a):
        d = d.replace(ctrl=a)
        return jax.lax.scan(lambda d, _: (mjx.step(model, d), None), d, (), frames)[0]

    step = jax.vmap(one)

    def run(data, actions):
        def body(d, a):
            d = step(d, a)
            return d, (d.qpos, d.qvel)

        return jax.lax.scan(body, data, actions)

    return jax.jit(run)


def compile_physics(runner, data, actions, linalg):
    """(compiled runner, seconds of `lower().compile()`), traced inside `linalg` (the env's Cholesky
    routing on the JAX side, a null context on Warp's)."""
    t0 = time.perf_counter()
    with linalg:
        compiled = runner.lower(data, actions).compile()
    return compiled, time.perf_counter() - t0


def time_physics(compiled, data, actions, repeats):
    """One first call, then `repeats` steady calls, all from `data` under `actions`, each blocked on:
    (first_s, [steady seconds], first call's (final data, (qpos, qvel)))."""
    return first_and_steady(lambda: compiled(data, actions), repeats)


def trajectory(out):
    """(qpos [T, B, nq], qvel [T, B, nv]) as numpy from a runner's output."""
    return tuple(np.asarray(x) for x in out[1])


def overflow_bits(final):
    """The OR of the per-world `overflow` bits of a Warp Data (0 for JAX data, which has none)."""
    bits = getattr(final._impl, "overflow", None)
    return 0 if bits is None else int(np.bitwise_or.reduce(np.asarray(bits).ravel()))


def overflow_names(bits, flags=None):
    """['ITERATIONS', ...]: the single-bit members of `flags` (mujoco_warp's OverflowType unless
    given, an IntFlag) set in `bits`."""
    if flags is None:
        from mujoco.mjx.third_party.mujoco_warp import OverflowType as flags
    return [m.name for m in flags if m.value and m.value & (m.value - 1) == 0 and bits & m.value]


def mj_opt(mj):
    """The solver options of an MjModel as the rows record them (env_opt's keys, and the timestep)."""
    import mujoco

    rk4 = int(mj.opt.integrator) == int(mujoco.mjtIntegrator.mjINT_RK4)
    return {"iterations": int(mj.opt.iterations), "ls_iterations": int(mj.opt.ls_iterations),
            "disableflags": int(mj.opt.disableflags), "integrator": "rk4" if rk4 else "euler",
            "timestep": float(mj.opt.timestep)}
