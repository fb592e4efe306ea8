"""mmpo_jax.small_linalg: the unrolled Cholesky factor / solves against jax.scipy.linalg, and the
scoped routing that `envs.make(..., cholesky="unrolled")` uses for MJX."""

import collections
import warnings

import chex
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import pytest

from mmpo_jax import envs, small_linalg


def _spd(rng, batch, n):
    a = rng.normal(size=(*batch, n, n)).astype(np.float32)
    return a @ np.swapaxes(a, -1, -2) + n * np.eye(n, dtype=np.float32)


@pytest.mark.parametrize("n", [1, 2, 3, 6, 9])
def test_factor_and_solve_match_jax(n):
    rng = np.random.default_rng(n)
    a = _spd(rng, (4,), n)
    for lower in (False, True):
        c, low = small_linalg.cho_factor(a, lower=lower)
        ref, _ = jsl.cho_factor(a, lower=lower)
        assert low is lower
        tri = jnp.tril if lower else jnp.triu
        np.testing.assert_allclose(tri(c), tri(ref), rtol=1e-5, atol=1e-5)
        other = jnp.triu(c, 1) if lower else jnp.tril(c, -1)
        assert float(jnp.max(jnp.abs(other))) == 0.0  # zeros in the other triangle, as jax's
        b_vec = rng.normal(size=(4, n)).astype(np.float32)
        b_mat = rng.normal(size=(4, n, 3)).astype(np.float32)
        np.testing.assert_allclose(small_linalg.cho_solve((c, lower), b_mat), np.linalg.solve(a, b_mat),
                                   rtol=1e-4, atol=1e-5)
        x = jax.vmap(lambda ci, bi: small_linalg.cho_solve((ci, lower), bi))(c, b_vec)
        np.testing.assert_allclose(x, np.linalg.solve(a, b_vec[..., None])[..., 0], rtol=1e-4, atol=1e-5)


def test_cholesky_lower_is_a_factor():
    a = _spd(np.random.default_rng(0), (), 5)
    low = small_linalg.cholesky_lower(jnp.asarray(a))
    chex.assert_shape(low, (5, 5))
    np.testing.assert_allclose(low @ low.T, a, rtol=1e-5, atol=1e-5)
    assert float(jnp.max(jnp.abs(jnp.triu(low, 1)))) == 0.0 and bool(jnp.all(jnp.diag(low) > 0))


def test_large_matrices_fall_back_to_jax():
    n = small_linalg.MAX_UNROLLED + 1
    a = _spd(np.random.default_rng(1), (), n)
    c, _ = small_linalg.cho_factor(a)
    ref, _ = jsl.cho_factor(a)
    np.testing.assert_array_equal(c, ref)  # jax's own result, bit for bit
    jaxpr = jax.make_jaxpr(lambda m: small_linalg.cho_factor(m)[0])(a)
    assert "cholesky" in str(jaxpr)


def test_context_routes_jax_scipy_only_inside_and_restores():
    original = jsl.cho_factor, jsl.cho_solve
    a = _spd(np.random.default_rng(2), (), 3)
    with small_linalg.unrolled_cholesky():
        with small_linalg.unrolled_cholesky():  # re-entrant
            assert jsl.cho_factor is small_linalg.cho_factor
        assert jsl.cho_solve is small_linalg.cho_solve
        inside = str(jax.make_jaxpr(lambda m: jsl.cho_solve(jsl.cho_factor(m), jnp.ones(3)))(a))
    assert (jsl.cho_factor, jsl.cho_solve) == original
    outside = str(jax.make_jaxpr(lambda m: jsl.cho_solve(jsl.cho_factor(m), jnp.ones(3)))(a))
    assert "cholesky" not in inside and "triangular_solve" not in inside
    assert "cholesky" in outside and "triangular_solve" in outside


def _primitives(jaxpr) -> collections.Counter:
    count = collections.Counter()

    def walk(j):
        for e in j.eqns:
            count[e.primitive.name] += 1
            for p in e.params.values():
                for q in p if isinstance(p, (list, tuple)) else [p]:
                    if hasattr(q, "jaxpr"):
                        walk(q.jaxpr if hasattr(q.jaxpr, "eqns") else q.jaxpr.jaxpr)

    walk(jaxpr.jaxpr)
    return count


@pytest.mark.slow
@pytest.mark.xdist_group("mjx-inverted_pendulum")
def test_unrolled_env_keeps_the_task_and_drops_the_library_calls(mjx):
    """InvertedPendulum, 200 random actions from the same keys (20-step episodes, as in
    tests/test_envs.py, whose compiled unrolled rollout this shares): the unrolled factorisation gives
    the same trajectory within 1e-4 (same rewards, terminations and resets), and its step holds no
    cholesky / triangular_solve primitive (the jax one holds 7 / 14: step, auto-reset, solver)."""
    ref_env = mjx.env("inverted_pendulum", episode_length=20, cholesky="jax")
    env = mjx.env("inverted_pendulum", episode_length=20)
    assert env.cholesky == "unrolled"
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    prims = {e.cholesky: _primitives(jax.make_jaxpr(e.step)(state, jnp.zeros(1))) for e in (ref_env, env)}
    assert prims["jax"]["cholesky"] > 0 and prims["jax"]["triangular_solve"] > 0
    assert prims["unrolled"]["cholesky"] == 0 and prims["unrolled"]["triangular_solve"] == 0

    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (200, 4, 1), minval=-1.0, maxval=1.0)
    r = mjx.rollout("inverted_pendulum", keys, actions, episode_length=20)
    ref = mjx.rollout("inverted_pendulum", keys, actions, episode_length=20, cholesky="jax")
    np.testing.assert_allclose(r.q, ref.q, atol=1e-4)
    np.testing.assert_allclose(r.reward, ref.reward, atol=1e-4)
    np.testing.assert_array_equal(r.terminated, ref.terminated)
    assert r.terminated.any()  # falls and resets are covered


def test_make_rejects_an_unknown_cholesky():
    with pytest.raises(ValueError, match=r"cholesky='lapack'.*\('jax', 'unrolled'\)"):
        envs.make("point_mass", cholesky="lapack")


@pytest.mark.slow
def test_the_default_cholesky_is_per_task_and_the_argument_overrides_it(monkeypatch):
    monkeypatch.setenv("MMPO_JAX_CHOLESKY", "jax")  # no longer read: the choice is make's argument alone
    assert set(envs.DEFAULT_CHOLESKY) == set(envs.NAMES) | set(envs.TOY_NAMES)
    assert envs.resolve_cholesky("hopper") == "unrolled" and envs.resolve_cholesky("halfcheetah") == "unrolled"
    assert envs.resolve_cholesky("halfcheetah", "jax") == "jax"  # the argument wins
    assert envs.resolve_cholesky("point_mass") == "jax"  # no MJX
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert envs.make("inverted_pendulum").cholesky == "unrolled"
        assert envs.make("inverted_pendulum", cholesky="jax").cholesky == "jax"
