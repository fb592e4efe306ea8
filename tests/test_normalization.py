"""Tests for mmpo_jax.normalization against numpy and a plain re-implementation of VecNormalize."""

import jax
import jax.numpy as jnp
import numpy as np

from mmpo_jax import normalization as nz


def _batches(rng, sizes, shape, scale=3.0, shift=5.0):
    return [rng.normal(shift, scale, (n, *shape)).astype(np.float32) for n in sizes]


def test_running_stats_match_numpy_over_uneven_batches():
    rng = np.random.default_rng(0)
    batches = _batches(rng, [1, 7, 64, 3, 250], (4,))
    rms = nz.rms_init((4,), prior_count=0.0)
    update = jax.jit(nz.rms_update)
    for b in batches:
        rms = update(rms, b)
    data = np.concatenate(batches, 0)
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-4)
    assert float(rms.count) == len(data) and rms.count.dtype == jnp.float32


def test_default_prior_count_is_baselines_epsilon():
    rng = np.random.default_rng(1)
    batches = _batches(rng, [5, 100, 31], (2, 3))
    rms = nz.rms_init((2, 3))
    assert float(rms.count) == np.float32(1e-4)
    for b in batches:
        rms = nz.rms_update(rms, b)
    data = np.concatenate(batches, 0)
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-4)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-3)


def test_large_offset_is_stable():
    rng = np.random.default_rng(2)
    batches = _batches(rng, [100] * 20, (), scale=0.01, shift=1e3)
    rms = nz.rms_init((), prior_count=0.0)
    for b in batches:
        rms = nz.rms_update(rms, b)
    data = np.concatenate(batches).astype(np.float64)
    np.testing.assert_allclose(rms.var, data.var(), rtol=0.05)


def test_normalize_and_clip():
    rms = nz.RunningMeanStd(mean=jnp.array([1.0, -2.0]), var=jnp.array([4.0, 0.25]),
                            count=jnp.float32(10))
    x = jnp.array([[3.0, -2.0], [1.0 + 2 * 50, -2.0 - 0.5 * 50]])
    y = nz.rms_normalize(rms, x)
    np.testing.assert_allclose(y[0], [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(y[1], [10.0, -10.0])
    np.testing.assert_allclose(nz.rms_normalize(rms, x, clip=5.0)[1], [5.0, -5.0])


def test_vmap_over_runs():
    rng = np.random.default_rng(3)
    data = rng.normal(size=(3, 16, 2)).astype(np.float32)  # [runs, B, obs]
    rms = jax.vmap(lambda _: nz.rms_init((2,), prior_count=0.0))(jnp.arange(3))
    rms = jax.vmap(nz.rms_update)(rms, data)
    np.testing.assert_allclose(rms.mean, data.mean(1), atol=1e-6)
    np.testing.assert_allclose(rms.var, data.var(1), rtol=1e-5)


class NumpyVecNormalizeReward:
    """baselines VecNormalize's reward path, written plainly in float64."""

    def __init__(self, n, gamma, clip=10.0, eps=1e-8):
        self.ret = np.zeros(n)
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4
        self.gamma, self.clip, self.eps = gamma, clip, eps

    def step(self, rews, dones):
        self.ret = self.ret * self.gamma + rews
        b_mean, b_var, b_count = self.ret.mean(), self.ret.var(), len(self.ret)
        delta = b_mean - self.mean
        tot = self.count + b_count
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / tot
        self.mean, self.var, self.count = self.mean + delta * b_count / tot, m2 / tot, tot
        out = np.clip(rews / np.sqrt(self.var + self.eps), -self.clip, self.clip)
        self.ret[dones] = 0.0
        return out


def test_reward_scaler_matches_numpy_vecnormalize():
    rng = np.random.default_rng(4)
    n, gamma = 6, 0.99
    ref = NumpyVecNormalizeReward(n, gamma)
    scaler = nz.reward_scaler_init(n)
    step = jax.jit(nz.reward_scaler_step)
    for t in range(300):
        rews = rng.normal(1.0, 2.0, n).astype(np.float32)
        dones = rng.uniform(size=n) < 0.05
        scaler, scaled = step(scaler, rews, dones, gamma)
        expected = ref.step(rews.astype(np.float64), dones)
        np.testing.assert_allclose(scaled, expected, rtol=2e-4, atol=1e-5)
    np.testing.assert_allclose(scaler.ret, ref.ret, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(scaler.rms.var, ref.var, rtol=1e-4)


def test_reward_scaler_clips_and_resets_ret():
    scaler = nz.reward_scaler_init(2)
    scaler, _ = nz.reward_scaler_step(scaler, jnp.array([1.0, 1.0]), jnp.array([False, True]), 0.9)
    np.testing.assert_allclose(scaler.ret, [1.0, 0.0])
    tiny = scaler.replace(rms=nz.RunningMeanStd(jnp.float32(0), jnp.float32(1e-6), jnp.float32(1e6)))
    _, scaled = nz.reward_scaler_step(tiny, jnp.array([5.0, -5.0]), jnp.array([False, False]), 0.9)
    np.testing.assert_allclose(scaled, [10.0, -10.0])


def test_reward_scaler_traced_gamma_under_vmap():
    scalers = jax.vmap(lambda _: nz.reward_scaler_init(4))(jnp.arange(2))
    gammas = jnp.array([0.9, 0.99])
    rews = jnp.ones((2, 4))
    dones = jnp.zeros((2, 4), bool)
    f = jax.jit(jax.vmap(nz.reward_scaler_step, in_axes=(0, 0, 0, 0)))
    s, _ = f(scalers, rews, dones, gammas)
    s, _ = f(s, rews, dones, gammas)
    np.testing.assert_allclose(s.ret, [[1.9] * 4, [1.99] * 4], rtol=1e-6)
