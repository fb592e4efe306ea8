"""The choices the thesis leaves open, each changing its part and nothing else: the learning-rate
schedule (`lr_decay`), the KL ramp's direction (`kl_direction`), the policy mean's output
(`mean_output`), the hidden activation (`activation`) and the data handling (`data`). All on the toy
task and small shapes."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import presets, sweep
from mmpo_jax import config, divergences, losses, rollout
from mmpo_jax.algorithms import base, mmpo
from mmpo_jax.envs import make as make_env
from mmpo_jax.networks import make_networks
from mmpo_jax.train import make_trainer

from tests.toy import grid_fn, toy_static


# ------------------------------------------------------------------------- learning-rate schedule

def test_lr_multiplier_is_linear_and_reaches_zero_at_the_end():
    p = jnp.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(base.lr_multiplier(p, 1.0), 1.0 - p, atol=1e-7)
    assert float(base.lr_multiplier(1.0, 1.0)) == 0.0
    np.testing.assert_allclose(base.lr_multiplier(p, 0.0), np.ones(11))
    np.testing.assert_allclose(np.diff(np.asarray(base.lr_multiplier(p, 1.0))), -0.1, atol=1e-6)  # constant slope


def test_scheduled_scales_both_learning_rates_and_nothing_else():
    hp = config.default_hparams("mmpo", lr=1e-3, lr_value=2e-3, lr_decay=1.0)
    out = base.scheduled(hp, jnp.float32(0.25))
    assert math.isclose(float(out.lr), 0.75e-3, rel_tol=1e-6)
    assert math.isclose(float(out.lr_value), 1.5e-3, rel_tol=1e-6)
    for name in config.HPARAM_NAMES:
        if name not in ("lr", "lr_value"):
            assert float(getattr(out, name)) == float(getattr(hp, name)), name


def test_mmpo_and_fppo_default_to_the_linear_schedule():
    assert config.default_hparams("mmpo").lr_decay == 1.0
    assert config.default_hparams("fppo").lr_decay == 1.0
    assert "lr_decay" in config.ALGO_HPARAMS["mmpo"] and "lr_decay" in config.ALGO_HPARAMS["fppo"]


def _toy_batch(key, n=128, obs=3, act=2):
    k = jax.random.split(key, 6)
    mean_old = 0.1 * jax.random.normal(k[0], (n, act))
    log_std_old = jnp.zeros((act,))
    action = mean_old + jax.random.normal(k[1], (n, act))
    lp = jnp.sum(-0.5 * (action - mean_old) ** 2 - 0.5 * jnp.log(2 * jnp.pi), -1)
    return base.Batch(obs=jax.random.normal(k[2], (n, obs)), action=action, log_prob_old=lp,
                      advantage=jax.random.normal(k[3], (n,)), returns=jax.random.normal(k[4], (n,)),
                      value_old=jnp.zeros((n,)), mean_old=mean_old, log_std_old=log_std_old)


@pytest.mark.slow
def test_decay_at_progress_p_equals_a_constant_lr_scaled_by_1_minus_p():
    """Every Adam (the three policy Adams and the value Adam) sees the scheduled rate."""
    static = toy_static(minibatch_size=32, epochs=1)
    nets = make_networks(3, 2)
    algo = mmpo.make(static, nets)
    hp_decay = config.default_hparams("mmpo", eps=1e-4, beta=-1e-3, lr=1e-2, lr_value=1e-2, lr_decay=1.0).as_arrays()
    hp_const = config.default_hparams("mmpo", eps=1e-4, beta=-1e-3, lr=4e-3, lr_value=4e-3, lr_decay=0.0).as_arrays()
    state = algo.init(jax.random.PRNGKey(0), hp_decay)
    batch = _toy_batch(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    a, _ = algo.update(state, batch, hp_decay, key, jnp.float32(0.6))
    b, _ = algo.update(state, batch, hp_const, key, jnp.float32(0.6))
    for x, y in zip(jax.tree.leaves((a.policy, a.value)), jax.tree.leaves((b.policy, b.value))):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    c, _ = algo.update(state, batch, hp_decay, key, jnp.float32(0.0))
    assert not np.allclose(c.policy.log_std, a.policy.log_std)


@pytest.mark.slow
def test_both_schedules_and_both_kl_directions_run_in_one_compiled_program():
    """The grid program of tests/test_train.py (2 configs x 2 seeds): lr_decay 0 and 1 in one call
    per KL direction, one trace for both calls."""
    fn, traces = grid_fn(toy_static())
    keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(4)])
    kl = {}
    for k in (0.0, 1.0):
        grid = [config.default_hparams("mmpo", eps=1e-3, lr_decay=d, kl_direction=k).as_arrays() for d in (0.0, 1.0)]
        _, m = fn(jax.tree.map(lambda *x: jnp.stack(x), *grid), keys)
        kl[k] = np.asarray(m["kl"])  # [2 schedules, 2 seeds, 3 iterations]
        assert np.isfinite(kl[k]).all()
    assert len(traces) == 1
    for k in (0.0, 1.0):
        # the first iteration's rollout is the same for both schedules (same key, same initial
        # policy); the schedule changes nothing at progress 0, so they agree there
        np.testing.assert_allclose(kl[k][0, :, 0], kl[k][1, :, 0], rtol=1e-5)
    assert not np.allclose(kl[0.0][0, 0, 1:], kl[0.0][1, 0, 1:])  # ... and differ afterwards


# ------------------------------------------------------------------------------ KL ramp direction

def test_kl_direction_selects_the_divergence_the_ramp_bounds():
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    mean_new, mean_old = jax.random.normal(k1, (16, 3)), jax.random.normal(k2, (16, 3))
    ls_new, ls_old = jnp.array([0.3, -0.2, 0.1]), jnp.zeros(3)
    fwd = float(jnp.mean(divergences.gaussian_kl(mean_new, ls_new, mean_old, ls_old)))
    rev = float(jnp.mean(divergences.gaussian_kl(mean_old, ls_old, mean_new, ls_new)))
    assert abs(fwd - rev) > 1e-3  # the two directions differ on this data
    l0, i0 = losses.mmpo_kl_loss(mean_new, ls_new, mean_old, ls_old, 0.1, 0.0)
    l1, i1 = losses.mmpo_kl_loss(mean_new, ls_new, mean_old, ls_old, 0.1, 1.0)
    np.testing.assert_allclose([float(i0.kl), float(i1.kl)], [fwd, rev], rtol=1e-6)
    np.testing.assert_allclose([float(l0), float(l1)], [max(fwd - 0.1, 0), max(rev - 0.1, 0)], rtol=1e-6)
    # traced: the selector may be a jit argument, and gradients flow through the chosen direction only
    g = jax.jit(jax.grad(lambda m, d: losses.mmpo_kl_loss(m, ls_new, mean_old, ls_old, 0.1, d)[0]))
    g_rev = jax.grad(lambda m: jnp.mean(divergences.gaussian_kl(mean_old, ls_old, m, ls_new)))(mean_new)
    np.testing.assert_allclose(g(mean_new, 1.0), g_rev, rtol=1e-5, atol=1e-8)


@pytest.mark.slow
def test_kl_direction_changes_only_the_kl_step():
    """With the ramp inactive (eps huge) both directions give the same update; with it active they differ."""
    static = toy_static(minibatch_size=32, epochs=1)
    algo = mmpo.make(static, make_networks(3, 2))
    batch = _toy_batch(jax.random.PRNGKey(6))
    hp = lambda eps, d: config.default_hparams("mmpo", eps=eps, kl_direction=d, lr=1e-2).as_arrays()  # noqa: E731
    state = algo.init(jax.random.PRNGKey(7), hp(1.0, 0.0))
    key = jax.random.PRNGKey(8)
    upd_jit = jax.jit(lambda h: algo.update(state, batch, h, key, jnp.float32(0.0))[0].policy)  # one compile
    upd = lambda h: jax.tree.leaves(upd_jit(h))  # noqa: E731
    for x, y in zip(upd(hp(1e3, 0.0)), upd(hp(1e3, 1.0))):
        np.testing.assert_array_equal(x, y)
    assert any(not np.allclose(x, y) for x, y in zip(upd(hp(1e-6, 0.0)), upd(hp(1e-6, 1.0))))


def test_selectors_parse_by_name_and_label_by_name():
    spec = sweep.parse(["env=point_mass", "kl_direction=new_old,old_new", "out=/tmp/unused-dir"])
    pts = spec.groups[0].points
    assert [p["kl_direction"] for p in pts] == [0.0, 1.0]
    assert "kl_direction=old_new" in spec.groups[0].labels[1]
    with pytest.raises(sweep.UsageError, match="valid choices: new_old, old_new"):
        sweep.parse(["kl_direction=sideways"])
    with pytest.raises(sweep.UsageError, match="lr_decay"):
        sweep.parse(["lr_decay=1.5"])


# ------------------------------------------------------------------ network and data-handling keys

def test_tanh_mean_output_bounds_the_mean_and_changes_nothing_else():
    lin, tanh = make_networks(3, 2, mean_output="linear"), make_networks(3, 2, mean_output="tanh")
    policy, value = lin.init(jax.random.PRNGKey(9))
    policy = policy.replace(mean=jax.tree.map(lambda x: 300.0 * x, policy.mean))  # a large pre-activation
    obs = jax.random.normal(jax.random.PRNGKey(10), (5, 3))
    m_lin, ls_lin = lin.policy(policy, obs)
    m_tanh, ls_tanh = tanh.policy(policy, obs)
    np.testing.assert_allclose(m_tanh, jnp.tanh(m_lin), rtol=1e-6)
    assert float(jnp.max(jnp.abs(m_lin))) > 1.0 >= float(jnp.max(jnp.abs(m_tanh)))
    np.testing.assert_array_equal(ls_lin, ls_tanh)
    np.testing.assert_array_equal(lin.value(value, obs), tanh.value(value, obs))
    # same parameter structure: init is the same function of the key
    for x, y in zip(jax.tree.leaves(lin.init(jax.random.PRNGKey(0))), jax.tree.leaves(tanh.init(jax.random.PRNGKey(0)))):
        np.testing.assert_array_equal(x, y)


def test_tanh_activation_changes_the_hidden_layers_of_both_networks():
    relu, tanh = make_networks(3, 2, activation="relu"), make_networks(3, 2, activation="tanh")
    policy, value = relu.init(jax.random.PRNGKey(11))
    obs = jax.random.normal(jax.random.PRNGKey(12), (5, 3))
    assert not np.allclose(relu.value(value, obs), tanh.value(value, obs))
    assert not np.allclose(relu.policy(policy, obs)[0], tanh.policy(policy, obs)[0])
    with pytest.raises(ValueError, match="valid choices: relu, tanh"):
        make_networks(3, 2, activation="gelu")


def test_ppo1_data_handling():
    vec, ppo1 = toy_static(), toy_static(data="ppo1")
    assert (vec.obs_clip, vec.reward_scaling, vec.batch_advantage_norm) == (10.0, True, False)
    assert (ppo1.obs_clip, ppo1.reward_scaling, ppo1.batch_advantage_norm) == (5.0, False, True)
    # advantages: once per batch with ppo1, per minibatch otherwise
    adv = jnp.arange(8.0) ** 2
    b = _toy_batch(jax.random.PRNGKey(13), n=8)._replace(advantage=adv)
    np.testing.assert_allclose(base.prepare_advantages(b, ppo1).advantage, base.normalize_advantages(adv), rtol=1e-6)
    np.testing.assert_array_equal(base.prepare_advantages(b, vec).advantage, adv)
    mb = adv[:4]
    np.testing.assert_array_equal(base.minibatch_advantages(mb, ppo1), mb)
    np.testing.assert_allclose(base.minibatch_advantages(mb, vec), base.normalize_advantages(mb), rtol=1e-6)
    with pytest.raises(config.ConfigError, match="valid choices: vecnormalize, ppo1"):
        toy_static(data="ppo2")


@pytest.mark.slow
def test_ppo1_rollout_clips_observations_at_5_and_keeps_raw_rewards():
    env = make_env("point_mass")
    nets = make_networks(env.observation_size, env.action_size)
    policy, _ = nets.init(jax.random.PRNGKey(14))
    col = rollout.init_collector(env, jax.random.PRNGKey(15), 4)
    # a tight running variance makes normalised observations large, so the clip bound shows
    col = col.replace(obs_rms=col.obs_rms.replace(var=jnp.full_like(col.obs_rms.var, 1e-6), count=jnp.float32(1e9)))
    run = lambda clip, scale: rollout.collect(env, nets, policy, col, jax.random.PRNGKey(16), 0.99, 6,  # noqa: E731
                                              True, scale, True, clip)[1]
    t5, t10 = run(5.0, False), run(10.0, True)
    assert float(jnp.max(jnp.abs(t5.obs))) == pytest.approx(5.0)
    assert float(jnp.max(jnp.abs(t10.obs))) == pytest.approx(10.0)
    np.testing.assert_array_equal(t5.scaled_reward, t5.reward)
    assert not np.allclose(t10.scaled_reward, t10.reward)


@pytest.mark.slow
def test_trainer_reads_the_data_key():
    """data=ppo1 reaches the rollout: scaled rewards equal raw rewards in the collected trajectory."""
    t = make_trainer(toy_static(data="ppo1"))
    hp = config.default_hparams("mmpo").as_arrays()
    state = t.init(hp, jax.random.PRNGKey(17))
    _, traj, _ = jax.jit(t.collect)(state, hp, jax.random.PRNGKey(18))
    np.testing.assert_array_equal(traj.scaled_reward, traj.reward)
    assert float(jnp.max(jnp.abs(traj.obs))) <= 5.0


def test_fig36_baselines_are_the_baselines_scripts_settings():
    groups = {g.algo: g for g in presets.PRESETS["fig3.6"].groups}
    trpo = config.default_static("trpo", "hopper", **groups["trpo"].static)
    assert (tuple(trpo.hidden), trpo.activation, trpo.data, trpo.steps_per_iter, trpo.cg_iters, trpo.value_epochs) == \
        ((32, 32), "tanh", "ppo1", 1024, 10, 5)
    hp = config.default_hparams("trpo", **groups["trpo"].points[0])
    assert (hp.delta, hp.damping, hp.lr_value, hp.lam) == (0.01, 0.1, 1e-3, 0.98)
    ppo = config.default_static("ppo", "hopper", **groups["ppo"].static)
    assert (tuple(ppo.hidden), ppo.activation, ppo.data, ppo.anneal, ppo.epochs, ppo.minibatch_size, ppo.value_clip) == \
        ((64, 64), "tanh", "ppo1", True, 10, 64, False)
    php = config.default_hparams("ppo", **groups["ppo"].points[0])
    assert php.value_coef == 1.0 and math.isinf(php.max_grad_norm)


@pytest.mark.slow
def test_value_clip_off_gives_ppo1s_plain_value_loss_and_changes_nothing_else():
    from mmpo_jax.algorithms import ppo

    nets = make_networks(3, 2)
    batch = _toy_batch(jax.random.PRNGKey(19))._replace(returns=100.0 + jnp.zeros((128,)))  # far from V_old = 0
    hp = config.default_hparams("ppo", lr=1e-2).as_arrays()
    out = {}
    for clip_v in (True, False):
        algo = ppo.make(toy_static("ppo", minibatch_size=32, epochs=1, value_clip=clip_v), nets)
        state = algo.init(jax.random.PRNGKey(20), hp)
        out[clip_v] = algo.update(state, batch, hp, jax.random.PRNGKey(21), jnp.float32(0.0))
    v_clip, v_plain = out[True][1]["loss_value"], out[False][1]["loss_value"]
    # the clipped loss is 0.5 max(...) >= 0.5 (V - R)^2; the plain one is mean (V - R)^2 (about 1e4 here)
    assert float(v_plain) > 5e3 and float(v_clip) > 2.5e3
    # and the value network follows a different gradient
    assert not np.allclose(out[True][0].value["params"]["Dense_2"]["bias"], out[False][0].value["params"]["Dense_2"]["bias"])
