"""TRPO and the alpha-divergence-constrained f-TRPO (Sec. 2.3.3, 4.2.2).

Maximise the surrogate's linearisation g.d subject to 0.5 d^T H d <= delta, H the Hessian at theta_old
of mean[D(pi_old || pi_theta)] (`divergence="kl"`: KL; `"alpha"`: the closed-form Gaussian
alpha-divergence with the traced `alpha`; for any f with f''(1) = 1 both equal the Fisher matrix,
Appendix B). CG with damping, full step sqrt(2 delta / s^T H s) s, batched backtracking line search
accepting the first step with surrogate improvement > 0 and mean divergence <= 1.5 delta.
Advantages are normalised over the whole batch (baselines trpo_mpi). The value function is fitted by
Adam (lr_value, default 1e-3) for `value_epochs` epochs of `value_minibatch`: the learner's loop.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mmpo_jax import divergences, losses
from mmpo_jax import trust_region as tr
from mmpo_jax.algorithms import base
from mmpo_jax.networks import Networks, gaussian_log_prob


# The hyperparameters TRPO reads (the CLI rejects the others) and the defaults that differ from
# `config.StaticConfig` / `config.Hyperparams` (baselines trpo_mpi).
HPARAMS = ("delta", "alpha", "damping", "lr_value", "gamma", "lam", "env_start", "timeout")
STATIC_DEFAULTS = dict(steps_per_iter=1024, epochs=1, minibatch_size=1024, value_epochs=5, value_minibatch=64)
HPARAM_DEFAULTS = dict(lr_value=1e-3, gamma=0.99, lam=0.98, delta=0.01, damping=0.1)


class TRPOOpt(NamedTuple):
    value: object


def make(static, nets: Networks) -> base.Algorithm:
    """TRPO for a `StaticConfig` (divergence, cg_iters, ls_steps, value fitting)."""
    opt = base.adam()
    use_alpha = static.divergence == "alpha"

    def init(key, hparams) -> base.AlgoState:
        del hparams
        policy, value = nets.init(key)
        return base.AlgoState(policy=policy, value=value, opt=TRPOOpt(opt.init(value)), extra=())

    def policy_step(policy, batch: base.Batch, hp):
        adv = base.normalize_advantages(batch.advantage)

        def surrogate(p):
            mean, log_std = nets.policy(p, batch.obs)
            j, _ = losses.surrogate_objective(gaussian_log_prob(mean, log_std, batch.action) - batch.log_prob_old, adv)
            return j

        def divergence(p):  # mean D(pi_old || pi_theta)
            mean, log_std = nets.policy(p, batch.obs)
            if use_alpha:
                d = divergences.gaussian_alpha_divergence(batch.mean_old, batch.log_std_old, mean, log_std, hp.alpha)
            else:
                d = divergences.gaussian_kl(batch.mean_old, batch.log_std_old, mean, log_std)
            return jnp.mean(d)

        return tr.trust_region_update(surrogate, divergence, policy, hp.delta, damping=hp.damping,
                                      cg_iters=static.cg_iters, ls_steps=static.ls_steps)

    def prepare(state: base.AlgoState, batch: base.Batch, hp, progress):
        """The policy step, then the value fit's loop carry (value, Adam state) and data (obs, returns)."""
        del progress
        policy, info = policy_step(state.policy, batch, hp)
        return (state.value, state.opt.value), (batch.obs, batch.returns), (hp, state.replace(policy=policy), info)

    def value_minibatch(carry, mb, ctx):
        value, opt_v = carry
        obs, returns = mb
        v_fn = lambda v: losses.value_loss(nets.value(v, obs), returns)  # noqa: E731
        (l_v, _), g = jax.value_and_grad(v_fn, has_aux=True)(value)
        value, opt_v = base.adam_step(value, g, opt_v, ctx[0].lr_value)
        return (value, opt_v), l_v

    def finish(carry, batch: base.Batch, hp, ctx, l_v):
        del batch, hp
        value, opt_v = carry
        _, state, info = ctx
        new = state.replace(value=value, opt=TRPOOpt(opt_v))
        return new, {"step_accepted": info.accepted.astype(jnp.float32), "step_fraction": info.step_fraction,
                     "surrogate_improvement": info.improvement, "divergence": info.divergence,
                     "loss_value": jnp.mean(l_v)}

    learner = base.Learner(prepare, value_minibatch, finish, static.value_minibatch, static.value_epochs,
                           static.learner_unroll)
    return base.Algorithm(init, learner)
