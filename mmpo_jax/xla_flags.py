"""XLA flags the experiments set before JAX starts its backend.

MJX's constraint solver runs `while` loops (solver and line-search iterations) inside every env
step, and the rollout is a `lax.scan` (another `while`). On a GPU each loop iteration otherwise
returns to the host to test its condition and launch the body. With `WHILE` and `CONDITIONAL` in
XLA's command buffers (CUDA graphs with conditional nodes) the loops run on the device, without a
host round trip per iteration; the flags change no arithmetic.

Set `MMPO_JAX_COMMAND_BUFFERS=0` to leave XLA_FLAGS alone.
"""

from __future__ import annotations

import os

LOOP_COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
ASYNC_COPY_PASSES = ("gpu-copy-async-wrapper", "dynamic-slice-copy-fusion-async-wrapper")
NO_ASYNC_COPIES = f"--xla_disable_hlo_passes={','.join(ASYNC_COPY_PASSES)}"
"""Opt-in. XLA (jax 0.11.2) wraps a loop's pure-copy dynamic-(update-)slices, such as a scan stacking
its outputs or taking a minibatch, in async start/done pairs, and a loop whose body holds one runs
host-driven (`mmpo_jax.device_loops`, which removes most of them in the library's own loops). These
passes are the two that create such pairs. On top of device_loops they remove the few async
starts left (in the minibatch loop); the training rate does not change consistently, so they are
not a default (`python -m experiments.bench train async_copies=0` measures them)."""
OPT_OUT = "MMPO_JAX_COMMAND_BUFFERS"


def with_loop_command_buffers(xla_flags: str) -> str:
    """XLA_FLAGS text with LOOP_COMMAND_BUFFERS appended, unless it already sets command buffers."""
    if "xla_gpu_enable_command_buffer" in xla_flags:
        return xla_flags
    return f"{xla_flags} {LOOP_COMMAND_BUFFERS}".strip()


def enable_loop_command_buffers(environ=os.environ) -> bool:
    """Append LOOP_COMMAND_BUFFERS to environ["XLA_FLAGS"] (before the first JAX computation: XLA
    reads the flags when its backend starts). Returns whether the flag is now in effect. No effect on
    CPU; skipped when environ[OPT_OUT] == "0". Child processes inherit it through the environment."""
    if environ.get(OPT_OUT, "1") == "0":
        return False
    environ["XLA_FLAGS"] = with_loop_command_buffers(environ.get("XLA_FLAGS", ""))
    return LOOP_COMMAND_BUFFERS in environ["XLA_FLAGS"]


def disable_async_copies(environ=os.environ) -> None:
    """Add ASYNC_COPY_PASSES to environ["XLA_FLAGS"]'s --xla_disable_hlo_passes list (created if
    absent), before the first JAX computation. Child processes inherit it."""
    flags = environ.get("XLA_FLAGS", "").split()
    for i, f in enumerate(flags):
        if f.startswith("--xla_disable_hlo_passes="):
            names = [n for n in f.split("=", 1)[1].split(",") if n]
            names += [n for n in ASYNC_COPY_PASSES if n not in names]
            flags[i] = "--xla_disable_hlo_passes=" + ",".join(names)
            break
    else:
        flags.append(NO_ASYNC_COPIES)
    environ["XLA_FLAGS"] = " ".join(flags)


FAST_CPU_COMPILE = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
"""Compile time over run time on the CPU: LLVM without optimisation and XLA's CPU fusions emitted
by its older (non-MLIR) emitters. Programs compile several times faster and run up to about twice as
slow; the test suite sets them (tests/conftest.py), a long run should not. Figures:
benchmarks/cpu-2026-12-22-compile-flags/."""


def with_flags(xla_flags: str, flags: tuple[str, ...]) -> str:
    """XLA_FLAGS text with each of `flags` appended whose name (the part before "=") it does not
    set yet: an explicit setting wins."""
    words = xla_flags.split()
    names = {w.split("=", 1)[0] for w in words}
    words += [f for f in flags if f.split("=", 1)[0] not in names]
    return " ".join(words)
