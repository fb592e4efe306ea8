"""StaticConfig.action_bounds: "clip" (the env gets clip(a, -1, 1)) vs "simulator" (the env gets the
raw sample; the simulator clamps the controls, the control cost sees the raw action, as gym -v2)."""


import jax
import numpy as np
import pytest

from mmpo_jax import envs
from mmpo_jax.config import ConfigError, StaticConfig, validate_static
from mmpo_jax.train import make_trainer

from tests.toy import noisy_collect


@pytest.mark.slow
@pytest.mark.parametrize("name", envs.NAMES)
def test_every_thesis_task_clamps_its_controls_to_the_policy_bounds(mjx, name):
    """The "simulator" mode relies on MJX clamping ctrl to ctrlrange: every actuator of the seven
    tasks is ctrllimited with range [-1, 1] (InvertedPendulum: brax maps [-1, 1] affinely onto its
    range), so the physics of a raw action equals the physics of clip(a, -1, 1)."""
    sys = mjx.env(name).brax_env.sys
    assert np.all(np.asarray(sys.actuator_ctrllimited)), name
    if name != "inverted_pendulum":
        np.testing.assert_array_equal(np.asarray(sys.actuator_ctrlrange),
                                      np.tile([-1.0, 1.0], (sys.nu, 1)), err_msg=name)


@pytest.mark.slow
@pytest.mark.xdist_group("mjx-reacher")
def test_reacher_raw_action_same_physics_costlier_reward(mjx):
    """200 steps of 4 envs (conftest's compiled reacher rollout, shared with tests/test_envs.py)."""
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    a = np.random.default_rng(0).uniform(-3, 3, (200, 4, 2)).astype(np.float32)
    raw = mjx.rollout("reacher", keys, a, episode_length=50)
    clip = mjx.rollout("reacher", keys, np.clip(a, -1, 1), episode_length=50)
    r_raw, q_raw, r_clip, q_clip = raw.reward, raw.q, clip.reward, clip.q
    np.testing.assert_allclose(q_raw, q_clip, atol=1e-5)  # MJX clamps ctrl to ctrlrange
    extra = np.sum(np.square(a), -1) - np.sum(np.square(np.clip(a, -1, 1)), -1)  # brax: -|a|^2
    np.testing.assert_allclose(r_clip - r_raw, extra, rtol=1e-4, atol=1e-4)
    assert extra.max() > 1.0


@pytest.mark.parametrize("clip", [True, False])
def test_collect_passes_raw_or_clipped_actions(clip):
    """point_mass clamps its motion like a ctrllimited actuator; its action cost sees what the env got."""
    tr = noisy_collect(envs.make("point_mass"), clip_actions=clip)  # std 4.5: most samples leave [-1, 1]
    a = np.asarray(tr.action)
    assert np.mean(np.abs(a) > 1) > 0.5
    seen = np.clip(a, -1, 1) if clip else a
    pos = np.asarray(tr.next_obs)
    np.testing.assert_allclose(np.asarray(tr.reward), -np.linalg.norm(pos, axis=-1) - 0.01 * np.sum(seen**2, -1),
                               rtol=1e-5, atol=1e-5)


def test_action_bounds_validated_and_threaded_to_training():
    with pytest.raises(ConfigError, match="action_bounds='tanh'.*clip, simulator"):
        validate_static(StaticConfig(action_bounds="tanh"))
    tr = make_trainer(StaticConfig(task="point_mass", action_bounds="simulator", total_steps=256,
                                   steps_per_iter=64, num_envs=4, minibatch_size=32, epochs=1))
    assert tr.static.action_bounds == "simulator"


def test_checkpoint_identity_leaves_out_added_fields_at_their_old_value():
    """Runs checkpointed before action_bounds existed still resume; a 'simulator' run is told apart."""
    old = StaticConfig().identity()
    assert "action_bounds" not in old and old["algo"] == "mmpo"
    assert StaticConfig(action_bounds="simulator").identity()["action_bounds"] == "simulator"
