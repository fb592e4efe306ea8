"""`Env.step_batch`'s auto-reset modes (envs.RESETS): "lazy" (what training uses on one device)
gives vmap(env.step)'s states and results exactly while computing the batch's resets only in steps
where an episode ended; "none" leaves ended episodes unreset; `api.plan` picks per device count."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpo_jax import envs

N, T = 6, 60


def _toy(**kw):
    return envs.make("point_mass", terminate_distance=1.2, episode_length=13, **kw)


def _scan(env, step, actions, key=0):
    """States' leaves and results after every step of `step(states, actions)` from N reset envs."""
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(key), N))

    def body(s, a):
        s, r = step(s, a)
        return s, (s, r)

    return jax.jit(lambda a: jax.lax.scan(body, states, a)[1])(actions)


def _actions(env, key=1):
    return jax.random.uniform(jax.random.PRNGKey(key), (T, N, env.action_size), minval=-1.0, maxval=1.0)


def _assert_same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_lazy_resets_equal_vmap_of_step_bit_for_bit():
    """Terminations and time limits at different steps of different envs, steps with and without an
    ended episode: every state leaf and result of "lazy" and "always" equals vmap(env.step)'s."""
    env = _toy()
    actions = _actions(env)
    expect = _scan(env, jax.vmap(env.step), actions)
    _, res = expect
    done = np.asarray(res.terminated | res.truncated)
    assert done.any(axis=1).sum() >= 3 and not done.any(axis=1).all()  # both kinds of step occur
    assert np.asarray(res.terminated).any() and np.asarray(res.truncated).any()
    for resets in ("lazy", "always"):
        _assert_same(_scan(env, lambda s, a: env.step_batch(s, a, resets), actions), expect)


class _CountingToy(envs.PointMass):
    """The toy, counting its reset computations (a host callback inside `_reset_inner`)."""

    calls = []

    def _reset_inner(self, key):
        jax.debug.callback(lambda: self.calls.append(1))
        return super()._reset_inner(key)


def test_lazy_resets_are_computed_only_in_steps_where_an_episode_ended():
    """The batch's resets run once per step with an ended episode ("lazy"), every step ("always")."""
    env = _CountingToy(episode_length=13, terminate_distance=1.2)
    actions = _actions(env)
    counts = {}
    for resets in ("lazy", "always"):
        env.calls.clear()
        _, res = jax.block_until_ready(_scan(env, lambda s, a, r=resets: env.step_batch(s, a, r), actions))
        counts[resets] = len(env.calls) - 1  # the initial vmapped reset runs its callback once
    steps_with_end = int(np.asarray(res.terminated | res.truncated).any(axis=1).sum())
    assert counts == {"lazy": steps_with_end, "always": T}
    assert steps_with_end < T


def test_no_resets_keep_each_env_in_its_first_episode():
    """"none": the results equal vmap(step)'s up to and including each env's first episode end;
    afterwards the env is not reset (its step counter runs past the limit)."""
    env = _toy()
    actions = _actions(env)
    (_, ref), (states, res) = _scan(env, jax.vmap(env.step), actions), _scan(
        env, lambda s, a: env.step_batch(s, a, "none"), actions)
    first_end = np.argmax(np.asarray(ref.terminated | ref.truncated), axis=0)  # [N]
    live = np.arange(T)[:, None] <= first_end[None, :]
    np.testing.assert_array_equal(np.asarray(res.reward)[live], np.asarray(ref.reward)[live])
    np.testing.assert_array_equal(np.asarray(states.steps)[-1], np.full(N, T))


def test_batched_step_resets_lazily_under_outer_vmaps_with_the_same_bits():
    """batched_step(env, "lazy") under a vmap over runs (one flat batch, one cond) equals nested
    vmap(vmap(env.step))."""
    env = _toy()
    r = 3
    flat = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), r * N))
    states = jax.tree.map(lambda x: x.reshape((r, N) + x.shape[1:]), flat)
    acts = jax.random.uniform(jax.random.PRNGKey(2), (T, r, N, env.action_size), minval=-1.0, maxval=1.0)

    def roll(step):
        return jax.jit(lambda a: jax.lax.scan(lambda s, x: (lambda o: (o[0], o))(step(s, x)), states, a)[1])(acts)

    _assert_same(roll(jax.vmap(envs.batched_step(env, "lazy"))), roll(jax.vmap(jax.vmap(env.step))))


def test_bad_resets_value_names_the_choices():
    env = _toy()
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    with pytest.raises(ValueError, match="resets='sometimes'; expected one of lazy, always, none"):
        env.step_batch(s, jnp.zeros((2, 2)), "sometimes")


def test_plan_resets_lazily_on_one_device():
    from mmpo_jax import api
    from mmpo_jax.config import StaticConfig

    static = StaticConfig(task="point_mass", num_envs=4, steps_per_iter=64, minibatch_size=16, epochs=1,
                          total_steps=128)
    program = api.plan(static, [{}], [0, 1], devices=jax.local_devices()[:1])
    assert program.trainer.resets == "lazy"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["inverted_pendulum"])
def test_lazy_resets_of_an_mjx_task_equal_vmap_of_step(mjx, name):
    """An MJX task (brax State, MJX Data) through 200 steps of random actions at a 20-step limit
    (time limits and falls): the lazy rollout's every output equals the vmap(env.step) one's."""
    from tests.test_envs import TEST_LIMIT, rollout

    ref, actions = rollout(mjx, name, "random")
    keys = jax.random.split(jax.random.PRNGKey(0), actions.shape[1])
    lazy = mjx.rollout(name, keys, actions, resets="lazy", episode_length=TEST_LIMIT.get(name, 20))
    assert (ref.terminated | ref.truncated).any(axis=1).sum() > 5
    assert not (ref.terminated | ref.truncated).any(axis=1).all()
    for field in ref._fields:
        np.testing.assert_array_equal(getattr(lazy, field), getattr(ref, field), err_msg=field)
