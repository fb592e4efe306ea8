"""StaticConfig.action_space / envs.make(action_space=...): "unit" (the policy acts in [-1, 1] per
actuator, which the task maps onto the actuator's range) against "gym" (the actuators' own units,
as gym's -v2 action spaces; only InvertedPendulum's range, [-3, 3], is not [-1, 1])."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from mmpo_jax import envs, evaluate, rollout
from mmpo_jax.config import ConfigError, StaticConfig, validate_static

from tests.toy import noisy_collect


def test_env_action_clips_at_the_bound():
    a = jnp.array([-5.0, -2.0, 0.5, 4.0])
    np.testing.assert_array_equal(rollout.env_action(a, True, 3.0), [-3.0, -2.0, 0.5, 3.0])
    np.testing.assert_array_equal(rollout.env_action(a, True), [-1.0, -1.0, 0.5, 1.0])
    np.testing.assert_array_equal(rollout.env_action(a, False, 3.0), a)


def _wide_toy(bound, **options):
    """point_mass with its `action_bound` set by hand: what the rollout and evaluation must clip to."""
    env = envs.make("point_mass", **options)
    env.action_bound = bound
    return env


def test_collect_and_evaluation_clip_at_the_envs_action_bound():
    """The rollout and the evaluation give the env clip(a, -b, b) with b = env.action_bound: the toy's
    action cost sees exactly that."""
    tr = noisy_collect(_wide_toy(2.0), clip_actions=True)  # std 4.5: most samples leave [-2, 2]
    a = np.asarray(tr.action)
    assert np.mean(np.abs(a) > 2) > 0.3 and np.mean((np.abs(a) > 1) & (np.abs(a) < 2)) > 0.05
    pos = np.asarray(tr.next_obs)
    cost = 0.01 * np.sum(np.clip(a, -2, 2) ** 2, -1)
    np.testing.assert_allclose(np.asarray(tr.reward), -np.linalg.norm(pos, axis=-1) - cost, rtol=1e-5, atol=1e-5)

    def act(obs, k):
        return jnp.full((obs.shape[0], 2), 1.5)

    def total(bound):
        return np.asarray(evaluate.run_episodes(_wide_toy(bound), act, jax.random.PRNGKey(3), 2))

    diff = total(2.0) - total(1.0)  # the same motion (the toy clamps it), a costlier action at bound 2
    np.testing.assert_allclose(diff, -0.01 * (2 * 1.5**2 - 2 * 1.0) * 50, rtol=1e-4)


def test_random_baseline_is_uniform_over_the_action_space():
    """The random baseline draws actions uniformly from [-b, b], b = env.action_bound: the toy at speed 0
    (it stays where it starts, so the distance term is the same) with bound 3 instead of 1 costs
    0.01 (9 - 1) E|u|^2 = 0.08 x 2/3 more per step (u uniform over [-1, 1]^2), over its 50 steps."""
    static = StaticConfig(task="point_mass", eval_episodes=64)
    key = jax.random.PRNGKey(0)
    r1 = float(evaluate.make_random_baseline(static, _wide_toy(1.0, speed=0.0))(key))
    r3 = float(evaluate.make_random_baseline(static, _wide_toy(3.0, speed=0.0))(key))
    assert r1 - r3 == pytest.approx(50 * 0.08 * 2 / 3, rel=0.05)


def test_action_space_validated_and_refused_for_the_toy():
    with pytest.raises(ConfigError, match="action_space='motor'; valid choices: unit, gym"):
        validate_static(StaticConfig(action_space="motor"))
    with pytest.raises(ConfigError, match="action_space='gym' is not valid for task 'point_mass'.*valid choices: unit"):
        validate_static(StaticConfig(task="point_mass", action_space="gym"))
    with pytest.raises(ValueError, match="no actuators"):
        envs.make("point_mass", action_space="gym")
    with pytest.raises(ValueError, match="action_space='motor'; valid choices: unit, gym"):
        envs.make("inverted_pendulum", action_space="motor")
    assert StaticConfig().identity() == StaticConfig(action_space="unit").identity()
    assert StaticConfig(action_space="gym").identity()["action_space"] == "gym"


@struct.dataclass
class _Inner:
    """Stands in for brax's State in `_step_inner`: the fields it reads and replaces."""
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


class _RecordingBrax:
    """Stands in for brax's env: records the action that would reach the physics."""

    def __init__(self):
        self.actions = []

    def step(self, inner, action):
        self.actions.append(np.asarray(action))
        return inner


@pytest.mark.slow
@pytest.mark.xdist_group("mjx-inverted_pendulum")
def test_inverted_pendulum_in_motor_units_is_the_unit_task_at_a_third(mjx):
    """InvertedPendulum with action_space "gym": action_bound 3 (its motor's ctrlrange [-3, 3]), and a
    step with action a hands brax's task (which maps [-1, 1] onto the motor) a / 3; the unit env
    hands it a unchanged. Nothing else in the step differs (brax's env is replaced by a recorder, so
    nothing compiles)."""
    gym_env = mjx.env("inverted_pendulum", episode_length=20, action_space="gym")
    unit_env = mjx.env("inverted_pendulum", episode_length=20)
    assert gym_env.action_bound == 3.0 and unit_env.action_bound == 1.0
    inner = _Inner(obs=jnp.zeros(4), reward=jnp.zeros(()), done=jnp.zeros(()), metrics={}, info={})
    a = jnp.array([-3.0, 1.5, 2.4])
    for env, expect in ((gym_env, np.asarray(a) / 3.0), (unit_env, np.asarray(a))):
        env = copy.copy(env)
        env.brax_env = _RecordingBrax()
        out, obs, reward, done = env._step_inner(inner, a)
        np.testing.assert_allclose(env.brax_env.actions[0], expect, rtol=1e-6)
        np.testing.assert_array_equal(obs, inner.obs)
        assert float(reward) == 0.0 and not bool(done)
    static = StaticConfig(task="inverted_pendulum", action_space="gym", episode_length=20)
    assert envs.for_static(static).action_bound == 3.0
