"""Running observation normalisation and return-based reward scaling.

Pure functions over `flax.struct` states that live in the train state (vmapped over runs,
checkpointed). They reproduce OpenAI baselines' `VecNormalize`, which the thesis' runs used:

- observations: `clip((x - mean) / sqrt(var + eps), -clip, clip)` with the running mean/var of
  every observation seen (`rms_update`, Chan et al.'s parallel merge, population variance);
- rewards: a running discounted return `ret = ret * gamma + r` per env; its running variance
  scales the reward, `clip(r / sqrt(var(ret) + eps), -clip, clip)`; `ret` restarts at 0 where the
  episode ended (terminated or truncated).

Shapes: `RunningMeanStd` of shape S has mean/var [*S] and a float32 scalar count; batches are
[B, *S]. `RewardScaler.ret` is [N] (one entry per parallel env), its rms has shape ().
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningMeanStd:
    mean: jax.Array
    var: jax.Array
    count: jax.Array  # float32 scalar


def rms_init(shape=(), prior_count: float = 1e-4) -> RunningMeanStd:
    """mean 0, var 1 with baselines' tiny prior count 1e-4 (the first batch dominates).

    prior_count=0 gives the exact statistics of the data (the first batch must be non-empty).
    """
    shape = tuple(shape) if not isinstance(shape, int) else (shape,)
    return RunningMeanStd(
        mean=jnp.zeros(shape, jnp.float32),
        var=jnp.ones(shape, jnp.float32),
        count=jnp.asarray(prior_count, jnp.float32),
    )


def rms_update(rms: RunningMeanStd, batch: jax.Array) -> RunningMeanStd:
    """Merge a batch [B, *shape] into the running statistics (Chan et al. 1979 parallel rule).

    With n_a, n_b counts and delta = mean_b - mean_a:
      mean = mean_a + delta * n_b / n,  M2 = M2_a + M2_b + delta^2 * n_a * n_b / n.
    """
    batch = jnp.asarray(batch, jnp.float32)
    b_count = jnp.asarray(batch.shape[0], jnp.float32)
    b_mean = jnp.mean(batch, axis=0)
    b_var = jnp.var(batch, axis=0)
    total = rms.count + b_count
    delta = b_mean - rms.mean
    mean = rms.mean + delta * (b_count / total)
    m2 = rms.var * rms.count + b_var * b_count + jnp.square(delta) * (rms.count * b_count / total)
    return RunningMeanStd(mean=mean, var=m2 / total, count=total)


def rms_normalize(rms: RunningMeanStd, x: jax.Array, clip: float = 10.0, eps: float = 1e-8):
    """clip((x - mean) / sqrt(var + eps), -clip, clip); x is [..., *shape]."""
    return jnp.clip((x - rms.mean) / jnp.sqrt(rms.var + eps), -clip, clip)


@struct.dataclass
class RewardScaler:
    ret: jax.Array  # [N] running discounted return per env
    rms: RunningMeanStd  # statistics of ret, shape ()


def reward_scaler_init(num_envs: int) -> RewardScaler:
    return RewardScaler(ret=jnp.zeros((num_envs,), jnp.float32), rms=rms_init(()))


def reward_scaler_step(
    scaler: RewardScaler,
    rewards: jax.Array,
    dones: jax.Array,
    gamma,
    clip: float = 10.0,
    eps: float = 1e-8,
):
    """One vectorised step of VecNormalize's reward rule -> (scaler, scaled rewards [N]).

    ret <- ret * gamma + r; rms <- update(rms, ret); scaled = clip(r / sqrt(var + eps));
    then ret <- 0 where done. `gamma` may be traced (a swept hyperparameter).
    """
    rewards = jnp.asarray(rewards, jnp.float32)
    ret = scaler.ret * gamma + rewards
    rms = rms_update(scaler.rms, ret)
    scaled = jnp.clip(rewards / jnp.sqrt(rms.var + eps), -clip, clip)
    ret = jnp.where(jnp.asarray(dones, bool), 0.0, ret)
    return RewardScaler(ret=ret, rms=rms), scaled
