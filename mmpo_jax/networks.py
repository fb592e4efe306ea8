"""Policy-mean and value MLPs (Table 3.1) and the diagonal Gaussian policy.

Shapes: observations [..., obs_size]; actions [..., action_size]; `log_std` [action_size] is one
state-independent vector (the thesis' Sigma), initialised to 0. Both networks are
obs -> 64 -> ReLU -> 64 -> ReLU -> out (Table 3.1; `activation="tanh"` for OpenAI baselines'
`mlp_policy`) with orthogonal initialisation (gain sqrt(2) on hidden layers, 0.01 on the policy output
and 1 on the value output, as OpenAI baselines). The policy mean is the linear output (Table 3.1) or,
with `mean_output="tanh"`, its tanh (bounded to [-1, 1], as in the thesis author's prototypes).
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

_LOG_2PI = float(np.log(2.0 * np.pi))


def orthogonal(scale: float = 1.0) -> Callable:
    """Orthogonal kernel initialiser (Saxe et al. 2014; OpenAI baselines' `ortho_init`) without LAPACK.

    For a kernel [in, out]: draw a Gaussian [max, min] matrix, orthonormalise its columns by
    Gram-Schmidt with re-orthogonalisation (CGS2; the Q of its QR with R's diagonal positive, i.e. a
    Haar-distributed orthogonal matrix, as `flax.linen.initializers.orthogonal`), transpose when
    in < out, multiply by `scale`. Why not flax's: its QR is a LAPACK custom call, and on XLA:CPU a
    program holding it beside a wide vmapped env reset (e.g. init of 2 runs x 64 MJX envs) deadlocks
    the CPU thread pool. Only elementwise ops and small matmuls here.
    """

    def init(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
        if len(shape) != 2:
            raise ValueError(f"orthogonal init takes a 2-D kernel shape, got {tuple(shape)}")
        n_in, n_out = int(shape[0]), int(shape[1])
        m, n = max(n_in, n_out), min(n_in, n_out)
        a = jax.random.normal(key, (m, n), jnp.float32)

        def column(q, j):
            earlier = (jnp.arange(n) < j).astype(q.dtype)  # columns 0..j-1 are already orthonormal
            v = q[:, j]
            for _ in range(2):  # CGS2: a second pass removes what rounding left of the projections
                v = v - q @ ((q.T @ v) * earlier)
            return q.at[:, j].set(v / jnp.linalg.norm(v)), None

        q, _ = jax.lax.scan(column, a, jnp.arange(n))
        q = q if n_in >= n_out else q.T
        return (scale * q).astype(dtype)

    return init


_ACTIVATIONS = {"relu": nn.relu, "tanh": jnp.tanh}


class MLP(nn.Module):
    """Fully connected network (ReLU or tanh hidden layers) with a linear output layer."""

    hidden: Sequence[int]
    out: int
    out_gain: float
    activation: str = "relu"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = _ACTIVATIONS[self.activation]
        for width in self.hidden:
            x = nn.Dense(width, kernel_init=orthogonal(np.sqrt(2.0)),
                         bias_init=nn.initializers.zeros)(x)
            x = act(x)
        return nn.Dense(self.out, kernel_init=orthogonal(self.out_gain),
                        bias_init=nn.initializers.zeros)(x)


@flax.struct.dataclass
class PolicyParams:
    """theta = [omega, Sigma]: MLP parameters of the mean and the state-independent log std [A]."""

    mean: dict
    log_std: jax.Array


class Networks(NamedTuple):
    """Pure functions of one architecture; build with `make_networks`.

    init(key) -> (PolicyParams, value_params)
    policy(params, obs [..., O]) -> (mean [..., A], log_std [A])
    value(value_params, obs [..., O]) -> [...]
    """

    init: Callable
    policy: Callable
    value: Callable


def make_networks(obs_size: int, action_size: int, hidden: Sequence[int] = (64, 64), activation: str = "relu",
                  mean_output: str = "linear") -> Networks:
    """Policy-mean and value MLPs for the given sizes (Table 3.1); activation "relu" or "tanh",
    mean_output "linear" or "tanh"."""
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation={activation!r}; valid choices: {', '.join(_ACTIVATIONS)}")
    if mean_output not in ("linear", "tanh"):
        raise ValueError(f"mean_output={mean_output!r}; valid choices: linear, tanh")
    mean_net = MLP(tuple(hidden), action_size, 0.01, activation)
    value_net = MLP(tuple(hidden), 1, 1.0, activation)
    squash = jnp.tanh if mean_output == "tanh" else (lambda x: x)

    def init(key: jax.Array) -> tuple[PolicyParams, dict]:
        k_pi, k_v = jax.random.split(key)
        dummy = jnp.zeros((obs_size,), jnp.float32)
        policy = PolicyParams(mean=mean_net.init(k_pi, dummy),
                              log_std=jnp.zeros((action_size,), jnp.float32))
        return policy, value_net.init(k_v, dummy)

    def policy(params: PolicyParams, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        return squash(mean_net.apply(params.mean, obs)), params.log_std

    def value(params: dict, obs: jax.Array) -> jax.Array:
        return value_net.apply(params, obs)[..., 0]

    return Networks(init, policy, value)


def gaussian_sample(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """a ~ N(mean, diag(exp(log_std)^2)); mean [..., A], log_std [A] -> [..., A]."""
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """log N(action; mean, diag(exp(2 log_std))) summed over the last axis -> [...]."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * _LOG_2PI, axis=-1)


def mean_action(mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """The deterministic (mean) action used by the mean-action evaluation protocol."""
    del log_std
    return mean
