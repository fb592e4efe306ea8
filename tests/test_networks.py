"""The LAPACK-free orthogonal initialiser, and the init it keeps from deadlocking on CPU."""

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpo_jax import networks


@pytest.mark.parametrize("shape", [(17, 64), (64, 64), (64, 6), (64, 1), (1, 64)])
def test_orthogonal_is_orthonormal_and_scaled(shape):
    w = np.asarray(networks.orthogonal(np.sqrt(2.0))(jax.random.PRNGKey(3), shape), np.float64)
    assert w.shape == shape
    small = w if shape[0] >= shape[1] else w.T  # columns of the taller orientation are orthonormal
    np.testing.assert_allclose(small.T @ small, 2.0 * np.eye(min(shape)), atol=2e-5)


def test_orthogonal_equals_qr_with_positive_diagonal():
    """Same Gaussian draw -> numpy's QR Q with the signs of diag(R) made positive (Haar measure)."""
    key, shape = jax.random.PRNGKey(7), (64, 11)
    a = np.asarray(jax.random.normal(key, shape, jnp.float32), np.float64)
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))
    np.testing.assert_allclose(np.asarray(networks.orthogonal(1.0)(key, shape)), q, atol=3e-5)
    wide = np.asarray(networks.orthogonal(0.5)(key, (11, 64)))
    np.testing.assert_allclose(wide, 0.5 * q.T, atol=3e-5)


def test_orthogonal_keys_differ_and_bad_shape():
    f = networks.orthogonal(1.0)
    assert not np.allclose(f(jax.random.PRNGKey(0), (8, 8)), f(jax.random.PRNGKey(1), (8, 8)))
    with pytest.raises(ValueError, match="2-D"):
        f(jax.random.PRNGKey(0), (2, 3, 4))


@pytest.mark.slow
def test_init_of_64_envs_does_not_deadlock_on_cpu(child_env):
    """jit(vmap(trainer.init)) of 2 runs x 64 inverted_pendulum envs hung forever on XLA:CPU while the
    networks used flax's QR-based orthogonal init (a LAPACK custom call beside the wide env reset).
    Run in a child with a time limit, so a regression fails instead of hanging the suite."""
    code = textwrap.dedent("""
        import jax, jax.numpy as jnp
        from mmpo_jax import config
        from mmpo_jax.train import make_trainer
        st = config.default_static("mmpo", task="inverted_pendulum", num_envs=64, total_steps=8192)
        tr = make_trainer(st)
        hps = jax.tree.map(lambda x: jnp.stack([x, x]), config.default_hparams("mmpo").as_arrays())
        s = jax.block_until_ready(jax.jit(jax.vmap(tr.init))(hps, jax.random.split(jax.random.PRNGKey(0), 2)))
        print("init done", s.collector.obs.shape if hasattr(s.collector, "obs") else "")
    """)
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240,
                             env=child_env())
    except subprocess.TimeoutExpired:
        pytest.fail("trainer init of 2 x 64 envs did not finish in 240 s (deadlock?)")
    assert out.returncode == 0 and "init done" in out.stdout, out.stderr[-2000:]
