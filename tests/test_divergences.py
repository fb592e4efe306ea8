"""Tests for mmpo_jax.divergences: hand values, limits, identities, quadrature, sampling, jit/vmap."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate

from mmpo_jax import divergences as dv

ALPHAS = (-4.0, -1.0, 0.0, 0.5, 1.0, 2.0, 5.0)


def ref_alpha_fn(log_u, a):
    """float64 reference with no cancellation: f_a(e^l) = l int_0^1 e^{s a l} expm1((1-s) l) ds."""
    val, _ = integrate.quad(lambda s: math.exp(s * a * log_u) * math.expm1((1 - s) * log_u), 0.0, 1.0,
                            epsabs=0.0, epsrel=1e-13)
    return log_u * val


def f32(x):
    return np.float32(x)


# jitted once with alpha traced (eager op-by-op dispatch of the many small ops is slow on CPU)
alpha_fn = jax.jit(dv.alpha_fn)
alpha_fn_from_log = jax.jit(dv.alpha_fn_from_log)
gad_jit = jax.jit(dv.gaussian_alpha_divergence)
sampled = jax.jit(dv.sampled_alpha_divergence)


# ---------------------------------------------------------------- alpha_fn

@pytest.mark.parametrize("u,a,expected", [
    (math.e, 1.0, 1.0),                 # e*1 - (e - 1)
    (math.e, 0.0, math.e - 2.0),        # -1 + (e - 1)
    (3.0, 2.0, 2.0),                    # (u - 1)^2 / 2
    (4.0, 0.5, 2.0),                    # (2 - 1 - 1.5) / (-0.25)
    (2.0, -1.0, 0.25),                  # (u - 1)^2 / (2u)
    (1.0, 0.3, 0.0),
    (0.5, 5.0, (0.5 ** 5 - 1 - 5 * (0.5 - 1)) / 20.0),
])
def test_alpha_fn_hand_values(u, a, expected):
    np.testing.assert_allclose(dv.alpha_fn(f32(u), f32(a)), expected, rtol=1e-6, atol=1e-7)


LOG_US = np.array([-10, -3, -1, -0.1, -1e-3, -1e-6, 0.0, 1e-6, 1e-3, 0.1, 0.4, 1, 3, 10])


@pytest.mark.parametrize("a", [-4.0, -1.0, -1e-6, 0.0, 1e-6, 1e-4, 0.3, 0.5, 0.7,
                               1 - 1e-4, 1 - 1e-6, 1.0, 1 + 1e-6, 1 + 1e-4, 2.0, 5.0])
def test_alpha_fn_float32_matches_float64_reference(a):
    got = np.asarray(alpha_fn_from_log(jnp.asarray(LOG_US, jnp.float32), f32(a)))
    # the reference is evaluated at the float32-rounded inputs
    ref = np.array([ref_alpha_fn(float(f32(l)), float(f32(a))) for l in LOG_US])
    np.testing.assert_allclose(got, ref, rtol=3e-6, atol=1e-30)


def test_alpha_fn_limits_are_kl_generators_and_continuous():
    # the float64 reference is taken at the float32-rounded inputs
    u = np.array([0.05, 0.5, 0.9, 0.999, 1.001, 1.5, 4.0, 50.0], np.float32).astype(np.float64)
    f1 = u * np.log(u) - (u - 1)
    f0 = -np.log(u) + (u - 1)
    uj = jnp.asarray(u, jnp.float32)
    np.testing.assert_allclose(alpha_fn(uj, 1.0), f1, rtol=2e-6)
    np.testing.assert_allclose(alpha_fn(uj, 0.0), f0, rtol=2e-6)
    for da in (1e-6, -1e-6):
        np.testing.assert_allclose(alpha_fn(uj, f32(1 + da)), f1, rtol=2e-5)
        np.testing.assert_allclose(alpha_fn(uj, f32(da)), f0, rtol=2e-5)
    for da in (1e-4, -1e-4):
        # O(da) away from the limit, in the right direction: d f_a / da at a = 1 is finite and known
        # to first order; here just check closeness and that the float32 value is not noise.
        np.testing.assert_allclose(alpha_fn(uj, f32(1 + da)), f1, rtol=3e-3)
        np.testing.assert_allclose(alpha_fn(uj, f32(da)), f0, rtol=3e-3)


@pytest.mark.parametrize("a", [-4.0, -1.0, 0.0, 1e-6, 0.25, 0.5, 0.8, 1.0, 1 + 1e-4, 2.0, 5.0])
def test_alpha_fn_reflection_identity(a):
    # u f_a(1/u) = f_{1-a}(u)
    log_u = jnp.linspace(-5.0, 5.0, 41)
    lhs = jnp.exp(log_u) * alpha_fn_from_log(-log_u, a)
    rhs = alpha_fn_from_log(log_u, 1.0 - a)
    np.testing.assert_allclose(lhs, rhs, rtol=2e-5, atol=1e-7)


_grad_u = jax.jit(jax.vmap(jax.grad(dv.alpha_fn), in_axes=(0, None)))


def test_alpha_fn_derivative_matches_formula():
    # f_a'(u) = (u^(a-1) - 1) / (a - 1);  a = 1: log u
    u = jnp.array([0.2, 0.9, 1.0, 1.3, 5.0])
    for a in (-1.0, 0.0, 0.5, 2.0, 5.0):
        g = _grad_u(u, a)
        np.testing.assert_allclose(g, (u ** (a - 1) - 1) / (a - 1), rtol=1e-5, atol=1e-6)
    g1 = _grad_u(u, 1.0)
    np.testing.assert_allclose(g1, jnp.log(u), rtol=1e-5, atol=1e-6)


def test_alpha_fn_second_derivative_at_one_is_one():
    # f_a''(1) = 1 for all alpha (Appendix B), which is why every alpha-TRPO is TRPO.
    second = jax.jit(jax.vmap(jax.grad(jax.grad(dv.alpha_fn)), in_axes=(None, 0)))
    np.testing.assert_allclose(second(1.0, jnp.array([-4.0, 0.0, 0.5, 1.0, 5.0])), 1.0, rtol=1e-5)


def test_alpha_fn_values_and_gradients_finite_on_grid():
    log_u = jnp.linspace(-10.0, 10.0, 101)
    alphas = jnp.concatenate([jnp.linspace(-4.0, 5.0, 91),
                              jnp.array([0.0, 1.0, 1e-6, -1e-6, 1 + 1e-6, 1 - 1e-6, 0.5])])
    lu, aa = jnp.meshgrid(log_u, alphas)
    vals = alpha_fn_from_log(lu, aa)
    grads = jax.jit(jax.vmap(jax.grad(dv.alpha_fn_from_log, argnums=(0, 1))))(lu.ravel(), aa.ravel())
    assert np.all(np.isfinite(vals)) and np.all(vals >= 0)
    assert all(np.all(np.isfinite(g)) for g in grads)
    # u -> alpha_fn(u) gradients too (through log)
    gu = jax.jit(jax.vmap(jax.grad(dv.alpha_fn)))(jnp.exp(lu.ravel()), aa.ravel())
    assert np.all(np.isfinite(gu))


def test_alpha_fn_no_nan_far_out():
    lu = jnp.array([-300.0, -100.0, -50.0, 50.0, 100.0, 300.0])
    for a in (-4.0, 0.0, 0.3, 0.5, 0.7, 1.0, 5.0):
        v = alpha_fn_from_log(lu, a)
        assert not np.any(np.isnan(v)), (a, v)
        assert np.all(v >= 0)


# ---------------------------------------------------------------- KL and entropy

def test_gaussian_kl_hand_value():
    # KL(N(0,1) || N(1, 2^2)) = log 2 + (1 + 1) / 8 - 1/2
    kl = dv.gaussian_kl(jnp.array([0.0]), jnp.array([0.0]), jnp.array([1.0]), jnp.log(jnp.array([2.0])))
    np.testing.assert_allclose(kl, math.log(2.0) + 2.0 / 8.0 - 0.5, rtol=1e-6)
    # summed over the last axis, log_std broadcast from [A]
    m_p, m_q = jnp.zeros((3, 2)), jnp.ones((3, 2))
    kl2 = dv.gaussian_kl(m_p, jnp.zeros(2), m_q, jnp.log(jnp.array([2.0, 2.0])))
    chex.assert_shape(kl2, (3,))
    np.testing.assert_allclose(kl2, 2 * (math.log(2.0) + 2.0 / 8.0 - 0.5), rtol=1e-6)
    assert float(dv.gaussian_kl(m_p, jnp.zeros(2), m_p, jnp.zeros(2))[0]) == 0.0


def test_gaussian_entropy_hand_value():
    h = dv.gaussian_entropy(jnp.array([[0.0, math.log(2.0)]]))
    np.testing.assert_allclose(h, [math.log(2.0) + math.log(2 * math.pi * math.e)], rtol=1e-6)


# ---------------------------------------------------------------- closed-form alpha-divergence

def quad_alpha_div_1d(m_p, s_p, m_q, s_q, a):
    """float64 quadrature of integral q f_a(p/q), written in p, q to avoid ratio overflow."""
    def logn(x, m, s):
        return -0.5 * ((x - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)

    def integrand(x):
        lp, lq = logn(x, m_p, s_p), logn(x, m_q, s_q)
        p, q = math.exp(lp), math.exp(lq)
        if a == 1.0:
            return p * (lp - lq) - p + q
        if a == 0.0:
            return q * (lq - lp) + p - q
        return (math.exp(a * lp + (1 - a) * lq) - q - a * (p - q)) / (a * (a - 1))

    val, _ = integrate.quad(integrand, -60.0, 60.0, points=[m_p, m_q], limit=400,
                            epsabs=1e-13, epsrel=1e-11)
    return val


# (m_p, s_p, m_q, s_q): all converge for every alpha in ALPHAS (s_p/s_q in (0.9, 1.1))
CONVERGENT = [(0.2, 1.0, -0.1, 1.05), (0.0, 1.0, 0.3, 0.95), (1.0, 0.5, 1.2, 0.52)]
WIDE = [(0.0, 1.0, 0.5, 1.6), (0.3, 0.8, -0.2, 0.5)]  # converge for alpha in [0, 1] only


def _gad_1d(m_p, s_p, m_q, s_q, a, dtype):
    arr = lambda v: jnp.asarray([v], dtype)  # noqa: E731
    return float(gad_jit(arr(m_p), jnp.log(arr(s_p)), arr(m_q), jnp.log(arr(s_q)),
                        jnp.asarray(a, dtype))[()])


@pytest.mark.parametrize("a", ALPHAS)
def test_gaussian_alpha_divergence_matches_quadrature_float64(a):
    cases = CONVERGENT + (WIDE if 0.0 <= a <= 1.0 else [])
    with jax.enable_x64(True):
        for c in cases:
            np.testing.assert_allclose(_gad_1d(*c, a, jnp.float64), quad_alpha_div_1d(*c, a),
                                       rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("a", ALPHAS + (1e-6, 1 - 1e-6, 1 + 1e-4))
def test_gaussian_alpha_divergence_float32_close_to_float64(a):
    for c in CONVERGENT:
        with jax.enable_x64(True):
            ref = _gad_1d(*c, a, jnp.float64)
        np.testing.assert_allclose(_gad_1d(*c, a, jnp.float32), ref, rtol=5e-5)


def test_gaussian_alpha_divergence_limits_are_kl():
    key = jax.random.PRNGKey(0)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    m_p, m_q = 0.5 * jax.random.normal(k1, (5, 3)), 0.5 * jax.random.normal(k2, (5, 3))
    ls_p, ls_q = 0.1 * jax.random.normal(k3, (5, 3)), 0.1 * jax.random.normal(k4, (5, 3))
    kl_pq = dv.gaussian_kl(m_p, ls_p, m_q, ls_q)
    kl_qp = dv.gaussian_kl(m_q, ls_q, m_p, ls_p)
    gad = lambda a: gad_jit(m_p, ls_p, m_q, ls_q, a)  # noqa: E731
    np.testing.assert_allclose(gad(1.0), kl_pq, rtol=1e-5)
    np.testing.assert_allclose(gad(0.0), kl_qp, rtol=1e-5)
    for d in (1e-6, -1e-6, 1e-4, -1e-4):
        tol = 3e-5 if abs(d) < 1e-5 else 3e-3
        np.testing.assert_allclose(gad(f32(1 + d)), kl_pq, rtol=tol)
        np.testing.assert_allclose(gad(f32(d)), kl_qp, rtol=tol)
    # symmetry D_a(p||q) = D_{1-a}(q||p)
    for a in (-1.0, 0.3, 2.0):
        np.testing.assert_allclose(gad(a), gad_jit(m_q, ls_q, m_p, ls_p, 1 - a),
                                   rtol=1e-5)


def test_gaussian_alpha_divergence_inf_where_it_diverges():
    # a / var_p + (1 - a) / var_q <= 0 -> +inf, per row; other rows finite
    m = jnp.zeros((2, 2))
    ls_p = jnp.log(jnp.array([[1.0, 1.0], [1.0, 1.0]]))
    ls_q = jnp.log(jnp.array([[1.0, 1.2], [1.0, 1.0]]))
    d = gad_jit(m, ls_p, m.at[1].set(0.5), ls_q, -4.0)
    assert np.isposinf(d[0]) and np.isfinite(d[1])
    assert np.isposinf(gad_jit(jnp.zeros(1), jnp.log(jnp.array([1.2])),
                                                    jnp.zeros(1), jnp.zeros(1), 5.0))
    # exactly on the boundary: a/var_p + (1-a)/var_q = 2/1 - 1/0.5 = 0
    assert np.isposinf(gad_jit(jnp.zeros(1), jnp.zeros(1), jnp.zeros(1),
                                                    0.5 * jnp.log(jnp.array([0.5])), 2.0))
    # gradients stay finite (zero for the infinite row)
    g = jax.jit(jax.grad(lambda mu: jnp.sum(jnp.where(
        jnp.isfinite(d), dv.gaussian_alpha_divergence(mu, ls_p, m.at[1].set(0.5), ls_q, -4.0), 0.0))))(m)
    assert np.all(np.isfinite(g))


@pytest.mark.parametrize("a", [-1.0, 0.5, 2.0, 1.0, 0.0])
def test_gaussian_alpha_divergence_product_form(a):
    ps = [(0.2, 1.0, -0.1, 1.05), (0.0, 1.0, 0.3, 0.95), (1.0, 0.5, 1.2, 0.52)]
    d_i = np.array([quad_alpha_div_1d(*c, a) for c in ps])
    if a in (0.0, 1.0):
        expected = d_i.sum()
    else:
        integrals = 1.0 - a * (1 - a) * d_i  # I_i = int p_i^a q_i^(1-a)
        expected = (1.0 - np.prod(integrals)) / (a * (1 - a))
    with jax.enable_x64(True):
        c = np.array(ps, np.float64)
        got = gad_jit(c[:, 0], np.log(c[:, 1]), c[:, 2], np.log(c[:, 3]), a)  # one float64 compile
        np.testing.assert_allclose(got, expected, rtol=1e-8)


def _d_from_old(theta, a):
    m0, ls0 = jnp.array([0.3, -0.2]), jnp.array([0.1, -0.4])
    return dv.gaussian_alpha_divergence(m0, ls0, theta[:2], theta[2:], a)


# gradient and Hessian in one program, compiled once (alpha is traced)
_fisher = jax.jit(lambda theta, a: (jax.grad(_d_from_old)(theta, a), jax.hessian(_d_from_old)(theta, a)))


@pytest.mark.parametrize("a", [-4.0, 0.0, 0.5, 1.0, 5.0])
def test_gaussian_alpha_divergence_hessian_is_fisher(a):
    # d^2/dtheta^2 D_a(p_old || p_theta) at theta = old equals the Fisher diag(1/s^2, 2) per dim.
    m0, ls0 = jnp.array([0.3, -0.2]), jnp.array([0.1, -0.4])
    theta0 = jnp.concatenate([m0, ls0])
    grad, hess = _fisher(theta0, a)
    np.testing.assert_allclose(grad, 0.0, atol=1e-6)
    fisher = jnp.diag(jnp.concatenate([jnp.exp(-2 * ls0), jnp.array([2.0, 2.0])]))
    np.testing.assert_allclose(hess, fisher, rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------- sampled estimator

def test_sampled_alpha_divergence_special_cases():
    lr = jnp.linspace(-3.0, 3.0, 13)
    r = jnp.exp(lr)
    np.testing.assert_allclose(sampled(lr, 1.0), r - 1 - lr, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(sampled(lr, 0.0), r * lr - r + 1, rtol=1e-5, atol=1e-7)
    for a in ALPHAS:
        d = sampled(lr, a)
        np.testing.assert_allclose(d, r * alpha_fn(1.0 / r, a), rtol=1e-5, atol=1e-7)
        assert np.all(d >= 0)


@pytest.mark.parametrize("a", ALPHAS)
def test_sampled_alpha_divergence_mean_converges_to_closed_form(a):
    n = 200_000
    m_old, ls_old = jnp.array([0.0, 0.3]), jnp.array([0.0, -0.2])
    m_new, ls_new = jnp.array([0.1, 0.2]), jnp.array([0.02, -0.21])
    x = m_old + jnp.exp(ls_old) * jax.random.normal(jax.random.PRNGKey(1), (n, 2))

    def logp(m, ls):
        return jnp.sum(-0.5 * ((x - m) / jnp.exp(ls)) ** 2 - ls - 0.5 * jnp.log(2 * jnp.pi), axis=-1)

    d = sampled(logp(m_new, ls_new) - logp(m_old, ls_old), a)
    est, se = float(jnp.mean(d)), float(jnp.std(d)) / math.sqrt(n)
    closed = float(gad_jit(m_old, ls_old, m_new, ls_new, a))
    assert se < 0.05 * closed
    assert abs(est - closed) < 4 * se + 1e-6, (est, closed, se)


# ---------------------------------------------------------------- jit / vmap / shapes

class TestTransforms(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_alpha_fn_variants(self):
        f = self.variant(dv.alpha_fn)
        np.testing.assert_allclose(f(jnp.array([3.0]), 2.0), [2.0], rtol=1e-6)
        np.testing.assert_allclose(f(jnp.array([math.e]), 1.0), [1.0], rtol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_divergence_variants(self):
        m_p, ls_p, m_q, ls_q = jnp.zeros((4, 2)), jnp.zeros(2), jnp.ones((4, 2)), jnp.zeros(2)
        kl = self.variant(dv.gaussian_kl)(m_p, ls_p, m_q, ls_q)
        np.testing.assert_allclose(kl, jnp.ones(4), rtol=1e-6)
        gad = self.variant(dv.gaussian_alpha_divergence)(m_p, ls_p, m_q, ls_q, 1.0)
        np.testing.assert_allclose(gad, kl, rtol=1e-5)
        h = self.variant(dv.gaussian_entropy)(jnp.zeros((4, 2)))
        np.testing.assert_allclose(h, jnp.full(4, math.log(2 * math.pi * math.e)), rtol=1e-6)
        s = self.variant(dv.sampled_alpha_divergence)(jnp.array([0.0, 0.5]), 1.0)
        np.testing.assert_allclose(s, [0.0, math.exp(0.5) - 1.5], rtol=1e-6)


def test_vmap_over_traced_alpha_matches_loop():
    alphas = jnp.array(ALPHAS + (1e-6, 1 + 1e-6))
    m_p, ls_p = jnp.array([[0.2, 0.0]]), jnp.array([0.0, 0.05])
    m_q, ls_q = jnp.array([[0.0, 0.1]]), jnp.array([0.03, 0.0])
    batched = jax.jit(jax.vmap(dv.gaussian_alpha_divergence, in_axes=(None, None, None, None, 0)))(
        m_p, ls_p, m_q, ls_q, alphas)
    loop = jnp.stack([gad_jit(m_p, ls_p, m_q, ls_q, a) for a in alphas])
    np.testing.assert_allclose(batched, loop, rtol=1e-6)
    lr = jnp.linspace(-2, 2, 5)
    vs = jax.vmap(dv.sampled_alpha_divergence, in_axes=(None, 0))(lr, alphas)
    chex.assert_shape(vs, (alphas.shape[0], 5))
    np.testing.assert_allclose(vs, jnp.stack([sampled(lr, a) for a in alphas]),
                               rtol=1e-6)
    # vmap over batch of Gaussians
    kl = jax.vmap(dv.gaussian_kl)(jnp.zeros((3, 4, 2)), jnp.zeros((3, 2)), jnp.ones((3, 4, 2)),
                                  jnp.zeros((3, 2)))
    chex.assert_shape(kl, (3, 4))


def test_shape_mismatch_raises_naming_shapes():
    with pytest.raises(ValueError, match=r"\(4, 3\).*\(4, 2\)"):
        dv.gaussian_kl(jnp.zeros((4, 3)), jnp.zeros(3), jnp.zeros((4, 2)), jnp.zeros(2))
    with pytest.raises(ValueError, match="do not broadcast"):
        dv.gaussian_alpha_divergence(jnp.zeros((4, 2)), jnp.zeros(2), jnp.zeros((5, 2)), jnp.zeros(2), 0.5)
    with pytest.raises(ValueError, match="action axis"):
        dv.gaussian_entropy(jnp.zeros(()))


def test_overflow_gives_inf_with_finite_gradient():
    # prod_i I_i ~ exp(a(1-a) K) overflows float32: +inf, and the gradient is 0, not NaN
    def fn(m):
        return dv.gaussian_alpha_divergence(m, jnp.zeros(1), jnp.zeros(1), jnp.zeros(1), -1.0)

    assert np.isposinf(jax.jit(fn)(jnp.array([20.0])))
    g = jax.jit(jax.grad(fn))(jnp.array([20.0]))
    assert np.all(np.isfinite(g))
    # equal variances: D_a = (e^{a(a-1) dm^2 / 2} - 1) / (a(a-1)) = (e - 1) / 2 at a = -1, dm = 1
    np.testing.assert_allclose(jax.jit(fn)(jnp.array([1.0])), math.expm1(1.0) / 2.0, rtol=1e-5)


def test_sampled_alpha_divergence_gradients_finite_on_grid():
    lr = jnp.linspace(-10.0, 10.0, 81)
    for a in (-4.0, -1e-6, 0.0, 0.5, 1.0, 1 + 1e-6, 5.0):
        g = jax.jit(jax.vmap(jax.grad(dv.sampled_alpha_divergence), in_axes=(0, None)))(lr, a)
        assert np.all(np.isfinite(g))
        # d/dl f_{1-a}(e^l) = e^l (e^{-a l} - 1) / (-a) -> sign of l (minimum at l = 0)
        assert np.all(np.sign(np.asarray(g)) == np.sign(np.asarray(lr)))
