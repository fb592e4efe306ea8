"""Policy and value losses (Chapters 2-4). Each returns ``(scalar, Info)``.

"objective" = to maximise, "loss" = to minimise. Batch convention: per-sample arrays are ``[B]``;
Gaussian means are ``[B, A]`` and log-stds ``[A]`` (state-independent) or ``[B, A]``.
``log_ratio = logp_theta(a_t|s_t) - logp_old(a_t|s_t)`` and ``r_t = exp(log_ratio)``.
Swept scalars (eps, beta, clip, beta_kl, alpha, beta_f) may be traced.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax.numpy as jnp

from mmpo_jax import divergences


class SurrogateInfo(NamedTuple):
    ratio_mean: chex.Array


class KLConstraintInfo(NamedTuple):
    kl: chex.Array  # mean_t KL in the ramp's direction
    active: chex.Array  # 1.0 where the ramp is active (kl > eps), else 0.0


class EntropyConstraintInfo(NamedTuple):
    entropy_change: chex.Array  # mean_t [H(new) - H(old)]
    active: chex.Array


class ValueInfo(NamedTuple):
    mse: chex.Array
    explained_variance: chex.Array


class ClipInfo(NamedTuple):
    clip_fraction: chex.Array  # fraction of samples with |r - 1| > clip
    approx_kl: chex.Array  # mean (r - 1 - log r), a non-negative estimate of KL(old || new)


class KLPenaltyInfo(NamedTuple):
    surrogate: chex.Array
    kl: chex.Array


class FPPOInfo(NamedTuple):
    divergence: chex.Array  # mean_t d_t, estimate of D_alpha(pi_old || pi_new)
    surrogate: chex.Array


def ramp(x: chex.Array) -> chex.Array:
    """max(x, 0) with gradient exactly 0 for x <= 0 (equality included) and 1 for x > 0.

    (``jnp.maximum`` would give 1/2 at the tie.)
    """
    x = jnp.asarray(x)
    return jnp.where(x > 0, x, jnp.zeros_like(x))


def _check_batch(log_ratio, advantages):
    chex.assert_rank([log_ratio, advantages], 1)
    chex.assert_equal_shape([log_ratio, advantages])


def surrogate_objective(log_ratio, advantages):
    """Eq. 3.6: ``J = mean_t[r_t A_t]``. log_ratio, advantages [B] -> scalar."""
    _check_batch(log_ratio, advantages)
    ratio = jnp.exp(log_ratio)
    return jnp.mean(ratio * advantages), SurrogateInfo(ratio_mean=jnp.mean(ratio))


def _check_policy_shapes(mean_new, log_std_new, mean_old, log_std_old):
    chex.assert_rank([mean_new, mean_old], 2)
    chex.assert_equal_shape([mean_new, mean_old])
    chex.assert_rank([log_std_new, log_std_old], {1, 2})
    chex.assert_equal_shape_suffix([mean_new, log_std_new, log_std_old], 1)


def mmpo_kl_loss(mean_new, log_std_new, mean_old, log_std_old, eps, direction=0.0):
    """Eq. 3.7: ``L_KL = max(mean_t KL(pi_theta(.|s_t) || pi_old(.|s_t)) - eps, 0)``.

    ``direction`` (a 0/1 selector, may be traced): 0 bounds KL(pi_theta || pi_old) as Eq. 3.7 writes
    it, 1 bounds KL(pi_old || pi_theta), the direction the thesis' code base computed.
    Gradient exactly 0 while the constraint holds (mean KL <= eps), the KL's gradient otherwise.
    Shapes: means [B, A], log_stds [A] or [B, A]; eps, direction scalars.
    """
    _check_policy_shapes(mean_new, log_std_new, mean_old, log_std_old)
    kl_new_old = jnp.mean(divergences.gaussian_kl(mean_new, log_std_new, mean_old, log_std_old))
    kl_old_new = jnp.mean(divergences.gaussian_kl(mean_old, log_std_old, mean_new, log_std_new))
    kl = jnp.where(jnp.asarray(direction) > 0.5, kl_old_new, kl_new_old)
    excess = kl - eps
    return ramp(excess), KLConstraintInfo(kl=kl, active=(excess > 0).astype(kl.dtype))


def mmpo_entropy_loss(log_std_new, log_std_old, beta):
    """Sec. 3.2.2: ``L_Ent = max(mean_t[H(pi_theta) - H(pi_old)] - beta, 0)``.

    ``beta = +inf`` switches the term off (loss 0, gradient exactly 0, no NaN), so a sweep can
    encode "no entropy term" as a value. Shapes: log_stds [A] or [B, A]; beta scalar.
    """
    chex.assert_rank([log_std_new, log_std_old], {1, 2})
    chex.assert_equal_shape_suffix([log_std_new, log_std_old], 1)
    change = jnp.mean(divergences.gaussian_entropy(log_std_new)) - jnp.mean(
        divergences.gaussian_entropy(log_std_old))
    excess = change - beta
    return ramp(excess), EntropyConstraintInfo(entropy_change=change,
                                               active=(excess > 0).astype(change.dtype))


def value_loss(values, returns):
    """Eq. 3.8: ``mean_t (V(s_t) - R_t)^2``. values, returns [B] -> scalar.

    Info.explained_variance = 1 - Var[R - V] / Var[R] (0 where Var[R] = 0).
    """
    chex.assert_rank([values, returns], 1)
    chex.assert_equal_shape([values, returns])
    err = values - returns
    mse = jnp.mean(jnp.square(err))
    var_r = jnp.var(returns)
    safe_var = jnp.where(var_r > 0, var_r, 1.0)
    ev = jnp.where(var_r > 0, 1.0 - jnp.var(err) / safe_var, 0.0)
    return mse, ValueInfo(mse=mse, explained_variance=ev)


def clipped_value_loss(values, value_old, returns, clip):
    """OpenAI baselines ppo2's clipped value loss
    ``0.5 * mean_t max((V(s_t) - R_t)^2, (V_old(s_t) + clip(V(s_t) - V_old(s_t), -c, c) - R_t)^2)``.

    values, value_old, returns [B]; clip: scalar c (may be traced) -> scalar, ValueInfo of the
    unclipped error (mse = mean (V - R)^2, explained variance of R by V).
    """
    chex.assert_rank([values, value_old, returns], 1)
    chex.assert_equal_shape([values, value_old, returns])
    v_clipped = value_old + jnp.clip(values - value_old, -clip, clip)
    loss = 0.5 * jnp.mean(jnp.maximum(jnp.square(values - returns), jnp.square(v_clipped - returns)))
    return loss, value_loss(values, returns)[1]


def ppo_clip_objective(log_ratio, advantages, clip):
    """Sec. 2.3.4: ``mean_t min(r_t A_t, clip(r_t, 1 - c, 1 + c) A_t)``. [B], [B], scalar -> scalar."""
    _check_batch(log_ratio, advantages)
    ratio = jnp.exp(log_ratio)
    clipped = jnp.clip(ratio, 1.0 - clip, 1.0 + clip)
    obj = jnp.mean(jnp.minimum(ratio * advantages, clipped * advantages))
    info = ClipInfo(clip_fraction=jnp.mean((jnp.abs(ratio - 1.0) > clip).astype(ratio.dtype)),
                    approx_kl=jnp.mean(jnp.expm1(log_ratio) - log_ratio))
    return obj, info


def ppo_kl_penalty_objective(log_ratio, advantages, kl, beta_kl):
    """Eq. 2.6: ``mean_t[r_t A_t] - beta_kl mean_t[KL_t]``. [B], [B], [B], scalar -> scalar."""
    _check_batch(log_ratio, advantages)
    chex.assert_equal_shape([log_ratio, kl])
    surr = jnp.mean(jnp.exp(log_ratio) * advantages)
    mean_kl = jnp.mean(kl)
    return surr - beta_kl * mean_kl, KLPenaltyInfo(surrogate=surr, kl=mean_kl)


def fppo_objective(log_ratio, advantages, alpha, beta_f):
    """Eq. 4.4: ``mean_t[r_t A_t] - beta_f mean_t[d_t]``, ``d_t = f_{1-alpha}(r_t)``.

    ``mean_t d_t`` estimates ``D_alpha(pi_old || pi_theta)`` from a_t ~ pi_old.
    log_ratio, advantages [B]; alpha, beta_f scalars (traced) -> scalar.
    """
    _check_batch(log_ratio, advantages)
    surr = jnp.mean(jnp.exp(log_ratio) * advantages)
    div = jnp.mean(divergences.sampled_alpha_divergence(log_ratio, alpha))
    return surr - beta_f * div, FPPOInfo(divergence=div, surrogate=surr)
