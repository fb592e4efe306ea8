"""`env_start`: where a run's N environments start their first episode. "sync" (0, the default)
starts every environment at step 0; "staggered" (1) counts U{0, ..., L - 1} steps as already passed
in each environment's first episode, so its first time limit comes that much earlier. Staggering
changes the step counters only (same reset states, same networks), an episode cut short is not
logged, and both levels run in one compiled program."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import sweep
from experiments.spec import hp_to_json
from mmpo_jax import config, envs, rollout
from mmpo_jax.networks import make_networks

from tests.toy import grid_fn, toy_static


def _tree_equal(a, b):
    return all(np.array_equal(x, y, equal_nan=True) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_offsets_are_zero_in_sync_and_spread_over_the_episode_when_staggered():
    key = jax.random.PRNGKey(0)
    assert np.all(np.asarray(rollout.start_offsets(key, 64, 50, jnp.float32(0.0))) == 0)
    u = np.asarray(rollout.start_offsets(key, 64, 50, jnp.float32(1.0)))
    assert u.dtype == np.int32 and u.min() >= 0 and u.max() <= 49
    assert len(np.unique(u)) > 20  # spread out, not one shared phase


def test_staggering_moves_only_the_step_counters_and_marks_shortened_episodes():
    env = envs.make("point_mass")
    key = jax.random.PRNGKey(3)
    sync = rollout.init_collector(env, key, 16)
    assert _tree_equal(sync, rollout.init_collector(env, key, 16, jnp.float32(0.0)))
    assert np.all(np.asarray(sync.env.steps) == 0) and np.all(np.asarray(sync.ep_return) == 0)
    stag = rollout.init_collector(env, key, 16, jnp.float32(1.0))
    u = np.asarray(stag.env.steps)
    np.testing.assert_array_equal(u, np.asarray(rollout.start_offsets(jax.random.fold_in(key, 1), 16, 50,
                                                                      jnp.float32(1.0))))
    assert _tree_equal((stag.env.inner, stag.env.obs, stag.env.key, stag.obs_rms, stag.reward_scaler),
                       (sync.env.inner, sync.env.obs, sync.env.key, sync.obs_rms, sync.reward_scaler))
    np.testing.assert_array_equal(np.isnan(np.asarray(stag.ep_return)), u > 0)


def test_a_staggered_first_episode_ends_early_and_unlogged_later_ones_are_logged():
    env = envs.make("point_mass")  # no termination: every episode ends at the 50-step limit
    nets = make_networks(env.observation_size, env.action_size)
    policy, _ = nets.init(jax.random.PRNGKey(0))
    col = rollout.init_collector(env, jax.random.PRNGKey(1), 16, jnp.float32(1.0))
    u = np.asarray(col.env.steps)
    _, tr = rollout.collect(env, nets, policy, col, jax.random.PRNGKey(2), jnp.float32(0.99), 120)
    trunc, logged = np.asarray(tr.truncated), np.asarray(tr.episode_done)
    ret, reward = np.asarray(tr.episode_return), np.asarray(tr.reward)
    assert not np.asarray(tr.terminated).any()
    for i in range(16):
        ends = np.flatnonzero(trunc[:, i])
        np.testing.assert_array_equal(ends, np.arange(49 - u[i], 120, 50))  # first limit u_i early
        np.testing.assert_array_equal(np.flatnonzero(logged[:, i]), ends[1:] if u[i] else ends)
        for end in ends[1:]:  # a whole episode's logged return is the sum of its 50 rewards
            assert ret[end, i] == pytest.approx(reward[end - 49:end + 1, i].sum(), rel=1e-5)
        assert ret[ends[0], i] == (0.0 if u[i] else pytest.approx(reward[:50, i].sum(), rel=1e-5))


@pytest.mark.parametrize("name,bad", [("env_start", "random"), ("timeout", "never")])
def test_selector_parses_by_name_for_every_algorithm_and_earlier_runs_keep_their_identity(name, bad):
    """The selectors every algorithm reads (`env_start`; `timeout`, tests/test_timeout.py)."""
    zero, one = config.SELECTORS[name]
    spec = sweep.parse(["env=point_mass", f"{name}={zero},{one}", "out=/tmp/unused-dir"])
    g = spec.groups[0]
    assert [p[name] for p in g.points] == [0.0, 1.0] and f"{name}={one}" in g.labels[1]
    assert name not in hp_to_json(g.points[0]) and hp_to_json(g.points[1])[name] == 1.0
    for algo in config.ALGOS:
        assert name in config.ALGO_HPARAMS[algo] and getattr(config.default_hparams(algo), name) == 0.0
    with pytest.raises(sweep.UsageError, match=f"valid choices: {zero}, {one}"):
        sweep.parse([f"{name}={bad}"])


@pytest.mark.slow
def test_both_levels_run_in_one_program_and_sync_is_unchanged():
    """One trace for a grid of both levels; its sync member equals a run of an all-sync grid (the
    staggered member does not change its neighbour), and the staggered member starts from the same
    networks and reset states but learns from different batches."""
    static = toy_static("mmpo")
    train, traces = grid_fn(static)
    hp = lambda starts: jax.tree.map(lambda *x: jnp.stack(x), *[  # noqa: E731
        config.default_hparams("mmpo", env_start=s).as_arrays() for s in starts])
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    (mixed, m_mixed), (both_sync, m_sync) = train(hp([0.0, 1.0]), keys), train(hp([0.0, 0.0]), keys)
    assert len(traces) == 1
    first = lambda tree, c: jax.tree.map(lambda x: x[c], tree)  # noqa: E731
    assert _tree_equal(first(mixed, 0), first(both_sync, 0)) and _tree_equal(first(m_mixed, 0), first(m_sync, 0))
    assert not _tree_equal(first(mixed.algo.policy, 1), first(both_sync.algo.policy, 1))
    assert not np.array_equal(np.asarray(m_mixed["episodes"][1]), np.asarray(m_sync["episodes"][1]))
