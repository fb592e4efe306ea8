"""f-PPO: the alpha-divergence penalised surrogate (Chapter 4, Algorithm 2, Eq. 4.4).

Per minibatch: theta <- Adam ascending mean[r_t A_t] - beta_f * mean[d_t], with
d_t = f_{1-alpha}(r_t) = r_t f_alpha(1/r_t) the per-sample estimate of D_alpha(pi_old || pi_theta)
over a_t ~ pi_old; phi <- Adam descending the value loss (Eq. 4.6). Both Adams use lr (lr_value) times
the schedule's factor 1 - lr_decay * progress (`base.scheduled`). Advantages are normalised per
minibatch (per batch with `data="ppo1"`). alpha and beta_f are traced: one compile serves the seven alphas of Fig. 4.2.
"""

from __future__ import annotations

from typing import NamedTuple

import jax

from mmpo_jax import losses
from mmpo_jax.algorithms import base
from mmpo_jax.networks import Networks, gaussian_log_prob


# The hyperparameters f-PPO reads (the CLI rejects the others) and the defaults that differ from
# `config.StaticConfig` / `config.Hyperparams` (Table A.2).
HPARAMS = ("alpha", "beta_f", "lr", "lr_value", "lr_decay", "gamma", "lam", "env_start", "timeout")
STATIC_DEFAULTS = dict(steps_per_iter=2048, epochs=10, minibatch_size=128)
HPARAM_DEFAULTS = dict(lr=3e-4, lr_value=3e-4, gamma=0.99, lam=0.95, beta_f=2.0, lr_decay=1.0)


class FPPOOpt(NamedTuple):
    policy: object
    value: object


def make(static, nets: Networks) -> base.Algorithm:
    """f-PPO for a `StaticConfig` (minibatch size K = 128 in Table A.2, epochs)."""
    opt = base.adam()

    def init(key, hparams) -> base.AlgoState:
        del hparams
        policy, value = nets.init(key)
        return base.AlgoState(policy=policy, value=value, opt=FPPOOpt(opt.init(policy), opt.init(value)),
                              extra=())

    def minibatch(state: base.AlgoState, mb: base.Batch, hp) -> tuple[base.AlgoState, dict]:
        adv = base.minibatch_advantages(mb.advantage, static)

        def neg_objective(p):
            mean, log_std = nets.policy(p, mb.obs)
            log_ratio = gaussian_log_prob(mean, log_std, mb.action) - mb.log_prob_old
            obj, info = losses.fppo_objective(log_ratio, adv, hp.alpha, hp.beta_f)
            return -obj, info

        (neg_obj, info), g = jax.value_and_grad(neg_objective, has_aux=True)(state.policy)
        policy, opt_pi = base.adam_step(state.policy, g, state.opt.policy, hp.lr)
        v_fn = lambda v: losses.value_loss(nets.value(v, mb.obs), mb.returns)  # noqa: E731
        (l_v, _), g_v = jax.value_and_grad(v_fn, has_aux=True)(state.value)
        value, opt_v = base.adam_step(state.value, g_v, state.opt.value, hp.lr_value)
        new = state.replace(policy=policy, value=value, opt=FPPOOpt(opt_pi, opt_v))
        return new, {"loss_objective": neg_obj, "divergence": info.divergence, "loss_value": l_v}

    return base.Algorithm(init, base.batch_learner(static, minibatch))
