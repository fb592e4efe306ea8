"""TRPO and the alpha-divergence-constrained f-TRPO (Sec. 2.3.3, 4.2.2; SPEC section 5).

Maximise the surrogate's linearisation g.d subject to 0.5 d^T H d <= delta, H the Hessian at theta_old
of mean[D(pi_old || pi_theta)] (`divergence="kl"`: KL; `"alpha"`: the closed-form Gaussian
alpha-divergence with the traced `alpha`; for any f with f''(1) = 1 both equal the Fisher matrix,
Appendix B). CG with damping, full step sqrt(2 delta / s^T H s) s, batched backtracking line search
accepting the first step with surrogate improvement > 0 and mean divergence <= 1.5 delta.
Advantages are normalised over the whole batch (baselines trpo_mpi). The value function is fitted by
Adam (lr_value, default 1e-3) for `value_epochs` epochs of `value_minibatch`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mmpo_jax import device_loops, divergences, losses
from mmpo_jax import trpo as tr
from mmpo_jax.algorithms import base
from mmpo_jax.networks import Networks, gaussian_log_prob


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

    def value_step(state: base.AlgoState, batch: base.Batch, hp, key, zero):
        def body(carry, mb):
            value, opt_v = carry
            obs, returns = mb
            v_fn = lambda v: losses.value_loss(nets.value(v, obs), returns)  # noqa: E731
            (l_v, _), g = jax.value_and_grad(v_fn, has_aux=True)(value)
            value, opt_v = base.adam_step(value, g, opt_v, hp.lr_value)
            return (value, opt_v), l_v

        (value, opt_v), l_v = base.minibatch_epochs(body, (state.value, state.opt.value), (batch.obs, batch.returns),
                                                    static.value_minibatch, static.value_epochs, key,
                                                    static.learner_unroll, zero)
        return value, opt_v, jnp.mean(l_v)

    def update(state: base.AlgoState, batch: base.Batch, hp, key, progress):
        policy, info = policy_step(state.policy, batch, hp)
        value, opt_v, l_v = value_step(state, batch, hp, key, device_loops.runtime_zero(progress))
        new = state.replace(policy=policy, value=value, opt=TRPOOpt(opt_v))
        return new, {"step_accepted": info.accepted.astype(jnp.float32), "step_fraction": info.step_fraction,
                     "surrogate_improvement": info.improvement, "divergence": info.divergence,
                     "loss_value": l_v}

    return base.Algorithm(init, update)
