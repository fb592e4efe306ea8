"""The toy configurations the test files share, so that their compiled programs are shared too.

A compiled program depends on the static configuration and the array shapes only (hyperparameter
values are inputs), and conftest's persistent compilation cache serves it to every test, worker
and child process that builds it again. So tests that do not depend on the shape use these:

- `SWEEP`: the static words of a tiny sweep on point_mass (4 iterations of 128 steps on 8 envs,
  2 epochs of 4 minibatches, a checkpoint every 2 iterations: chunks of 2).
- `TINY`: `SWEEP` with an MMPO grid of 2 points x 2 seeds, the 4-run program of tests/test_sweep.py,
  test_run_failures.py, test_tensorboard.py, test_api.py and test_workers.py (whose MMPO group has
  4 seeds: the same 4 runs).
- `API_STATIC`: `SWEEP`'s static settings as `mmpo_jax.train_grid` keywords.
- `toy_static(algo)`: the StaticConfig of the single-run toy programs (tests/test_train.py,
  test_device_loops.py, test_thesis_choices.py).
- `noisy_collect(env, clip_actions)`: 5 rollout steps of 8 envs under a wide untrained policy
  (tests/test_action_bounds.py, test_action_space.py).
"""

import jax
import jax.numpy as jnp

from mmpo_jax import config, rollout
from mmpo_jax.networks import make_networks
from mmpo_jax.train import make_train

SWEEP = ["env=point_mass", "total_steps=512", "steps_per_iter=128", "num_envs=8", "minibatch_size=32",
         "epochs=2", "eval_episodes=2", "checkpoint_every=2"]
GRID = ["eps=0.01,0.02", "seeds=2"]
TINY = SWEEP + GRID
API_STATIC = dict(total_steps=512, steps_per_iter=128, num_envs=8, minibatch_size=32, epochs=2, eval_episodes=2)


def toy_static(algo="mmpo", **kw):
    """3 iterations of 256 steps on 8 point_mass envs, 2 epochs of 4 minibatches (policy and value)."""
    base = dict(num_envs=8, steps_per_iter=256, minibatch_size=64, epochs=2, total_steps=3 * 256,
                value_minibatch=64, value_epochs=2)
    base.update(kw)
    return config.default_static(algo, "point_mass", **base)


def seeds_fn(static):
    """jit(vmap over seeds) of `make_train(static)`: (hparams, keys [S]) -> per-seed results."""
    return jax.jit(jax.vmap(make_train(static), (None, 0)))


def grid_fn(static):
    """jit(vmap over configs of vmap over seeds) of `make_train(static)`, and the list it appends to
    at every trace: (hparams [C], keys [S]) -> results [C, S]."""
    train, traces = make_train(static), []

    def counted(hp, key):
        traces.append(1)
        return train(hp, key)

    return jax.jit(jax.vmap(jax.vmap(counted, (None, 0)), (0, None))), traces


def noisy_collect(env, clip_actions: bool):
    """5 rollout steps of 8 envs of a 2-d, 2-action task (point_mass) under an untrained policy with
    std 4.5 (log_std 1.5: most samples leave [-2, 2]), raw observations and rewards: the trajectory."""
    nets = make_networks(2, 2)
    policy, _ = nets.init(jax.random.PRNGKey(0))
    policy = policy.replace(log_std=jnp.full((2,), 1.5))
    col = rollout.init_collector(env, jax.random.PRNGKey(1), 8)
    _, tr = rollout.collect(env, nets, policy, col, jax.random.PRNGKey(2), jnp.float32(0.99), 5,
                            normalize_obs=False, scale_reward=False, clip_actions=clip_actions)
    return tr
