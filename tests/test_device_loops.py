"""device_loops.opaque: the same bits for every dtype, a run-time zero the tracer cannot fold, and a
training run that is bit-identical with it on and off (it only changes what XLA may turn into a copy)."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpo_jax import config, device_loops
from mmpo_jax.train import make_train

from tests.toy import toy_static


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


def test_on_device_wraps_a_scan_body_without_changing_it():
    body = lambda c, x: (c + x, 2.0 * x)  # noqa: E731
    xs, z = jnp.arange(5.0), device_loops.runtime_zero(jnp.int32(3))
    ref = jax.lax.scan(body, 0.0, xs)
    for inputs, xors in ((True, 2), (False, 1)):
        wrapped = device_loops.on_device(z, body, inputs)
        got = jax.lax.scan(wrapped, 0.0, xs)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert str(jax.make_jaxpr(lambda x: jax.lax.scan(wrapped, 0.0, x))(xs)).count("xor") == xors
    assert device_loops.on_device(None, body) is body


def _on_and_off(algo):
    """One toy training run with `opaque` on and one with it off: (xor counts of the two traced
    programs, (metrics, state) on, (metrics, state) off)."""
    hp = config.default_hparams(algo).as_arrays()
    key = jax.random.PRNGKey(5)
    static = toy_static(algo)  # the program tests/test_train.py compiles too (shared compilation cache)
    xors = [str(jax.make_jaxpr(make_train(static, opaque_copies=o))(hp, key)).count("xor") for o in (True, False)]
    state_on, on = jax.jit(make_train(static))(hp, key)
    state_off, off = jax.jit(make_train(static, opaque_copies=False))(hp, key)
    return xors, (on, state_on), (off, state_off)


def _leaves(metrics, state):
    def data(a):  # typed PRNG keys as their uint32 words
        return jax.random.key_data(a) if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key) else a

    return [(k, np.asarray(metrics[k])) for k in metrics] + [
        ("state", np.asarray(data(a))) for a in jax.tree.leaves(state)]


def assert_same_training(algo, exact):
    """`opaque` on and off trace different programs and train alike: bit for bit (`exact`), else to
    float32 rounding (NaN where NaN; the tolerance of tests/test_train.py)."""
    xors, on, off = _on_and_off(algo)
    assert xors[0] > xors[1]  # the switch changes the traced program
    for (k, a), (_, b) in zip(_leaves(*on), _leaves(*off)):
        if exact:
            np.testing.assert_array_equal(a, b, err_msg=k)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4, err_msg=k)  # as tests/test_train.py


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "trpo"])
def test_training_is_the_same_with_and_without(algo):
    """Each algorithm's minibatch loops, the rollout, GAE and the iteration metrics go through
    `opaque`; switching it off (`make_train(..., opaque_copies=False)`) trains alike. Under the suite's
    compile-time XLA flags (tests/conftest.py) fusions may round differently, so: to float32 rounding.
    MMPO: bit for bit, in the test below."""
    assert_same_training(algo, exact=False)


@pytest.mark.slow
def test_training_is_bit_identical_with_and_without_under_xlas_default_flags(child_env):
    """The same bits, on and off, where XLA compiles as it does for a user (no XLA_FLAGS): MMPO, in a
    child process."""
    p = subprocess.run([sys.executable, os.path.abspath(__file__), "mmpo"], env=child_env({"XLA_FLAGS": ""}),
                       capture_output=True, text=True, timeout=600, check=False)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    assert "bit-identical: mmpo" in p.stdout



@pytest.mark.slow
@pytest.mark.parametrize("algo", ["mmpo", "ppo_kl", "trpo"])
def test_the_training_loops_update_equals_the_algorithms_own(algo):
    """`Trainer.update` (the training loop's copy of the learner loop, through `on_device`) and
    `Algorithm.update` (`base.learn`) give the same bits."""
    from mmpo_jax.train import make_trainer

    hp = config.default_hparams(algo).as_arrays()
    trainer = make_trainer(toy_static(algo, total_steps=4 * 256))
    state = trainer.init(hp, jax.random.PRNGKey(7)).replace(iteration=jnp.int32(1))
    batch = trainer.collect(state, hp, jax.random.PRNGKey(8))[2]
    key, progress = jax.random.PRNGKey(9), jnp.float32(1) / trainer.static.num_iterations
    ours = jax.jit(trainer.update)(state, batch, hp, key)
    theirs = jax.jit(trainer.algorithm.update)(state.algo, batch, hp, key, progress)
    assert "xor" in str(jax.make_jaxpr(trainer.update)(state, batch, hp, key))
    assert "xor" not in str(jax.make_jaxpr(trainer.algorithm.update)(state.algo, batch, hp, key, progress))
    assert sorted(ours[1]) == sorted(theirs[1])
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


if __name__ == "__main__":  # the child of test_training_is_bit_identical_with_and_without_under_xlas_default_flags
    for name in sys.argv[1:]:
        assert_same_training(name, exact=True)
        print(f"bit-identical: {name}")
