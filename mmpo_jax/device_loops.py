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
`on_device(zero, body)` applies it to a scan body's per-step input and output. The training loop
(`mmpo_jax.train`) is the one user: it scans the library's pure step functions through `on_device`;
`make_trainer(..., opaque_copies=False)` leaves them as they are (zero=None).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

_UNSIGNED = {1: jnp.uint8, 2: jnp.uint16, 4: jnp.uint32, 8: jnp.uint64}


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
    """`tree` unchanged in value; with `zero` given, every array leaf goes through an XOR with it
    (see the module docstring). zero: int32 scalar from `runtime_zero`, or None (no-op)."""
    if zero is None:
        return tree
    return jax.tree.map(lambda x: _through(zero, x), tree)


def on_device(zero: jax.Array | None, body: Callable, inputs: bool = True) -> Callable:
    """The scan body `body(carry, x) -> (carry, y)` with y, and x where `inputs`, passed through
    `opaque(zero, .)`: the same values, and the scan's per-step slice of xs (inputs) and stacking of
    ys are fused with a computation instead of being copies. zero=None: `body` itself."""
    if zero is None:
        return body

    def wrapped(carry: Any, x: Any) -> tuple[Any, Any]:
        carry, y = body(carry, opaque(zero, x) if inputs else x)
        return carry, opaque(zero, y)

    return wrapped
