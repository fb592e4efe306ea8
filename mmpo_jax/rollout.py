"""Experience collection: a `lax.scan` of vmapped policy sampling and `env.step`.

Shape convention: time-major [L, N] with L = T / N steps per environment and N environments.
Observation normalisation and reward scaling (SPEC section 7) happen here, on the fly, as baselines'
VecNormalize does: the running observation statistics are updated with each step's observations
before they are normalised, and rewards are divided by the running std of the discounted return.
Logged returns are raw rewards.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from mmpo_jax import device_loops
from mmpo_jax import normalization as norm
from mmpo_jax.envs import merge_batch_axes
from mmpo_jax.networks import Networks, PolicyParams, gaussian_log_prob, gaussian_sample


class Transition(NamedTuple):
    """One step of N environments; stacked by the scan to [L, N, ...]."""

    obs: jax.Array            # [N, O] normalised observation the policy saw
    action: jax.Array         # [N, A] raw sample (log-probs use it; the env got clip(a, -1, 1) or a)
    log_prob: jax.Array       # [N] log pi_old(a|s)
    reward: jax.Array         # [N] raw environment reward
    scaled_reward: jax.Array  # [N] reward used for learning (scaled when static.scale_reward)
    terminated: jax.Array     # [N] bool: bootstrap 0
    truncated: jax.Array      # [N] bool: bootstrap V(next_obs)
    next_obs: jax.Array       # [N, O] normalised true next observation (before any reset)
    episode_return: jax.Array  # [N] raw return of the episode that ended at this step, else 0
    episode_done: jax.Array   # [N] bool: an episode ended at this step


@flax.struct.dataclass
class Collector:
    """What the rollout carries between iterations (all batched over N environments)."""

    env: Any                          # EnvState [N]
    obs_rms: norm.RunningMeanStd      # [O]
    reward_scaler: norm.RewardScaler  # [N]
    ep_return: jax.Array              # [N] raw return of the running episodes


def init_collector(env, key: jax.Array, num_envs: int) -> Collector:
    """Reset N environments with independent keys and empty statistics."""
    env_state = jax.vmap(env.reset)(jax.random.split(key, num_envs))
    return Collector(env=env_state, obs_rms=norm.rms_init((env.observation_size,)),
                     reward_scaler=norm.reward_scaler_init(num_envs),
                     ep_return=jnp.zeros((num_envs,), jnp.float32))


def _normalize(obs_rms: norm.RunningMeanStd, obs: jax.Array, enabled: bool) -> jax.Array:
    return norm.rms_normalize(obs_rms, obs) if enabled else obs


def env_action(action: jax.Array, clip_actions: bool) -> jax.Array:
    """What the env gets for a policy sample [..., A]: clip(a, -1, 1), or the raw sample."""
    return jnp.clip(action, -1.0, 1.0) if clip_actions else action


def pack_transition(tr: Transition, batch_ndim: int = 1) -> jax.Array:
    """One step's Transition [*B, ...] (B: the first `batch_ndim` axes, e.g. [N] or [R, N]) as one
    float32 array [*B, K] (bools as 0 / 1, exact; None fields left out), so that the scan stacks a
    single output per step instead of one per field; `unpack_transition` inverts it."""
    cols = [jnp.asarray(x, jnp.float32).reshape(x.shape[:batch_ndim] + (-1,)) for x in tr if x is not None]
    return jnp.concatenate(cols, axis=-1)


def unpack_transition(packed: jax.Array, like: Transition, batch_ndim: int = 1) -> Transition:
    """[..., K] from `pack_transition` -> Transition [..., *features] with the feature shapes (after
    the first `batch_ndim` axes) and dtypes of `like`'s fields (a None field stays None)."""
    out, start = [], 0
    lead = packed.shape[:-1]
    for x in like:
        if x is None:
            out.append(None)
            continue
        features = tuple(x.shape[batch_ndim:])
        width = int(np.prod(features, dtype=np.int64))
        out.append(packed[..., start:start + width].reshape(lead + features).astype(x.dtype))
        start += width
    return Transition(*out)


def collect(env, nets: Networks, policy: PolicyParams, collector: Collector, key: jax.Array,
            gamma: jax.Array, length: int, normalize_obs: bool = True,
            scale_reward: bool = True, clip_actions: bool = True,
            zero: jax.Array | None = None, pack: bool = False,
            log_prob_after: bool = False) -> tuple[Collector, Transition]:
    """Run `length` steps of the N environments under `policy`; returns Transition [length, N].

    One run's view: under `vmap` (over seeds, configs, ...) every batch axis merges into one explicit
    runs axis R (`_collect_runs`, through `jax.custom_batching.custom_vmap`), and the scan carries
    the R runs' environments as ONE flat [R * N] batch, stepped by one `vmap(env.step)`; only the
    observations and actions are reshaped to [R, N, ...] for the R policies. Stepping a flat batch
    whose carry were [R, N, ...] (a per-step reshape) compiled to ~40 more copies per step than the
    raw runner (experiments.rollout_probe); this way the step loop's env part is the raw runner's.

    clip_actions: the env gets clip(a, -1, 1) (StaticConfig.action_bounds "clip"), else the raw
    sample ("simulator": the simulator clamps the controls, the control cost sees the raw action).
    zero: `device_loops.runtime_zero(...)`; each step's Transition then passes through
    `device_loops.opaque` before the scan stacks it (same values; the loop can stay on the GPU).
    pack: the scan stacks one [N, K] float32 array per step (`pack_transition`) instead of one array
    per field; same values. log_prob_after: log pi_old(a|s) is computed after the scan, over the
    stacked [length, N] observations and actions, instead of in every step; same formula. Both cut
    the kernels of a step (experiments.rollout_probe measures each).
    """
    opts = dict(length=length, normalize_obs=normalize_obs, scale_reward=scale_reward,
                clip_actions=clip_actions, opaque=zero is not None, pack=pack,
                log_prob_after=log_prob_after)
    zero = jnp.zeros((), jnp.int32) if zero is None else jnp.asarray(zero, jnp.int32)

    @jax.custom_batching.custom_vmap
    def runs(policy, collector, key, gamma, zero):  # every argument with a leading runs axis R
        return _collect_runs(env, nets, policy, collector, key, gamma, zero, **opts)

    @runs.def_vmap
    def _merge(axis_size, in_batched, *args):  # [B, R, ...] -> [B * R, ...] -> back
        def batched(x, is_batched):
            return x if is_batched else jnp.broadcast_to(x, (axis_size,) + x.shape)

        args = merge_batch_axes(jax.tree.map(batched, args, tuple(in_batched)))
        out = runs(*args)
        out = jax.tree.map(lambda x: x.reshape((axis_size, x.shape[0] // axis_size) + x.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    one = jax.tree.map(lambda x: x[None], (policy, collector, key, gamma, zero))
    return jax.tree.map(lambda x: x[0], runs(*one))


def _act(nets: Networks, policy: PolicyParams, obs_rms: norm.RunningMeanStd, env_obs: jax.Array,
         key: jax.Array, normalize_obs: bool):
    """One run's policy half of a step: statistics updated with the observations [N, O], the
    normalised observations, pi_old's (mean [N, A], log_std [A]) and a sample a [N, A]."""
    obs_rms = norm.rms_update(obs_rms, env_obs) if normalize_obs else obs_rms
    obs = _normalize(obs_rms, env_obs, normalize_obs)
    mean, log_std = nets.policy(policy, obs)
    return obs_rms, obs, mean, log_std, gaussian_sample(key, mean, log_std)


def _record(scaler: norm.RewardScaler, ep_return: jax.Array, obs_rms: norm.RunningMeanStd,
            obs: jax.Array, mean: jax.Array, log_std: jax.Array, action: jax.Array, res,
            gamma: jax.Array, normalize_obs: bool, scale_reward: bool, log_prob: bool):
    """One run's bookkeeping half of a step, after the env step's result `res` [N]: the new reward
    scaler and running returns, and the step's Transition [N, ...] (log_prob None when not `log_prob`)."""
    done = jnp.logical_or(res.terminated, res.truncated)
    if scale_reward:
        scaler, scaled = norm.reward_scaler_step(scaler, res.reward, done, gamma)
    else:
        scaled = res.reward
    ep_return = ep_return + res.reward
    tr = Transition(obs=obs, action=action,
                    log_prob=gaussian_log_prob(mean, log_std, action) if log_prob else None,
                    reward=res.reward, scaled_reward=scaled, terminated=res.terminated,
                    truncated=res.truncated, next_obs=_normalize(obs_rms, res.final_obs, normalize_obs),
                    episode_return=jnp.where(done, ep_return, 0.0), episode_done=done)
    return scaler, jnp.where(done, 0.0, ep_return), tr


def _collect_runs(env, nets: Networks, policy: PolicyParams, collector: Collector, key: jax.Array,
                  gamma: jax.Array, zero: jax.Array, *, length: int, normalize_obs: bool,
                  scale_reward: bool, clip_actions: bool, opaque: bool, pack: bool,
                  log_prob_after: bool) -> tuple[Collector, Transition]:
    """`collect` for R runs given explicitly: every argument has a leading axis R (collector.env
    [R, N, ...], key [R, 2], gamma [R], zero [R]); returns (Collector [R], Transition [R, length, N]).
    The scan carries the environments flat, [R * N, ...]."""
    runs = jax.tree.leaves(gamma)[0].shape[0] if jnp.ndim(gamma) else 1
    num_envs = collector.ep_return.shape[1]
    step_zero = jnp.max(zero) if opaque else None  # 0 at run time for every run; unknown to XLA
    env_step = jax.vmap(env.step)

    def by_run(x):  # [R * N, ...] -> [R, N, ...]
        return x.reshape((runs, num_envs) + x.shape[1:])

    def transition(carry, k):
        env_state, obs_rms, scaler, ep_return = carry
        obs_rms, obs, mean, log_std, action = jax.vmap(
            lambda p, r, o, kk: _act(nets, p, r, o, kk, normalize_obs))(policy, obs_rms, by_run(env_state.obs), k)
        env_state, res = env_step(env_state, merge_batch_axes(env_action(action, clip_actions)))
        scaler, ep_return, tr = jax.vmap(
            lambda *a: _record(*a, normalize_obs=normalize_obs, scale_reward=scale_reward,
                               log_prob=not log_prob_after))(
            scaler, ep_return, obs_rms, obs, mean, log_std, action, jax.tree.map(by_run, res), gamma)
        return (env_state, obs_rms, scaler, ep_return), tr

    def step(carry, k):
        carry, tr = transition(carry, k)
        return carry, device_loops.opaque(step_zero, pack_transition(tr, 2) if pack else tr)

    keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, length))(key), 0, 1)  # [length, R, 2]
    carry = (merge_batch_axes(collector.env), collector.obs_rms, collector.reward_scaler, collector.ep_return)
    if pack:
        like = jax.eval_shape(transition, carry, keys[0])[1]  # the fields' [R, N, ...] shapes
    carry, traj = jax.lax.scan(step, carry, keys)  # Transition [length, R, N, ...]
    if pack:
        traj = unpack_transition(traj, like, 2)
    traj = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traj)  # [R, length, N, ...]
    if log_prob_after:
        mean, log_std = jax.vmap(nets.policy)(policy, traj.obs)
        traj = traj._replace(log_prob=gaussian_log_prob(mean, log_std[:, None, None], traj.action))
    env_state, obs_rms, scaler, ep_return = carry
    return Collector(env=jax.tree.map(by_run, env_state), obs_rms=obs_rms, reward_scaler=scaler,
                     ep_return=ep_return), traj
