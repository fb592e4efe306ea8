"""Experience collection: a `lax.scan` of vmapped policy sampling and `env.step`.

Shape convention: time-major [L, N] with L = T / N steps per environment and N environments.
Observation normalisation and reward scaling happen here, on the fly, as baselines'
VecNormalize does: the running observation statistics are updated with each step's observations
before they are normalised, and rewards are divided by the running std of the discounted return.
Logged returns are raw rewards.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from mmpo_jax import normalization as norm
from mmpo_jax.envs import batched_step
from mmpo_jax.networks import Networks, PolicyParams, gaussian_log_prob, gaussian_sample


class Transition(NamedTuple):
    """One step of N environments; stacked by the scan to [L, N, ...]."""

    obs: jax.Array            # [N, O] normalised observation the policy saw
    action: jax.Array         # [N, A] raw sample (log-probs use it; the env got clip(a, -b, b) or a)
    log_prob: jax.Array       # [N] log pi_old(a|s)
    reward: jax.Array         # [N] raw environment reward
    scaled_reward: jax.Array  # [N] reward used for learning (scaled when static.scale_reward)
    terminated: jax.Array     # [N] bool: bootstrap 0
    truncated: jax.Array      # [N] bool: bootstrap V(next_obs)
    next_obs: jax.Array       # [N, O] normalised true next observation (before any reset)
    episode_return: jax.Array  # [N] raw return of the episode that ended at this step, else 0
    episode_done: jax.Array   # [N] bool: an episode ended at this step (not one cut short by env_start)


@flax.struct.dataclass
class Collector:
    """What the rollout carries between iterations (all batched over N environments)."""

    env: Any                          # EnvState [N]
    obs_rms: norm.RunningMeanStd      # [O]
    reward_scaler: norm.RewardScaler  # [N]
    ep_return: jax.Array              # [N] raw return of the running episodes (NaN: not logged)


def start_offsets(key: jax.Array, num_envs: int, episode_length: int, env_start: jax.Array) -> jax.Array:
    """[N] int32 steps each environment's first episode counts as already passed: 0 with
    env_start 0 ("sync"), U{0, ..., episode_length - 1} with env_start 1 ("staggered"). Traced."""
    u = jax.random.randint(key, (num_envs,), 0, episode_length, jnp.int32)
    return jnp.where(env_start > 0.5, u, jnp.zeros_like(u))


def init_collector(env, key: jax.Array, num_envs: int, env_start: jax.Array = 0.0) -> Collector:
    """Reset N environments with independent keys and empty statistics.

    env_start (Hyperparams.env_start, traced 0/1): with 1 each environment's step counter starts at
    `start_offsets`, so its first time limit comes that many steps early. The running return of an
    environment so shortened starts at NaN: its first episode ends unlogged (`make_step`). The reset
    states are the same at either setting (the offsets draw from `fold_in(key, 1)`)."""
    env_state = jax.vmap(env.reset)(jax.random.split(key, num_envs))
    offsets = start_offsets(jax.random.fold_in(key, 1), num_envs, env.episode_length, jnp.asarray(env_start))
    env_state = env_state.replace(steps=env_state.steps + offsets)
    return Collector(env=env_state, obs_rms=norm.rms_init((env.observation_size,)),
                     reward_scaler=norm.reward_scaler_init(num_envs),
                     ep_return=jnp.where(offsets > 0, jnp.nan, 0.0).astype(jnp.float32))


def _normalize(obs_rms: norm.RunningMeanStd, obs: jax.Array, enabled: bool, clip: float) -> jax.Array:
    return norm.rms_normalize(obs_rms, obs, clip) if enabled else obs


def env_action(action: jax.Array, clip_actions: bool, bound: float = 1.0) -> jax.Array:
    """What the env gets for a policy sample [..., A]: clip(a, -bound, bound), or the raw sample;
    `bound` is the env's `action_bound` (1, or the actuators' half-range with action_space "gym")."""
    return jnp.clip(action, -bound, bound) if clip_actions else action


def make_step(env, nets: Networks, policy: PolicyParams, gamma: jax.Array, normalize_obs: bool = True,
              scale_reward: bool = True, clip_actions: bool = True, obs_clip: float = 10.0,
              resets: str = "lazy"):
    """The rollout's scan body `step(collector, key) -> (collector, Transition [N])`: one step of the N
    environments under `policy` (`collect` scans it; the training loop scans it itself).

    clip_actions: the env gets clip(a, -b, b) with b = env.action_bound (StaticConfig.action_bounds
    "clip"), else the raw sample ("simulator": the simulator clamps the controls, the control cost sees the raw action).
    obs_clip: the bound of normalised observations (StaticConfig.obs_clip: 10, or 5 with data="ppo1").
    resets: how the batch auto-resets (`envs.RESETS`; the same transitions either way).
    """
    env_step = batched_step(env, resets)  # one flat batch of environments under the caller's vmaps

    def step(c: Collector, k: jax.Array) -> tuple[Collector, Transition]:
        obs_rms = norm.rms_update(c.obs_rms, c.env.obs) if normalize_obs else c.obs_rms
        obs = _normalize(obs_rms, c.env.obs, normalize_obs, obs_clip)
        mean, log_std = nets.policy(policy, obs)
        action = gaussian_sample(k, mean, log_std)
        env_state, res = env_step(c.env, env_action(action, clip_actions, env.action_bound))
        done = jnp.logical_or(res.terminated, res.truncated)
        if scale_reward:
            scaler, scaled = norm.reward_scaler_step(c.reward_scaler, res.reward, done, gamma)
        else:
            scaler, scaled = c.reward_scaler, res.reward
        ep_return = c.ep_return + res.reward
        logged = jnp.logical_and(done, jnp.isfinite(ep_return))  # not a first episode cut short
        tr = Transition(obs=obs, action=action, log_prob=gaussian_log_prob(mean, log_std, action),
                        reward=res.reward, scaled_reward=scaled, terminated=res.terminated,
                        truncated=res.truncated,
                        next_obs=_normalize(obs_rms, res.final_obs, normalize_obs, obs_clip),
                        episode_return=jnp.where(logged, ep_return, 0.0), episode_done=logged)
        new = Collector(env=env_state, obs_rms=obs_rms, reward_scaler=scaler,
                        ep_return=jnp.where(done, 0.0, ep_return))
        return new, tr

    return step


def collect(env, nets: Networks, policy: PolicyParams, collector: Collector, key: jax.Array,
            gamma: jax.Array, length: int, normalize_obs: bool = True,
            scale_reward: bool = True, clip_actions: bool = True,
            obs_clip: float = 10.0, resets: str = "lazy") -> tuple[Collector, Transition]:
    """Run `length` steps of the N environments under `policy`; returns Transition [length, N].

    A `lax.scan` of `make_step(...)` over `jax.random.split(key, length)` (one key per step).
    """
    step = make_step(env, nets, policy, gamma, normalize_obs, scale_reward, clip_actions, obs_clip, resets)
    return jax.lax.scan(step, collector, jax.random.split(key, length))
