"""Divergence-constrained trust-region step (Sec. 2.3.3, 4.2.2).

Maximise the linearised surrogate ``g . d`` subject to ``0.5 d^T H d <= delta`` where H is the
Hessian at theta_old of ``mean_t D(pi_old || pi_theta)`` (the Fisher matrix for any f with
f''(1) = 1, Appendix B). Everything works on parameter pytrees, uses fixed iteration counts and
no Python branching on traced values, so it runs under ``jax.jit`` and ``jax.vmap`` (e.g. over seeds
and hyperparameters). H is never formed: only Hessian-vector products by forward-over-reverse AD.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax.tree_utils as otu

PyTree = chex.ArrayTree


class CGState(NamedTuple):
    x: PyTree
    r: PyTree  # residual b - A x
    p: PyTree  # search direction
    rs: chex.Array  # r . r


class LineSearchInfo(NamedTuple):
    accepted: chex.Array  # bool: some step fraction passed both tests
    step_fraction: chex.Array  # 0.5^j of the accepted candidate, 0 when rejected
    improvement: chex.Array  # surrogate(new) - surrogate(old), 0 when rejected
    divergence: chex.Array  # divergence_fn(new), 0 when rejected


class TrustRegionInfo(NamedTuple):
    accepted: chex.Array
    step_fraction: chex.Array
    improvement: chex.Array
    divergence: chex.Array
    grad_norm: chex.Array  # ||g||
    shs: chex.Array  # s^T (H + damping I) s
    expected_improvement: chex.Array  # g . d of the full step (linear model)
    cg_residual: chex.Array  # ||(H + damping I) s - g||


def _safe_div(num, den):
    """num / den, and 0 where den == 0 (no NaN in value or gradient)."""
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _cg_body(matvec, _, state: CGState) -> CGState:
    ap = matvec(state.p)
    step = _safe_div(state.rs, otu.tree_vdot(state.p, ap))
    x = otu.tree_add_scale(state.x, step, state.p)
    r = otu.tree_add_scale(state.r, -step, ap)
    rs_new = otu.tree_vdot(r, r)
    p = otu.tree_add_scale(r, _safe_div(rs_new, state.rs), state.p)
    return CGState(x=x, r=r, p=p, rs=rs_new)


def conjugate_gradient(matvec: Callable[[PyTree], PyTree], b: PyTree, iters: int) -> PyTree:
    """Solve ``A x = b`` for symmetric positive-definite A given as ``matvec``, from x0 = 0.

    Exactly ``iters`` (a Python int) iterations in a ``lax.fori_loop``; once the residual is 0 the
    step sizes are defined as 0, so further iterations leave x unchanged instead of producing NaN.
    b and x are pytrees of the same structure.
    """
    b = jax.tree_util.tree_map(jnp.asarray, b)
    out = jax.eval_shape(matvec, b)  # trace-time only
    if (jax.tree_util.tree_structure(out) != jax.tree_util.tree_structure(b)
        or any(o.shape != x.shape
               for o, x in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(b)))):
        raise ValueError("conjugate_gradient: matvec must map b to a pytree of b's structure and shapes; "
                         f"b has shapes {jax.tree_util.tree_map(jnp.shape, b)}, "
                         f"matvec(b) has {jax.tree_util.tree_map(lambda o: o.shape, out)}.")
    init = CGState(x=otu.tree_zeros_like(b), r=b, p=b, rs=otu.tree_vdot(b, b))
    body = lambda i, s: _cg_body(matvec, i, s)  # noqa: E731
    return jax.lax.fori_loop(0, iters, body, init).x


def hessian_vector_product(fn: Callable[[PyTree], chex.Array], params: PyTree,
                           damping: chex.Numeric = 0.0) -> Callable[[PyTree], PyTree]:
    """``v -> (Hess fn)(params) v + damping v`` by forward-over-reverse AD (jvp of grad).

    ``fn`` maps params to a scalar. The linearisation of grad is built once (``jax.linearize``) so
    repeated products inside CG reuse it.
    """
    _, hvp = jax.linearize(jax.grad(fn), params)

    def matvec(v):
        return otu.tree_add_scale(hvp(v), damping, v)

    return matvec


def trust_region_step(g: PyTree, s: PyTree, Hs: PyTree, delta: chex.Numeric) -> PyTree:
    """Full step ``d = sqrt(2 delta / (s^T H s)) s``, so that 0.5 d^T H d = delta.

    Returns a zero step where ``s^T H s`` is not positive and finite (no curvature information) or
    where ``g . s <= 0`` (s is no ascent direction of the linearised surrogate), instead of NaN/inf.
    Args:
        g: surrogate gradient; s: CG solution of (H + damping) s = g; Hs: H s (callers pass the damped
            product, as baselines' trpo_mpi does); delta: trust-region size (traced scalar).
    """
    chex.assert_trees_all_equal_shapes(g, s, Hs, custom_message="trust_region_step: g, s, Hs differ")
    shs = otu.tree_vdot(s, Hs)
    ok = (shs > 1e-30) & jnp.isfinite(shs) & (otu.tree_vdot(g, s) > 0)
    scale = jnp.where(ok, jnp.sqrt(2.0 * delta / jnp.where(ok, shs, 1.0)), 0.0)
    return otu.tree_scale(scale, s)


def backtracking_line_search(surrogate_fn: Callable[[PyTree], chex.Array],
                             divergence_fn: Callable[[PyTree], chex.Array],
                             params_old: PyTree, full_step: PyTree, delta: chex.Numeric,
                             num_steps: int = 10, max_divergence_factor: float = 1.5):
    """Backtracking on ``params_old + 0.5^j d``, j = 0..num_steps-1, all candidates scored at once.

    The candidates are evaluated with ``jax.vmap`` over j (no sequential while loop), then the first
    j with ``surrogate(new) - surrogate(old) > 0`` and ``divergence(new) <= max_divergence_factor *
    delta`` (both finite) is selected; if none qualifies params_old is kept.
    Returns ``(params, LineSearchInfo)``.
    """
    chex.assert_trees_all_equal_shapes(params_old, full_step,
                                       custom_message="backtracking_line_search: params vs full_step")
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(full_step), float)
    fractions = 0.5 ** jnp.arange(num_steps, dtype=dtype)

    def candidate(frac):
        return otu.tree_add_scale(params_old, frac, full_step)

    def score(frac):
        p = candidate(frac)
        return surrogate_fn(p), divergence_fn(p)

    surr, div = jax.vmap(score)(fractions)
    improvement = surr - surrogate_fn(params_old)
    ok = (improvement > 0) & (div <= max_divergence_factor * delta) & jnp.isfinite(surr) & jnp.isfinite(div)
    accepted = jnp.any(ok)
    j = jnp.argmax(ok)
    frac = jnp.where(accepted, fractions[j], 0.0)
    new = jax.tree_util.tree_map(lambda o, c: jnp.where(accepted, c, o), params_old, candidate(fractions[j]))
    info = LineSearchInfo(accepted=accepted, step_fraction=frac,
                          improvement=jnp.where(accepted, improvement[j], 0.0),
                          divergence=jnp.where(accepted, div[j], 0.0))
    return new, info


def trust_region_update(surrogate_fn: Callable[[PyTree], chex.Array],
                        divergence_fn: Callable[[PyTree], chex.Array],
                        params: PyTree, delta: chex.Numeric, damping: chex.Numeric = 0.1,
                        cg_iters: int = 10, ls_steps: int = 10, max_divergence_factor: float = 1.5):
    """One TRPO / f-TRPO policy update (Sec. 2.3.3, 4.2.2).

    g = grad surrogate at params; H = Hessian of ``divergence_fn`` (mean D(pi_old || pi_theta), which
    is 0 with zero gradient at params) via HVPs; ``s = CG((H + damping I), g, cg_iters)``;
    ``d = sqrt(2 delta / s^T (H + damping I) s) s``; backtracking line search. Returns
    ``(new_params, TrustRegionInfo)``.
    """
    g = jax.grad(surrogate_fn)(params)
    matvec = hessian_vector_product(divergence_fn, params, damping)
    s = conjugate_gradient(matvec, g, cg_iters)
    hs = matvec(s)
    d = trust_region_step(g, s, hs, delta)
    new, ls = backtracking_line_search(surrogate_fn, divergence_fn, params, d, delta, ls_steps,
                                       max_divergence_factor)
    info = TrustRegionInfo(accepted=ls.accepted, step_fraction=ls.step_fraction,
                           improvement=ls.improvement, divergence=ls.divergence,
                           grad_norm=otu.tree_norm(g), shs=otu.tree_vdot(s, hs),
                           expected_improvement=otu.tree_vdot(g, d),
                           cg_residual=otu.tree_norm(otu.tree_sub(hs, g)))
    return new, info
