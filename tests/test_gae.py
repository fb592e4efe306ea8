"""Tests for mmpo_jax.gae against a plain per-episode Python loop."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpo_jax.gae import gae_advantages_and_returns, generalized_advantage_estimation

gae_jit = jax.jit(generalized_advantage_estimation)


def reference_gae(rewards, values, next_values, term, trunc, gamma, lam):
    """Split each env's stream into episodes and run textbook GAE on each (float64)."""
    t_len, n = rewards.shape
    adv = np.zeros((t_len, n))
    for j in range(n):
        start = 0
        for t in range(t_len):
            if term[t, j] or trunc[t, j] or t == t_len - 1:
                # episode (or batch-cut fragment) covering start..t; bootstrap from next_values[t]
                # unless it terminated
                last_bootstrap = 0.0 if term[t, j] else next_values[t, j]
                running = 0.0
                for k in range(t, start - 1, -1):
                    nv = last_bootstrap if k == t else values[k + 1, j]
                    delta = rewards[k, j] + gamma * nv - values[k, j]
                    running = delta + gamma * lam * running
                    adv[k, j] = running
                start = t + 1
    return adv


def _random_batch(seed, t_len=37, n=5, p_end=0.1):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(t_len, n))
    values = rng.normal(size=(t_len, n))
    # within an episode, next_values[t] = values[t+1]; at episode ends it is V(true final state)
    next_values = np.concatenate([values[1:], rng.normal(size=(1, n))], axis=0)
    ends = rng.random((t_len, n)) < p_end
    kind = rng.random((t_len, n)) < 0.5
    term, trunc = ends & kind, ends & ~kind
    final_v = rng.normal(size=(t_len, n))  # V of the true final obs, not of the reset state
    next_values = np.where(ends, final_v, next_values)
    return rewards, values, next_values, term, trunc


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 1.0), (0.99, 0.0)])
def test_gae_matches_python_loop(seed, gamma, lam):
    r, v, nv, term, trunc = _random_batch(seed)
    assert term.any() and trunc.any()
    got = gae_jit(*(jnp.asarray(x, jnp.float32) for x in (r, v, nv)), term, trunc, gamma, lam)
    np.testing.assert_allclose(got, reference_gae(r, v, nv, term, trunc, gamma, lam), rtol=1e-4, atol=1e-4)


def test_gae_hand_values():
    # one env, 3 steps; truncation at t=1 bootstraps next_values[1]; termination at t=2 bootstraps 0
    r = jnp.array([[1.0], [2.0], [3.0]])
    v = jnp.array([[0.5], [1.0], [1.5]])
    nv = jnp.array([[1.0], [10.0], [99.0]])
    term = jnp.array([[False], [False], [True]])
    trunc = jnp.array([[False], [True], [False]])
    g, lam = 0.5, 0.5
    a2 = 3.0 - 1.5
    a1 = 2.0 + g * 10.0 - 1.0
    a0 = (1.0 + g * 1.0 - 0.5) + g * lam * a1
    adv = generalized_advantage_estimation(r, v, nv, term, trunc, g, lam)
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], rtol=1e-6)
    out = gae_advantages_and_returns(r, v, nv, term, trunc, g, lam)
    np.testing.assert_allclose(out.returns, out.advantages + v)


def test_gae_lambda_one_no_ends_is_discounted_return_minus_value():
    r = jnp.ones((4, 1))
    v = jnp.zeros((4, 1))
    nv = jnp.array([[0.0], [0.0], [0.0], [2.0]])  # = values[t+1], bootstrap V = 2 after the batch
    z = jnp.zeros((4, 1), bool)
    adv = generalized_advantage_estimation(r, v, nv, z, z, 0.5, 1.0)
    # A_t = sum_k 0.5^k r + 0.5^(4-t) * 2 = 2 for every t
    np.testing.assert_allclose(adv[:, 0], [2.0, 2.0, 2.0, 2.0], rtol=1e-6)


class TestGAETransforms(chex.TestCase):

    @chex.variants(with_jit=True, without_jit=True)
    def test_variants_agree(self):
        r, v, nv, term, trunc = _random_batch(3, t_len=11, n=3)
        args = [jnp.asarray(x, jnp.float32) for x in (r, v, nv)] + [jnp.asarray(term), jnp.asarray(trunc)]
        got = self.variant(generalized_advantage_estimation)(*args, 0.99, 0.95)
        np.testing.assert_allclose(got, reference_gae(r, v, nv, term, trunc, 0.99, 0.95), rtol=1e-4,
                                   atol=1e-4)


def test_vmap_over_traced_gamma_lam_and_seeds():
    r, v, nv, term, trunc = _random_batch(4, t_len=13, n=2)
    args = [jnp.asarray(x, jnp.float32) for x in (r, v, nv)] + [jnp.asarray(term), jnp.asarray(trunc)]
    gammas, lams = jnp.array([0.9, 0.99]), jnp.array([0.95, 0.5])
    out = jax.jit(jax.vmap(generalized_advantage_estimation, in_axes=(None,) * 5 + (0, 0)))(
        *args, gammas, lams)
    for i in range(2):
        np.testing.assert_allclose(out[i], reference_gae(r, v, nv, term, trunc, float(gammas[i]),
                                                         float(lams[i])), rtol=1e-4, atol=1e-4)
    # vmap over a leading seed axis of [T, N] batches
    stacked = [jnp.stack([a, a]) for a in args]
    out2 = jax.vmap(generalized_advantage_estimation, in_axes=(0,) * 5 + (None, None))(
        *stacked, 0.99, 0.95)
    chex.assert_shape(out2, (2, 13, 2))


def test_float_flags_accepted():
    r, v, nv, term, trunc = _random_batch(5, t_len=9, n=2)
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    a = gae_jit(f(r), f(v), f(nv), term, trunc, 0.99, 0.95)
    b = gae_jit(f(r), f(v), f(nv), f(term), f(trunc), 0.99, 0.95)
    np.testing.assert_allclose(a, b)


def test_shape_mismatch_raises():
    z = jnp.zeros((5, 3))
    with pytest.raises(AssertionError, match=r"\(5, 3\).*\(5, 2\)|\(5, 2\).*\(5, 3\)"):
        generalized_advantage_estimation(z, z, jnp.zeros((5, 2)), z, z, 0.99, 0.95)
    with pytest.raises(AssertionError, match="rank"):
        generalized_advantage_estimation(jnp.zeros(5), jnp.zeros(5), jnp.zeros(5), jnp.zeros(5),
                                         jnp.zeros(5), 0.99, 0.95)


@pytest.mark.parametrize("seed", [0, 1])
def test_terminal_timeout_is_the_loop_with_every_truncation_a_termination(seed):
    """timeout=1 (ppo1's handling of gym's time limit) bootstraps 0 at a truncation; timeout=0 keeps
    V of the true final state; the two differ only on steps whose episode fragment ends in a truncation."""
    r, v, nv, term, trunc = _random_batch(seed)
    args = [jnp.asarray(x, jnp.float32) for x in (r, v, nv)] + [term, trunc]
    terminal = jax.jit(generalized_advantage_estimation)(*args, 0.99, 0.95, 1.0)
    np.testing.assert_allclose(terminal, reference_gae(r, v, nv, term | trunc, np.zeros_like(trunc), 0.99, 0.95),
                               rtol=1e-4, atol=1e-4)
    bootstrap = jax.jit(generalized_advantage_estimation)(*args, 0.99, 0.95, 0.0)
    np.testing.assert_allclose(bootstrap, generalized_advantage_estimation(*args, 0.99, 0.95), rtol=0, atol=1e-6)
    same = np.isclose(np.asarray(terminal), np.asarray(bootstrap), rtol=0, atol=1e-6)
    for j in range(r.shape[1]):  # a step's fragment ends at its episode's next end (or the batch's)
        ends = np.flatnonzero(term[:, j] | trunc[:, j])
        for t in range(r.shape[0]):
            nxt = ends[ends >= t]
            assert same[t, j] == (not (nxt.size and trunc[nxt[0], j]))


def test_timeout_is_traced_one_program_runs_both():
    r, v, nv, term, trunc = _random_batch(2, t_len=13, n=3)
    args = [jnp.asarray(x, jnp.float32) for x in (r, v, nv)] + [term, trunc]
    both = jax.jit(jax.vmap(generalized_advantage_estimation, in_axes=(None,) * 7 + (0,)))(
        *args, 0.99, 0.95, jnp.array([0.0, 1.0]))
    np.testing.assert_allclose(both[0], generalized_advantage_estimation(*args, 0.99, 0.95, 0.0), atol=1e-6)
    np.testing.assert_allclose(both[1], generalized_advantage_estimation(*args, 0.99, 0.95, 1.0), atol=1e-6)
    assert not np.allclose(both[0], both[1])
