"""Static configuration (shapes, loop lengths) apart from traced hyperparameters.

`StaticConfig` holds Python values that fix array shapes and loop lengths; it is closed over by
`make_train` and changing it recompiles. `Hyperparams` holds float32 scalars that are *traced*
arguments of the train function, so one compiled program serves a whole grid of them. Never branch
in Python on a `Hyperparams` field.

Defaults are the thesis' (Tables A.1, A.2) for MMPO and f-PPO, OpenAI baselines' for TRPO and PPO;
each algorithm module declares its own (`HPARAMS`, `STATIC_DEFAULTS`, `HPARAM_DEFAULTS`) and this
module collects them (`ALGO_HPARAMS`, `default_static`, `default_hparams`). `beta=None` (MMPO without
the entropy term) is encoded as `beta=+inf`: the entropy ramp `max(dH - beta, 0)` is then
identically 0 with zero gradient, so a grid mixing MMPO and MMPO+Ent still compiles once.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp

from mmpo_jax import envs
from mmpo_jax.algorithms import fppo, mmpo, ppo, trpo

ALGOS = ("mmpo", "fppo", "trpo", "ppo", "ppo_kl")


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the value and the valid choices."""


ACTION_BOUNDS = ("clip", "simulator")
ACTIVATIONS = ("relu", "tanh")
MEAN_OUTPUTS = ("linear", "tanh")
DATA_HANDLING = ("vecnormalize", "ppo1")
MATMUL_PRECISIONS = ("default", "highest")
# StaticConfig fields added after runs were first checkpointed, with the value those runs implicitly had.
ADDED_FIELDS = {"action_bounds": "clip", "learner_unroll": 1, "solver_iterations": None, "activation": "relu",
                "mean_output": "linear", "data": "vecnormalize", "value_clip": True,
                "integrator": "euler", "contacts": "brax", "action_space": "unit",
                "matmul_precision": "default"}


def _key(kind: str, choices: tuple[str, ...] = ()):
    """A StaticConfig field that is also a sweep key: `kind` is how the CLI parses it ("int": a
    positive integer, "bool", "choice" of `choices`, "widths": e.g. 64x64, "int_or_none")."""
    return lambda default: dataclasses.field(default=default, metadata={"cli": kind, "choices": choices})


@dataclasses.dataclass(frozen=True)
class StaticConfig:
    """Python values that fix shapes and loop lengths (changing one recompiles).

    Attributes:
      algo: one of `ALGOS`.
      task: an `mmpo_jax.envs.NAMES` or `TOY_NAMES` entry.
      num_envs: environments per run N; `steps_per_iter` must be a multiple of it.
      steps_per_iter: transitions T collected per iteration (thesis: 2048).
      epochs: passes M over the batch per iteration.
      minibatch_size: K; must divide `steps_per_iter`.
      total_steps: environment steps per run; iterations = total_steps // steps_per_iter.
      hidden: hidden layer widths of the policy-mean and value MLPs (Table 3.1: 64, 64).
      cg_iters, ls_steps: TRPO conjugate-gradient iterations and backtracking steps.
      value_epochs, value_minibatch: TRPO value-function fitting.
      normalize_obs, scale_reward: running observation normalisation and return-based reward
        scaling (docs/DESIGN_CHOICES.md).
      activation: hidden-layer nonlinearity of both MLPs, "relu" (Table 3.1) or "tanh" (OpenAI
        baselines' `mlp_policy`, which the TRPO and PPO baselines of Fig. 3.6 used).
      mean_output: the policy mean's output layer, "linear" (Table 3.1) or "tanh" (bounded to
        [-1, 1], as in the thesis author's public prototypes).
      data: "vecnormalize" (observations clipped at +-10 after normalising, rewards scaled by the
        running std of the discounted return, advantages normalised per minibatch) or "ppo1"
        (OpenAI baselines ppo1 / trpo_mpi: observations clipped at +-5, raw rewards, advantages
        normalised once per batch). "ppo1" turns reward scaling off whatever `scale_reward` says.
      value_clip: PPO-clip's value loss: True, baselines ppo2's clipped one,
        0.5 max((V-R)^2, (V_old + clip(V - V_old, -c, c) - R)^2); False, the plain (V-R)^2 of ppo1.
      mmpo_update: "sequential" (Algorithm 1: the KL step at the theta after the surrogate step)
        or "simultaneous" (both gradients at the same theta).
      divergence: TRPO's constraint, "kl" or "alpha" (the f-constrained variant).
      anneal: PPO-clip's linear annealing of lr and clip range to 0 (thesis Sec. 3.4.3).
      episode_length: override of the task's time limit (None: the task's own, 1000 steps; 50 for Reacher and point_mass).
      action_bounds: how a sampled action meets the action bounds. "clip": the env
        gets clip(a, -1, 1), so its control cost sees the clipped action. "simulator": the env gets
        the raw sample, the simulator clamps the controls to the actuators' ctrlrange (MJX, every
        thesis task's actuators are ctrllimited) and the control cost sees the raw action, as in
        gym's -v2 tasks under OpenAI baselines (the thesis' runs). Log-probs use the raw sample in both.
      eval_episodes: final-score episodes per seed (the thesis' protocol: 20).
      learner_unroll: minibatch steps per iteration of the learner's `lax.scan` (its `unroll`): a
        GPU lever against per-iteration loop overhead; the arithmetic is the same for every value.
      solver_iterations: MJX's constraint-solver iteration cap (`envs.make`'s `solver_iterations`;
        None: the library's, envs.DEFAULT_SOLVER_ITERATIONS where the task has one, else brax's).
        Not allowed for the toy task, which has no solver.
      integrator: MuJoCo's time integrator (`envs.make`'s `integrator`): "euler" (brax's models of the
        seven tasks) or "rk4" (what gym's -v2 XMLs of every task but HalfCheetah set). The field's
        own default is "euler"; `default_static` (what sweeps use) takes the task's,
        envs.DEFAULT_INTEGRATOR (RK4 on InvertedPendulum and InvertedDoublePendulum). Only "euler"
        for the toy task.
      contacts: which geoms collide (`envs.make`'s `contacts`): "brax" (brax's models) or "gym" (gym's
        -v2 XMLs: every body geom meets the floor on Hopper, Walker2d and HalfCheetah, Hopper's geoms
        also each other; the same model on the other tasks). Only "brax" for the toy task.
      action_space: the units the policy acts in (`envs.make`'s `action_space`): "unit" ([-1, 1] per
        actuator, mapped by the task onto the actuator's range) or "gym" (the actuators' own units, as
        gym's -v2 action spaces: InvertedPendulum's [-3, 3], so the policy's initial std of 1 is a
        third of the range rather than all of it; the other six tasks' ranges are [-1, 1]). Only
        "unit" for the toy task.
      matmul_precision: the precision of float32 matrix products in the whole program (physics,
        networks, losses): "default" (JAX's: full float32 on a CPU, TF32 tensor cores, a 10-bit
        mantissa, on NVIDIA GPUs since Ampere, H100 and H200 included) or "highest" (full float32
        everywhere; `jax.default_matmul_precision("highest")` while the program is traced). A CPU
        computes the same either way.
    """

    algo: str = "mmpo"
    task: str = "inverted_pendulum"
    num_envs: int = _key("int")(16)
    steps_per_iter: int = _key("int")(2048)
    epochs: int = _key("int")(10)
    minibatch_size: int = _key("int")(64)
    total_steps: int = _key("int")(1_000_000)
    hidden: tuple[int, ...] = _key("widths")((64, 64))
    cg_iters: int = _key("int")(10)
    ls_steps: int = _key("int")(10)
    value_epochs: int = _key("int")(5)
    value_minibatch: int = _key("int")(64)
    normalize_obs: bool = _key("bool")(True)
    scale_reward: bool = _key("bool")(True)
    mmpo_update: str = _key("choice", ("sequential", "simultaneous"))("sequential")
    divergence: str = _key("choice", ("kl", "alpha"))("kl")
    anneal: bool = _key("bool")(True)
    episode_length: int | None = _key("int_or_none")(None)
    eval_episodes: int = _key("int")(20)
    action_bounds: str = _key("choice", ACTION_BOUNDS)("clip")
    learner_unroll: int = _key("int")(1)
    solver_iterations: int | None = _key("int_or_none")(None)
    activation: str = _key("choice", ACTIVATIONS)("relu")
    mean_output: str = _key("choice", MEAN_OUTPUTS)("linear")
    data: str = _key("choice", DATA_HANDLING)("vecnormalize")
    value_clip: bool = _key("bool")(True)
    integrator: str = _key("choice", envs.INTEGRATORS)("euler")
    contacts: str = _key("choice", envs.CONTACTS)("brax")
    action_space: str = _key("choice", envs.ACTION_SPACES)("unit")
    matmul_precision: str = _key("choice", MATMUL_PRECISIONS)("default")

    def traced_with_precision(self, fn: Callable) -> Callable:
        """`fn` traced under `matmul_precision` (unchanged for "default")."""
        if self.matmul_precision == "default":
            return fn

        @functools.wraps(fn)
        def wrapped(*args, **kwargs):
            with jax.default_matmul_precision(self.matmul_precision):
                return fn(*args, **kwargs)
        return wrapped

    @property
    def obs_clip(self) -> float:
        """The bound of normalised observations: 10 (VecNormalize) or 5 (ppo1's observation filter)."""
        return 5.0 if self.data == "ppo1" else 10.0

    @property
    def reward_scaling(self) -> bool:
        """Rewards are scaled for learning: `scale_reward`, unless `data="ppo1"` (raw rewards)."""
        return self.scale_reward and self.data != "ppo1"

    @property
    def batch_advantage_norm(self) -> bool:
        """Advantages are normalised once over the whole batch (ppo1), not per minibatch."""
        return self.data == "ppo1"

    @property
    def clip_actions(self) -> bool:
        """The env gets clip(a, -b, b), b its `action_bound` (action_bounds "clip"), else the raw sample."""
        return self.action_bounds == "clip"

    @property
    def num_iterations(self) -> int:
        return self.total_steps // self.steps_per_iter

    @property
    def rollout_length(self) -> int:
        """Steps per environment per iteration, T / N."""
        return self.steps_per_iter // self.num_envs

    @property
    def num_minibatches(self) -> int:
        return self.steps_per_iter // self.minibatch_size

    def replace(self, **changes: Any) -> "StaticConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    def identity(self) -> dict[str, Any]:
        """`to_dict()` without the fields added later that still hold the value earlier runs had
        (`ADDED_FIELDS`): what a checkpoint stores and compares, so older checkpoints still resume."""
        return {k: v for k, v in self.to_dict().items() if not (k in ADDED_FIELDS and v == ADDED_FIELDS[k])}


@flax.struct.dataclass
class Hyperparams:
    """Traced float32 scalars (a leading axis of any size when vmapped over a grid).

    eps: MMPO KL bound (Eq. 3.7). beta: MMPO+Ent entropy-change bound (+inf = off).
    alpha: alpha-divergence parameter (f-PPO, f-TRPO). beta_f: f-PPO penalty coefficient (Eq. 4.4).
    lr: policy learning rate (MMPO: each of the three policy Adams). lr_value: value Adam.
    gamma, lam: discount and GAE lambda. clip: PPO clip range. delta: TRPO trust region.
    damping: CG damping. kl_target, beta_kl: PPO adaptive-KL target and initial coefficient.
    value_coef: PPO value-loss weight. max_grad_norm: PPO global gradient-norm clip.
    lr_decay: MMPO and f-PPO learning-rate schedule (every Adam, the value Adam included): the rate at
      training progress p in [0, 1) is lr * (1 - lr_decay * p); 0 keeps it constant, 1 decays it
      linearly to 0 at the end of training (OpenAI baselines ppo1's `schedule='linear'`).
    kl_direction: the direction of MMPO's KL ramp (Eq. 3.7), a 0/1 selector: 0 = KL(pi_theta || pi_old)
      as the thesis writes it, 1 = KL(pi_old || pi_theta) as its code base computed it.
    ramp_idle: what MMPO's ramp Adams (KL and entropy) do on a minibatch where their ramp is inactive,
      a 0/1 selector: 0 = "step", Adam steps on the zero gradient, so the momentum of earlier active
      steps keeps moving the parameters; 1 = "skip", the ramp's Adam and the parameters stay as they
      were, so the ramp moves nothing while its constraint holds (Sec. 3.2.1's two cases).
    env_start: where the N environments of a run start their first episode, a 0/1 selector (every
      algorithm): 0 = "sync", all at step 0 of an episode, so tasks that rarely terminate (Swimmer,
      HalfCheetah, Reacher, a balanced pendulum) keep their N environments at the same time step of
      their episodes, and each iteration's batch covers one stretch of the episode; 1 = "staggered",
      environment i starts its first episode as if u_i ~ U{0, ..., episode_length - 1} steps had
      passed (its first time limit comes u_i steps early), which spreads the batch over the episode.
      A first episode cut short this way is not logged as an episode return.
    timeout: what GAE does at an episode's time limit, a 0/1 selector (every algorithm): 0 =
      "bootstrap", delta bootstraps V of the true final state (the limit is not part of the task);
      1 = "terminal", it bootstraps 0 as at a termination, as OpenAI baselines' ppo1 and trpo_mpi did
      (gym's TimeLimit reported done, and their GAE cut the return there).
    """

    eps: Any = 0.015
    beta: Any = math.inf
    alpha: Any = -1.0
    beta_f: Any = 2.0
    lr: Any = 3e-4
    lr_value: Any = 3e-4
    gamma: Any = 0.99
    lam: Any = 0.95
    clip: Any = 0.2
    delta: Any = 0.01
    damping: Any = 0.1
    kl_target: Any = 0.01
    beta_kl: Any = 1.0
    value_coef: Any = 0.5
    max_grad_norm: Any = 0.5
    lr_decay: Any = 0.0
    kl_direction: Any = 0.0
    ramp_idle: Any = 0.0
    env_start: Any = 0.0
    timeout: Any = 0.0

    def to_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def as_arrays(self) -> "Hyperparams":
        """All fields as float32 jnp arrays (what the train function is traced with)."""
        return Hyperparams(**{k: jnp.asarray(v, jnp.float32) for k, v in self.to_dict().items()})


HPARAM_NAMES = tuple(f.name for f in dataclasses.fields(Hyperparams))
STATIC_NAMES = tuple(f.name for f in dataclasses.fields(StaticConfig))
# The StaticConfig fields a sweep may set, name -> (kind, choices), from the fields' declarations.
STATIC_KEYS: dict[str, tuple[str, tuple[str, ...]]] = {
    f.name: (f.metadata["cli"], f.metadata["choices"]) for f in dataclasses.fields(StaticConfig) if "cli" in f.metadata}

# Each algorithm's hyperparameters and defaults, declared beside its code (`HPARAMS`,
# `STATIC_DEFAULTS`, `HPARAM_DEFAULTS` in mmpo_jax.algorithms.<module>; the algorithm modules do
# not import this one).
_DECLARED = {"mmpo": (mmpo.HPARAMS, mmpo.STATIC_DEFAULTS, mmpo.HPARAM_DEFAULTS),
             "fppo": (fppo.HPARAMS, fppo.STATIC_DEFAULTS, fppo.HPARAM_DEFAULTS),
             "trpo": (trpo.HPARAMS, trpo.STATIC_DEFAULTS, trpo.HPARAM_DEFAULTS),
             "ppo": (ppo.HPARAMS, ppo.STATIC_DEFAULTS, ppo.HPARAM_DEFAULTS),
             "ppo_kl": (ppo.KL_HPARAMS, ppo.KL_STATIC_DEFAULTS, ppo.KL_HPARAM_DEFAULTS)}
assert tuple(_DECLARED) == ALGOS
# The hyperparameters each algorithm reads (the CLI rejects the others for that algorithm).
ALGO_HPARAMS: dict[str, tuple[str, ...]] = {a: d[0] for a, d in _DECLARED.items()}
# Per-algorithm defaults that differ from the dataclass defaults.
_STATIC_DEFAULTS: dict[str, dict[str, Any]] = {a: d[1] for a, d in _DECLARED.items()}
_HPARAM_DEFAULTS: dict[str, dict[str, Any]] = {a: d[2] for a, d in _DECLARED.items()}


def _check_algo(algo: str) -> None:
    if algo not in ALGOS:
        raise ConfigError(f"unknown algo {algo!r}; valid choices: {', '.join(ALGOS)}")


def default_static(algo: str = "mmpo", task: str = "inverted_pendulum", **overrides: Any) -> StaticConfig:
    """The algorithm's default `StaticConfig` for `task`, with `overrides` applied and validated. The
    task's own defaults fill what `overrides` leaves out: its integrator (envs.DEFAULT_INTEGRATOR)."""
    _check_algo(algo)
    unknown = sorted(set(overrides) - set(STATIC_NAMES))
    if unknown:
        raise ConfigError(f"unknown static key(s) {unknown}; valid: {', '.join(STATIC_NAMES)}")
    per_task = {"integrator": envs.resolve_integrator(task)}
    cfg = StaticConfig(algo=algo, task=task, **{**_STATIC_DEFAULTS[algo], **per_task, **overrides})
    validate_static(cfg)
    return cfg


def default_hparams(algo: str = "mmpo", **overrides: Any) -> Hyperparams:
    """The algorithm's default `Hyperparams` with `overrides` applied and validated.

    `beta=None` means "no entropy term" and is stored as +inf.
    """
    _check_algo(algo)
    unknown = sorted(set(overrides) - set(HPARAM_NAMES))
    if unknown:
        raise ConfigError(f"unknown hyperparameter(s) {unknown}; valid: {', '.join(HPARAM_NAMES)}")
    if "beta" in overrides and overrides["beta"] is None:
        overrides = {**overrides, "beta": math.inf}
    hp = Hyperparams(**{**_HPARAM_DEFAULTS[algo], **overrides})
    validate_hparams(hp)
    return hp


def _positive_int(cfg: StaticConfig, name: str) -> None:
    v = getattr(cfg, name)
    if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
        raise ConfigError(f"{name}={v!r} must be a positive integer")


def validate_static(cfg: StaticConfig) -> None:
    """Raise `ConfigError` naming the bad value and the valid choices."""
    _check_algo(cfg.algo)
    tasks = tuple(envs.NAMES) + tuple(envs.TOY_NAMES)
    if cfg.task not in tasks:
        raise ConfigError(f"unknown task {cfg.task!r}; valid choices: {', '.join(tasks)}")
    for name in ("num_envs", "steps_per_iter", "epochs", "minibatch_size", "total_steps", "cg_iters",
                 "ls_steps", "value_epochs", "value_minibatch", "eval_episodes"):
        _positive_int(cfg, name)
    if cfg.episode_length is not None:
        _positive_int(cfg, "episode_length")
    if not cfg.hidden or any((not isinstance(h, int)) or h <= 0 for h in cfg.hidden):
        raise ConfigError(f"hidden={cfg.hidden!r} must be a non-empty tuple of positive integers")
    if cfg.steps_per_iter % cfg.num_envs:
        raise ConfigError(f"steps_per_iter={cfg.steps_per_iter} must be a multiple of num_envs={cfg.num_envs}")
    if cfg.steps_per_iter % cfg.minibatch_size:
        raise ConfigError(
            f"minibatch_size={cfg.minibatch_size} does not divide steps_per_iter={cfg.steps_per_iter} "
            f"into whole minibatches (divisors near it: {_near_divisors(cfg.steps_per_iter, cfg.minibatch_size)})")
    if cfg.algo == "trpo" and cfg.steps_per_iter % cfg.value_minibatch:
        raise ConfigError(f"value_minibatch={cfg.value_minibatch} does not divide steps_per_iter={cfg.steps_per_iter}")
    if cfg.total_steps < cfg.steps_per_iter:
        raise ConfigError(f"total_steps={cfg.total_steps} is less than one iteration (steps_per_iter={cfg.steps_per_iter})")
    if not isinstance(cfg.learner_unroll, int) or cfg.learner_unroll < 1:
        raise ConfigError(f"learner_unroll={cfg.learner_unroll!r}; valid choices: an integer >= 1")
    if cfg.solver_iterations is not None:
        if not isinstance(cfg.solver_iterations, int) or cfg.solver_iterations < 1:
            raise ConfigError(f"solver_iterations={cfg.solver_iterations!r}; valid choices: an integer >= 1 "
                              "or None (the library's default)")
        if cfg.task in envs.TOY_NAMES:
            raise ConfigError(f"solver_iterations={cfg.solver_iterations} is not valid for task {cfg.task!r}, "
                              f"which has no physics solver; valid choices: None, or a task of {', '.join(envs.NAMES)}")
    if cfg.contacts != "brax" and cfg.task in envs.TOY_NAMES:
        raise ConfigError(f"contacts={cfg.contacts!r} is not valid for task {cfg.task!r}, which has no "
                          f"physics contacts; valid choices: brax, or a task of {', '.join(envs.NAMES)}")
    if cfg.action_space != "unit" and cfg.task in envs.TOY_NAMES:
        raise ConfigError(f"action_space={cfg.action_space!r} is not valid for task {cfg.task!r}, which has no "
                          f"actuators; valid choices: unit, or a task of {', '.join(envs.NAMES)}")
    if cfg.integrator != "euler" and cfg.task in envs.TOY_NAMES:
        raise ConfigError(f"integrator={cfg.integrator!r} is not valid for task {cfg.task!r}, which has no "
                          f"physics integrator; valid choices: euler, or a task of {', '.join(envs.NAMES)}")
    for name, (kind, choices) in STATIC_KEYS.items():
        if kind == "choice" and getattr(cfg, name) not in choices:
            raise ConfigError(f"{name}={getattr(cfg, name)!r}; valid choices: {', '.join(choices)}")
        if kind == "bool" and not isinstance(getattr(cfg, name), bool):
            raise ConfigError(f"{name}={getattr(cfg, name)!r}; valid choices: True, False")


def _near_divisors(n: int, k: int) -> str:
    divs = [d for d in range(1, n + 1) if n % d == 0]
    divs.sort(key=lambda d: abs(d - k))
    return ", ".join(str(d) for d in sorted(divs[:4]))


# name -> (test, description of the valid range)
_HP_RANGES: dict[str, tuple[Any, str]] = {
    "eps": (lambda v: 0 < v < math.inf, "eps > 0 (finite)"),
    "beta": (lambda v: not math.isnan(v) and v > -math.inf, "a real number, or none (+inf: entropy term off)"),
    "alpha": (lambda v: -50 <= v <= 50, "-50 <= alpha <= 50"),
    "beta_f": (lambda v: 0 <= v < math.inf, "beta_f >= 0"),
    "lr": (lambda v: 0 < v < 1, "0 < lr < 1"),
    "lr_value": (lambda v: 0 < v < 1, "0 < lr_value < 1"),
    "gamma": (lambda v: 0 < v <= 1, "0 < gamma <= 1"),
    "lam": (lambda v: 0 <= v <= 1, "0 <= lam <= 1"),
    "clip": (lambda v: 0 < v < 1, "0 < clip < 1"),
    "delta": (lambda v: 0 < v < math.inf, "delta > 0"),
    "damping": (lambda v: 0 <= v < math.inf, "damping >= 0"),
    "kl_target": (lambda v: 0 < v < math.inf, "kl_target > 0"),
    "beta_kl": (lambda v: 0 < v < math.inf, "beta_kl > 0"),
    "value_coef": (lambda v: 0 <= v < math.inf, "value_coef >= 0"),
    "max_grad_norm": (lambda v: 0 < v, "max_grad_norm > 0 (inf: no clipping)"),
    "lr_decay": (lambda v: 0 <= v <= 1, "0 <= lr_decay <= 1 (0: constant, 1: linear to 0)"),
    "kl_direction": (lambda v: v in (0.0, 1.0), "kl_direction = new_old (0) or old_new (1)"),
    "ramp_idle": (lambda v: v in (0.0, 1.0), "ramp_idle = step (0) or skip (1)"),
    "env_start": (lambda v: v in (0.0, 1.0), "env_start = sync (0) or staggered (1)"),
    "timeout": (lambda v: v in (0.0, 1.0), "timeout = bootstrap (0) or terminal (1)"),
}

# Traced 0/1 selectors: the names the CLI and the labels use for their values 0 and 1.
SELECTORS: dict[str, tuple[str, str]] = {"kl_direction": ("new_old", "old_new"), "ramp_idle": ("step", "skip"),
                                         "env_start": ("sync", "staggered"), "timeout": ("bootstrap", "terminal")}

# Hyperparameters added after runs were made without them, with the value those runs had: a grid
# point's identity (config.json, checkpoints) leaves them out at that value, so those runs resume.
ADDED_HPARAMS = {"ramp_idle": 0.0, "env_start": 0.0, "timeout": 0.0}


def point_identity(point: dict[str, Any]) -> dict[str, Any]:
    """A grid point without the `ADDED_HPARAMS` that hold the value earlier runs had."""
    return {k: v for k, v in point.items() if not (k in ADDED_HPARAMS and v == ADDED_HPARAMS[k])}


def validate_hparam(name: str, value: float) -> None:
    """Raise `ConfigError` if one hyperparameter value is out of range."""
    if name not in _HP_RANGES:
        raise ConfigError(f"unknown hyperparameter {name!r}; valid: {', '.join(HPARAM_NAMES)}")
    test, desc = _HP_RANGES[name]
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}={value!r} is not a number; expected {desc}") from None
    if math.isnan(v) or not test(v):
        raise ConfigError(f"{name}={value!r} is out of range; expected {desc}")


def validate_hparams(hp: Hyperparams) -> None:
    """Validate every field of a (scalar, unbatched) `Hyperparams`."""
    for name, value in hp.to_dict().items():
        validate_hparam(name, value)
