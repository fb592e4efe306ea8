"""Generalised advantage estimation (Sec. 2.1.3), termination and truncation kept apart.

Shape convention: every array is time-major ``[T, N]`` (T steps of N parallel environments).
``next_values[t]`` is V of the TRUE next state s_{t+1} (the final observation of an episode, never
the state an auto-reset put in its place).
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp


class GAEOutput(NamedTuple):
    advantages: chex.Array  # [T, N]
    returns: chex.Array  # [T, N] = advantages + values (the value-regression target R_t)


def gae_step(carry, xs):
    """One step of the reverse scan: A_t = delta_t + gamma lam (1 - done_t) A_{t+1}.

    carry: (A_{t+1} [N], gamma * lam); xs: (delta_t [N], done_t [N]) -> (carry, A_t [N])."""
    gamma_lam = carry[1]
    delta, done = xs
    adv = delta + gamma_lam * (1.0 - done) * carry[0]
    return (adv, gamma_lam), adv


def gae_inputs(rewards, values, next_values, terminations, truncations, gamma, lam, timeout=0.0):
    """The reverse scan's initial carry and inputs: ((0 [N], gamma lam), (delta [T, N], done [T, N]))
    with ``delta_t = r_t + gamma (1 - term_t) V(s_{t+1}) - V(s_t)`` and ``done_t = term_t or trunc_t``;
    shapes and dtypes as `generalized_advantage_estimation`. With ``timeout`` 1 a truncation counts as
    a termination in delta too (``term_t := term_t or trunc_t``)."""
    chex.assert_rank(rewards, 2)
    chex.assert_equal_shape([rewards, values, next_values, terminations, truncations])
    dtype = jnp.result_type(rewards, values, next_values, float)
    term, trunc = jnp.asarray(terminations).astype(dtype), jnp.asarray(truncations).astype(dtype)
    done = jnp.maximum(term, trunc)
    term = jnp.maximum(term, jnp.asarray(timeout, dtype) * trunc)  # timeout 1: a time limit ends the return
    gamma = jnp.asarray(gamma, dtype)
    deltas = rewards + gamma * (1.0 - term) * next_values - values
    init = (jnp.zeros(rewards.shape[1:], dtype), gamma * jnp.asarray(lam, dtype))
    return init, (deltas.astype(dtype), done)


def generalized_advantage_estimation(rewards, values, next_values, terminations, truncations,
                                     gamma, lam, timeout=0.0) -> chex.Array:
    """GAE advantages, [T, N] -> [T, N].

    ``delta_t = r_t + gamma (1 - term_t) V(s_{t+1}) - V(s_t)`` and
    ``A_t = delta_t + gamma lam (1 - done_t) A_{t+1}`` with ``done_t = term_t or trunc_t``: a
    termination bootstraps 0, a time-limit truncation bootstraps ``next_values[t]`` (V of the true
    final state), and in both cases nothing is carried over from the next episode. ``A`` after the
    last step is 0 (the last step bootstraps through ``next_values[T-1]`` in delta).
    ``timeout`` 1 (traced 0/1, `Hyperparams.timeout`) bootstraps 0 at a truncation too, as OpenAI
    baselines' ppo1 and trpo_mpi did with gym's time limit.

    Args:
        rewards, values, next_values: float [T, N].
        terminations, truncations: bool or {0, 1} float [T, N].
        gamma, lam: scalars (may be traced).
        timeout: 0 (bootstrap V at a time limit) or 1 (a time limit is terminal); may be traced.
    Returns:
        advantages [T, N] (float dtype of ``rewards``): a reverse `lax.scan` of `gae_step` over
        `gae_inputs`.
    """
    init, xs = gae_inputs(rewards, values, next_values, terminations, truncations, gamma, lam, timeout)
    _, adv = jax.lax.scan(gae_step, init, xs, reverse=True)
    return adv


def gae_advantages_and_returns(rewards, values, next_values, terminations, truncations,
                               gamma, lam, timeout=0.0) -> GAEOutput:
    """``generalized_advantage_estimation`` plus the returns ``R_t = A_t + V(s_t)`` (Eq. 3.8 target)."""
    adv = generalized_advantage_estimation(rewards, values, next_values, terminations, truncations,
                                           gamma, lam, timeout)
    return GAEOutput(advantages=adv, returns=adv + values)
