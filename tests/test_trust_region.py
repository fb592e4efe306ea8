"""Tests for mmpo_jax.trust_region: CG, Hessian-vector products, step size, batched line search, full update."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from mmpo_jax import divergences as dv
from mmpo_jax import trust_region


def random_spd(key, n, cond=10.0):
    q, _ = jnp.linalg.qr(jax.random.normal(key, (n, n)))
    eig = jnp.geomspace(1.0, cond, n)
    return (q * eig) @ q.T


# ---------------------------------------------------------------- conjugate gradient

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cg_matches_solve(seed):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    a = random_spd(k1, 8)
    b = jax.random.normal(k2, (8,))
    x = jax.jit(lambda a, b: trust_region.conjugate_gradient(lambda v: a @ v, b, 12))(a, b)
    np.testing.assert_allclose(x, jnp.linalg.solve(a, b), rtol=1e-3, atol=1e-4)


def test_cg_few_iterations_reduce_residual_monotonically_enough():
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    a = random_spd(k1, 20, cond=10.0)
    b = jax.random.normal(k2, (20,))
    res = [float(jnp.linalg.norm(a @ trust_region.conjugate_gradient(lambda v: a @ v, b, k) - b))
           for k in (0, 2, 5, 20)]
    assert res[0] == pytest.approx(float(jnp.linalg.norm(b)))
    assert res[1] < res[0] and res[2] < res[1] and res[3] < 1e-3 * res[0]


def test_cg_pytree_matches_flat_solve():
    key = jax.random.PRNGKey(4)
    k1, k2 = jax.random.split(key)
    b = {"w": jax.random.normal(k1, (3, 2)), "b": jax.random.normal(k2, (2,))}
    flat_b, unravel = ravel_pytree(b)
    a = random_spd(jax.random.PRNGKey(5), flat_b.size)
    matvec = lambda v: unravel(a @ ravel_pytree(v)[0])  # noqa: E731
    x = trust_region.conjugate_gradient(matvec, b, 12)
    chex.assert_trees_all_equal_shapes(x, b)
    np.testing.assert_allclose(ravel_pytree(x)[0], jnp.linalg.solve(a, flat_b), rtol=1e-3, atol=1e-4)


def test_cg_zero_residual_is_not_nan():
    a = random_spd(jax.random.PRNGKey(6), 4)
    x0 = trust_region.conjugate_gradient(lambda v: a @ v, jnp.zeros(4), 10)
    np.testing.assert_array_equal(x0, 0.0)
    # identity: exact after one step, then the residual is exactly 0 for the remaining 49
    b = jnp.array([1.0, -2.0, 3.0])
    x = trust_region.conjugate_gradient(lambda v: v, b, 50)
    np.testing.assert_allclose(x, b, rtol=1e-6)
    g = jax.grad(lambda b: jnp.sum(trust_region.conjugate_gradient(lambda v: 2.0 * v, b, 20)))(b)
    assert np.all(np.isfinite(g))


def test_cg_vmap_over_problems():
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    mats = jax.jit(jax.vmap(lambda k: random_spd(k, 6)))(keys)
    bs = jax.random.normal(jax.random.PRNGKey(8), (4, 6))
    xs = jax.jit(jax.vmap(lambda a, b: trust_region.conjugate_gradient(lambda v: a @ v, b, 10)))(mats, bs)
    np.testing.assert_allclose(xs, jnp.linalg.solve(mats, bs[..., None])[..., 0], rtol=1e-3, atol=1e-4)


def test_cg_bad_matvec_shape_raises():
    with pytest.raises(ValueError, match=r"\(2,\).*\(3,\)"):
        trust_region.conjugate_gradient(lambda v: jnp.zeros(3), jnp.zeros(2), 3)


# ---------------------------------------------------------------- Hessian-vector products

def init_mlp(key, obs=3, hidden=8, act=2):
    k1, k2 = jax.random.split(key)
    return {"w1": 0.5 * jax.random.normal(k1, (obs, hidden)), "b1": jnp.zeros(hidden),
            "w2": 0.5 * jax.random.normal(k2, (hidden, act)), "b2": jnp.zeros(act),
            "log_std": jnp.zeros(act)}


def policy(params, obs):
    h = jnp.tanh(obs @ params["w1"] + params["b1"])
    return h @ params["w2"] + params["b2"], params["log_std"]


OBS = jax.random.normal(jax.random.PRNGKey(10), (16, 3))


def mean_kl_from(old_params):
    mean_old, ls_old = policy(old_params, OBS)

    def fn(params):
        mean, ls = policy(params, OBS)
        return jnp.mean(dv.gaussian_kl(mean_old, ls_old, mean, ls))
    return fn


def test_hvp_matches_dense_hessian_on_tiny_policy():
    p_old = init_mlp(jax.random.PRNGKey(11))
    # evaluate away from the old params so the Hessian is not only the Fisher
    p = jax.tree_util.tree_map(lambda x: x + 0.1, p_old)
    fn = mean_kl_from(p_old)
    flat_p, unravel = ravel_pytree(p)
    dense = jax.jit(jax.hessian(lambda f: fn(unravel(f))))(flat_p)
    v = unravel(jax.random.normal(jax.random.PRNGKey(12), flat_p.shape))
    hvp = jax.jit(lambda p, v, damping: trust_region.hessian_vector_product(fn, p, damping)(v))
    for damping in (0.0, 0.1):
        hv = hvp(p, v, damping)
        chex.assert_trees_all_equal_shapes(hv, v)
        flat_v = ravel_pytree(v)[0]
        np.testing.assert_allclose(ravel_pytree(hv)[0], dense @ flat_v + damping * flat_v,
                                   rtol=1e-4, atol=1e-5)


def test_hvp_of_quadratic():
    a = random_spd(jax.random.PRNGKey(13), 5)
    hv = trust_region.hessian_vector_product(lambda x: 0.5 * x @ a @ x, jnp.ones(5), 0.5)(jnp.arange(5.0))
    np.testing.assert_allclose(hv, a @ jnp.arange(5.0) + 0.5 * jnp.arange(5.0), rtol=1e-5)


# ---------------------------------------------------------------- step size

def test_trust_region_step_hand_value_and_guards():
    g = {"a": jnp.array([1.0, 0.0])}
    s = {"a": jnp.array([2.0, 0.0])}
    hs = {"a": jnp.array([1.0, 0.0])}  # s^T H s = 2
    d = trust_region.trust_region_step(g, s, hs, 0.01)
    np.testing.assert_allclose(d["a"], np.sqrt(2 * 0.01 / 2.0) * np.array([2.0, 0.0]), rtol=1e-6)
    # 0.5 d^T H d = delta
    np.testing.assert_allclose(0.5 * jnp.vdot(d["a"], np.sqrt(2 * 0.01 / 2.0) * hs["a"]), 0.01, rtol=1e-5)
    for bad_hs in (jnp.zeros(2), jnp.array([-1.0, 0.0]), jnp.array([1e-38, 0.0])):
        d = trust_region.trust_region_step(g, s, {"a": bad_hs}, 0.01)
        np.testing.assert_array_equal(d["a"], 0.0)
    d = trust_region.trust_region_step({"a": -g["a"]}, s, hs, 0.01)  # s not an ascent direction
    np.testing.assert_array_equal(d["a"], 0.0)
    d = trust_region.trust_region_step({"a": jnp.zeros(2)}, {"a": jnp.zeros(2)}, {"a": jnp.zeros(2)}, 0.01)
    np.testing.assert_array_equal(d["a"], 0.0)


def test_trust_region_step_shape_mismatch_raises():
    with pytest.raises(AssertionError, match=r"\(2,\) != \(3,\)"):
        trust_region.trust_region_step({"a": jnp.zeros(2)}, {"a": jnp.zeros(3)}, {"a": jnp.zeros(2)}, 0.1)


# ---------------------------------------------------------------- line search

def ls_problem(p0, d, delta, k):
    """Concave surrogate g.(p-p0) - k|p-p0|^2 with g = d, divergence 0.5|p-p0|^2."""
    def surrogate(p):
        x = p - p0
        return jnp.vdot(d, x) - k * jnp.vdot(x, x)

    def divergence(p):
        x = p - p0
        return 0.5 * jnp.vdot(x, x)
    return surrogate, divergence


def expected_fraction(d, delta, k, n=10, factor=1.5):
    d = np.asarray(d, np.float64)
    for j in range(n):
        f = 0.5 ** j
        imp = f * d @ d - k * f * f * d @ d
        div = 0.5 * f * f * d @ d
        if imp > 0 and div <= factor * delta:
            return f
    return 0.0


def test_line_search_selects_first_acceptable_under_vmap():
    rng = np.random.default_rng(0)
    b = 16
    p0 = jnp.asarray(rng.normal(size=(b, 3)), jnp.float32)
    d = jnp.asarray(rng.normal(size=(b, 3)) * rng.uniform(0.1, 3.0, size=(b, 1)), jnp.float32)
    delta = jnp.asarray(rng.uniform(0.005, 0.5, size=b), jnp.float32)
    k = jnp.asarray(rng.uniform(0.1, 20.0, size=b), jnp.float32)
    k = k.at[0].set(1e6)  # improvement only for tiny steps: all 10 rejected
    d = d.at[1:4].multiply(0.05)  # small, gently curved problems: the full step is accepted
    k = k.at[1:4].set(0.5)

    def one(p0, d, delta, k):
        s, dv_ = ls_problem(p0, d, delta, k)
        return trust_region.backtracking_line_search(s, dv_, p0, d, delta)

    new, info = jax.jit(jax.vmap(one))(p0, d, delta, k)
    exp = np.array([expected_fraction(d[i], float(delta[i]), float(k[i])) for i in range(b)])
    assert exp[0] == 0.0 and np.sum(exp == 1.0) > 0 and np.sum((exp > 0) & (exp < 1)) > 0
    np.testing.assert_allclose(info.step_fraction, exp, rtol=1e-6)
    np.testing.assert_array_equal(info.accepted, exp > 0)
    np.testing.assert_allclose(new, p0 + exp[:, None] * d, rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(info.divergence) <= 1.5 * np.asarray(delta) + 1e-7)
    assert np.all(np.asarray(info.improvement)[exp > 0] > 0)
    assert float(info.improvement[0]) == 0.0 and float(info.divergence[0]) == 0.0
    np.testing.assert_array_equal(new[0], p0[0])


def test_line_search_rejects_nan_candidates():
    p0 = jnp.zeros(2)
    d = jnp.ones(2)
    surrogate = lambda p: jnp.where(jnp.sum(p) > 1.0, jnp.nan, jnp.sum(p))  # noqa: E731
    divergence = lambda p: 0.0 * jnp.sum(p)  # noqa: E731
    new, info = trust_region.backtracking_line_search(surrogate, divergence, p0, d, 1.0)
    assert float(info.step_fraction) == 0.5  # j=0 gives NaN, j=1 (sum = 1) is fine
    np.testing.assert_allclose(new, 0.5 * d)


# ---------------------------------------------------------------- full update

def test_trust_region_update_quadratic_matches_analytic():
    f = random_spd(jax.random.PRNGKey(20), 4)
    g = jnp.array([1.0, -0.5, 0.2, 0.3])
    surrogate = lambda p: jnp.vdot(g, p)  # noqa: E731
    divergence = lambda p: 0.5 * p @ f @ p  # noqa: E731
    delta, damping = 0.01, 0.1
    new, info = jax.jit(lambda p, dl: trust_region.trust_region_update(surrogate, divergence, p, dl, damping=damping,
                                                               cg_iters=10))(jnp.zeros(4), delta)
    fd = np.asarray(f, np.float64) + damping * np.eye(4)
    s = np.linalg.solve(fd, np.asarray(g, np.float64))
    d = np.sqrt(2 * delta / (s @ fd @ s)) * s
    np.testing.assert_allclose(new, d, rtol=1e-3, atol=1e-6)
    assert bool(info.accepted) and float(info.step_fraction) == 1.0
    assert float(info.divergence) <= delta * (1 + 1e-4)  # damping only shrinks the step
    np.testing.assert_allclose(info.expected_improvement, g @ d, rtol=1e-3)


def tiny_policy_problem(key):
    k1, k2, k3 = jax.random.split(key, 3)
    p_old = init_mlp(k1)
    mean_old, ls_old = policy(p_old, OBS)
    actions = mean_old + jnp.exp(ls_old) * jax.random.normal(k2, mean_old.shape)
    adv = jax.random.normal(k3, (OBS.shape[0],))

    def logp(params):
        mean, ls = policy(params, OBS)
        return jnp.sum(-0.5 * ((actions - mean) / jnp.exp(ls)) ** 2 - ls, axis=-1)

    logp_old = jax.lax.stop_gradient(logp(p_old))
    surrogate = lambda p: jnp.mean(jnp.exp(logp(p) - logp_old) * adv)  # noqa: E731
    return p_old, surrogate, mean_kl_from(p_old)


@functools.lru_cache(maxsize=None)
def shared_problem():
    """(p_old, surrogate, mean KL, jitted KL-constrained update): built on first use, not at import
    (collection stays quick on every worker)."""
    p_old, surrogate, mean_kl = tiny_policy_problem(jax.random.PRNGKey(21))
    update = jax.jit(lambda p, dl: trust_region.trust_region_update(surrogate, mean_kl, p, dl))
    return p_old, surrogate, mean_kl, update


def test_trust_region_update_on_tiny_policy_respects_bound():
    p_old, surrogate, divergence, kl_update = shared_problem()
    for delta in (0.01, 0.05):
        new, info = kl_update(p_old, delta)
        assert bool(info.accepted)
        assert 0.0 < float(divergence(new)) <= 1.5 * delta
        np.testing.assert_allclose(info.divergence, divergence(new), rtol=1e-5)
        np.testing.assert_allclose(info.improvement, surrogate(new) - surrogate(p_old), rtol=1e-4, atol=1e-7)
        assert float(info.improvement) > 0 and np.isfinite(float(info.cg_residual))


@pytest.mark.slow
def test_trust_region_update_alpha_divergence_and_vmap_over_delta():
    p_old, surrogate, _, kl_update = shared_problem()
    mean_old, ls_old = policy(p_old, OBS)

    def update(delta, alpha):
        def divergence(p):
            mean, ls = policy(p, OBS)
            return jnp.mean(dv.gaussian_alpha_divergence(mean_old, ls_old, mean, ls, alpha))
        return trust_region.trust_region_update(surrogate, divergence, p_old, delta)

    deltas = jnp.array([0.002, 0.01, 0.05])
    alphas = jnp.array([0.5, 1.0, -1.0])
    new, info = jax.jit(jax.vmap(update))(deltas, alphas)
    assert np.all(np.asarray(info.accepted))
    assert np.all(np.asarray(info.divergence) <= 1.5 * np.asarray(deltas))
    assert np.all(np.asarray(info.improvement) > 0)
    # larger trust region, larger (accepted) first-order gain
    gains = np.asarray(info.expected_improvement)
    assert gains[0] < gains[1] < gains[2]
    # alpha = 1 row equals the plain-KL TRPO step of the same problem (alpha-div at 1 is KL)
    new_kl, _ = kl_update(p_old, deltas[1])
    for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(new_kl)):
        np.testing.assert_allclose(a[1], b, rtol=1e-3, atol=1e-6)


class TestTRPOTransforms(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_update_variants(self):
        f = jnp.diag(jnp.array([1.0, 2.0]))
        g = jnp.array([1.0, 1.0])
        fn = self.variant(lambda p, d: trust_region.trust_region_update(lambda x: jnp.vdot(g, x),
                                                                lambda x: 0.5 * x @ f @ x, p, d, damping=0.0,
                                                                cg_iters=2))
        new, info = fn(jnp.zeros(2), 0.01)
        s = np.array([1.0, 0.5])
        np.testing.assert_allclose(new, np.sqrt(2 * 0.01 / (s @ np.asarray(f) @ s)) * s, rtol=1e-4)
        assert bool(info.accepted)

    @chex.variants(with_jit=True, without_jit=True)
    def test_cg_variants(self):
        a = jnp.array([[3.0, 1.0], [1.0, 2.0]])
        x = self.variant(lambda b: trust_region.conjugate_gradient(lambda v: a @ v, b, 2))(jnp.array([1.0, 0.0]))
        np.testing.assert_allclose(x, jnp.linalg.solve(a, jnp.array([1.0, 0.0])), rtol=1e-5)
