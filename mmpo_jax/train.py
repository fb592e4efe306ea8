"""The training loop: one `jax.lax.scan` over iterations of collect -> GAE -> algorithm update.

`make_trainer(static, env, algorithm)` closes over the static configuration (shapes, loop lengths)
and returns pure functions of traced `Hyperparams` and keys, so
`jax.jit(jax.vmap(jax.vmap(train, (None, 0)), (0, None)))` runs a grid x seeds as one program:

    init(hparams, key) -> TrainState
    run(state, hparams, num_iterations) -> (TrainState, metrics)   # num_iterations: static int
    train(hparams, key) = run(init(hparams, key), hparams, static.num_iterations)

The loops of an iteration are scanned here, from the library's pure step functions
(`rollout.make_step`, `gae.gae_step`, the algorithm's `Learner`), each body through
`device_loops.on_device` (bit-identical values; it keeps the loops on the GPU, see `device_loops`);
`make_trainer(..., opaque_copies=False)` scans the bare bodies.

Running in chunks (`run` twice with n and m iterations) gives exactly the state and metrics of one
run of n + m iterations: every key lives in the state. Metrics are a dict of float32 arrays
[num_iterations]: env_steps, episode_return (mean raw return of the episodes that
finished in the iteration, NaN when none did), episodes, entropy, kl and kl_old_new (mean
KL(new||old) and KL(old||new) on the batch after the update), entropy_change, nan (1 once any non-finite value appeared; from then on the run keeps its last finite
parameters, `_freeze_if_diverged`), plus the algorithm's
own (loss terms, MMPO's active-ramp shares, f-PPO's divergence estimate, TRPO's step statistics).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from mmpo_jax import device_loops, divergences, envs, gae, rollout
from mmpo_jax.algorithms import base
from mmpo_jax.algorithms.registry import get_algorithm
from mmpo_jax.config import Hyperparams, StaticConfig, validate_static
from mmpo_jax.networks import Networks, make_networks


@flax.struct.dataclass
class TrainState:
    """Everything a run needs to continue: parameters, optimizer states, normalisation statistics,
    environment states, the PRNG key and the iteration counter."""

    algo: base.AlgoState
    collector: rollout.Collector
    key: jax.Array
    iteration: jax.Array  # int32
    nan: jax.Array        # bool, sticky: a non-finite parameter or KL appeared


class Trainer(NamedTuple):
    static: StaticConfig
    env: object
    nets: Networks
    algorithm: base.Algorithm
    init: Callable
    run: Callable
    iteration: Callable
    collect: Callable  # (state, hparams, key) -> (collector, traj, Batch): an iteration's first half
    update: Callable   # (state, batch, hparams, key) -> (AlgoState, info): its second half
    resets: str = "lazy"  # the rollout's auto-reset (envs.RESETS)


def _flat(x: jax.Array) -> jax.Array:
    """[L, N, ...] -> [L * N, ...]."""
    return x.reshape((-1,) + x.shape[2:])


def make_batch(nets: Networks, algo: base.AlgoState, traj: rollout.Transition, hp: Hyperparams,
               zero: jax.Array | None = None) -> base.Batch:
    """GAE advantages (termination and truncation apart) and pi_old's parameters, flattened to [T].
    zero: `device_loops.runtime_zero(...)`: the GAE scan's body goes through `device_loops.on_device`
    (same values); None: `gae.generalized_advantage_estimation` itself."""
    values = nets.value(algo.value, traj.obs)
    next_values = nets.value(algo.value, traj.next_obs)
    init, xs = gae.gae_inputs(traj.scaled_reward, values, next_values, traj.terminated, traj.truncated,
                              hp.gamma, hp.lam, hp.timeout)
    _, adv = jax.lax.scan(device_loops.on_device(zero, gae.gae_step, inputs=False), init, xs, reverse=True)
    obs = _flat(traj.obs)
    mean_old, log_std_old = nets.policy(algo.policy, obs)
    return base.Batch(obs=obs, action=_flat(traj.action), log_prob_old=_flat(traj.log_prob),
                      advantage=_flat(adv), returns=_flat(adv + values), value_old=_flat(values),
                      mean_old=mean_old, log_std_old=log_std_old)


def learn(learner: base.Learner, state: base.AlgoState, batch: base.Batch, hp: Hyperparams, key: jax.Array,
          progress: jax.Array, zero: jax.Array | None = None) -> tuple[base.AlgoState, dict]:
    """`base.learn` with its two loops' bodies through `device_loops.on_device(zero, .)`: each
    minibatch and each step's info, and each epoch's stacked info (same values as `base.learn`)."""
    carry, data, ctx = learner.prepare(state, batch, hp, progress)
    step = device_loops.on_device(zero, lambda c, mb: learner.minibatch(c, mb, ctx))
    n_mb = base.num_minibatches(data, learner.minibatch_size)

    def epoch(c, k):
        mbs = base.epoch_minibatches(k, data, learner.minibatch_size)
        return jax.lax.scan(step, c, mbs, unroll=min(learner.unroll, n_mb))

    carry, info = jax.lax.scan(device_loops.on_device(zero, epoch, inputs=False), carry,
                               jax.random.split(key, learner.epochs))
    return learner.finish(carry, batch, hp, ctx, info)


def _episode_stats(traj: rollout.Transition) -> tuple[jax.Array, jax.Array]:
    count = jnp.sum(traj.episode_done.astype(jnp.float32))
    mean = jnp.where(count > 0, jnp.sum(traj.episode_return) / jnp.maximum(count, 1.0), jnp.nan)
    return mean, count


def _freeze_if_diverged(diverged: jax.Array, last_finite: base.AlgoState, new: base.AlgoState) -> base.AlgoState:
    """A diverged run keeps the last parameters and optimizer states that were finite.

    Its `nan` flag stays set (the report excludes it), but it goes on acting with a finite policy: a
    NaN action would make MJX's solver run to its iteration limit in every step, and in a vmapped
    sweep that slows every other run of the batch.
    """
    return jax.tree.map(lambda old, x: jnp.where(diverged, old, x), last_finite, new)


def make_trainer(static: StaticConfig, env=None, algorithm: base.Algorithm | None = None,
                 opaque_copies: bool = True, resets: str = "lazy") -> Trainer:
    """Pure init/run functions for one run of `static` (vmap them over seeds and Hyperparams).

    opaque_copies: scan the loop bodies through `device_loops.on_device` (the default; the same
    values, the loops stay on a GPU); False scans them bare.
    resets: the rollout's auto-reset (`envs.RESETS`): "lazy" computes resets only in steps where an
    episode of the flat batch ended; "always" every step, which a program split over several devices
    needs to stay free of cross-device communication (`api.plan` picks). The same values either way."""
    validate_static(static)
    env = env if env is not None else envs.for_static(static)
    nets = make_networks(env.observation_size, env.action_size, static.hidden, static.activation, static.mean_output)
    algorithm = algorithm if algorithm is not None else get_algorithm(static, nets)
    n_iter = static.num_iterations

    def init(hp: Hyperparams, key: jax.Array) -> TrainState:
        k_algo, k_env, k_run = jax.random.split(key, 3)
        return TrainState(algo=algorithm.init(k_algo, hp),
                          collector=rollout.init_collector(env, k_env, static.num_envs, hp.env_start),
                          key=k_run, iteration=jnp.zeros((), jnp.int32), nan=jnp.zeros((), bool))

    def zero(x: jax.Array) -> jax.Array | None:
        return device_loops.runtime_zero(x) if opaque_copies else None

    def collect(state: TrainState, hp: Hyperparams, key: jax.Array):
        """The first half of an iteration: T steps with pi_old, GAE -> (collector, traj, Batch [T])."""
        z = zero(state.iteration)
        step = rollout.make_step(env, nets, state.algo.policy, hp.gamma, static.normalize_obs,
                                 static.reward_scaling, static.clip_actions, static.obs_clip, resets)
        collector, traj = jax.lax.scan(device_loops.on_device(z, step, inputs=False), state.collector,
                                       jax.random.split(key, static.rollout_length))
        return collector, traj, make_batch(nets, state.algo, traj, hp, z)

    def update(state: TrainState, batch: base.Batch, hp: Hyperparams, key: jax.Array):
        """The second half: the algorithm's update at this iteration's training progress."""
        progress = state.iteration.astype(jnp.float32) / n_iter
        return learn(algorithm.learner, state.algo, batch, hp, key, progress, zero(progress))

    def iteration(state: TrainState, hp: Hyperparams) -> tuple[TrainState, dict]:
        key, k_roll, k_upd = jax.random.split(state.key, 3)
        collector, traj, batch = collect(state, hp, k_roll)
        algo, info = update(state, batch, hp, k_upd)

        mean_new, log_std_new = nets.policy(algo.policy, batch.obs)
        kl = jnp.mean(divergences.gaussian_kl(mean_new, log_std_new, batch.mean_old, batch.log_std_old))
        kl_old_new = jnp.mean(divergences.gaussian_kl(batch.mean_old, batch.log_std_old, mean_new, log_std_new))
        entropy = divergences.gaussian_entropy(log_std_new)
        finite = base.tree_all_finite((algo.policy, algo.value)) & jnp.isfinite(kl)
        nan = state.nan | ~finite
        algo = _freeze_if_diverged(nan, state.algo, algo)
        ep_return, episodes = _episode_stats(traj)
        metrics = {"env_steps": (state.iteration + 1).astype(jnp.float32) * static.steps_per_iter,
                   "episode_return": ep_return, "episodes": episodes, "entropy": entropy, "kl": kl,
                   "kl_old_new": kl_old_new,
                   "entropy_change": entropy - divergences.gaussian_entropy(batch.log_std_old),
                   "nan": nan.astype(jnp.float32), **info}
        metrics = device_loops.opaque(zero(state.iteration),
                                      {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()})
        new = TrainState(algo=algo, collector=collector, key=key, iteration=state.iteration + 1, nan=nan)
        return new, metrics

    def run(state: TrainState, hp: Hyperparams, num_iterations: int) -> tuple[TrainState, dict]:
        return jax.lax.scan(lambda s, _: iteration(s, hp), state, None, length=num_iterations)

    traced = static.traced_with_precision
    return Trainer(static, env, nets, algorithm, traced(init), traced(run), traced(iteration), traced(collect),
                   traced(update), resets)


def make_train(static: StaticConfig, env=None, algorithm: base.Algorithm | None = None,
               opaque_copies: bool = True) -> Callable:
    """train(hparams, key) -> (TrainState, metrics [static.num_iterations]); pure, jit/vmap-able."""
    t = make_trainer(static, env, algorithm, opaque_copies)

    def train(hp: Hyperparams, key: jax.Array):
        return t.run(t.init(hp, key), hp, static.num_iterations)

    return train
