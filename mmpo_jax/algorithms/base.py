"""What every algorithm shares: the update batch, the state layout, Adam with a traced learning rate,
and the epochs x minibatches loop.

Every algorithm module exposes `make(static, nets) -> Algorithm(init, update)`:
  init(key, hparams) -> AlgoState
  update(state, batch, hparams, key, progress) -> (AlgoState, info: dict[str, scalar])
`progress` is the fraction of training done before this iteration (for PPO's linear annealing).
Batch arrays are flat [B] = [T] (time and environments merged).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mmpo_jax import device_loops
from mmpo_jax.networks import PolicyParams

# baselines' Adam epsilon (ppo2, trpo_mpi's value Adam); optax's default is 1e-8.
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


class Algorithm(NamedTuple):
    init: Callable
    update: Callable


def adam() -> optax.GradientTransformation:
    """Adam's moment scaling alone; the traced learning rate is applied in `adam_step`.

    `optax.flatten` keeps the moments as one flat vector: the same elementwise arithmetic on one array
    instead of one per parameter leaf (fewer kernels where the compiler does not fuse the leaves; with
    the per-epoch gather of `minibatch_epochs`, an MMPO update on an H200 took 4-6% less time)."""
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


def minibatch_epochs(body: Callable, carry: Any, data: Any, minibatch_size: int, epochs: int,
                     key: jax.Array, unroll: int = 1, zero: jax.Array | None = None) -> tuple[Any, Any]:
    """Scan `body(carry, minibatch) -> (carry, info)` over `epochs` shuffled passes of K-sized minibatches.

    data: a pytree of arrays with a shared leading axis [B]; each epoch gathers it once in a fresh
    random order and the scan slices K consecutive rows per step (one gather per epoch rather than
    per minibatch: fewer kernels per step on a GPU, the same minibatches in the same order).
    unroll: minibatch steps per scan iteration (`StaticConfig.learner_unroll`; same arithmetic).
    zero: `device_loops.runtime_zero(...)`; each minibatch and each step's info then pass through
    `device_loops.opaque` (same values; the loops can stay on the GPU).
    Returns the final carry and info stacked to [epochs, B // K].
    """
    batch_size = jax.tree.leaves(data)[0].shape[0]
    n_mb = batch_size // minibatch_size

    def step(c: Any, mb: Any) -> tuple[Any, Any]:
        c, info = body(c, device_loops.opaque(zero, mb))
        return c, device_loops.opaque(zero, info)

    def epoch(c: Any, k: jax.Array) -> tuple[Any, Any]:
        perm = jax.random.permutation(k, batch_size)
        shuffled = jax.tree.map(lambda x: x[perm].reshape((n_mb, minibatch_size) + x.shape[1:]), data)
        c, info = jax.lax.scan(step, c, shuffled, unroll=min(unroll, n_mb))
        return c, device_loops.opaque(zero, info)

    return jax.lax.scan(epoch, carry, jax.random.split(key, epochs))


def batch_epochs(body: Callable, carry: Any, batch: Batch, static, key: jax.Array,
                 zero: jax.Array | None = None) -> tuple[Any, Any]:
    """`minibatch_epochs` over a Batch with `static`'s minibatch size, epochs and unroll: `body(carry,
    mb: Batch)` gets K rows of every field and the shared log_std_old (which is not shuffled)."""
    body_mb = lambda c, mb: body(c, mb._replace(log_std_old=batch.log_std_old))  # noqa: E731
    return minibatch_epochs(body_mb, carry, batch._replace(log_std_old=None), static.minibatch_size, static.epochs,
                            key, static.learner_unroll, zero)


def minibatch_update(minibatch: Callable, static) -> Callable:
    """update(state, batch, hp, key, progress) applying `minibatch(state, mb: Batch, hp) -> (state, info)`
    over `static.epochs` shuffled passes of `static.minibatch_size`; info averaged over all minibatches.
    `minibatch` gets `scheduled(hp, progress)` (the learning rates of this iteration) and the batch after
    `prepare_advantages`."""

    def update(state: AlgoState, batch: Batch, hp, key: jax.Array, progress: jax.Array):
        hp_t = scheduled(hp, progress)
        state, info = batch_epochs(lambda s, mb: minibatch(s, mb, hp_t), state, prepare_advantages(batch, static),
                                   static, key, device_loops.runtime_zero(progress))
        return state, jax.tree.map(jnp.mean, info)

    return update


def tree_all_finite(tree: Any) -> jax.Array:
    """True when every leaf of the pytree is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)
