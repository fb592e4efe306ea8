"""The sweep's flat runs axis on a device mesh, and its split over hosts.

A sweep group is R = configs x seeds independent runs. The runner flattens them into one leading
axis (run i = config i // S, seed i % S) and vmaps `Trainer.init` / `Trainer.run` / the evaluation
once over it. Here that axis is laid out on a 1-D `Mesh` of devices (axis name "runs") with
`NamedSharding(mesh, P("runs"))`: every leaf of the train state, the hyperparameters, the keys and
the metrics has the runs axis first, so jit partitions the vmapped program into one slice of runs
per device; the runs never interact, so the partitioned program needs no collectives
(`check_split` verifies it from the compiled executable). The train state is initialised on one
device and then spread (see experiments/runner.py: a sharded init deadlocks on multi-device CPU).

When R does not divide by the device count the axis is padded to a multiple of it by repeating
real runs (`pad_index`: run j of the padded axis is real run j % R), so padding rows compute a
copy of a real run (finite whenever that run is) and are sliced off (`unpad`) before anything is
saved. Host arrays and checkpoints only ever hold the R real runs, so a run saved on one device
count resumes on another.

Several hosts (`jax.distributed`): each process takes a contiguous block of the runs of every group
(`split_runs`) and trains it on its own local devices; nothing crosses hosts during training. The
runner writes one part file per host and process 0 merges them.
"""

from __future__ import annotations

import math
import os
import re
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["AXIS", "resolve_devices", "runs_mesh", "runs_sharding", "padded_size", "pad_index", "pad",
           "unpad", "split_runs", "collectives", "check_split", "distributed_requested",
           "initialize_distributed"]

AXIS = "runs"

# HLO ops that move data between devices; a split of independent runs needs none of them
_COLLECTIVES = ("all-reduce", "all-gather", "all-to-all", "collective-permute", "reduce-scatter",
                "collective-broadcast", "ragged-all-to-all")


def resolve_devices(devices: str | int, available: Sequence[Any] | None = None) -> list[Any]:
    """`devices=all` -> every local device; an integer n -> the first n (ValueError if fewer exist)."""
    available = list(jax.local_devices() if available is None else available)
    if devices == "all":
        return available
    n = int(devices)
    if n < 1:
        raise ValueError(f"devices={devices} is out of range; expected all or an integer >= 1")
    if n > len(available):
        raise ValueError(f"devices={n} but this process sees {len(available)} device(s) "
                         f"({available[0].platform}); use devices=all or at most {len(available)}")
    return available[:n]


def runs_mesh(devices: Sequence[Any]) -> Mesh:
    """A 1-D mesh whose only axis, "runs", spans `devices`."""
    return Mesh(np.asarray(list(devices), dtype=object), (AXIS,))


def runs_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (runs) axis split over the mesh, every other axis whole on each device."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def padded_size(n: int, num_devices: int) -> int:
    """The smallest multiple of `num_devices` that is >= n."""
    return num_devices * math.ceil(n / num_devices)


def pad_index(n: int, num_devices: int) -> np.ndarray:
    """Indices into the n real runs for each row of the padded axis: 0..n-1, then 0, 1, ... again."""
    if n < 1:
        raise ValueError("no runs to shard")
    return np.arange(padded_size(n, num_devices)) % n


def pad(tree: Any, num_devices: int) -> Any:
    """Pad every leaf's leading axis (n real runs) to a multiple of `num_devices` by repeating runs."""
    n = _leading(tree)
    idx = pad_index(n, num_devices)
    if len(idx) == n:
        return tree
    return jax.tree.map(lambda x: x[idx] if isinstance(x, np.ndarray) else jnp.take(x, idx, axis=0), tree)


def unpad(tree: Any, n: int) -> Any:
    """The first n rows (the real runs) of every leaf."""
    return jax.tree.map(lambda x: x[:n], tree)


def _leading(tree: Any) -> int:
    sizes = {x.shape[0] for x in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"leaves disagree on the runs axis: sizes {sorted(sizes)}")
    return sizes.pop()


def split_runs(n: int, process_index: int, process_count: int) -> range:
    """Process `process_index`'s contiguous block of runs 0..n-1 (sizes differ by at most one)."""
    if not 0 <= process_index < process_count:
        raise ValueError(f"process index {process_index} outside 0..{process_count - 1}")
    lo = process_index * n // process_count
    hi = (process_index + 1) * n // process_count
    return range(lo, hi)


def collectives(hlo_text: str) -> list[str]:
    """Names of the cross-device ops in an HLO module's text (empty: no communication)."""
    found = set()
    for op in _COLLECTIVES:
        if re.search(rf"\b{op}(-start)?\(", hlo_text):
            found.add(op)
    return sorted(found)


def check_split(compiled: Any, sharding: NamedSharding) -> dict[str, Any]:
    """What a compiled executable does with the runs axis: whether every output is split like
    `sharding`, and the collectives in its partitioned HLO (none for independent runs)."""
    outs = jax.tree.leaves(compiled.output_shardings)
    out_shapes = jax.tree.leaves(compiled.out_info)
    split = all(s.is_equivalent_to(sharding, len(a.shape)) for s, a in zip(outs, out_shapes))
    hlo = compiled.as_text()
    return {"devices": sharding.mesh.size, "outputs_split": bool(split), "collectives": collectives(hlo)}


# ------------------------------------------------------------------------------------- hosts

_LAUNCHERS = (("SLURM_STEP_NUM_TASKS", "srun"), ("OMPI_COMM_WORLD_SIZE", "mpirun"))


def distributed_requested(mode: str, environ: Mapping[str, str] | None = None) -> bool:
    """distributed=on -> True; off -> False; auto -> True when a multi-process launch is visible:
    JAX_COORDINATOR_ADDRESS is set, or srun / mpirun started more than one task."""
    if mode in ("on", "off"):
        return mode == "on"
    env = os.environ if environ is None else environ
    if env.get("JAX_COORDINATOR_ADDRESS"):
        return True
    return any(_int(env.get(var)) > 1 for var, _ in _LAUNCHERS)


def _int(s: str | None) -> int:
    try:
        return int(s) if s else 0
    except ValueError:
        return 0


def initialize_distributed(environ: Mapping[str, str] | None = None) -> tuple[int, int]:
    """`jax.distributed.initialize()` before any computation; returns (process_index, process_count).

    Coordinator, process count and id come from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and
    JAX_PROCESS_ID when set, otherwise from jax's cluster detection (SLURM, Open MPI, ...)."""
    env = os.environ if environ is None else environ
    kwargs = {}
    if env.get("JAX_COORDINATOR_ADDRESS"):
        kwargs["coordinator_address"] = env["JAX_COORDINATOR_ADDRESS"]
    for var, arg in (("JAX_NUM_PROCESSES", "num_processes"), ("JAX_PROCESS_ID", "process_id")):
        if env.get(var):
            kwargs[arg] = int(env[var])
    jax.distributed.initialize(**kwargs)
    return jax.process_index(), jax.process_count()
