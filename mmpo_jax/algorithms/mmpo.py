"""MMPO and MMPO+Ent (Chapter 3, Algorithm 1).

Per minibatch, in Algorithm 1's order, each with its own Adam (lr = hparams.lr, value: lr_value, both
times the schedule's factor 1 - lr_decay * progress, `base.scheduled`):
  1. theta <- Adam_J ascending J = mean[r_t A_t]                                    (Eq. 3.6)
  2. theta <- Adam_KL descending L_KL = max(mean[KL(pi_theta || pi_old)] - eps, 0)   (Eq. 3.7;
     `kl_direction=1` bounds KL(pi_old || pi_theta) instead), at the theta after step 1
     (`mmpo_update="sequential"`, default) or at the same theta as step 1 (`"simultaneous"`).
  3. log_std <- Adam_Ent descending L_Ent = max(mean[H(pi_theta) - H(pi_old)] - beta, 0)
     (Sec. 3.2.2; beta = +inf switches it off: zero gradient, so Adam_Ent never moves).
  4. phi <- Adam_V descending mean[(V_phi(s_t) - R_t)^2]                            (Eq. 3.8)
Advantages are normalised per minibatch (per batch with `data="ppo1"`). A ramp's gradient is exactly 0
while its constraint holds. With `ramp_idle=0` ("step", the default) Adam_KL / Adam_Ent still step on
that zero gradient, as any Adam run every minibatch does: the decaying first moment of an active step
keeps moving the parameters over the following minibatches (late in training, one active step among
idle ones moves them by about ten times that step in all). With `ramp_idle=1` ("skip") an
inactive ramp's Adam and the parameters it updates stay as they were, so a ramp moves nothing while
its constraint holds, as Sec. 3.2.1 describes the two cases.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mmpo_jax import losses
from mmpo_jax.algorithms import base
from mmpo_jax.networks import Networks, gaussian_log_prob


# The hyperparameters MMPO and MMPO+Ent read (the CLI rejects the others) and the defaults that
# differ from `config.StaticConfig` / `config.Hyperparams` (Table A.1).
HPARAMS = ("eps", "beta", "lr", "lr_value", "lr_decay", "kl_direction", "ramp_idle", "gamma", "lam", "env_start",
           "timeout")
STATIC_DEFAULTS = dict(steps_per_iter=2048, epochs=10, minibatch_size=64)
HPARAM_DEFAULTS = dict(lr=3e-4, lr_value=3e-4, gamma=0.99, lam=0.95, lr_decay=1.0, kl_direction=0.0,
                       ramp_idle=0.0)


def ramp_step(params, grads, opt_state, lr, active, ramp_idle):
    """One ramp Adam's step (Algorithm 1's KL or entropy step): `base.adam_step`, or, where the ramp is
    inactive and `ramp_idle` is 1 ("skip"), the parameters and the Adam state unchanged. Traced:
    `active` a bool scalar, `ramp_idle` a 0/1 float; with ramp_idle 0 the step is adam_step's exactly."""
    new_params, new_state = base.adam_step(params, grads, opt_state, lr)
    hold = jnp.logical_and(ramp_idle > 0.5, jnp.logical_not(active))
    keep = lambda old, new: jax.tree.map(lambda o, n: jnp.where(hold, o, n), old, new)  # noqa: E731
    return keep(params, new_params), keep(opt_state, new_state)


class MMPOOpt(NamedTuple):
    j: object      # Adam_J over all policy parameters
    kl: object     # Adam_KL over all policy parameters
    ent: object    # Adam_Ent over log_std only
    value: object  # Adam_V


def make(static, nets: Networks) -> base.Algorithm:
    """MMPO for a `StaticConfig` (minibatch size, epochs, update order)."""
    sequential = static.mmpo_update == "sequential"
    opt = base.adam()

    def init(key, hparams) -> base.AlgoState:
        del hparams
        policy, value = nets.init(key)
        return base.AlgoState(policy=policy, value=value,
                              opt=MMPOOpt(opt.init(policy), opt.init(policy), opt.init(policy.log_std),
                                          opt.init(value)),
                              extra=())

    def minibatch(state: base.AlgoState, mb: base.Batch, hp) -> tuple[base.AlgoState, dict]:
        adv = base.minibatch_advantages(mb.advantage, static)

        def neg_surrogate(p):
            mean, log_std = nets.policy(p, mb.obs)
            j, info = losses.surrogate_objective(gaussian_log_prob(mean, log_std, mb.action) - mb.log_prob_old, adv)
            return -j, info

        def kl_loss(p):
            mean, log_std = nets.policy(p, mb.obs)
            return losses.mmpo_kl_loss(mean, log_std, mb.mean_old, mb.log_std_old, hp.eps, hp.kl_direction)

        (neg_j, _), g_j = jax.value_and_grad(neg_surrogate, has_aux=True)(state.policy)
        p1, opt_j = base.adam_step(state.policy, g_j, state.opt.j, hp.lr)
        (l_kl, kl_info), g_kl = jax.value_and_grad(kl_loss, has_aux=True)(p1 if sequential else state.policy)
        p2, opt_kl = ramp_step(p1, g_kl, state.opt.kl, hp.lr, kl_info.active, hp.ramp_idle)

        ent_fn = lambda ls: losses.mmpo_entropy_loss(ls, mb.log_std_old, hp.beta)  # noqa: E731
        (l_ent, ent_info), g_ent = jax.value_and_grad(ent_fn, has_aux=True)(p2.log_std)
        log_std, opt_ent = ramp_step(p2.log_std, g_ent, state.opt.ent, hp.lr, ent_info.active, hp.ramp_idle)

        v_fn = lambda v: losses.value_loss(nets.value(v, mb.obs), mb.returns)  # noqa: E731
        (l_v, _), g_v = jax.value_and_grad(v_fn, has_aux=True)(state.value)
        value, opt_v = base.adam_step(state.value, g_v, state.opt.value, hp.lr_value)

        new = state.replace(policy=p2.replace(log_std=log_std), value=value,
                            opt=MMPOOpt(opt_j, opt_kl, opt_ent, opt_v))
        info = {"loss_surrogate": neg_j, "loss_kl": l_kl, "loss_entropy": l_ent, "loss_value": l_v,
                "kl_ramp_active": kl_info.active.astype(jnp.float32),
                "ent_ramp_active": ent_info.active.astype(jnp.float32)}
        return new, info

    return base.Algorithm(init, base.batch_learner(static, minibatch))
