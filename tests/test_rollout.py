"""rollout.collect: the runs axis made explicit under vmap (one flat env batch carried by the scan),
its pack / log_prob_after options, and the Transition packing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpo_jax import device_loops, envs, rollout
from mmpo_jax.networks import make_networks

STEPS = 40  # point_mass episodes are 25 steps here: every run resets at least once


def _setup(runs=4, num_envs=3):
    env = envs.make("point_mass", episode_length=25)
    nets = make_networks(env.observation_size, env.action_size)
    keys = jax.random.split(jax.random.PRNGKey(0), runs)
    policy = jax.vmap(lambda k: nets.init(k)[0])(keys)
    policy = policy.replace(log_std=policy.log_std + jnp.linspace(-0.5, 0.5, runs)[:, None])
    collector = jax.vmap(lambda k: rollout.init_collector(env, k, num_envs))(jax.random.split(keys[0], runs))
    gamma = jnp.linspace(0.9, 0.99, runs)
    step_keys = jax.random.split(jax.random.PRNGKey(3), runs)
    zero = device_loops.runtime_zero(jnp.arange(runs))
    return env, nets, (policy, collector, step_keys, gamma, zero)


def _collect(env, nets, **opts):
    def one(policy, collector, key, gamma, zero):
        return rollout.collect(env, nets, policy, collector, key, gamma, STEPS, zero=zero, **opts)
    return one


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _assert_same(a, b, tol=0.0):
    la, lb = _leaves(a), _leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        if tol:
            np.testing.assert_allclose(x, y, rtol=tol, atol=tol)
        else:
            np.testing.assert_array_equal(x, y)


def test_each_run_as_if_alone():
    """Run i of a vmapped batch of R runs gets what it gets in a batch of its own (to rounding: the
    CPU's vector code for a batch of 4 and of 1 may round the last bit apart)."""
    env, nets, args = _setup()
    fn = jax.jit(jax.vmap(_collect(env, nets)))
    together = fn(*args)
    assert float(jnp.sum(together[1].episode_done)) >= 4 * 3  # the auto-reset was exercised
    for i in range(4):
        alone = fn(*jax.tree.map(lambda x: x[i:i + 1], args))
        _assert_same(jax.tree.map(lambda x: x[i:i + 1], together), alone, tol=1e-5)


def test_nested_vmaps_equal_one_vmap():
    """vmap(vmap(collect)) over [2, 2] runs gives the [4]-run results (the axes merge into one)."""
    env, nets, args = _setup()
    flat = jax.jit(jax.vmap(_collect(env, nets)))(*args)
    nested = jax.jit(jax.vmap(jax.vmap(_collect(env, nets))))(
        *jax.tree.map(lambda x: x.reshape((2, 2) + x.shape[1:]), args))
    _assert_same(flat, jax.tree.map(lambda x: x.reshape((4,) + x.shape[2:]), nested))


def test_unbatched_call_shapes():
    """Without vmap, collect is one run: Transition [STEPS, N, ...], Collector [N]."""
    env, nets, args = _setup()
    collector, traj = jax.jit(_collect(env, nets))(*jax.tree.map(lambda x: x[0], args))
    assert traj.obs.shape == (STEPS, 3, env.observation_size)
    assert traj.action.shape == (STEPS, 3, env.action_size)
    assert traj.log_prob.shape == traj.episode_done.shape == (STEPS, 3)
    assert traj.episode_done.dtype == jnp.bool_
    assert collector.ep_return.shape == (3,)
    assert jax.tree.leaves(collector.env)[0].shape[0] == 3


@pytest.mark.parametrize("opts", [{"pack": True}, {"log_prob_after": True},
                                  {"pack": True, "log_prob_after": True}])
def test_options_give_the_same_values(opts):
    env, nets, args = _setup()
    base = jax.jit(jax.vmap(_collect(env, nets)))(*args)
    other = jax.jit(jax.vmap(_collect(env, nets, **opts)))(*args)
    _assert_same(base[0], other[0])
    for name in rollout.Transition._fields:
        a, b = getattr(base[1], name), getattr(other[1], name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        if name == "log_prob" and opts.get("log_prob_after"):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)  # one batched matmul vs per step
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)


def test_pack_roundtrip():
    tr = rollout.Transition(obs=jnp.arange(12.0).reshape(2, 3, 2), action=-jnp.ones((2, 3, 1)), log_prob=None,
                            reward=jnp.full((2, 3), 0.5), scaled_reward=jnp.zeros((2, 3)),
                            terminated=jnp.array([[True, False, True]] * 2), truncated=jnp.zeros((2, 3), bool),
                            next_obs=jnp.ones((2, 3, 2)), episode_return=jnp.full((2, 3), 7.0),
                            episode_done=jnp.ones((2, 3), bool))
    packed = rollout.pack_transition(tr, batch_ndim=2)
    assert packed.shape == (2, 3, 2 + 1 + 1 + 1 + 1 + 1 + 2 + 1 + 1)
    back = rollout.unpack_transition(packed[None], tr, batch_ndim=2)  # a leading time axis, as the scan stacks
    assert back.log_prob is None
    for name in rollout.Transition._fields:
        if getattr(tr, name) is not None:
            np.testing.assert_array_equal(getattr(back, name)[0], getattr(tr, name), err_msg=name)
            assert getattr(back, name).dtype == getattr(tr, name).dtype
