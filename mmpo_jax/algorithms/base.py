"""What every algorithm shares: the update batch, the state layout, Adam with a traced learning rate,
and the epochs x minibatches loop.

Every algorithm module exposes `make(static, nets) -> Algorithm(init, learner)`:
  init(key, hparams) -> AlgoState
  update(state, batch, hparams, key, progress) -> (AlgoState, info: dict[str, scalar])
`progress` is the fraction of training done before this iteration (for PPO's linear annealing).
`update` is `learn(learner, ...)`: the algorithm's `Learner` parts (before the loop, one minibatch
step, after the loop) around the shared epochs x minibatches loop `minibatch_epochs`; the training
loop runs the same parts in its own copy of that loop (`mmpo_jax.train`).
Batch arrays are flat [B] = [T] (time and environments merged).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mmpo_jax.networks import PolicyParams

# baselines' Adam epsilon (ppo2, ppo1's pposgd_simple); optax's default is 1e-8.
ADAM_EPS = 1e-5


class Batch(NamedTuple):
    """One iteration's data, flattened to [B]; `mean_old`/`log_std_old` are pi_old's parameters."""

    obs: jax.Array          # [B, O]
    action: jax.Array       # [B, A]
    log_prob_old: jax.Array  # [B]
    advantage: jax.Array    # [B] GAE advantages (not normalised)
    returns: jax.Array      # [B] R_t = A_t + V_old(s_t)  (Eq. 3.8 target)
    value_old: jax.Array    # [B] V_old(s_t)
    mean_old: jax.Array     # [B, A]
    log_std_old: jax.Array  # [A]


@flax.struct.dataclass
class AlgoState:
    """Policy and value parameters plus algorithm-specific optimizer states and extras."""

    policy: PolicyParams
    value: Any
    opt: Any      # algorithm-specific NamedTuple of optax states
    extra: Any    # algorithm-specific traced scalars (e.g. PPO-KL's adaptive beta)


class Learner(NamedTuple):
    """An update as three pure parts around one epochs x minibatches loop over `data`:

      prepare(state, batch, hp, progress) -> (carry, data, ctx)  before the loop; data: pytree [B, ...]
      minibatch(carry, mb, ctx) -> (carry, info)                  one step on K = minibatch_size rows
      finish(carry, batch, hp, ctx, info) -> (state, info)        info stacked [epochs, B // K]
    """

    prepare: Callable
    minibatch: Callable
    finish: Callable
    minibatch_size: int
    epochs: int
    unroll: int = 1  # minibatch steps per scan iteration (StaticConfig.learner_unroll)


class Algorithm(NamedTuple):
    init: Callable
    learner: Learner

    def update(self, state: AlgoState, batch: Batch, hp, key: jax.Array, progress: jax.Array):
        """(AlgoState, info): one iteration's update, `learn(self.learner, ...)`."""
        return learn(self.learner, state, batch, hp, key, progress)


def adam() -> optax.GradientTransformation:
    """Adam's moment scaling alone; the traced learning rate is applied in `adam_step`.

    `optax.flatten` keeps the moments as one flat vector: the same elementwise arithmetic on one array
    instead of one per parameter leaf (fewer kernels where the compiler does not fuse the leaves)."""
    return optax.flatten(optax.scale_by_adam(eps=ADAM_EPS))


def adam_step(params: Any, grads: Any, opt_state: Any, lr: jax.Array) -> tuple[Any, Any]:
    """One Adam *descent* step with a traced learning rate: params - lr * adam(grads)."""
    updates, opt_state = adam().update(grads, opt_state, params)
    return jax.tree.map(lambda p, u: p - lr * u, params, updates), opt_state


def normalize_advantages(adv: jax.Array) -> jax.Array:
    """Mean 0, std 1 over the given (mini)batch, as the PPO baseline does."""
    return (adv - adv.mean()) / (adv.std() + 1e-8)


def lr_multiplier(progress: jax.Array, decay: jax.Array) -> jax.Array:
    """The learning-rate schedule's factor 1 - decay * progress (progress in [0, 1]: the fraction of
    training done before this iteration). decay 0: constant; decay 1: linear from 1 at the start to 0
    at the end of training, as OpenAI baselines ppo1's `schedule='linear'` (its `cur_lrmult`)."""
    return 1.0 - decay * progress


def scheduled(hp, progress: jax.Array):
    """`hp` with `lr` and `lr_value` multiplied by `lr_multiplier(progress, hp.lr_decay)`."""
    m = lr_multiplier(progress, hp.lr_decay)
    return hp.replace(lr=hp.lr * m, lr_value=hp.lr_value * m)


def prepare_advantages(batch: Batch, static) -> Batch:
    """The batch's advantages normalised once over the whole batch where `static.batch_advantage_norm`
    (data="ppo1"); otherwise unchanged (`minibatch_advantages` then normalises each minibatch)."""
    if static.batch_advantage_norm:
        return batch._replace(advantage=normalize_advantages(batch.advantage))
    return batch


def minibatch_advantages(adv: jax.Array, static) -> jax.Array:
    """A minibatch's advantages [K] as the loss uses them: normalised per minibatch (VecNormalize-style
    data handling) or already normalised per batch by `prepare_advantages` (ppo1)."""
    return adv if static.batch_advantage_norm else normalize_advantages(adv)


def num_minibatches(data: Any, minibatch_size: int) -> int:
    """B // K for a pytree of arrays with a shared leading axis [B]."""
    return jax.tree.leaves(data)[0].shape[0] // minibatch_size


def epoch_minibatches(key: jax.Array, data: Any, minibatch_size: int) -> Any:
    """One epoch's minibatches: `data` [B, ...] gathered once in a random order (`key`) and cut into
    [B // K, K, ...] (one gather per epoch rather than per minibatch: fewer kernels per step on a
    GPU, the same minibatches in the same order)."""
    batch_size = jax.tree.leaves(data)[0].shape[0]
    n_mb = batch_size // minibatch_size
    perm = jax.random.permutation(key, batch_size)
    return jax.tree.map(lambda x: x[perm].reshape((n_mb, minibatch_size) + x.shape[1:]), data)


def minibatch_epochs(body: Callable, carry: Any, data: Any, minibatch_size: int, epochs: int,
                     key: jax.Array, unroll: int = 1) -> tuple[Any, Any]:
    """Scan `body(carry, minibatch) -> (carry, info)` over `epochs` shuffled passes of K-sized minibatches.

    data: a pytree of arrays with a shared leading axis [B]; each epoch scans `epoch_minibatches`
    of it with its own key (`jax.random.split(key, epochs)`).
    unroll: minibatch steps per scan iteration (`StaticConfig.learner_unroll`; same arithmetic).
    Returns the final carry and info stacked to [epochs, B // K].
    """
    n_mb = num_minibatches(data, minibatch_size)

    def epoch(c: Any, k: jax.Array) -> tuple[Any, Any]:
        return jax.lax.scan(body, c, epoch_minibatches(k, data, minibatch_size), unroll=min(unroll, n_mb))

    return jax.lax.scan(epoch, carry, jax.random.split(key, epochs))


def learn(learner: Learner, state: AlgoState, batch: Batch, hp, key: jax.Array, progress: jax.Array):
    """An algorithm's update: `learner.prepare`, `minibatch_epochs` of `learner.minibatch`, `learner.finish`."""
    carry, data, ctx = learner.prepare(state, batch, hp, progress)
    carry, info = minibatch_epochs(lambda c, mb: learner.minibatch(c, mb, ctx), carry, data,
                                   learner.minibatch_size, learner.epochs, key, learner.unroll)
    return learner.finish(carry, batch, hp, ctx, info)


def _mean_info(state: AlgoState, batch: Batch, hp, ctx, info) -> tuple[AlgoState, dict]:
    """The default `finish`: the state, and every info entry averaged over all minibatch steps."""
    del batch, hp, ctx
    return state, jax.tree.map(jnp.mean, info)


def batch_learner(static, minibatch: Callable, context: Callable | None = None,
                  finish: Callable | None = None) -> Learner:
    """A `Learner` whose loop carries the AlgoState over the Batch (after `prepare_advantages`) in
    `static.epochs` shuffled passes of `static.minibatch_size` rows.

    minibatch(state, mb: Batch, ctx) -> (state, info): mb holds K rows of every field and the
      shared log_std_old (which is not shuffled).
    context(hp, progress) -> ctx: what every step reads (default `scheduled(hp, progress)`, the
      learning rates of this iteration).
    finish(state, batch, hp, ctx, info) -> (state, info): default, info averaged over all steps.
    """
    context = context if context is not None else scheduled

    def prepare(state: AlgoState, batch: Batch, hp, progress: jax.Array):
        data = prepare_advantages(batch, static)
        return state, data._replace(log_std_old=None), (context(hp, progress), data.log_std_old)

    def step(state: AlgoState, mb: Batch, ctx):
        inner, log_std_old = ctx
        return minibatch(state, mb._replace(log_std_old=log_std_old), inner)

    def done(state: AlgoState, batch: Batch, hp, ctx, info):
        return (finish or _mean_info)(state, batch, hp, ctx[0], info)

    return Learner(prepare, step, done, static.minibatch_size, static.epochs, static.learner_unroll)


def tree_all_finite(tree: Any) -> jax.Array:
    """True when every leaf of the pytree is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)
