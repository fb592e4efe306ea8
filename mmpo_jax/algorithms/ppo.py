"""PPO-clip and PPO with the adaptive KL penalty (Sec. 2.3.4, Eq. 2.6).

Both follow OpenAI baselines' ppo2 (mujoco defaults), whose code the thesis ran: one Adam (eps 1e-5)
over the policy and a separate value network ("copy"), loss = -objective + value_coef * value loss,
global gradient-norm clip `max_grad_norm`, advantages normalised per minibatch (per batch with
`data="ppo1"`).
- `ppo` (clip): objective min(r A, clip(r, 1-c, 1+c) A); baselines' clipped value loss
  0.5 * max((V-R)^2, (V_old + clip(V-V_old, -c, c) - R)^2) (`static.value_clip`; off: ppo1's plain
  mean (V-R)^2, which follows returns of any scale); with `static.anneal` the learning rate
  and the clip range fall linearly to 0 over training (thesis Sec. 3.4.3: clip = 0.2 m).
- `ppo_kl`: objective mean(r A) - beta_kl * mean(KL(pi_theta || pi_old)) (Eq. 2.6) with the plain
  value loss; after each iteration beta_kl halves when the mean KL d < kl_target / 1.5 and doubles
  when d > 1.5 kl_target. The current beta_kl lives in `AlgoState.extra`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from mmpo_jax import divergences, losses
from mmpo_jax.algorithms import base
from mmpo_jax.networks import Networks, gaussian_log_prob


# The hyperparameters each variant reads (the CLI rejects the others) and the defaults that differ
# from `config.StaticConfig` / `config.Hyperparams` (baselines ppo2's mujoco settings: 32 minibatches).
HPARAMS = ("lr", "clip", "gamma", "lam", "value_coef", "max_grad_norm", "env_start", "timeout")
STATIC_DEFAULTS = dict(steps_per_iter=2048, epochs=10, minibatch_size=64, anneal=True)
HPARAM_DEFAULTS = dict(lr=3e-4, gamma=0.99, lam=0.95, clip=0.2, value_coef=0.5, max_grad_norm=0.5)
KL_HPARAMS = ("lr", "kl_target", "beta_kl", "gamma", "lam", "value_coef", "max_grad_norm", "env_start", "timeout")
KL_STATIC_DEFAULTS = dict(steps_per_iter=2048, epochs=10, minibatch_size=64, anneal=False)
KL_HPARAM_DEFAULTS = dict(lr=3e-4, gamma=0.99, lam=0.95, kl_target=0.01, beta_kl=1.0, value_coef=0.5,
                          max_grad_norm=0.5)


class PPOOpt(NamedTuple):
    adam: object  # one Adam over (policy, value)


class PPOKLExtra(NamedTuple):
    beta_kl: jax.Array  # adaptive penalty coefficient


def _global_norm(tree) -> jax.Array:
    """Global L2 norm of a pytree (optax.tree.norm where present; older optax: global_norm)."""
    tree_ns = getattr(optax, "tree", None)
    return tree_ns.norm(tree) if tree_ns is not None and hasattr(tree_ns, "norm") else optax.global_norm(tree)


def make(static, nets: Networks, adaptive_kl: bool = False) -> base.Algorithm:
    """PPO-clip (`adaptive_kl=False`) or PPO adaptive-KL for a `StaticConfig`."""
    opt = base.adam()

    def init(key, hparams) -> base.AlgoState:
        policy, value = nets.init(key)
        extra = PPOKLExtra(jnp.asarray(hparams.beta_kl, jnp.float32)) if adaptive_kl else ()
        return base.AlgoState(policy=policy, value=value, opt=PPOOpt(opt.init((policy, value))), extra=extra)

    def loss_fn(params, mb: base.Batch, hp, clip, beta_kl):
        policy, value = params
        adv = base.minibatch_advantages(mb.advantage, static)
        mean, log_std = nets.policy(policy, mb.obs)
        log_ratio = gaussian_log_prob(mean, log_std, mb.action) - mb.log_prob_old
        v = nets.value(value, mb.obs)
        if adaptive_kl:
            kl = divergences.gaussian_kl(mean, log_std, mb.mean_old, mb.log_std_old)
            obj, _ = losses.ppo_kl_penalty_objective(log_ratio, adv, kl, beta_kl)
            v_loss, _ = losses.value_loss(v, mb.returns)
        else:
            obj, _ = losses.ppo_clip_objective(log_ratio, adv, clip)
            v_loss = (losses.clipped_value_loss(v, mb.value_old, mb.returns, clip)[0] if static.value_clip
                      else losses.value_loss(v, mb.returns)[0])
        return -obj + hp.value_coef * v_loss, {"loss_policy": -obj, "loss_value": v_loss}

    def minibatch(state: base.AlgoState, mb: base.Batch, hp, lr, clip):
        beta_kl = state.extra.beta_kl if adaptive_kl else None
        params = (state.policy, state.value)
        (_, info), g = jax.value_and_grad(loss_fn, has_aux=True)(params, mb, hp, clip, beta_kl)
        g_norm = _global_norm(g)
        g = jax.tree.map(lambda x: x * jnp.minimum(1.0, hp.max_grad_norm / (g_norm + 1e-6)), g)
        (policy, value), adam_state = base.adam_step(params, g, state.opt.adam, lr)
        info["grad_norm"] = g_norm
        return state.replace(policy=policy, value=value, opt=PPOOpt(adam_state)), info

    def context(hp, progress):
        frac = 1.0 - progress if static.anneal else 1.0
        return hp, hp.lr * frac, hp.clip * frac

    def finish(state: base.AlgoState, batch: base.Batch, hp, ctx, info):
        info = jax.tree.map(jnp.mean, info)
        if adaptive_kl:
            mean, log_std = nets.policy(state.policy, batch.obs)
            d = jnp.mean(divergences.gaussian_kl(mean, log_std, batch.mean_old, batch.log_std_old))
            b = state.extra.beta_kl
            b = jnp.where(d < hp.kl_target / 1.5, b / 2.0, jnp.where(d > 1.5 * hp.kl_target, b * 2.0, b))
            state = state.replace(extra=PPOKLExtra(b))
            info["beta_kl"] = b
        else:
            info["clip_range"] = jnp.asarray(ctx[2], jnp.float32)
        return state, info

    learner = base.batch_learner(static, lambda s, mb, ctx: minibatch(s, mb, *ctx), context, finish)
    return base.Algorithm(init, learner)
