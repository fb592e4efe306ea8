"""Keep the training program's loops on the GPU: no copy-only dynamic-(update-)slice in a loop body.

With XLA's loop command buffers (`xla_flags.LOOP_COMMAND_BUFFERS`) a `while` loop whose body is all
kernels runs as one CUDA graph with a conditional node. XLA (jax 0.11.2) turns a dynamic-update-slice
or dynamic-slice that only copies (a scan stacking a value it did not compute in the same fusion,
a scan slicing a minibatch for a matmul) into an async copy start/done pair, and a loop holding such
a pair runs host-driven: one graph launch and one condition read-back per trip (the rollout, GAE,
minibatch and epoch loops of training would; `experiments.bench`'s train rows list the loops that
still hold async copies).

`opaque(zero, tree)` returns the same bits through an XOR with `zero`, an int32 that is 0 at run time
but unknown to the compiler (`runtime_zero`), so the slice or its update is fused with a (no-op)
computation and is no longer a copy. Results are bit-identical (`tests/test_device_loops.py`).
`MMPO_JAX_OPAQUE_COPIES=0` (read when a function is traced) turns it off, for a same-run peer.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp

OPT_OUT = "MMPO_JAX_OPAQUE_COPIES"
_UNSIGNED = {1: jnp.uint8, 2: jnp.uint16, 4: jnp.uint32, 8: jnp.uint64}


def enabled(environ=os.environ) -> bool:
    """Whether `opaque` rewrites its leaves (the default); environ[OPT_OUT] == "0" turns it off."""
    return environ.get(OPT_OUT, "1") != "0"


def runtime_zero(x: jax.Array) -> jax.Array:
    """int32 0 from a traced value known (to us, not to XLA) to be >= 0 or NaN, such as an iteration
    count or the training progress; shape of x (a scalar per run under the sweep's vmaps)."""
    return (jnp.asarray(x) < 0).astype(jnp.int32)


def _through(zero: jax.Array, x: Any) -> Any:
    """x, bit for bit, as the output of an XOR with `zero` (x's shape and dtype)."""
    if x is None or not hasattr(x, "dtype") or jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return x
    if x.dtype == jnp.bool_:
        return jnp.logical_xor(x, zero != 0)
    unsigned = _UNSIGNED[jnp.dtype(x.dtype).itemsize]
    bits = jax.lax.bitcast_convert_type(x, unsigned)
    return jax.lax.bitcast_convert_type(bits ^ zero.astype(unsigned), x.dtype)


def opaque(zero: jax.Array | None, tree: Any) -> Any:
    """`tree` unchanged in value; with `zero` given and `enabled()`, every array leaf goes through an
    XOR with it (see the module docstring). zero: int32 scalar from `runtime_zero`, or None (no-op)."""
    if zero is None or not enabled():
        return tree
    return jax.tree.map(lambda x: _through(zero, x), tree)
