"""Orbax checkpoints of a whole (possibly vmapped) training state.

A checkpoint holds one pytree (the batched `TrainState` of a sweep group: parameters, all optimizer
states, normalisation statistics, PRNG keys, iteration; plus whatever else the caller puts in, such
as the metrics collected so far) and a JSON metadata dict that identifies the run it belongs to.

- Writes are atomic: orbax writes into a temporary directory and renames it when complete, so a
  process killed mid-save leaves the previous checkpoint as the latest readable one.
- `restore` checks the stored metadata against the expected one and the stored tree structure,
  shapes and dtypes against a target; any difference, and any unreadable checkpoint, raises
  `CheckpointError` with a message saying what differs. There is no silent restart.
- Typed PRNG keys (`jax.random.key`) are stored as their raw `key_data` and re-wrapped on restore
  with the target's key implementation; orbax itself need not know about them.
"""

from __future__ import annotations

import json
import math
import os
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import orbax.checkpoint as ocp

__all__ = ["CheckpointError", "Checkpointer"]


class CheckpointError(RuntimeError):
    """A checkpoint is unreadable, or belongs to a different run than the one asked for."""


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_storable(tree: Any) -> dict[str, np.ndarray]:
    """The tree as a flat dict leaf_00000.. -> numpy array (typed keys as raw key data).

    Flat, index-named leaves keep orbax independent of the tree's node types and path spellings;
    the paths themselves are checked through the metadata's "structure". Zero-size leaves (MJX
    states hold some, e.g. `act` of a model without activations) are left out: orbax refuses them
    and their value is fixed by their shape, which the target supplies on restore.
    """
    out = {}
    for i, x in enumerate(jax.tree.leaves(tree)):
        if _is_key(x):
            x = jax.random.key_data(x)
        x = np.asarray(x)
        if x.size:
            out[f"leaf_{i:05d}"] = x
    return out


def _is_closed_loop_wakeup(unraisable: Any) -> bool:
    """A RuntimeError('Event loop is closed') raised by asyncio's call_soon_threadsafe."""
    exc, tb = unraisable.exc_value, unraisable.exc_traceback
    if not (isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed"):
        return False
    while tb is not None:
        if tb.tb_frame.f_code.co_name == "call_soon_threadsafe":
            return True
        tb = tb.tb_next
    return False


def _drop_closed_loop_wakeups() -> None:
    """Silence the tracebacks that follow a failed read, and only those.

    When one leaf of a corrupt checkpoint fails to read, orbax's `asyncio.run` ends and closes its
    event loop while tensorstore is still reading the other leaves; each of those reads, when it
    completes, tries to wake the closed loop from a tensorstore thread and raises
    RuntimeError('Event loop is closed'), which Python prints as an "Exception ignored" traceback
    after the clear CheckpointError. This hook drops exactly those (see `_is_closed_loop_wakeup`)
    and hands every other unraisable exception to the hook that was installed before. Idempotent."""
    previous = sys.unraisablehook
    if getattr(previous, "_drops_closed_loop_wakeups", False):
        return

    def hook(unraisable):
        if not _is_closed_loop_wakeup(unraisable):
            previous(unraisable)

    hook._drops_closed_loop_wakeups = True
    sys.unraisablehook = hook


def _describe(tree: Any) -> dict[str, str]:
    """path -> 'dtype[shape]' of every leaf, keys described by their key data."""
    out = {}
    for path, x in jax.tree_util.tree_leaves_with_path(tree):
        x = _abstract(x)
        out[jax.tree_util.keystr(path)] = f"{np.dtype(x.dtype).name}{list(x.shape)}"
    return out


def _abstract(x: Any) -> jax.ShapeDtypeStruct:
    """Shape and dtype of a leaf as stored (a typed key as its key data)."""
    if _is_key(x):
        return jax.eval_shape(jax.random.key_data, x)
    if not hasattr(x, "shape"):
        x = np.asarray(x)
    return jax.ShapeDtypeStruct(x.shape, x.dtype)


def _diff(expected: dict, found: dict, what: str, limit: int = 6) -> str | None:
    lines = []
    for k in sorted(set(expected) | set(found)):
        e, f = expected.get(k, "<absent>"), found.get(k, "<absent>")
        if e != f:
            lines.append(f"  {what} {k}: expected {e}, checkpoint has {f}")
    if not lines:
        return None
    more = f"\n  ... and {len(lines) - limit} more" if len(lines) > limit else ""
    return "\n".join(lines[:limit]) + more


class Checkpointer:
    """Numbered checkpoints of one pytree under `directory` (one sub-directory per step).

    Args:
      directory: where the step directories live (created on first save).
      metadata: JSON-serialisable dict identifying the run; stored with every checkpoint and
        compared on restore.
      max_to_keep: how many most recent checkpoints to keep.
    """

    def __init__(self, directory: str | os.PathLike, metadata: dict[str, Any] | None = None,
                 max_to_keep: int = 2):
        self.directory = os.path.abspath(os.fspath(directory))
        self.metadata = json.loads(json.dumps(metadata or {}))  # normalise (tuples -> lists)
        self._max_to_keep = max_to_keep
        self._manager: ocp.CheckpointManager | None = None
        self.restored_info: dict[str, Any] = {}  # `info` of the last restored checkpoint

    def _mngr(self) -> ocp.CheckpointManager:
        if self._manager is None:
            options = ocp.CheckpointManagerOptions(
                max_to_keep=self._max_to_keep, create=True, enable_async_checkpointing=False)
            self._manager = ocp.CheckpointManager(self.directory, options=options)
        return self._manager

    def all_steps(self) -> list[int]:
        if not os.path.isdir(self.directory):
            return []
        return sorted(self._mngr().all_steps())

    def latest_step(self) -> int | None:
        steps = self.all_steps()
        return steps[-1] if steps else None

    def save(self, step: int, tree: Any, info: dict[str, Any] | None = None) -> None:
        """Write `tree` as checkpoint `step` (blocking; atomic rename when complete).

        info: JSON-serialisable facts about the run so far (e.g. accumulated timing); stored beside
        the metadata, not compared on restore, read back as `restored_info`."""
        mngr = self._mngr()
        meta = {**self.metadata, "structure": _describe(tree), "info": json.loads(json.dumps(info or {}))}
        mngr.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(_to_storable(tree)),
            meta=ocp.args.JsonSave(meta)), force=True)
        mngr.wait_until_finished()

    def restore(self, target: Any, step: int | None = None) -> tuple[int, Any]:
        """Restore checkpoint `step` (default: latest) into the structure of `target`.

        `target` is a pytree like the saved one (concrete arrays or `jax.ShapeDtypeStruct`s); its
        tree structure, leaf shapes and dtypes must equal the checkpoint's, and the stored metadata
        must equal this Checkpointer's. Returns (step, tree). Raises `CheckpointError` otherwise.
        """
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        where = os.path.join(self.directory, str(step))
        mngr = self._mngr()
        try:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # orbax raises many kinds; all mean "cannot read this"
            raise CheckpointError(f"checkpoint {where} is unreadable (corrupt or incomplete): "
                                  f"{type(e).__name__}: {e}") from e
        if not isinstance(meta, dict):
            raise CheckpointError(f"checkpoint {where} has no readable metadata")
        found_meta = {k: v for k, v in meta.items() if k not in ("structure", "info")}
        d = _diff(self.metadata, found_meta, "metadata")
        if d:
            raise CheckpointError(f"checkpoint {where} belongs to a different run:\n{d}")
        d = _diff(_describe(target), meta.get("structure", {}), "leaf")
        if d:
            raise CheckpointError(f"checkpoint {where} does not match the train state's structure:\n{d}")
        leaves, treedef = jax.tree.flatten(target)
        _drop_closed_loop_wakeups()  # before the read: its stray wake-ups may come at any time after
        abstract = {f"leaf_{i:05d}": a for i, a in enumerate(map(_abstract, leaves)) if math.prod(a.shape)}
        try:
            raw = mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract)))["state"]
        except Exception as e:
            raise CheckpointError(f"checkpoint {where} is unreadable (corrupt or incomplete): "
                                  f"{type(e).__name__}: {e}") from e

        def back(t, i):
            key = f"leaf_{i:05d}"
            r = raw[key] if key in raw else np.zeros(_abstract(t).shape, _abstract(t).dtype)
            if _is_key(t):
                return jax.random.wrap_key_data(jnp.asarray(r), impl=jax.random.key_impl(t))
            if isinstance(t, np.ndarray):  # host arrays (e.g. metrics so far) stay host arrays
                return np.asarray(r).astype(t.dtype)
            return jnp.asarray(r).astype(t.dtype)
        try:
            tree = jax.tree.unflatten(treedef, [back(t, i) for i, t in enumerate(leaves)])
        except Exception as e:
            raise CheckpointError(f"checkpoint {where} does not match the train state: {e}") from e
        for t, r in zip(jax.tree.leaves(target), jax.tree.leaves(tree)):
            if np.shape(t) != np.shape(r):
                raise CheckpointError(f"checkpoint {where}: leaf shape {np.shape(r)} != expected {np.shape(t)}")
        info = meta.get("info", {})  # a checkpoint without `info` has none
        self.restored_info = info if isinstance(info, dict) else {}
        return step, tree

    def close(self) -> None:
        if self._manager is not None:
            self._manager.close()
            self._manager = None
