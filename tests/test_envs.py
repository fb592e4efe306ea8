"""Tests for mmpo_jax.envs (CPU).

MJX compiles take ~15-40 s per task on a 2-core CPU, so each task is compiled ONCE per test run:
conftest's session fixture `mjx` holds a jitted `rollout(keys [N, 2], actions [T, N, A])` that
resets N envs and scans T vmapped steps. Actions are an input, so random, periodic and constant
action patterns (and other files' tests of the same task) reuse the same executable.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpo_jax import envs

# Observation / action sizes as documented in docs/ENVIRONMENTS.md (brax MJX versions).
SIZES = {
    "halfcheetah": (17, 6),
    "hopper": (11, 3),
    "inverted_double_pendulum": (8, 1),  # gym: 11
    "inverted_pendulum": (4, 1),
    "reacher": (11, 2),
    "swimmer": (8, 2),
    "walker2d": (17, 6),
    "point_mass": (2, 2),
}
# Short limits for the tests (20 steps); reacher and the toy keep their default (50), spelt out so
# that other files' tests of these tasks (same make arguments) share the compiled rollout.
TEST_LIMIT = {"reacher": 50, "point_mass": 50}
N_ENVS, T_STEPS = 4, 200


def built(mjx, name):
    """The task at the tests' time limit (TEST_LIMIT) and its compiled rollout (conftest's `mjx`)."""
    return mjx.env(name, episode_length=TEST_LIMIT.get(name, 20))


def pattern_actions(name, env, rng):
    t = np.arange(T_STEPS)[:, None, None]
    if name == "swimmer":  # travelling wave: joint 2 lags joint 1 by a quarter period
        dt = float(env.brax_env.dt)
        w = 2 * np.pi / 1.5
        a = np.concatenate([np.sin(w * dt * t), np.sin(w * dt * t - np.pi / 2)], -1)
        return np.broadcast_to(a, (T_STEPS, N_ENVS, 2))
    if name in ("hopper", "walker2d"):  # constant full torque: falls over
        return np.ones((T_STEPS, N_ENVS, env.action_size))
    return np.zeros((T_STEPS, N_ENVS, env.action_size))


_ROLLOUTS = {}


def rollout(mjx, name, kind, seed=0):
    """N_ENVS envs for T_STEPS steps of random or patterned actions (computed once per process)."""
    if (name, kind, seed) not in _ROLLOUTS:
        env = built(mjx, name)
        rng = np.random.default_rng(seed)
        if kind == "random":
            actions = rng.uniform(-1, 1, (T_STEPS, N_ENVS, env.action_size))
        else:
            actions = pattern_actions(name, env, rng)
        actions = np.asarray(actions, np.float32)
        keys = jax.random.split(jax.random.PRNGKey(seed), N_ENVS)
        r = mjx.rollout(name, keys, actions, episode_length=TEST_LIMIT.get(name, 20))
        _ROLLOUTS[name, kind, seed] = r, actions
    return _ROLLOUTS[name, kind, seed]


# the MJX tasks compile their rollout (slow); the toy does not
ALL = [pytest.param(n, marks=pytest.mark.slow) for n in envs.NAMES] + list(envs.TOY_NAMES)


@pytest.mark.parametrize("name", ALL)
def test_steps_finite_with_documented_sizes(mjx, name):
    env = built(mjx, name)
    assert (env.observation_size, env.action_size) == SIZES[name]
    r, _ = rollout(mjx, name, "random")
    assert r.obs.shape == (T_STEPS, N_ENVS, SIZES[name][0])
    for x in (r.init_obs, r.reward, r.final_obs, r.obs, r.q):
        assert np.all(np.isfinite(x)), name
    assert r.reward.dtype == np.float32 and r.terminated.dtype == bool
    assert np.all(r.init_steps == 0)


@pytest.mark.parametrize("name", ALL)
def test_resets_with_different_keys_differ(mjx, name):
    r, _ = rollout(mjx, name, "random")
    for i in range(N_ENVS):
        for j in range(i + 1, N_ENVS):
            assert not np.allclose(r.init_obs[i], r.init_obs[j])


@pytest.mark.parametrize("name", ALL)
def test_time_limit_and_auto_reset(mjx, name):
    env = built(mjx, name)
    limit = env.episode_length
    assert limit == (50 if name in ("reacher", "point_mass") else TEST_LIMIT.get(name, 20))
    n_trunc = 0
    for kind in ("random", "pattern"):
        r, _ = rollout(mjx, name, kind)
        done = r.terminated | r.truncated
        assert not np.any(r.terminated & r.truncated)
        prev_steps = np.concatenate([r.init_steps[None], r.steps[:-1]], 0)
        # Truncation exactly when the limit is reached without termination.
        np.testing.assert_array_equal(r.truncated, (prev_steps + 1 == limit) & ~r.terminated)
        np.testing.assert_array_equal(r.steps, np.where(done, 0, prev_steps + 1))
        # final_obs is the pre-reset observation; state.obs is the reset one where done.
        np.testing.assert_array_equal(r.final_obs[~done], r.obs[~done])
        for t, i in zip(*np.nonzero(done)):
            assert not np.allclose(r.final_obs[t, i], r.obs[t, i])
            # fresh initial state: differs from this env's first initial state and from every
            # other reset of the rollout
            assert not np.allclose(r.obs[t, i], r.init_obs[i])
        resets = r.obs[done]
        assert len({tuple(np.round(x, 6)) for x in resets}) == len(resets)
        n_trunc += int(r.truncated.sum())
    assert n_trunc > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", envs.NAMES)
def test_default_episode_limits(mjx, name):
    env = mjx.env(name)
    assert env.episode_length == (50 if name == "reacher" else 1000)
    assert env.name == name


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hopper", "walker2d"])
def test_falling_terminates(mjx, name):
    n_term = 0
    for kind in ("random", "pattern"):
        r, _ = rollout(mjx, name, kind)
        assert not np.any(r.terminated & r.truncated)
        n_term += int(r.terminated.sum())
        # fallen: the final (pre-reset) state is unhealthy; the reset state is upright again
        for t, i in zip(*np.nonzero(r.terminated)):
            assert r.steps[t, i] == 0
    assert n_term > 0


@pytest.mark.slow
@pytest.mark.xdist_group("mjx-swimmer")
def test_swimmer_travelling_wave_moves_forward(mjx):
    r, _ = rollout(mjx, "swimmer", "pattern")
    x_vel = r.final_obs[..., 3]  # qvel[0]: slider1 (x) velocity
    assert np.all(x_vel.mean(0) > 0.02), x_vel.mean(0)
    assert r.reward.mean() > 0.02


@pytest.mark.slow
@pytest.mark.xdist_group("mjx-swimmer")
def test_swimmer_mjx_matches_mujoco_c(mjx):
    """The MJX fluid model (density 4000, viscosity 0.1) follows MuJoCo's C implementation."""
    import mujoco

    env = built(mjx, "swimmer")
    r, actions = rollout(mjx, "swimmer", "pattern")
    m = env.sys.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = r.init_q[0], r.init_qd[0]
    for t in range(env.episode_length - 1):  # r.q at the last step is the reset state
        d.ctrl[:] = actions[t, 0]
        for _ in range(env.brax_env._n_frames):
            mujoco.mj_step(m, d)
        np.testing.assert_allclose(d.qpos, r.q[t, 0], atol=2e-3)


def test_unknown_name_lists_names():
    with pytest.raises(ValueError) as err:
        envs.make("ant")
    for name in envs.NAMES + envs.TOY_NAMES:
        assert name in str(err.value)


@pytest.mark.slow
def test_solver_options_passthrough():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        default = envs.make("hopper")
        brax_own = envs.make("hopper", ls_iterations=None)
        both = envs.make("hopper", solver_iterations=2, ls_iterations=4)
    assert envs.DEFAULT_LS_ITERATIONS == 8
    assert (default.sys.opt.iterations, default.sys.opt.ls_iterations) == (4, 8)
    assert (brax_own.sys.opt.iterations, brax_own.sys.opt.ls_iterations) == (4, 50)
    assert (both.sys.opt.iterations, both.sys.opt.ls_iterations) == (2, 4)
    envs.make("point_mass")  # the default solver option does not apply to the toy
    with pytest.raises(ValueError):
        envs.make("point_mass", ls_iterations=4)


@pytest.mark.slow
def test_default_solver_iteration_caps():
    """envs.DEFAULT_SOLVER_ITERATIONS caps IP at 1, Reacher at 2 and Swimmer at 3 (brax: 100, 100, 8);
    None keeps brax's; a bad value is refused naming it and the choices."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, cap, brax in (("inverted_pendulum", 1, 100), ("reacher", 2, 100), ("swimmer", 3, 8)):
            assert envs.make(name).sys.opt.iterations == cap == envs.DEFAULT_SOLVER_ITERATIONS[name]
            own = envs.make(name, solver_iterations=None)
            assert own.sys.opt.iterations == brax == own.brax_solver_iterations
        with pytest.raises(ValueError, match="solver_iterations='fast'; valid choices: 'default', None"):
            envs.make("reacher", solver_iterations="fast")
        with pytest.raises(ValueError, match="solver_iterations=0"):
            envs.make("reacher", solver_iterations=0)


@pytest.mark.slow
def test_static_solver_iterations_reach_the_trained_env_and_the_checkpoint_identity():
    """StaticConfig.solver_iterations (sweep key solver_iterations=K) caps MJX's solver of the env
    that make_trainer builds; None keeps brax's value and the identity of older checkpoints."""
    from mmpo_jax.config import ConfigError, StaticConfig
    from mmpo_jax.train import make_trainer

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        capped = make_trainer(StaticConfig(task="hopper", solver_iterations=2)).env
        default = envs.for_static(StaticConfig(task="hopper"))
    assert (capped.sys.opt.iterations, capped.sys.opt.ls_iterations) == (2, envs.DEFAULT_LS_ITERATIONS)
    assert default.sys.opt.iterations == 4  # brax's hopper
    assert "solver_iterations" not in StaticConfig(task="hopper").identity()
    assert StaticConfig(task="hopper", solver_iterations=2).identity()["solver_iterations"] == 2
    with pytest.raises(ConfigError, match="solver_iterations=0; valid choices: an integer >= 1"):
        make_trainer(StaticConfig(task="hopper", solver_iterations=0))


@pytest.mark.slow
@pytest.mark.xdist_group("mjx-hopper")
def test_default_line_search_keeps_the_task(mjx):
    """ls_iterations=8 (our default) vs brax's 50: the same 200 random actions from the same keys
    give the same hopper trajectory (contacts, falls, auto-resets) and the same rewards."""
    ours, actions = rollout(mjx, "hopper", "random")
    keys = jax.random.split(jax.random.PRNGKey(0), N_ENVS)
    ref = mjx.rollout("hopper", keys, actions, episode_length=TEST_LIMIT.get("hopper", 20), ls_iterations=None)
    np.testing.assert_allclose(ours.q, ref.q, atol=1e-4)
    np.testing.assert_allclose(ours.reward, ref.reward, atol=1e-3)
    np.testing.assert_array_equal(ours.terminated, ref.terminated)
    assert ours.terminated.any()  # the comparison covers falls and resets


def test_point_mass_exact_dynamics(mjx):
    r, actions = rollout(mjx, "point_mass", "random")
    prev = np.concatenate([r.init_obs[None], r.obs[:-1]], 0)
    np.testing.assert_allclose(r.final_obs, prev + 0.1 * actions, atol=1e-6)
    dist = np.linalg.norm(r.final_obs, axis=-1)
    np.testing.assert_allclose(r.reward, -dist - 0.01 * (actions**2).sum(-1), atol=1e-5)
    assert not r.terminated.any()
    assert r.truncated[49].all() and r.truncated[99].all() and r.truncated.sum() == 4 * N_ENVS


def test_point_mass_optional_termination_and_jit_vmap():
    env = envs.make("point_mass", terminate_distance=1.5, episode_length=30)
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    state = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    away = jnp.sign(state.obs)  # push away from the origin: leaves |pos| <= 1.5 within 10 steps
    any_term = np.zeros(8, bool)
    for _ in range(12):
        state, res = step(state, away)
        assert not np.any(np.asarray(res.terminated & res.truncated))
        any_term |= np.asarray(res.terminated)
        away = jnp.where(res.terminated[:, None], jnp.sign(state.obs), away)
    assert any_term.all()


def _same(a, b):
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(leaves_a) == len(leaves_b) and all(
        x.shape == y.shape and bool(jnp.array_equal(x, y)) for x, y in zip(leaves_a, leaves_b))


def _nested_first_step(env):
    """One program: reset the envs of `keys` [N] and take one vmap(vmap(env.step)) step of them as
    [1, N] (the compiled rollout's first step is the flat vmap(env.step) one)."""

    def first(keys, actions):
        states = jax.tree.map(lambda x: x[None], jax.vmap(env.reset)(keys))
        state, res = jax.vmap(jax.vmap(env.step))(states, actions[None])
        return jax.tree.map(lambda x: x[0], (state.obs, state.steps, res.reward, res.terminated, res.truncated,
                                             res.final_obs))

    return jax.jit(first)


@pytest.mark.slow
def test_batched_step_flattens_outer_vmaps_without_changing_a_bit():
    """envs.batched_step under vmap steps one flat [R * N] batch: every output equals nested
    vmap(vmap(env.step)) exactly, with batched or shared (unbatched) actions, two outer vmaps or none
    (on the toy task: the mechanism does not depend on the env)."""
    env = envs.make("point_mass")
    r, n = 3, 4
    flat = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), r * n))
    states = jax.tree.map(lambda x: x.reshape((r, n) + x.shape[1:]), flat)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (r, n, env.action_size), minval=-1.0, maxval=1.0)
    step = envs.batched_step(env)
    expect = jax.jit(jax.vmap(jax.vmap(env.step)))(states, actions)
    assert _same(jax.jit(jax.vmap(step))(states, actions), expect)
    shared = jax.jit(jax.vmap(jax.vmap(env.step), (0, None)))(states, actions[0])
    assert _same(jax.jit(jax.vmap(step, (0, None)))(states, actions[0]), shared)
    two = jax.jit(jax.vmap(jax.vmap(step)))(jax.tree.map(lambda x: x[None], states), actions[None])
    assert _same(jax.tree.map(lambda x: x[0], two), expect)
    flat_actions = actions.reshape(r * n, -1)
    assert _same(jax.jit(step)(flat, flat_actions), jax.jit(jax.vmap(env.step))(flat, flat_actions))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["inverted_pendulum"])
def test_nested_vmaps_of_an_mjx_step_equal_the_flat_one(mjx, name):
    """What batched_step relies on for MJX: a step batched over two leading axes, vmap(vmap(env.step))
    on [1, N], gives the bits of the flat vmap(env.step) on [N] (the first step of the compiled
    rollout, from the same keys and actions)."""
    env = built(mjx, name)
    r, actions = rollout(mjx, name, "random")
    keys = jax.random.split(jax.random.PRNGKey(0), N_ENVS)
    obs, steps, reward, terminated, truncated, final_obs = map(
        np.asarray, _nested_first_step(env)(keys, jnp.asarray(actions[0])))
    np.testing.assert_array_equal(obs, r.obs[0])
    np.testing.assert_array_equal(steps, r.steps[0])
    np.testing.assert_array_equal(reward, r.reward[0])
    np.testing.assert_array_equal(terminated, r.terminated[0])
    np.testing.assert_array_equal(truncated, r.truncated[0])
    np.testing.assert_array_equal(final_obs, r.final_obs[0])


def test_contacts_key_refuses_a_bad_value_and_the_toy():
    from mmpo_jax.config import ConfigError, StaticConfig, validate_static

    with pytest.raises(ValueError, match="contacts='soft'; valid choices: brax, gym"):
        envs.make("hopper", contacts="soft")
    with pytest.raises(ValueError, match="contacts"):
        envs.make("point_mass", contacts="gym")
    with pytest.raises(ConfigError, match="contacts='gym' is not valid for task 'point_mass'"):
        validate_static(StaticConfig(task="point_mass", contacts="gym"))
    with pytest.raises(ConfigError, match="contacts='all'; valid choices: brax, gym"):
        validate_static(StaticConfig(task="hopper", contacts="all"))
    assert "contacts" not in StaticConfig(task="hopper").identity()  # older checkpoints resume
    assert StaticConfig(task="hopper", contacts="gym").identity()["contacts"] == "gym"


def _model_arrays(mj):
    import numpy as np

    return {k: getattr(mj, k) for k in dir(mj) if not k.startswith("_")
            and isinstance(getattr(mj, k), np.ndarray)}


@pytest.mark.slow
def test_gym_contacts_change_only_which_geoms_collide():
    """contacts="gym": every body geom of Hopper, Walker2d and HalfCheetah gets contype 1 (it meets the
    floor, as in gym's -v2 XMLs), Hopper's also conaffinity 1 and condim 1 (its geoms meet each other,
    frictionless); every other model array and the solver options stay brax's / the library's; the
    other four tasks get the same model."""
    import numpy as np

    collision = {"geom_contype", "geom_conaffinity", "geom_condim"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in envs.NAMES:
            a, b = envs.make(name), envs.make(name, contacts="gym")
            ma, mb = _model_arrays(a.sys.mj_model), _model_arrays(b.sys.mj_model)
            assert ma.keys() == mb.keys()
            differ = {k for k in ma if ma[k].shape != mb[k].shape or not np.array_equal(ma[k], mb[k])}
            body = ma["geom_bodyid"] > 0
            mode = envs.GYM_CONTACTS.get(name)
            if mode is None:
                assert differ == set(), name
                continue
            assert mb["geom_contype"][body].tolist() == [1] * int(body.sum()), name
            assert mb["geom_contype"][~body].tolist() == ma["geom_contype"][~body].tolist()
            want_aff = 1 if mode == "self" else 0
            assert mb["geom_conaffinity"][body].tolist() == [want_aff] * int(body.sum()), name
            assert mb["geom_condim"][body].tolist() == [1 if mode == "self" else 3] * int(body.sum()), name
            assert "geom_contype" in differ and differ <= collision, (name, differ)
            for field in ("iterations", "ls_iterations", "integrator", "timestep"):
                assert getattr(b.sys.opt, field) == getattr(a.sys.opt, field), (name, field)
            assert np.array_equal(np.asarray(b.sys.geom_contype), mb["geom_contype"])  # what MJX collides
