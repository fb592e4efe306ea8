"""Cholesky factorisation and solves of tiny dense matrices as plain per-entry arithmetic.

Why: MJX factors the joint-space inertia M (nv x nv, nv = 2..9 for the thesis' tasks) with
`jax.scipy.linalg.cho_factor` / `cho_solve` in every step and every reset (7 factorisations and
14 triangular solves per `Env.step`, the auto-reset's forward pass and the Newton solver's Hessian
included). On a GPU each of those is a cuSOLVER / cuBLAS batched call, with helpers (potrf, trsm,
pointer-array setup, small copies), each a separate launch: a large share of a training call's kernel
time (`benchmarks/nvidia-h100-2026-12-16-profile/`). Written out entry by entry (the textbook column algorithm, n^3/6 multiply-adds for
n <= MAX_UNROLLED) the same factor and solves are elementwise arithmetic on the vmapped batch, which
XLA fuses into few kernels.

`unrolled_cholesky()` is a context manager that routes `jax.scipy.linalg.cho_factor` / `cho_solve`
to these functions while JAX traces inside it (`envs.make(..., cholesky="unrolled")` traces MJX's
step and reset there); outside it nothing changes. Same mathematics; rounding differs from LAPACK /
cuSOLVER in the last bits (`tests/test_small_linalg.py`, `tests/test_envs.py`).
"""

from __future__ import annotations

import contextlib
import threading

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

MAX_UNROLLED = 16
"""Largest n written out entry by entry; larger matrices go to jax's own cho_factor / cho_solve."""

_JAX_CHO_FACTOR, _JAX_CHO_SOLVE = jsl.cho_factor, jsl.cho_solve
_lock = threading.Lock()
_depth = 0


def cholesky_lower(a: jax.Array) -> jax.Array:
    """L with a = L L^T for symmetric positive-definite a [..., n, n] (its lower triangle is read);
    zeros above the diagonal. Column by column: L_jj = sqrt(a_jj - sum_k<j L_jk^2),
    L_ij = (a_ij - sum_k<j L_ik L_jk) / L_jj for i > j."""
    n = a.shape[-1]
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        diag = jnp.sqrt(a[..., j, j] - sum(low[j][k] * low[j][k] for k in range(j)))
        low[j][j] = diag
        for i in range(j + 1, n):
            low[i][j] = (a[..., i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / diag
    zero = jnp.zeros_like(a[..., 0, 0])
    return jnp.stack([jnp.stack([low[i][j] if j <= i else zero for j in range(n)], -1) for i in range(n)], -2)


def _rows(b: jax.Array, vector: bool) -> list[jax.Array]:
    """b [..., n] (vector) or [..., n, m] -> its n rows, each [...] or [..., m]."""
    n = b.shape[-1] if vector else b.shape[-2]
    return [b[..., i] if vector else b[..., i, :] for i in range(n)]


def cho_solve_lower(low: jax.Array, b: jax.Array) -> jax.Array:
    """x with L L^T x = b: forward substitution L y = b, then back substitution L^T x = y.
    low [..., n, n] lower triangular; b [..., n] or [..., n, m]."""
    n = low.shape[-1]
    vector = b.ndim == low.ndim - 1
    entry = (lambda i, k: low[..., i, k]) if vector else (lambda i, k: low[..., i, k][..., None])
    rows = _rows(b, vector)
    y = [None] * n
    for i in range(n):
        y[i] = (rows[i] - sum(entry(i, k) * y[k] for k in range(i))) / entry(i, i)
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(entry(k, i) * x[k] for k in range(i + 1, n))) / entry(i, i)
    return jnp.stack(x, -1 if vector else -2)


def _unrolled(x: jax.Array) -> bool:
    """Whether this module factors / solves with x [..., n, n]: floating point, n <= MAX_UNROLLED."""
    return x.shape[-1] <= MAX_UNROLLED and jnp.issubdtype(x.dtype, jnp.floating)


def cho_factor(a, lower: bool = False, overwrite_a: bool = False, check_finite: bool = True):
    """`jax.scipy.linalg.cho_factor`'s contract: (c, lower), c the lower factor L or the upper L^T
    (zeros in the other triangle)."""
    a = jnp.asarray(a)
    if not _unrolled(a):
        return _JAX_CHO_FACTOR(a, lower=lower, overwrite_a=overwrite_a, check_finite=check_finite)
    low = cholesky_lower(a)
    return (low if lower else jnp.swapaxes(low, -1, -2)), lower


def cho_solve(c_and_lower, b, overwrite_b: bool = False, check_finite: bool = True):
    """`jax.scipy.linalg.cho_solve`'s contract: x with a x = b for (c, lower) from `cho_factor`."""
    c, lower = c_and_lower
    c, b = jnp.asarray(c), jnp.asarray(b)
    if not _unrolled(c):
        return _JAX_CHO_SOLVE(c_and_lower, b, overwrite_b=overwrite_b, check_finite=check_finite)
    return cho_solve_lower(c if lower else jnp.swapaxes(c, -1, -2), b)


@contextlib.contextmanager
def unrolled_cholesky():
    """While inside (re-entrant, thread-counted), `jax.scipy.linalg.cho_factor` / `cho_solve` are
    this module's. Only code traced inside is affected: a compiled program keeps what it traced."""
    global _depth
    with _lock:
        if _depth == 0:
            jsl.cho_factor, jsl.cho_solve = cho_factor, cho_solve
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                jsl.cho_factor, jsl.cho_solve = _JAX_CHO_FACTOR, _JAX_CHO_SOLVE
