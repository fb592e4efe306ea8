"""Divergences between (diagonal Gaussian) policies: alpha generator, KL, entropy, alpha-divergence.

Conventions:
- ``D_f(P||Q) = integral q f(p/q)``; the alpha generator ``f_a`` is Eq. 4.1.
- Gaussians are given as ``(mean [..., A], log_std [..., A])`` (``log_std`` broadcasts against the
    mean, e.g. a state-independent ``[A]`` vector); divergences and entropies sum over the last axis
    and return ``[...]``.
- ``alpha`` is always a (possibly traced) scalar or an array broadcastable to the other arguments.
    Every function selects between closed forms with ``jnp.where`` only; the unselected branches are
    fed safe inputs (the "double-where" trick) so neither values nor gradients ever pick up a NaN.

Numerics. All alpha-dependent formulas are rewritten so that nothing is divided by ``a``,
``a - 1`` or ``log u`` at the removable singularities. Two helpers carry the series:
``_h(x) = (e^x - 1 - x) / x^2`` and ``_k(z) = (z - log1p(z)) / z^2``, each evaluated by a Taylor
series close to 0 and by the closed form elsewhere. With them

        f_b(e^l) = l^2 (b h(b l) - h(l)) / (b - 1)          (exact for every real b; used for b <= 1/2)

and ``f_a(u) = u f_{1-a}(1/u)`` maps ``a > 1/2`` onto ``b = 1 - a < 1/2``, so no formula ever divides
by a small number: ``a = 0`` and ``a = 1`` are ordinary points.
"""

from __future__ import annotations

import math

import chex
import jax.numpy as jnp

_HALF_LOG_2PI_E = 0.5 * math.log(2.0 * math.pi * math.e)

# Taylor coefficients of h(x) = sum_k x^k / (k+2)!, k = 0..8 (|x| < 0.5: truncation < 1e-10).
_H_COEFFS = tuple(1.0 / math.factorial(k + 2) for k in range(9))
_H_SERIES_RADIUS = 0.5
# Taylor coefficients of k(z) = sum_n (-1)^n z^n / (n+2), n = 0..11 (|z| < 0.2: truncation < 1e-9).
_K_COEFFS = tuple((-1.0) ** n / (n + 2) for n in range(12))
_K_SERIES_RADIUS = 0.2
# |log u| beyond which f_a saturates (f_a -> 1/a for a > 1/2 as u -> 0; f_a ~ u/(1-a) for a <= 1/2
# as u -> inf, i.e. float32 overflow anyway). Clipping there keeps e^l * h(-l) from 0 * inf.
_LOG_CLIP = 85.0


def _horner(coeffs, x):
    acc = jnp.zeros_like(x) + coeffs[-1]
    for c in coeffs[-2::-1]:
        acc = acc * x + c
    return acc


def _h(x):
    """h(x) = (expm1(x) - x) / x^2, h(0) = 1/2; accurate for all x (series near 0)."""
    small = jnp.abs(x) < _H_SERIES_RADIUS
    x_big = jnp.where(small, 1.0, x)
    x_small = jnp.where(small, x, 0.0)
    return jnp.where(small, _horner(_H_COEFFS, x_small), (jnp.expm1(x_big) - x_big) / (x_big * x_big))


def _k(z):
    """k(z) = (z - log1p(z)) / z^2, k(0) = 1/2; for z > -1 (series near 0)."""
    small = jnp.abs(z) < _K_SERIES_RADIUS
    z_big = jnp.where(small, 1.0, z)
    z_small = jnp.where(small, z, 0.0)
    return jnp.where(small, _horner(_K_COEFFS, z_small), (z_big - jnp.log1p(z_big)) / (z_big * z_big))


def _f_low(log_u, b):
    """f_b(e^{log_u}) = l^2 (b h(b l) - h(l)) / (b - 1); stable for b <= 1/2 (no small divisor)."""
    return log_u * log_u * (b * _h(b * log_u) - _h(log_u)) / (b - 1.0)


def _alpha_from_log(log_u, a, one_minus_a):
    """f_a(e^{log_u}) given both a and 1 - a (so callers can pass the exact complement)."""
    low = a <= 0.5
    # Direct branch (a <= 1/2): f_a(u).
    a_lo = jnp.where(low, a, 0.0)
    l_lo = jnp.minimum(jnp.where(low, log_u, 0.0), _LOG_CLIP)
    direct = _f_low(l_lo, a_lo)
    # Reflected branch (a > 1/2): f_a(u) = u f_{1-a}(1/u) with 1 - a < 1/2.
    b_hi = jnp.where(low, 0.0, one_minus_a)
    l_hi = jnp.maximum(jnp.where(low, 0.0, log_u), -_LOG_CLIP)
    reflected = jnp.exp(l_hi) * _f_low(-l_hi, b_hi)
    return jnp.where(low, direct, reflected)


def alpha_fn_from_log(log_u: chex.Array, alpha: chex.Numeric) -> chex.Array:
    """Alpha generator f_alpha(u) of Eq. 4.1 evaluated at u = exp(log_u), elementwise.

    ``f_1(u) = u log u - (u - 1)``, ``f_0(u) = -log u + (u - 1)``,
    ``f_a(u) = ((u^a - 1) - a (u - 1)) / (a (a - 1))`` otherwise; one formula for all real alpha
    (see the module docstring), so alpha may be traced. Finite values and gradients for
    |log u| <= 80 at moderate alpha; float32 overflow of the true value gives +inf.

    Args:
        log_u: log of the ratio, any shape.
        alpha: scalar or broadcastable array.
    Returns:
        f_alpha(exp(log_u)), broadcast shape of the arguments.
    """
    log_u = jnp.asarray(log_u)
    alpha = jnp.asarray(alpha, dtype=jnp.result_type(log_u, float))
    return _alpha_from_log(log_u, alpha, 1.0 - alpha)


def alpha_fn(u: chex.Array, alpha: chex.Numeric) -> chex.Array:
    """Alpha generator f_alpha(u) of Eq. 4.1 for u > 0, elementwise (see ``alpha_fn_from_log``)."""
    return alpha_fn_from_log(jnp.log(u), alpha)


def sampled_alpha_divergence(log_ratio: chex.Array, alpha: chex.Numeric) -> chex.Array:
    """Per-sample estimate d_t = f_{1-a}(r_t) = r_t f_a(1/r_t) of D_a(pi_old || pi_new) (Eq. 4.4).

    ``r_t = exp(log_ratio)``, ``log_ratio = logp_new(a_t) - logp_old(a_t)`` with ``a_t ~ pi_old``.
    Since ``D_a(P||Q) = E_P[(q/p) f_a(p/q)]`` with P = pi_old, Q = pi_new, the mean of ``d_t`` is an
    unbiased estimate of ``D_a(pi_old||pi_new)``; each ``d_t >= 0`` (f_{1-a} is convex, f(1) = f'(1) = 0).
    For alpha = 1 this is ``r - 1 - log r``.

    Args:
        log_ratio: any shape, e.g. [B].
        alpha: scalar (traced) or broadcastable.
    Returns:
        d_t, shape of ``log_ratio``.
    """
    log_ratio = jnp.asarray(log_ratio)
    alpha = jnp.asarray(alpha, dtype=jnp.result_type(log_ratio, float))
    return _alpha_from_log(log_ratio, 1.0 - alpha, alpha)


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q) -> chex.Array:
    """KL(p||q) of diagonal Gaussians, summed over the last (action) axis.

    ``sum_i [log s_q - log s_p + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2]``, written with
    expm1 so that it is accurate (and exactly 0) at p = q.
    Shapes: all arguments broadcast to [..., A]; returns [...].
    """
    _check_gaussians(mean_p, log_std_p, mean_q, log_std_q)
    d = jnp.asarray(log_std_p) - jnp.asarray(log_std_q)  # log(s_p / s_q)
    var_ratio_m1 = jnp.expm1(2.0 * d)  # s_p^2 / s_q^2 - 1
    mean_term = jnp.square(jnp.asarray(mean_p) - mean_q) * jnp.exp(-2.0 * jnp.asarray(log_std_q))
    per_dim = 0.5 * (var_ratio_m1 - 2.0 * d + mean_term)
    shape = jnp.broadcast_shapes(*(jnp.shape(v) for v in (mean_p, log_std_p, mean_q, log_std_q)))
    return jnp.sum(jnp.broadcast_to(per_dim, shape), axis=-1)


def gaussian_entropy(log_std: chex.Array) -> chex.Array:
    """Entropy of a diagonal Gaussian, ``sum_i (log_std_i + 0.5 log(2 pi e))``.

    Shapes: [..., A] -> [...].
    """
    log_std = jnp.asarray(log_std)
    if log_std.ndim == 0:
        raise ValueError(f"gaussian_entropy needs an action axis; got log_std shape {log_std.shape}.")
    return jnp.sum(log_std + _HALF_LOG_2PI_E, axis=-1)


def _expm1_over_x(x):
    """expm1(x) / x with value 1 at 0 (series near 0)."""
    small = jnp.abs(x) < 1e-3
    x_big = jnp.where(small, 1.0, x)
    x_small = jnp.where(small, x, 0.0)
    return jnp.where(small, 1.0 + x_small * (0.5 + x_small / 6.0), jnp.expm1(x_big) / x_big)


def _log_var_gap(b, r):
    """[b r - log(1 - b + b e^r)] / (b (1 - b)) for b <= 1/2 and 1 - b + b e^r > 0, no small divisor.

    The numerator is b r minus the Bernoulli(b) cumulant generating function at r. Near
    z = b expm1(r) = 0 it is written as (-r^2 h(r) + b x^2 k(z)) / (1 - b) with x = expm1(r);
    for |z| >= 1/2 (then b is bounded away from 0) the closed form is used.
    """
    x = jnp.expm1(r)
    z = b * x
    small = jnp.abs(z) < 0.5
    x_s = jnp.where(small, x, 0.0)
    series = (-r * r * _h(r) + b * x_s * x_s * _k(b * x_s)) / (1.0 - b)
    b_d = jnp.where(small, 0.5, b)
    closed = (b_d * r - jnp.log1p(b_d * x)) / (b_d * (1.0 - b_d))
    return jnp.where(small, series, closed)


def gaussian_alpha_divergence(mean_p, log_std_p, mean_q, log_std_q, alpha) -> chex.Array:
    """Closed-form D_alpha(p||q) = integral q f_alpha(p/q) of diagonal Gaussians.

    For a not in {0, 1}: ``D_a = (1 - prod_i I_i) / (a (1 - a))`` with
    ``I_i = integral p_i^a q_i^(1-a)``; ``log I_i = a (1 - a) K_i`` where
    ``K_i = -(m_p - m_q)^2 / (2 s_mix^2) + 0.5 [a r - log(1 - a + a e^r)] / (a (1 - a))``,
    ``r = log(s_q^2 / s_p^2)``, ``s_mix^2 = a s_q^2 + (1 - a) s_p^2``. Then
    ``D_a = -K expm1(a (1 - a) K) / (a (1 - a) K)`` with ``K = sum_i K_i``: every factor is finite at
    a = 0 (KL(q||p)) and a = 1 (KL(p||q)), so alpha may be traced and sit anywhere.
    The integral diverges (returns +inf) when ``a / s_p^2 + (1 - a) / s_q^2 <= 0`` in some dimension;
    +inf (with zero gradient) is also returned where ``prod_i I_i > e^80`` (float32 overflow).
    Uses ``D_a(p||q) = D_{1-a}(q||p)`` to keep the effective alpha <= 1/2.

    Shapes: means/log_stds broadcast to [..., A]; alpha a scalar; returns [...].
    """
    _check_gaussians(mean_p, log_std_p, mean_q, log_std_q)
    mean_p, log_std_p, mean_q, log_std_q = (jnp.asarray(v) for v in (mean_p, log_std_p, mean_q, log_std_q))
    shape = jnp.broadcast_shapes(mean_p.shape, log_std_p.shape, mean_q.shape, log_std_q.shape)
    alpha = jnp.asarray(alpha, dtype=jnp.result_type(mean_p, log_std_p, float))
    low = alpha <= 0.5
    b = jnp.where(low, alpha, 1.0 - alpha)
    r = 2.0 * (log_std_q - log_std_p)
    r_b = jnp.where(low, r, -r)
    # s_mix^2 = a s_q^2 + (1 - a) s_p^2 = s_p^2 (1 + a expm1(r)); its sign decides divergence.
    mix_rel = 1.0 + alpha * jnp.expm1(r)
    diverges = mix_rel <= 0.0
    mix_rel_safe = jnp.where(diverges, 1.0, mix_rel)
    r_safe = jnp.where(diverges, 0.0, r_b)
    mean_term = -0.5 * jnp.square(mean_p - mean_q) * jnp.exp(-2.0 * log_std_p) / mix_rel_safe
    k_i = mean_term + 0.5 * _log_var_gap(b, r_safe)
    k_tot = jnp.sum(jnp.broadcast_to(k_i, shape), axis=-1)
    log_integral = alpha * (1.0 - alpha) * k_tot
    # exp(log_integral) beyond ~e^80 overflows (float32) in value or gradient: report +inf with a
    # zero gradient rather than a NaN gradient.
    overflow = log_integral > _LOG_CLIP - 5.0
    k_safe = jnp.where(overflow, 0.0, k_tot)
    div = -k_safe * _expm1_over_x(alpha * (1.0 - alpha) * k_safe)
    any_div = jnp.any(jnp.broadcast_to(diverges, shape), axis=-1) | overflow
    return jnp.where(any_div, jnp.inf, div)


def _check_gaussians(mean_p, log_std_p, mean_q, log_std_q):
    """Trace-time shape check: all four broadcast together and means agree in the last axis."""
    shapes = [jnp.shape(v) for v in (mean_p, log_std_p, mean_q, log_std_q)]
    for s in shapes:
        if len(s) == 0:
            raise ValueError(f"Gaussian parameters need an action axis; got shapes {shapes}.")
    if len({s[-1] for s in shapes}) != 1:
        raise ValueError(
            f"Gaussian parameters disagree in the action dimension (last axis): shapes {shapes}.")
    try:
        jnp.broadcast_shapes(*shapes)
    except ValueError as e:
        raise ValueError(f"Gaussian parameter shapes do not broadcast: {shapes}.") from e
