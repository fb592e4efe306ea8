"""Tests for mmpo_jax.losses: hand values, ramp gradients, beta = +inf, jit/vmap, shapes."""


import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpo_jax import divergences as dv
from mmpo_jax import losses


def test_ramp_values_and_gradient():
    x = jnp.array([-1.0, 0.0, 1e-7, 2.0])
    np.testing.assert_array_equal(losses.ramp(x), np.array([0.0, 0.0, 1e-7, 2.0], np.float32))
    g = jax.vmap(jax.grad(losses.ramp))(x)
    np.testing.assert_array_equal(g, [0.0, 0.0, 1.0, 1.0])  # exactly 0 at the tie, not 0.5


def test_surrogate_hand_value():
    lr = jnp.log(jnp.array([1.0, 2.0, 0.5]))
    adv = jnp.array([1.0, -1.0, 4.0])
    j, info = losses.surrogate_objective(lr, adv)
    np.testing.assert_allclose(j, (1.0 - 2.0 + 2.0) / 3.0, rtol=1e-6)
    np.testing.assert_allclose(info.ratio_mean, 3.5 / 3.0, rtol=1e-6)
    # gradient w.r.t. log_ratio at 0 is A / B
    np.testing.assert_allclose(jax.grad(lambda l: losses.surrogate_objective(l, adv)[0])(jnp.zeros(3)),
                               adv / 3.0, rtol=1e-6)


def _policies(key, b=6, a=2, scale=0.1):
    k1, k2, k3 = jax.random.split(key, 3)
    mean_old = jax.random.normal(k1, (b, a))
    mean_new = mean_old + scale * jax.random.normal(k2, (b, a))
    ls_old = jnp.zeros(a)
    ls_new = scale * jax.random.normal(k3, (a,))
    return mean_new, ls_new, mean_old, ls_old


def test_mmpo_kl_loss_values_and_ramp_gradient():
    mean_new, ls_new, mean_old, ls_old = _policies(jax.random.PRNGKey(0))
    kl = float(jnp.mean(dv.gaussian_kl(mean_new, ls_new, mean_old, ls_old)))
    assert kl > 0

    def loss(params, eps):
        return losses.mmpo_kl_loss(params[0], params[1], mean_old, ls_old, eps)

    def mean_kl(params):
        return jnp.mean(dv.gaussian_kl(params[0], params[1], mean_old, ls_old))

    grad_loss = jax.jit(jax.grad(lambda p, e: loss(p, e)[0]))
    params = (mean_new, ls_new)
    # violated: value kl - eps, gradient = gradient of the mean KL
    l, info = loss(params, 0.5 * kl)
    np.testing.assert_allclose(l, 0.5 * kl, rtol=1e-5)
    np.testing.assert_allclose(info.kl, kl, rtol=1e-6)
    assert float(info.active) == 1.0
    g, g_kl = grad_loss(params, 0.5 * kl), jax.grad(mean_kl)(params)
    for a, b in zip(g, g_kl):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    # satisfied (strictly, and with equality): loss 0, gradient exactly 0
    # op by op: the kl the ramp compares with eps is the kl returned, so eps == kl holds bit for bit
    # (a compiled program may compute the two from separate fusions, rounded differently)
    grad_aux = jax.grad(loss, has_aux=True)
    kl_in_graph = grad_aux(params, 0.0)[1].kl
    for eps in (2.0 * kl, kl_in_graph):
        g, info = grad_aux(params, eps)
        assert float(info.active) == 0.0
        for leaf in g:
            np.testing.assert_array_equal(leaf, 0.0)
    assert float(grad_aux(params, kl_in_graph)[1].kl) == float(kl_in_graph)
    assert float(loss(params, 2.0 * kl)[0]) == 0.0


def test_mmpo_kl_loss_state_dependent_log_std():
    mean_new, ls_new, mean_old, ls_old = _policies(jax.random.PRNGKey(1))
    ls_new_b = jnp.broadcast_to(ls_new, mean_new.shape)
    l1, i1 = losses.mmpo_kl_loss(mean_new, ls_new, mean_old, ls_old, 0.0)
    l2, i2 = losses.mmpo_kl_loss(mean_new, ls_new_b, mean_old, jnp.zeros_like(mean_old), 0.0)
    np.testing.assert_allclose(l1, l2, rtol=1e-6)


def test_mmpo_entropy_loss_values_and_gradient():
    ls_old = jnp.zeros(3)
    ls_new = jnp.array([0.01, -0.02, 0.0])
    change = float(jnp.sum(ls_new))  # H(new) - H(old) = sum of log_std differences
    grad = jax.jit(jax.grad(lambda ls, beta: losses.mmpo_entropy_loss(ls, ls_old, beta)[0]))
    # change = -0.01: active for beta = -0.02 (change > beta), inactive for beta = -0.005
    l, info = losses.mmpo_entropy_loss(ls_new, ls_old, -0.02)
    np.testing.assert_allclose(info.entropy_change, change, atol=1e-6)
    np.testing.assert_allclose(l, change + 0.02, atol=1e-6)
    assert float(info.active) == 1.0
    np.testing.assert_allclose(grad(ls_new, -0.02), jnp.ones(3), rtol=1e-6)
    # holds: loss 0, gradient 0
    l, info = losses.mmpo_entropy_loss(ls_new, ls_old, -0.005)
    assert float(l) == 0.0 and float(info.active) == 0.0
    np.testing.assert_array_equal(grad(ls_new, -0.005), 0.0)
    # batched log_std [B, A]
    l_b, _ = losses.mmpo_entropy_loss(jnp.broadcast_to(ls_new, (4, 3)), jnp.zeros((4, 3)), -0.02)
    np.testing.assert_allclose(l_b, change + 0.02, atol=1e-6)


def test_mmpo_entropy_loss_beta_inf_is_off():
    ls_old = jnp.zeros(3)
    ls_new = jnp.array([5.0, -2.0, 3.0])
    fn = lambda ls, beta: losses.mmpo_entropy_loss(ls, ls_old, beta)  # noqa: E731
    l, info = jax.jit(fn)(ls_new, jnp.inf)
    assert float(l) == 0.0 and float(info.active) == 0.0 and np.isfinite(info.entropy_change)
    g = jax.jit(jax.grad(lambda ls, beta: fn(ls, beta)[0]))(ls_new, jnp.inf)
    np.testing.assert_array_equal(g, 0.0)
    # in one vmapped grid with finite betas (compiles once)
    betas = jnp.array([jnp.inf, -0.002, -0.01])
    gs = jax.jit(jax.vmap(jax.grad(lambda ls, beta: fn(ls, beta)[0]), in_axes=(None, 0)))(ls_new, betas)
    np.testing.assert_array_equal(gs[0], 0.0)
    np.testing.assert_allclose(gs[1:], 1.0)
    assert np.all(np.isfinite(gs))


def test_value_loss():
    v, r = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.0, 2.0, 5.0])
    l, info = losses.value_loss(v, r)
    np.testing.assert_allclose(l, (1 + 0 + 4) / 3, rtol=1e-6)
    np.testing.assert_allclose(info.explained_variance, 1 - np.var([1, 0, -2]) / np.var([0, 2, 5]),
                               rtol=1e-5)
    np.testing.assert_allclose(jax.grad(lambda x: losses.value_loss(x, r)[0])(v), 2 * (v - r) / 3)
    _, info0 = losses.value_loss(v, jnp.ones(3))
    assert float(info0.explained_variance) == 0.0


def test_ppo_clip_hand_values():
    ratios = jnp.array([1.5, 0.5, 1.1, 0.7])
    adv = jnp.array([1.0, 1.0, -1.0, -1.0])
    obj, info = losses.ppo_clip_objective(jnp.log(ratios), adv, 0.2)
    # min(rA, clip(r)A): 1.2, 0.5, -1.1, -0.8
    np.testing.assert_allclose(obj, (1.2 + 0.5 - 1.1 - 0.8) / 4, rtol=1e-5)
    np.testing.assert_allclose(info.clip_fraction, 0.75)
    np.testing.assert_allclose(info.approx_kl, jnp.mean(ratios - 1 - jnp.log(ratios)), rtol=1e-5)
    # gradient vanishes where clipped and favourable, survives where unclipped or pessimistic
    g = jax.grad(lambda l: losses.ppo_clip_objective(l, adv, 0.2)[0])(jnp.log(ratios))
    np.testing.assert_allclose(g, [0.0, 0.5 / 4, -1.1 / 4, 0.0], rtol=1e-5)


def test_ppo_kl_penalty_hand_value():
    lr = jnp.log(jnp.array([1.0, 2.0]))
    adv = jnp.array([1.0, 1.0])
    kl = jnp.array([0.1, 0.3])
    obj, info = losses.ppo_kl_penalty_objective(lr, adv, kl, 2.0)
    np.testing.assert_allclose(obj, 1.5 - 2.0 * 0.2, rtol=1e-6)
    np.testing.assert_allclose(info.kl, 0.2, rtol=1e-6)


@pytest.mark.parametrize("alpha", [-4.0, 0.0, 0.5, 1.0, 5.0])
def test_fppo_objective(alpha):
    lr = jnp.array([-0.3, 0.0, 0.2])
    adv = jnp.array([1.0, -2.0, 0.5])
    obj, info = jax.jit(losses.fppo_objective)(lr, adv, alpha, 2.0)
    r = np.exp(np.asarray(lr, np.float64))
    if alpha == 1.0:
        d = r - 1 - np.log(r)
    elif alpha == 0.0:
        d = r * np.log(r) - r + 1
    else:  # f_{1-a}(r)
        b = 1 - alpha
        d = (r ** b - 1 - b * (r - 1)) / (b * (b - 1))
    np.testing.assert_allclose(info.divergence, d.mean(), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(info.surrogate, np.mean(r * np.asarray(adv)), rtol=1e-6)
    np.testing.assert_allclose(obj, np.mean(r * np.asarray(adv)) - 2.0 * d.mean(), rtol=1e-5)
    # at log_ratio = 0 the penalty has zero gradient (pi_theta = pi_old is its minimum)
    g = jax.grad(lambda l: losses.fppo_objective(l, jnp.zeros(3), alpha, 2.0)[0])(jnp.zeros(3))
    np.testing.assert_allclose(g, 0.0, atol=1e-7)


class TestLossTransforms(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_variants(self):
        lr, adv = jnp.array([0.1, -0.2]), jnp.array([1.0, 2.0])
        ref = float(jnp.mean(jnp.exp(lr) * adv))
        np.testing.assert_allclose(self.variant(losses.surrogate_objective)(lr, adv)[0], ref, rtol=1e-6)
        np.testing.assert_allclose(self.variant(losses.fppo_objective)(lr, adv, 0.5, 0.0)[0], ref, rtol=1e-6)
        np.testing.assert_allclose(self.variant(losses.ppo_clip_objective)(lr, adv, 10.0)[0], ref, rtol=1e-6)
        np.testing.assert_allclose(
            self.variant(losses.ppo_kl_penalty_objective)(lr, adv, jnp.zeros(2), 1.0)[0], ref, rtol=1e-6)
        m = jnp.zeros((2, 3))
        l, _ = self.variant(losses.mmpo_kl_loss)(m + 1.0, jnp.zeros(3), m, jnp.zeros(3), 0.5)
        np.testing.assert_allclose(l, 1.0, rtol=1e-6)  # KL = 3 * 0.5 per sample
        l, _ = self.variant(losses.mmpo_entropy_loss)(jnp.full(3, 0.1), jnp.zeros(3), 0.0)
        np.testing.assert_allclose(l, 0.3, rtol=1e-5)
        l, _ = self.variant(losses.value_loss)(jnp.ones(2), jnp.zeros(2))
        np.testing.assert_allclose(l, 1.0)


def test_vmap_over_swept_scalars():
    mean_new, ls_new, mean_old, ls_old = _policies(jax.random.PRNGKey(2))
    eps = jnp.array([0.0, 0.01, 1e3])
    ls, infos = jax.vmap(losses.mmpo_kl_loss, in_axes=(None, None, None, None, 0))(
        mean_new, ls_new, mean_old, ls_old, eps)
    np.testing.assert_allclose(ls, jnp.maximum(infos.kl - eps, 0.0), rtol=1e-6)
    lr = jnp.array([0.1, -0.3, 0.2])
    adv = jnp.array([1.0, -1.0, 0.5])
    alphas = jnp.array([-4.0, -1.0, 0.0, 0.5, 1.0, 2.0, 5.0])
    objs, _ = jax.jit(jax.vmap(losses.fppo_objective, in_axes=(None, None, 0, None)))(lr, adv, alphas, 2.0)
    loop = jnp.stack([losses.fppo_objective(lr, adv, a, 2.0)[0] for a in alphas])
    np.testing.assert_allclose(objs, loop, rtol=1e-6)
    clips = jnp.array([0.1, 0.2])
    objs, _ = jax.vmap(losses.ppo_clip_objective, in_axes=(None, None, 0))(lr, adv, clips)
    chex.assert_shape(objs, (2,))
    # vmap over a leading batch of minibatches
    objs, _ = jax.vmap(losses.surrogate_objective)(jnp.stack([lr, lr]), jnp.stack([adv, adv]))
    chex.assert_shape(objs, (2,))


def test_shape_mismatch_raises_naming_shapes():
    with pytest.raises(AssertionError, match=r"\(3,\).*\(4,\)|\(4,\).*\(3,\)"):
        losses.surrogate_objective(jnp.zeros(3), jnp.zeros(4))
    with pytest.raises(AssertionError, match=r"\(3,\).*\(4,\)|\(4,\).*\(3,\)"):
        losses.fppo_objective(jnp.zeros(3), jnp.zeros(4), 0.5, 1.0)
    with pytest.raises(AssertionError, match=r"\(5, 2\).*\(5, 3\)|\(5, 3\).*\(5, 2\)"):
        losses.mmpo_kl_loss(jnp.zeros((5, 2)), jnp.zeros(2), jnp.zeros((5, 3)), jnp.zeros(3), 0.01)
    with pytest.raises(AssertionError):
        losses.mmpo_kl_loss(jnp.zeros((5, 2)), jnp.zeros(3), jnp.zeros((5, 2)), jnp.zeros(2), 0.01)
    with pytest.raises(AssertionError, match=r"\(2,\).*\(3,\)|\(3,\).*\(2,\)"):
        losses.value_loss(jnp.zeros(2), jnp.zeros(3))
    with pytest.raises(AssertionError, match="rank"):
        losses.ppo_clip_objective(jnp.zeros((2, 2)), jnp.zeros((2, 2)), 0.2)
    with pytest.raises(AssertionError):
        losses.mmpo_entropy_loss(jnp.zeros(2), jnp.zeros(3), 0.0)


def test_clipped_value_loss_takes_the_worse_of_the_plain_and_the_clipped_error():
    v, v_old, r = jnp.asarray([1.0, 0.0, 2.0]), jnp.asarray([0.0, 0.0, 2.5]), jnp.asarray([0.0, 1.0, 2.0])
    loss, info = losses.clipped_value_loss(v, v_old, r, 0.2)
    # squared errors, plain and clipped: row 0 (V moved +1, clipped to +0.2): 1 and 0.04 -> 1;
    # row 1: 1 and 1 -> 1; row 2 (V moved -0.5, clipped to -0.2: V_clipped = 2.3): 0 and 0.09 -> 0.09
    np.testing.assert_allclose(float(loss), 0.5 * (1.0 + 1.0 + 0.09) / 3, rtol=1e-6)
    np.testing.assert_allclose(float(info.mse), float(losses.value_loss(v, r)[0]), rtol=1e-6)
    wide, _ = losses.clipped_value_loss(v, v_old, r, 1e6)  # no clipping: half the plain mean square
    np.testing.assert_allclose(float(wide), 0.5 * float(losses.value_loss(v, r)[0]), rtol=1e-6)
    with pytest.raises(AssertionError):
        losses.clipped_value_loss(jnp.zeros(2), jnp.zeros(3), jnp.zeros(2), 0.2)
