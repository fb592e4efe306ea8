"""Training loop: vmap over seeds and grids equals separate runs, one compile per grid, every
algorithm on 1 and N environments, chunked runs equal one run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpo_jax import config
from mmpo_jax.train import make_train, make_trainer

from tests.toy import grid_fn, seeds_fn, toy_static

# vmapped and unvmapped programs batch their matmuls differently; after a few iterations of
# training the float32 results agree to about 1e-5 relative. We allow 1e-3 relative / 1e-4 absolute.
RTOL, ATOL = 1e-3, 1e-4
COMPARED = ("episode_return", "entropy", "kl", "loss_value")


def stack(trees):
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def assert_metrics_close(a, b, keys=COMPARED):
    for k in keys:
        if k in a:
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), rtol=RTOL, atol=ATOL, err_msg=k)


@pytest.mark.slow
def test_vmap_over_seeds_equals_separate_runs():
    static = toy_static()
    train = jax.jit(make_train(static))
    hp = config.default_hparams("mmpo").as_arrays()
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    _, batched = seeds_fn(static)(hp, keys)  # the program of the grid test's separate runs
    for i in range(2):
        _, single = train(hp, keys[i])
        assert_metrics_close(jax.tree.map(lambda x: x[i], batched), single)
    # and the seeds really differ
    assert not np.allclose(batched["entropy"][0], batched["entropy"][1]) or not np.allclose(
        batched["loss_value"][0], batched["loss_value"][1])


@pytest.mark.slow
def test_vmap_over_grid_equals_separate_runs_and_compiles_once():
    static = toy_static()
    fn, traces = grid_fn(static)
    hps = [config.default_hparams("mmpo", eps=e).as_arrays() for e in (1e-5, 0.05)]
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    _, grid = fn(stack(hps), keys)
    assert len(traces) == 1
    # a different grid of the same shape reuses the compiled program
    fn(stack([config.default_hparams("mmpo", eps=e, beta=-0.01).as_arrays() for e in (0.01, 0.02)]), keys)
    assert len(traces) == 1
    single_fn = seeds_fn(static)
    for i, hp in enumerate(hps):
        _, sep = single_fn(hp, keys)
        assert_metrics_close(jax.tree.map(lambda x: x[i], grid), sep)
    # the two eps values give different training
    assert not np.allclose(grid["kl"][0], grid["kl"][1])


@pytest.mark.slow
def test_chunked_run_equals_one_run():
    # one environment: rollout length 256 (the other tests use 8 envs of 32 steps)
    static = toy_static(num_envs=1, total_steps=4 * 256)
    t = make_trainer(static)
    hp = config.default_hparams("mmpo").as_arrays()
    run = jax.jit(t.run, static_argnums=2)
    s0 = t.init(hp, jax.random.PRNGKey(2))
    s_full, m_full = run(s0, hp, 4)
    s_a, m_a = run(s0, hp, 2)  # two chunks of one program
    s_b, m_b = run(s_a, hp, 2)
    joined = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), m_a, m_b)
    for k in m_full:
        np.testing.assert_array_equal(np.asarray(m_full[k]), np.asarray(joined[k]), err_msg=k)
    assert int(s_b.iteration) == 4
    chex_equal = jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b, equal_nan=True)), s_full, s_b)
    assert all(jax.tree.leaves(chex_equal))


def test_invalid_static_config_is_rejected():
    with pytest.raises(config.ConfigError, match="minibatch_size=100"):
        toy_static(minibatch_size=100)
    with pytest.raises(config.ConfigError, match="num_envs=7"):
        toy_static(num_envs=7)
    with pytest.raises(config.ConfigError, match="unknown task 'nope'.*halfcheetah"):
        config.default_static("mmpo", "nope")
    with pytest.raises(config.ConfigError, match="unknown algo 'sac'"):
        config.default_static("sac", "hopper")
    with pytest.raises(config.ConfigError, match="eps=-1"):
        config.default_hparams("mmpo", eps=-1)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["mmpo", "ppo", "trpo"])
def test_learner_unroll_keeps_the_arithmetic(algo):
    """StaticConfig.learner_unroll (the minibatch scan's unroll, a GPU lever) trains the same run."""
    hp = config.default_hparams(algo).as_arrays()
    key = jax.random.PRNGKey(3)
    _, one = jax.jit(make_train(toy_static(algo)))(hp, key)
    _, four = jax.jit(make_train(toy_static(algo, learner_unroll=4)))(hp, key)
    assert_metrics_close(one, four)
    np.testing.assert_allclose(np.asarray(one["loss_value"]), np.asarray(four["loss_value"]), rtol=RTOL)
    with pytest.raises(config.ConfigError, match="learner_unroll=0.*integer >= 1"):
        toy_static(algo, learner_unroll=0)


@pytest.mark.slow
def test_diverged_run_keeps_its_last_finite_parameters():
    """A run that goes NaN (f-PPO alpha=5 at lr=0.99 on the toy task) stays flagged but is frozen at
    the last finite parameters and optimizer states, so it keeps acting with finite actions."""
    static = toy_static("fppo", total_steps=4 * 256)
    t = make_trainer(static)
    hp = config.default_hparams("fppo", alpha=5.0, lr=0.99).as_arrays()
    s0 = t.init(hp, jax.random.PRNGKey(0))
    run = jax.jit(t.run, static_argnums=2)
    final, m = run(s0, hp, 4)
    nan = np.asarray(m["nan"])
    assert nan[-1] == 1.0, "alpha=5 with lr=0.99 should diverge on the toy task"
    first = int(np.argmax(nan > 0))  # the iteration whose update was not finite
    before = run(s0, hp, first)[0] if first else s0
    assert bool(final.nan)
    for a, b in zip(jax.tree.leaves(final.algo), jax.tree.leaves(before.algo)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(final.algo))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(final.collector)
               if jnp.issubdtype(x.dtype, jnp.floating))
