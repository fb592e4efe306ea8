"""Learning tests with real thresholds, and the algorithms' defining properties.

Every algorithm learns the pure-JAX point_mass task, and the properties (MMPO's KL bound, TRPO's
divergence bound on accepted steps, MMPO+Ent's entropy rate) are checked on those same toy runs:
one compiled program per algorithm, swept values (eps, beta) reuse it. On MJX inverted_pendulum
(slow: compiles the MJX training program), MMPO learns with one environment within its KL bound
(one MJX program: the training loop of every algorithm sees only batches, and each algorithm learns
point_mass above).
"""

import functools

import jax
import numpy as np
import pytest

from mmpo_jax import config
from mmpo_jax.config import ALGOS
from mmpo_jax.evaluate import make_evaluate, make_random_baseline
from mmpo_jax.train import make_train

TOY_STEPS = 40 * 512


@functools.lru_cache(maxsize=None)
def _toy_train(algo):
    static = config.default_static(algo, "point_mass", num_envs=16, steps_per_iter=512, minibatch_size=64,
                                   epochs=4, total_steps=TOY_STEPS, value_minibatch=64)
    return static, jax.jit(make_train(static))


@functools.lru_cache(maxsize=None)
def _toy_run(algo, **hp_kw):
    static, train = _toy_train(algo)
    hp = config.default_hparams(algo, **hp_kw)
    return static, hp, train(hp.as_arrays(), jax.random.PRNGKey(0))


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_every_algorithm_improves_on_point_mass(algo):
    static, _, (state, m) = _toy_run(algo)
    ret = np.asarray(m["episode_return"])
    first, last = np.nanmean(ret[:3]), np.nanmean(ret[-3:])
    # the return is negative (distance cost); learning must close at least half of the gap to 0
    assert last > first + 0.5 * abs(first), (algo, first, last)
    assert float(m["nan"][-1]) == 0.0
    if algo != "mmpo":  # one final-score check is enough (each compiles an evaluation program)
        return
    ev = jax.jit(make_evaluate(static))(state, jax.random.PRNGKey(9))
    rnd = jax.jit(make_random_baseline(static))(jax.random.PRNGKey(9))
    assert float(ev["mean_action_return"]) > float(rnd) + 0.5 * abs(float(rnd)), (algo, ev, rnd)


@pytest.mark.slow
def test_mmpo_keeps_its_kl_bound_on_point_mass():
    _, hp, (_, m) = _toy_run("mmpo")
    assert float(hp.eps) == 0.015
    kl = np.asarray(m["kl"])
    share = np.mean(kl <= 1.5 * 0.015)
    assert share >= 0.9, (share, kl)


@pytest.mark.slow
def test_trpo_accepted_steps_satisfy_the_divergence_bound():
    _, hp, (_, m) = _toy_run("trpo", delta=0.01)
    assert float(m["nan"][-1]) == 0.0
    accepted = np.asarray(m["step_accepted"]) > 0
    assert accepted.mean() > 0.5
    kl = np.asarray(m["kl"])[accepted]
    assert np.all(kl <= 1.5 * 0.01 + 1e-6), kl
    assert np.all(np.asarray(m["divergence"])[accepted] <= 1.5 * 0.01 + 1e-6)


@pytest.mark.slow
def test_mmpo_ent_lowers_entropy_at_least_at_rate_beta():
    beta = -0.01
    _, _, (_, m) = _toy_run("mmpo", eps=0.02, beta=beta)
    active = np.asarray(m["ent_ramp_active"]) > 0
    assert active.mean() > 0.5
    change = np.asarray(m["entropy_change"])[active]
    # the ramp drives mean[H_new - H_old] down to beta within each iteration; allow 20% slack
    assert np.mean(change) <= 0.8 * beta, change
    assert np.all(change <= 0.0), change
    _, _, (_, m_plain) = _toy_run("mmpo", eps=0.02)
    assert np.asarray(m["entropy"])[-1] < np.asarray(m_plain["entropy"])[-1]


@pytest.mark.slow
def test_mmpo_learns_inverted_pendulum_with_one_env_and_keeps_kl_bound():
    """25 iterations of 1024 steps of ONE MJX environment (a rollout of 1024 steps per iteration).
    Euler, not the task's RK4 default: the learner is under test, and Euler's program is cheaper."""
    static = config.default_static("mmpo", "inverted_pendulum", num_envs=1, steps_per_iter=1024, minibatch_size=64,
                                   epochs=5, total_steps=25 * 1024, value_minibatch=64, integrator="euler")
    hp = config.default_hparams("mmpo", eps=0.015)
    state, m = jax.jit(make_train(static))(hp.as_arrays(), jax.random.PRNGKey(0))
    assert float(m["nan"][-1]) == 0.0
    for k in ("entropy", "kl", "loss_value"):
        assert np.all(np.isfinite(np.asarray(m[k]))), k
    assert np.nansum(np.asarray(m["episodes"])) > 0
    ret = np.asarray(m["episode_return"])
    assert np.nanmean(ret[-3:]) > 3 * np.nanmean(ret[:2]), ret
    kl = np.asarray(m["kl"])
    share = np.mean(kl <= 1.5 * 0.015)
    assert share >= 0.9, (share, kl)
