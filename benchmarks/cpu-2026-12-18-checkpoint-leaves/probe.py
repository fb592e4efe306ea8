"""What one Table 3.4 sweep group's checkpoint holds: bytes per part of the state, before compression.

Nineteenth session. `jax.eval_shape` of `Trainer.init` (one run, MMPO, 16 envs per run), times the 12
runs of a group; the parts are the first three levels of the `TrainState` path. Each leaf is counted
as `mmpo_jax.checkpoint` stores it (its `_abstract`: a typed PRNG key as its key data).
Run: `python benchmarks/cpu-2026-12-18-checkpoint-leaves/probe.py > out.txt`
"""
import collections

import jax
import numpy as np

from mmpo_jax import config
from mmpo_jax.checkpoint import _abstract
from mmpo_jax.train import make_trainer

RUNS = 12

for task in ["walker2d", "halfcheetah", "inverted_pendulum"]:
    trainer = make_trainer(config.default_static("mmpo", task, num_envs=16))
    state = jax.eval_shape(trainer.init, config.default_hparams("mmpo"), jax.random.key(0))
    parts = collections.Counter()
    for path, x in jax.tree_util.tree_leaves_with_path(state):
        stored = _abstract(x)
        nbytes = stored.size * np.dtype(stored.dtype).itemsize
        parts[".".join(jax.tree_util.keystr(path).split(".")[:3])] += nbytes * RUNS
    print(f"{task}: {sum(parts.values()) / 1e6:.3f} MB for {RUNS} runs")
    for name, nbytes in parts.most_common(4):
        print(f"  {name} {nbytes / 1e6:.3f}")
