"""The learner's shared pieces (mmpo_jax.algorithms.base): the epochs x minibatches loop and Adam."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mmpo_jax.algorithms import base


def test_minibatch_epochs_partitions_the_batch_every_epoch():
    """Each epoch visits every row exactly once, in minibatches of K, in a fresh order per epoch."""
    b, k, epochs = 48, 8, 3
    data = {"row": jnp.arange(b), "twice": 2.0 * jnp.arange(b)[:, None]}

    def body(carry, mb):
        return carry + 1, mb

    steps, seen = base.minibatch_epochs(body, 0, data, k, epochs, jax.random.PRNGKey(0))
    assert int(steps) == epochs * b // k
    rows = np.asarray(seen["row"])
    assert rows.shape == (epochs, b // k, k)
    for e in range(epochs):
        np.testing.assert_array_equal(np.sort(rows[e].ravel()), np.arange(b))
    assert not np.array_equal(rows[0], rows[1])
    # fields stay aligned: every minibatch row carries its own values
    np.testing.assert_array_equal(np.asarray(seen["twice"])[..., 0], 2.0 * rows)


def test_flat_adam_step_equals_optax_adam_per_leaf():
    """`adam_step` (moments kept flat) follows optax's per-leaf Adam over several steps."""
    params = {"w": jnp.ones((3, 2)), "b": jnp.zeros(2), "log_std": jnp.full(2, -0.5)}
    ref_opt = optax.scale_by_adam(eps=base.ADAM_EPS)
    state, ref_state, ref = base.adam().init(params), ref_opt.init(params), params
    p = params
    for i in range(4):
        g = jax.tree.map(lambda x: jnp.sin(x + i) + 0.1 * i, p)
        p, state = base.adam_step(p, g, state, jnp.float32(3e-4))
        u, ref_state = ref_opt.update(g, ref_state, ref)
        ref = jax.tree.map(lambda x, d: x - 3e-4 * d, ref, u)
    for name in params:
        np.testing.assert_allclose(np.asarray(p[name]), np.asarray(ref[name]), rtol=1e-6, atol=1e-7)
        assert not np.allclose(np.asarray(p[name]), np.asarray(params[name]))
