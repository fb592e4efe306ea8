"""device_loops.opaque: the same bits for every dtype, a run-time zero the tracer cannot fold, and a
training run that is bit-identical with it on and off (it only changes what XLA may turn into a copy)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpo_jax import config, device_loops
from mmpo_jax.train import make_train

from tests.test_train import toy_static


def test_opaque_keeps_every_bit():
    f32 = jnp.asarray([0.0, -0.0, 1.5, -np.inf, np.inf, np.nan, 1e-45, -3.4e38], jnp.float32)
    tree = {"f": f32, "i": jnp.asarray([-7, 0, 2**31 - 1], jnp.int32), "b": jnp.asarray([True, False]),
            "u8": jnp.asarray([0, 255], jnp.uint8), "h": jnp.asarray([1.0, -2.0], jnp.bfloat16), "none": None}
    out = jax.jit(lambda z, t: device_loops.opaque(z, t))(device_loops.runtime_zero(jnp.int32(5)), tree)
    for k in ("f", "i", "b", "u8", "h"):
        assert out[k].dtype == tree[k].dtype and out[k].shape == tree[k].shape
        np.testing.assert_array_equal(np.asarray(out[k]).view(np.uint8), np.asarray(tree[k]).view(np.uint8), err_msg=k)
    assert out["none"] is None
    key = jax.random.key(0)  # typed PRNG keys pass through untouched
    assert device_loops.opaque(jnp.int32(0), key) is key


def test_runtime_zero_is_zero_and_traced():
    for x in (jnp.int32(0), jnp.int32(41), jnp.float32(0.25), jnp.float32(np.nan)):
        assert int(jax.jit(device_loops.runtime_zero)(x)) == 0
    assert int(device_loops.runtime_zero(jnp.int32(-1))) == 1  # not a constant: it reads its input
    jaxpr = str(jax.make_jaxpr(lambda i, x: device_loops.opaque(device_loops.runtime_zero(i), x))(
        jnp.int32(3), jnp.ones(4)))
    assert "xor" in jaxpr and "lt" in jaxpr


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["mmpo", "ppo", "trpo"])
def test_training_is_bit_identical_with_and_without(algo, monkeypatch):
    """Each algorithm's minibatch loops, the rollout and the iteration metrics go through `opaque`;
    switching it off (MMPO_JAX_OPAQUE_COPIES=0, read at trace time) gives the same bits."""
    hp = config.default_hparams(algo).as_arrays()
    key = jax.random.PRNGKey(5)
    static = toy_static(algo)  # the program tests/test_train.py compiles too (shared compilation cache)
    jaxpr_on = str(jax.make_jaxpr(make_train(static))(hp, key))
    state_on, on = jax.jit(make_train(static))(hp, key)
    monkeypatch.setenv(device_loops.OPT_OUT, "0")
    assert not device_loops.enabled()
    jaxpr_off = str(jax.make_jaxpr(make_train(static))(hp, key))
    state_off, off = jax.jit(make_train(static))(hp, key)
    assert jaxpr_on.count("xor") > jaxpr_off.count("xor")  # the switch changes the traced program
    for k in on:
        np.testing.assert_array_equal(np.asarray(on[k]), np.asarray(off[k]), err_msg=k)
    for a, b in zip(jax.tree.leaves(state_on), jax.tree.leaves(state_off)):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
