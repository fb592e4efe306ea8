"""Final-score protocol (Sec. 3.4.3) and the uniform-random baseline.

`static.eval_episodes` (20) episodes of the final policy per run, with sampled actions (the thesis'
protocol) and with the mean action, reported apart; each episode is one full episode from a fresh
initial state, scored by its raw return. Observations are normalised with the run's final (frozen)
statistics. Both protocols run side by side in one batch of 2 x episodes environments, so an
evaluation costs one episode length of sequential steps. Pure, jit- and vmap-able.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from mmpo_jax import envs, normalization
from mmpo_jax.rollout import env_action
from mmpo_jax.config import StaticConfig
from mmpo_jax.networks import Networks, gaussian_sample, make_networks


def run_episodes(env, act: Callable, key: jax.Array, num: int, clip_actions: bool = True) -> jax.Array:
    """Raw returns [num] of one episode per environment; act(obs [num, O], key) -> actions [num, A],
    given to the env clipped to [-b, b], b = env.action_bound (clip_actions), or raw (the simulator clamps them).
    No env is reset (`resets="none"`): the steps after an episode's end count for nothing."""
    k_reset, k_act = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, num))

    def step(carry, k):
        s, total, alive = carry
        s, res = env.step_batch(s, env_action(act(s.obs, k), clip_actions, env.action_bound), resets="none")
        total = total + jnp.where(alive, res.reward, 0.0)
        alive = alive & ~(res.terminated | res.truncated)
        return (s, total, alive), None

    init = (state, jnp.zeros((num,), jnp.float32), jnp.ones((num,), bool))
    (_, total, _), _ = jax.lax.scan(step, init, jax.random.split(k_act, env.episode_length))
    return total


def make_evaluate(static: StaticConfig, env=None, nets: Networks | None = None) -> Callable:
    """evaluate(train_state, key) -> {"sampled_return", "mean_action_return"} (means over episodes)."""
    env = env if env is not None else envs.for_static(static)
    nets = nets if nets is not None else make_networks(env.observation_size, env.action_size, static.hidden,
                                                       static.activation, static.mean_output)
    n = static.eval_episodes

    def evaluate(state, key: jax.Array) -> dict:
        policy, rms = state.algo.policy, state.collector.obs_rms

        def act(obs, k):
            if static.normalize_obs:
                obs = normalization.rms_normalize(rms, obs, static.obs_clip)
            mean, log_std = nets.policy(policy, obs)
            sampled = gaussian_sample(k, mean, log_std)
            return jnp.concatenate([sampled[:n], mean[n:]], axis=0)  # first n sample, last n use the mean

        returns = run_episodes(env, act, key, 2 * n, static.clip_actions)
        return {"sampled_return": jnp.mean(returns[:n]), "mean_action_return": jnp.mean(returns[n:]),
                "sampled_return_std": jnp.std(returns[:n]), "mean_action_return_std": jnp.std(returns[n:])}

    return static.traced_with_precision(evaluate)


def make_random_baseline(static: StaticConfig, env=None) -> Callable:
    """random_return(key) -> mean raw return of `eval_episodes` episodes of actions uniform over the
    action space, [-b, b] per actuator with b = env.action_bound."""
    env = env if env is not None else envs.for_static(static)
    bound = env.action_bound

    def random_return(key: jax.Array) -> jax.Array:
        def act(obs, k):
            return jax.random.uniform(k, (obs.shape[0], env.action_size), minval=-bound, maxval=bound)

        return jnp.mean(run_episodes(env, act, key, static.eval_episodes))

    return static.traced_with_precision(random_return)
