"""mmpo_jax.checkpoint: round trip of a batched state with keys and optax states; clear errors."""

import os
import shutil

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mmpo_jax.checkpoint import CheckpointError, Checkpointer

# orbax's background threads may outlive a closed asyncio loop at interpreter exit; harmless
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


@flax.struct.dataclass
class _State:
    params: dict
    opt: object
    key: jax.Array
    old_key: jax.Array
    iteration: jax.Array


def _state(seed=0, width=3):
    params = {"w": jnp.arange(width * 2, dtype=jnp.float32).reshape(width, 2) + seed, "b": jnp.zeros(2),
              "empty": jnp.zeros((0,))}  # MJX states hold zero-size arrays
    opt = optax.adam(1e-3).init(params)
    return _State(params=params, opt=opt, key=jax.random.key(seed), old_key=jax.random.PRNGKey(seed),
                  iteration=jnp.asarray(seed, jnp.int32))


def _batched(width=3):
    states = [_state(s, width) for s in range(4)]
    return jax.tree.map(lambda *x: jnp.stack(x).reshape((2, 2) + x[0].shape), *states)


def _equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            assert jnp.issubdtype(y.dtype, jax.dtypes.prng_key)
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_latest_and_keep(tmp_path):
    tree = {"state": _batched(), "metrics": {"r": np.arange(6.0, dtype=np.float32).reshape(2, 1, 3)}}
    ck = Checkpointer(tmp_path / "ck", metadata={"task": "t", "points": [1, 2]}, max_to_keep=2)
    assert ck.latest_step() is None
    for step in (1, 2, 3):
        ck.save(step, tree)
    assert ck.all_steps() == [2, 3]
    step, back = Checkpointer(tmp_path / "ck", metadata={"task": "t", "points": (1, 2)}).restore(tree)
    assert step == 3
    _equal(tree, back)
    # the restored keys still work
    jax.random.normal(back["state"].key[0, 0])


def test_mismatched_metadata_and_structure(tmp_path):
    tree = _batched()
    Checkpointer(tmp_path, metadata={"task": "a"}).save(5, tree)
    with pytest.raises(CheckpointError, match="different run"):
        Checkpointer(tmp_path, metadata={"task": "b"}).restore(tree)
    with pytest.raises(CheckpointError, match="structure"):
        Checkpointer(tmp_path, metadata={"task": "a"}).restore(_batched(width=4))


def test_corrupt_checkpoint(tmp_path):
    tree = _batched()
    Checkpointer(tmp_path, metadata={}).save(1, tree)
    step_dir = tmp_path / "1"
    # truncate every array data file of the state
    hit = 0
    for root, _, files in os.walk(step_dir / "state"):
        for f in files:
            p = os.path.join(root, f)
            if os.path.getsize(p) > 0 and not f.endswith(("_METADATA", ".json")) and "metadata" not in f:
                with open(p, "wb") as fh:
                    fh.write(b"garbage")
                hit += 1
    assert hit
    with pytest.raises(CheckpointError, match="unreadable|corrupt"):
        Checkpointer(tmp_path, metadata={}).restore(tree)
    shutil.rmtree(step_dir / "meta")
    with pytest.raises(CheckpointError):
        Checkpointer(tmp_path, metadata={}).restore(tree)
