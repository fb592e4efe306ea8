"""Environments: the seven thesis tasks (Table 3.2) on brax's MJX backend, plus a toy.

Every task is wrapped in one `Env` type with the same pure interface, for ONE environment
(vmap outside; rollouts are time-major [T, N] by `jax.lax.scan` of `env.step_batch`, vmap(env.step)
in effect):

    env = make("hopper")                     # or make("hopper", episode_length=20, ls_iterations=None)
    state = env.reset(key)                   # EnvState(inner, obs [obs_size], steps, key)
    state, res = env.step(state, action)     # action in [-1, 1]^action_size (clipped by the caller)
    res.reward, res.terminated, res.truncated, res.final_obs

Conventions:
- Time limit and auto-reset are implemented here, not with brax's EpisodeWrapper /
  AutoResetWrapper (the latter restores a cached first state, so every episode of one env would
  start identically). Every episode starts from a freshly sampled initial state: each step splits
  `state.key`, and the fresh sub-key seeds the reset used if the episode just ended.
- `terminated`: the MDP ended (fell over); GAE bootstraps 0. `truncated`: the time limit was hit
  and the step did NOT terminate; GAE bootstraps V(final_obs). `final_obs` is the true next
  observation before any reset; `state.obs` is the observation the policy sees next (the reset
  one when the episode ended).
- Resets (`Env.step_batch`, RESETS): `Env.step` of ONE environment draws its reset every step and
  selects it where the episode ended (`jnp.where`: under vmap a `lax.cond` would run both branches).
  A whole batch stepped by `step_batch(..., resets="lazy")` (what training uses on one device)
  computes the batch's resets only in steps where some episode ended (one `lax.cond` on the batch's
  `any(done)`, outside the per-env vmap), with the same results as `vmap(step)`: a reset costs about
  one physics step, and a control step is 2-5 of them, so most steps of tasks that seldom terminate
  skip a sixth to a third of their physics.
  "always" is `vmap(step)` (no batch-wide predicate: a program split over several devices keeps
  its runs free of cross-device communication); "none" never resets (evaluation, which scores
  each env's first episode only).
- Limits: Reacher 50 steps (as gym), all others 1000; `episode_length=` overrides.
- Swimmer: brax's `Swimmer` class only allows the `generalized` backend, so `MJXSwimmer` rebuilds
  it on `brax.envs.base.PipelineEnv` with `backend="mjx"` from brax's shipped `swimmer.xml`, with
  brax's reward (forward x-velocity - 1e-4 |a|^2) and observation (qpos[2:], qvel: 8 numbers).
- Solver options: `make(name, solver_iterations=k, ls_iterations=m)` replace the MJX model's
  `opt.iterations` / `opt.ls_iterations`; None leaves brax's setting unchanged (brax's MJX models
  keep MuJoCo's `ls_iterations=50`, the XML's `solver_maxls` never reaches MJX). The defaults are
  `ls_iterations=DEFAULT_LS_ITERATIONS` (8): same trajectories, a fraction of the step latency;
  and DEFAULT_SOLVER_ITERATIONS's caps on IP (1), Reacher (2) and Swimmer (3), which stop the batch
  waiting for the few envs a trained policy drives into joint limits.
- Integrator (`integrator=`): brax's models integrate with MuJoCo's semi-implicit Euler ("euler",
  the default); "rk4" sets MuJoCo's fourth-order Runge-Kutta, which gym's -v2 XMLs of every task
  but HalfCheetah use (brax's copies of the Hopper and Walker2d XMLs note that they removed it).
- MJX's dense Cholesky factor and solves (`cholesky=`): `mmpo_jax.small_linalg`'s unrolled
  elementwise version ("unrolled") or jax.scipy.linalg's ("jax": LAPACK on CPU, cuSOLVER / cuBLAS
  batched calls on GPU). `DEFAULT_CHOLESKY` picks per task from GPU measurements ("unrolled" on all
  seven); `make(name, cholesky=...)` overrides it. Trajectories agree
  to rounding (`tests/test_small_linalg.py`, `python -m experiments.bench cholesky`).
- `point_mass` (TOY_NAMES) is a tiny pure-JAX task with the same interface, for fast CPU tests.
"""

from __future__ import annotations

import contextlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mmpo_jax import quiet, small_linalg

NAMES = (
    "halfcheetah",
    "hopper",
    "inverted_double_pendulum",
    "inverted_pendulum",
    "reacher",
    "swimmer",
    "walker2d",
)
TOY_NAMES = ("point_mass",)

# gym's time limits: Reacher-v2 has 50 steps, the others 1000.
DEFAULT_EPISODE_LENGTH = {name: 1000 for name in NAMES}
DEFAULT_EPISODE_LENGTH["reacher"] = 50
DEFAULT_EPISODE_LENGTH["point_mass"] = 50


@struct.dataclass
class EnvState:
    """State of ONE environment (vmap outside).

    inner: the task's own state (a brax `State` for MJX tasks, `PointMassState` for the toy).
    obs: [obs_size] observation to act on (after auto-reset if the last step ended an episode).
    steps: int32 steps taken in the current episode.
    key: PRNG key from which the next reset is drawn.
    """

    inner: Any
    obs: jax.Array
    steps: jax.Array
    key: jax.Array


class StepResult(NamedTuple):
    """Outcome of one step. reward is the raw env reward (float32 scalar)."""

    reward: jax.Array
    terminated: jax.Array  # bool: MDP ended, bootstrap 0
    truncated: jax.Array  # bool: time limit hit and not terminated, bootstrap V(final_obs)
    final_obs: jax.Array  # [obs_size] true next observation, before any reset


# How `Env.step_batch` auto-resets a batch: every step (vmap of `Env.step`), only in steps where an
# episode ended (one batch-wide lax.cond), or never (evaluation).
RESETS = ("lazy", "always", "none")


def _select(pred, on_true, on_false):
    """Tree-wise `where` with a scalar predicate (one env; vmap outside)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


class Env:
    """A task with a time limit and auto-reset; pure methods, safe under jit/vmap/scan.

    Subclasses implement `_reset_inner(key) -> (inner, obs)` and
    `_step_inner(inner, action) -> (inner, obs, reward, terminated)`.
    Instances are plain Python objects hashed by identity, so they can be static arguments.
    """

    name: str
    observation_size: int
    action_size: int
    episode_length: int
    action_bound: float = 1.0  # the policy's action range is [-bound, bound] per actuator (ACTION_SPACES)

    def _reset_inner(self, key):
        raise NotImplementedError

    def _step_inner(self, inner, action):
        raise NotImplementedError

    def reset(self, key: jax.Array) -> EnvState:
        next_key, reset_key = jax.random.split(key)
        inner, obs = self._reset_inner(reset_key)
        return EnvState(inner=inner, obs=obs, steps=jnp.zeros((), jnp.int32), key=next_key)

    def _advance(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult, jax.Array]:
        """One env's step before its auto-reset: (state stepped, key not yet split; result; done)."""
        inner, obs, reward, terminated = self._step_inner(state.inner, action)
        steps = state.steps + 1
        terminated = jnp.asarray(terminated, bool)
        truncated = jnp.logical_and(steps >= self.episode_length, jnp.logical_not(terminated))
        result = StepResult(reward=jnp.asarray(reward, jnp.float32), terminated=terminated,
                            truncated=truncated, final_obs=obs)
        return (EnvState(inner=inner, obs=obs, steps=steps, key=state.key), result,
                jnp.logical_or(terminated, truncated))

    def _restart(self, stepped: EnvState, done: jax.Array, reset: tuple, next_key: jax.Array) -> EnvState:
        """One env after its step: the reset (inner, obs) where `done`, else `stepped`; next key."""
        reset_inner, reset_obs = reset
        return EnvState(inner=_select(done, reset_inner, stepped.inner),
                        obs=jnp.where(done, reset_obs, stepped.obs),
                        steps=jnp.where(done, jnp.zeros_like(stepped.steps), stepped.steps), key=next_key)

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        stepped, result, done = self._advance(state, action)
        # A fresh key every step: the reset drawn here is used only if the episode ended.
        next_key, reset_key = jax.random.split(state.key)
        return self._restart(stepped, done, self._reset_inner(reset_key), next_key), result

    def step_batch(self, states: EnvState, actions: jax.Array, resets: str = "lazy") -> tuple[EnvState, StepResult]:
        """`jax.vmap(self.step)` over a batch: states [N], actions [N, A] -> (states [N], StepResult [N]).

        resets (RESETS): "always" is vmap(step) itself. "lazy" draws the same reset keys every step
        but computes the batch's resets (`_reset_inner`, about one physics step of work) under a
        `lax.cond` on any(done), only in steps where some episode ended; the states it returns are
        vmap(step)'s (a reset is a pure function of its key). "none" skips resets: an ended episode's
        state keeps stepping, for callers that read each env's first episode only."""
        if resets not in RESETS:
            raise ValueError(f"resets={resets!r}; expected one of {', '.join(RESETS)}")
        if resets == "always":
            return jax.vmap(self.step)(states, actions)
        stepped, results, done = jax.vmap(self._advance)(states, actions)
        if resets == "none":
            return stepped, results
        keys = jax.vmap(jax.random.split)(stepped.key)  # [N, 2, ...]: (next key, reset key) per env
        next_key, reset_key = keys[:, 0], keys[:, 1]

        def with_resets():
            return jax.vmap(self._restart)(stepped, done, jax.vmap(self._reset_inner)(reset_key), next_key)

        return jax.lax.cond(jnp.any(done), with_resets, lambda: stepped.replace(key=next_key)), results

    def __repr__(self):
        return (
            f"{type(self).__name__}(name={self.name!r}, obs={self.observation_size}, "
            f"act={self.action_size}, episode_length={self.episode_length})"
        )


# --------------------------------------------------------------------------- MJX (brax) tasks


def _mjx_swimmer_class():
    """Build the MJX swimmer class lazily so importing this module does not import brax."""
    quiet.import_brax()
    from brax.envs.base import PipelineEnv, State
    from brax.io import mjcf
    from etils import epath

    class MJXSwimmer(PipelineEnv):
        """brax's swimmer.xml on the MJX pipeline; reward and obs as brax's (generalized) Swimmer.

        reward = forward_reward_weight * dx/dt - ctrl_cost_weight * |a|^2, dt = 4 x 0.01 s;
        obs = [qpos[2:] (3 angles), qvel (5)]; reset adds U(-0.1, 0.1) to qpos and qvel.
        """

        def __init__(
            self,
            forward_reward_weight=1.0,
            ctrl_cost_weight=1e-4,
            reset_noise_scale=0.1,
            n_frames=4,
            **kwargs,
        ):
            path = epath.resource_path("brax") / "envs/assets/swimmer.xml"
            super().__init__(sys=mjcf.load(path), backend="mjx", n_frames=n_frames, **kwargs)
            self._forward_reward_weight = forward_reward_weight
            self._ctrl_cost_weight = ctrl_cost_weight
            self._reset_noise_scale = reset_noise_scale

        def _noise(self, key, n):
            s = self._reset_noise_scale
            return jax.random.uniform(key, (n,), minval=-s, maxval=s)

        def reset(self, rng):
            _, k1, k2 = jax.random.split(rng, 3)
            q = self.sys.init_q + self._noise(k1, self.sys.q_size())
            qd = self._noise(k2, self.sys.qd_size())
            ps = self.pipeline_init(q, qd)
            zero = jnp.zeros(())
            metrics = {"reward_fwd": zero, "reward_ctrl": zero, "x_velocity": zero}
            return State(ps, self._obs(ps), zero, zero, metrics)

        def step(self, state, action):
            ps0 = state.pipeline_state
            ps = self.pipeline_step(ps0, action)
            x_velocity = (ps.q[0] - ps0.q[0]) / self.dt
            fwd = self._forward_reward_weight * x_velocity
            ctrl = self._ctrl_cost_weight * jnp.sum(jnp.square(action))
            metrics = {"reward_fwd": fwd, "reward_ctrl": -ctrl, "x_velocity": x_velocity}
            return state.replace(
                pipeline_state=ps, obs=self._obs(ps), reward=fwd - ctrl, metrics=metrics
            )

        def _obs(self, ps):
            return jnp.concatenate([ps.q[2:], ps.qd])

    return MJXSwimmer


def merge_batch_axes(tree: Any) -> Any:
    """Every leaf [R, N, ...] -> [R * N, ...] (sizes spelled out: MJX keeps empty [..., 0] arrays,
    where a -1 cannot be inferred)."""
    return jax.tree.map(lambda x: x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:]), tree)


def batched_step(env: "Env", resets: str = "lazy"):
    """`env.step_batch(..., resets)` (vmap(env.step) in effect) over [N] environments whose own vmap
    (over runs, configs, ...) steps ONE flat batch: under `vmap` the [R, N, ...] states are reshaped
    to [R * N, ...], stepped by one `step_batch` and reshaped back (`jax.custom_batching.custom_vmap`;
    nested vmaps flatten recursively). Same per-environment arithmetic as nested vmaps, which batch
    every MJX op over two leading axes; the flat program compiles faster, and a "lazy" reset's
    condition covers the whole flat batch (not a vmapped cond, which would compute both branches).

    (states [N], actions [N, A]) -> (states [N], StepResult [N])."""

    @jax.custom_batching.custom_vmap
    def step(states, actions):
        return env.step_batch(states, actions, resets)

    @step.def_vmap
    def _flat(axis_size, in_batched, states, actions):
        def batched(x, is_batched):
            return x if is_batched else jnp.broadcast_to(x, (axis_size,) + x.shape)

        args = merge_batch_axes(jax.tree.map(batched, (states, actions), tuple(in_batched)))
        n = jax.tree.leaves(args[1])[0].shape[0] // axis_size  # environments per batch member
        out = step(*args)
        out = jax.tree.map(lambda x: x.reshape((axis_size, n) + x.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return step


def _set_solver_options(brax_env, solver_iterations, ls_iterations, integrator="euler"):
    """Replace the MJX model's opt.iterations / opt.ls_iterations (None keeps brax's value) and its
    opt.integrator (INTEGRATORS). Returns brax's own opt.iterations (what a checkpoint's env identity
    is compared against)."""
    from mujoco import mjx

    brax_iterations = int(brax_env.sys.opt.iterations)
    changes = {}
    if integrator == "rk4":
        changes["integrator"] = mjx.IntegratorType.RK4
    if solver_iterations is not None:
        changes["iterations"] = int(solver_iterations)
    if ls_iterations is not None:
        changes["ls_iterations"] = int(ls_iterations)
    if changes:
        sys = brax_env.sys
        brax_env.sys = sys.replace(opt=sys.opt.replace(**changes))
    return brax_iterations


class BraxEnv(Env):
    """A brax PipelineEnv (MJX backend) with our own time limit and fresh-key auto-reset."""

    def __init__(self, name, brax_env, episode_length, cholesky="jax", brax_solver_iterations=None,
                 action_bound=1.0):
        self.name = name
        self.brax_env = brax_env
        self.action_bound = float(action_bound)
        self.cholesky = cholesky
        self.brax_solver_iterations = brax_solver_iterations  # brax's opt.iterations before `make`'s cap
        self.episode_length = int(episode_length)
        self.action_size = int(brax_env.action_size)
        # eval_shape: brax's observation_size runs an eager (slow, un-jitted) MJX reset. Through the
        # jitted reset, the trace is the one a rollout from raw uint32[2] keys reuses.
        shape = jax.eval_shape(self._reset_inner, jnp.zeros((2,), jnp.uint32))[1].shape
        self.observation_size = int(shape[-1])

    @property
    def sys(self):
        """The brax System (an mjx.Model); `sys.opt` holds the solver options."""
        return self.brax_env.sys

    def _linalg(self):
        """Where MJX's dense Cholesky factor and solves come from while this env traces."""
        return small_linalg.unrolled_cholesky() if self.cholesky == "unrolled" else contextlib.nullcontext()

    def _reset_inner(self, key):
        """brax's reset as one jitted function per `sys`: `step`'s auto-reset and `reset` trace MJX's
        reset once between them (jit reuses the trace for the same input shapes), not twice; XLA
        inlines the call, so the program is the same. A new `sys` (solver options replaced) gets a
        new function, so no trace of an older model is reused."""
        sys = self.brax_env.sys
        cached = getattr(self, "_reset_jit", None)
        if cached is None or cached[0] is not sys:
            cached = self._reset_jit = (sys, jax.jit(lambda k: self._reset_brax(k)))
        return cached[1](key)

    def _reset_brax(self, key):
        with self._linalg():
            inner = self.brax_env.reset(key)
        inner = inner.replace(reward=jnp.zeros((), jnp.float32), done=jnp.zeros((), jnp.float32))
        return inner, inner.obs

    def _step_inner(self, inner, action):
        # brax envs update `state.metrics` in place; copy so the caller's state is untouched.
        inner = inner.replace(metrics=dict(inner.metrics), info=dict(inner.info))
        if self.action_bound != 1.0:  # action_space "gym": the actuators' units -> the task's [-1, 1]
            action = action / self.action_bound
        with self._linalg():
            out = self.brax_env.step(inner, action)
        reward = jnp.asarray(out.reward, jnp.float32)
        done = jnp.asarray(out.done, jnp.float32)
        out = out.replace(reward=reward, done=done)
        return out, out.obs, reward, done > 0.5


# --------------------------------------------------------------------------- toy task


@struct.dataclass
class PointMassState:
    pos: jax.Array  # [2]


class PointMass(Env):
    """2-D point mass that must move to and stay at the origin (pure JAX, compiles in ms).

    obs = pos [2]; action [2] in [-1, 1]; pos' = pos + speed * clip(a, -1, 1); start pos ~ U(-1, 1)^2;
    reward = -|pos'| - action_cost * |a|^2. No termination unless `terminate_distance` is set
    (then the episode terminates when |pos'| > terminate_distance). The optimal policy is
    a = clip(-pos / speed, -1, 1) (return ~ -5 over 50 steps; uniform random actions ~ -45).
    """

    def __init__(
        self, episode_length=50, speed=0.1, action_cost=0.01, terminate_distance=None
    ):
        self.name = "point_mass"
        self.observation_size = 2
        self.action_size = 2
        self.episode_length = int(episode_length)
        self.speed = float(speed)
        self.action_cost = float(action_cost)
        self.terminate_distance = terminate_distance

    def _reset_inner(self, key):
        pos = jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)
        return PointMassState(pos=pos), pos

    def _step_inner(self, inner, action):
        pos = inner.pos + self.speed * jnp.clip(action, -1.0, 1.0)  # a ctrllimited actuator
        dist = jnp.sqrt(jnp.sum(jnp.square(pos)) + 1e-12)
        reward = -dist - self.action_cost * jnp.sum(jnp.square(action))
        if self.terminate_distance is None:
            terminated = jnp.zeros((), bool)
        else:
            terminated = dist > self.terminate_distance
        return PointMassState(pos=pos), pos, reward, terminated


# --------------------------------------------------------------------------- registry


DEFAULT_LS_ITERATIONS = 8
"""MJX line-search iterations used by `make` unless told otherwise. brax's MJX models keep MuJoCo's
50; with 8, fixed-action trajectories of the seven tasks agree with brax's to rounding
(`benchmarks/cpu-2026-12-13-solver/`; `tests/test_envs.py` checks hopper and walker2d) at a fraction
of the step latency."""


DEFAULT_SOLVER_ITERATIONS = {"inverted_pendulum": 1, "reacher": 2, "swimmer": 3}
"""MJX constraint-solver iterations `make` caps these tasks at unless told otherwise (the other four
keep brax's: 4 on hopper, walker2d and halfcheetah, 100 on inverted_double_pendulum, which showed
no such gap). brax gives IP and Reacher 100 and Swimmer 8. MJX's batched solver loop runs until
the slowest env of the batch converges, and trained policies drive a few envs into joint limits
where it takes 2-5 iterations; the caps remove that wait. The evidence:
- training vs raw stepping at a cap and at brax's setting: `benchmarks/nvidia-h200-2026-12-20-solver-caps/`;
- Table 3.4's returns at a cap against brax's setting (Reacher and IP at 2 bit-identical, IP at 1 and
  Swimmer within the seed spread): `benchmarks/cpu-2026-12-20-solver-caps-returns/`;
- a trained policy's actions replayed under the caps: `benchmarks/cpu-2026-12-20-solver-policy/`.
`make(name, solver_iterations=None)` keeps brax's value."""


CHOLESKY_CHOICES = ("jax", "unrolled")
INTEGRATORS = ("euler", "rk4")
"""`make(name, integrator=...)`: MuJoCo's semi-implicit Euler (brax's models) or RK4."""

CONTACTS = ("brax", "gym")
"""`make(name, contacts=...)`: which geoms collide. "brax": brax's models, where only some geoms touch
the floor (Hopper: the foot; Walker2d: the torso and both feet; HalfCheetah: the head, thighs and
feet). "gym": as gym's -v2 XMLs, every geom of the body touches the floor, and on Hopper the body's
geoms also touch each other (frictionless, condim 1; MuJoCo leaves out parent-child pairs), see
GYM_CONTACTS. On the other four tasks "gym" changes nothing: no geom of brax's models can collide
there, nor of gym's InvertedPendulum, Reacher and Swimmer XMLs (contype 0; Swimmer's collisions are
predefined, with no pairs)."""

ACTION_SPACES = ("unit", "gym")
"""`make(name, action_space=...)`: the units of the action a policy sends. "unit": [-1, 1] per
actuator, which the task maps onto the actuator's control range (brax's tasks: InvertedPendulum
scales by 3 to its motor's [-3, 3]). "gym": the actuators' own units, as gym's -v2 action spaces
(InvertedPendulum's is [-3, 3]); the env divides by the half-range before the task's step, and
`Env.action_bound` is that half-range, so a clipped action is clip(a, -bound, bound). Every actuator
of the other six tasks has the range [-1, 1], so there "gym" changes nothing."""

GYM_CONTACTS = {"hopper": "self", "walker2d": "floor", "halfcheetah": "floor"}
"""The tasks whose contacts `contacts="gym"` changes: "floor" sets contype 1 on every geom of a body
(gym's default geom: contype 1, conaffinity 0, so body geoms meet the floor alone); "self" also sets
conaffinity 1 and condim 1 on them (gym's Hopper: contype = conaffinity = 1, condim 1; a contact takes
the larger condim of its two geoms, so floor contacts keep the floor's 3)."""

BASE_INTEGRATOR = "euler"
DEFAULT_INTEGRATOR = {"inverted_pendulum": "rk4", "inverted_double_pendulum": "rk4"}
"""`make`'s per-task integrator when the argument is None; BASE_INTEGRATOR on the tasks not listed.

RK4 (what gym's -v2 XMLs set on these tasks) where MMPO's returns chose it by the ablation's rule
(`results/ablation/cpu-16env-integrator/`: InvertedPendulum and InvertedDoublePendulum, 24 seeds per
arm); brax's Euler on the others until they are measured (HalfCheetah's -v2 XML uses Euler too)."""


def resolve_integrator(name: str, integrator: str | None = None) -> str:
    """The integrator `make(name, integrator=...)` uses: the argument, else DEFAULT_INTEGRATOR's entry
    for the task, else BASE_INTEGRATOR. Raises ValueError naming a bad value and INTEGRATORS."""
    if integrator is None:
        return DEFAULT_INTEGRATOR.get(name, BASE_INTEGRATOR)
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator={integrator!r}; valid choices: {', '.join(INTEGRATORS)}")
    return integrator

DEFAULT_CHOLESKY = {name: "unrolled" for name in NAMES} | {"point_mass": "jax"}
"""`make`'s per-task `cholesky` when the argument is None.

"unrolled" on the seven tasks, where a GPU ran raw stepping and training faster with it
(`benchmarks/nvidia-h100-2026-12-16-cholesky/`: inverted_pendulum, inverted_double_pendulum, reacher,
swimmer, hopper; walker2d uses it too) and raw stepping at Table 3.4's batch
(`benchmarks/nvidia-h100-2026-12-22-cholesky-contacts/`: halfcheetah, 15% less per step).
point_mass has no MJX."""


def _set_contacts(brax_env, name: str, contacts: str) -> None:
    """Rebuild the brax System with gym's -v2 contact set (`contacts="gym"`, GYM_CONTACTS) on the
    tasks where it differs from brax's; "brax" and the other tasks leave the model as it is."""
    mode = GYM_CONTACTS.get(name) if contacts == "gym" else None
    if mode is None:
        return
    import copy

    from brax.io import mjcf

    mj = copy.copy(brax_env.sys.mj_model)
    body = mj.geom_bodyid > 0  # the world body's geom is the floor
    mj.geom_contype[body] = 1
    if mode == "self":
        mj.geom_conaffinity[body] = 1
        mj.geom_condim[body] = 1
    brax_env.sys = mjcf.load_model(mj)


def resolve_cholesky(name: str, cholesky: str | None = None) -> str:
    """The Cholesky choice `make(name, cholesky=...)` uses: the argument, else DEFAULT_CHOLESKY[name].
    Raises ValueError naming the bad value and CHOLESKY_CHOICES."""
    if cholesky is None:
        cholesky = DEFAULT_CHOLESKY[name]
    if cholesky not in CHOLESKY_CHOICES:
        raise ValueError(f"unknown cholesky={cholesky!r}; choices: {CHOLESKY_CHOICES}")
    return cholesky


def for_static(static) -> Env:
    """The env a `config.StaticConfig` trains and is evaluated on: its task, time limit
    (`episode_length`) and MJX solver iteration cap (`solver_iterations`; None: `make`'s default,
    DEFAULT_SOLVER_ITERATIONS or brax's)."""
    solver = "default" if static.solver_iterations is None else static.solver_iterations
    return make(static.task, episode_length=static.episode_length, solver_iterations=solver,
                integrator=static.integrator, contacts=static.contacts, action_space=static.action_space)


def make(
    name: str,
    episode_length: int | None = None,
    solver_iterations: int | str | None = "default",
    ls_iterations: int | None = DEFAULT_LS_ITERATIONS,
    cholesky: str | None = None,
    integrator: str | None = None,
    contacts: str = "brax",
    action_space: str = "unit",
    **options,
) -> Env:
    """Build a task by name (NAMES or TOY_NAMES).

    episode_length: time limit (default: 50 for reacher and point_mass, 1000 otherwise).
    solver_iterations / ls_iterations: MJX `opt.iterations` / `opt.ls_iterations`; None keeps
      brax's value (brax: ls_iterations=50). The defaults: solver_iterations "default" is
      DEFAULT_SOLVER_ITERATIONS[name] where the task has one, else brax's; ls_iterations is
      DEFAULT_LS_ITERATIONS (8). Setting either for the toy is an error.
    cholesky: where MJX's dense Cholesky factor / solves come from: "jax" (jax.scipy.linalg: LAPACK
      on CPU, cuSOLVER / cuBLAS batched calls on GPU) or "unrolled" (`mmpo_jax.small_linalg`: the
      same factorisation as fused elementwise arithmetic); None: DEFAULT_CHOLESKY[name]
      (`resolve_cholesky`).
    integrator: MuJoCo's time integrator, one of INTEGRATORS: "euler" (the semi-implicit Euler of
      brax's models, all seven tasks) or "rk4" (fourth-order Runge-Kutta, as gym's -v2 XMLs of every
      task but HalfCheetah set it; about four dynamics evaluations per physics step instead of one);
      None: DEFAULT_INTEGRATOR's per-task choice (`resolve_integrator`). Only "euler" for the toy.
    contacts: which geoms collide, one of CONTACTS: "brax" (brax's models) or "gym" (gym's -v2 XMLs:
      every body geom meets the floor, Hopper's also each other; GYM_CONTACTS). Only "brax" for the toy.
    action_space: the units of the actions `step` takes, one of ACTION_SPACES: "unit" ([-1, 1] per
      actuator) or "gym" (the actuators' units; `action_bound` is their half-range). Only "unit"
      for the toy.
    options: passed to the brax environment's constructor (e.g. reset_noise_scale) or to
      `PointMass` (speed, action_cost, terminate_distance).
    """
    if name not in NAMES and name not in TOY_NAMES:
        raise ValueError(f"unknown environment {name!r}; known: NAMES={NAMES}, TOY_NAMES={TOY_NAMES}")
    length = DEFAULT_EPISODE_LENGTH[name] if episode_length is None else int(episode_length)
    if length < 1:
        raise ValueError(f"episode_length must be >= 1, got {length}")
    cholesky = resolve_cholesky(name, cholesky)
    if contacts not in CONTACTS:
        raise ValueError(f"unknown contacts={contacts!r}; valid choices: {', '.join(CONTACTS)}")
    if action_space not in ACTION_SPACES:
        raise ValueError(f"unknown action_space={action_space!r}; valid choices: {', '.join(ACTION_SPACES)}")
    explicit_integrator = integrator is not None
    integrator = resolve_integrator(name, integrator)
    if solver_iterations == "default":
        solver_iterations = DEFAULT_SOLVER_ITERATIONS.get(name)
    elif solver_iterations is not None and (isinstance(solver_iterations, str) or solver_iterations < 1
                                            or int(solver_iterations) != solver_iterations):
        raise ValueError(f"solver_iterations={solver_iterations!r}; valid choices: 'default', None "
                         "(brax's value) or an integer >= 1")
    if name == "point_mass":
        if solver_iterations is not None or ls_iterations not in (None, DEFAULT_LS_ITERATIONS) \
                or (explicit_integrator and integrator != "euler") or contacts != "brax" \
                or action_space != "unit":
            raise ValueError("point_mass has no physics solver options (solver_iterations, ls_iterations, "
                             "integrator, contacts) and no actuators (action_space)")
        return PointMass(episode_length=length, **options)
    if name == "swimmer":
        brax_env = _mjx_swimmer_class()(**options)
    else:
        quiet.import_brax()
        from brax import envs as brax_envs

        brax_env = brax_envs.get_environment(name, backend="mjx", **options)
    _set_contacts(brax_env, name, contacts)
    brax_iterations = _set_solver_options(brax_env, solver_iterations, ls_iterations, integrator)
    return BraxEnv(name, brax_env, length, cholesky, brax_iterations,
                   _gym_action_bound(brax_env.sys) if action_space == "gym" else 1.0)


def _gym_action_bound(sys) -> float:
    """The actuators' common half control range (InvertedPendulum: 3); ranges centred on 0 and the
    same for every actuator, as on all seven tasks, else ValueError."""
    lo, hi = np.asarray(sys.actuator_ctrlrange, np.float64).T
    if not (np.allclose(lo, -hi) and np.allclose(hi, hi[0])):
        raise ValueError(f"action_space='gym' needs one control range [-b, b] for every actuator; got {lo}, {hi}")
    return float(hi[0])
