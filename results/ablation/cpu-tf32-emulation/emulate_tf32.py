"""Run `experiments.sweep WORDS` with every float32 matrix product's operands rounded to TF32 (a
10-bit mantissa, round to nearest even) before a float32 product: on a CPU, what an NVIDIA GPU's
default matmul precision does to the forward products."""

import sys

import jax
import jax.numpy as jnp
from jax._src.lax import lax as _lax

_ORIGINAL = _lax.dot_general


def to_tf32(x):
    """x rounded to 10 mantissa bits (float32 keeps 23): round to nearest, ties to even. The
    rounding has no derivative of its own (an integer bitcast): the gradient passes straight
    through, as for an unrounded x."""
    if getattr(x, "dtype", None) != jnp.float32:
        return x
    bits = jax.lax.bitcast_convert_type(x, jnp.uint32)
    bits = (bits + jnp.uint32(0x0FFF) + ((bits >> 13) & jnp.uint32(1))) & jnp.uint32(0xFFFFE000)
    rounded = jax.lax.bitcast_convert_type(bits, jnp.float32)
    return x + jax.lax.stop_gradient(rounded - x)  # rounded forward; the gradient passes as for x


def dot_general(lhs, rhs, *args, **kwargs):
    return _ORIGINAL(to_tf32(jnp.asarray(lhs)), to_tf32(jnp.asarray(rhs)), *args, **kwargs)


def install(scope: str = "all"):
    """scope "all": every dot_general (physics, networks, losses); "networks": only the policy and
    value MLPs' Dense layers; "physics": every one but those layers."""
    if scope in ("networks", "physics"):  # the networks' Dense layers: emulated, or kept exact
        import functools

        import flax.linen as nn

        from mmpo_jax import networks
        dense_dot = dot_general if scope == "networks" else _ORIGINAL
        networks.nn = type("nn", (), {**{k: getattr(nn, k) for k in dir(nn) if not k.startswith("__")},
                                      "Dense": functools.partial(nn.Dense, dot_general=dense_dot)})
        if scope == "networks":
            return
    _lax.dot_general = dot_general
    jax.lax.dot_general = dot_general


if __name__ == "__main__":
    scope = "all"
    if sys.argv[1:2] and sys.argv[1].startswith("scope="):
        scope = sys.argv.pop(1).split("=", 1)[1]
    install(scope)
    if scope in ("all", "physics"):
        a = jnp.linspace(1.0, 2.0, 64).reshape(8, 8)
        exact = _ORIGINAL(a, a, (((1,), (0,)), ((), ())))
        rel = float(jnp.max(jnp.abs(a @ a - exact) / jnp.abs(exact)))
        print(f"TF32 emulation ({scope}): max relative change of a test product {rel:.2e}", flush=True)
        assert 1e-5 < rel < 1e-2
    else:
        print("TF32 emulation on the networks' Dense layers", flush=True)
    from experiments import sweep
    sys.exit(sweep.main(sys.argv[1:]))
