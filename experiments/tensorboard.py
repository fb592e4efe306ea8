"""TensorBoard event files of a sweep, written as each chunk of iterations finishes.

One TensorBoard run per grid point x seed:

    <out>/tensorboard/<task>/<label>/seed<k>/events.out.tfevents.*

where <label> is the configuration's label (e.g. `MMPO+Ent_eps=0.01_beta=-0.003`). Every
per-iteration metric of `mmpo_jax.train` is a scalar `train/<metric>` against environment steps per
run; a text entry `config` names the task, algorithm, label, seed and hyperparameters.
Non-finite values (an iteration in which no episode finished has a NaN return) are left out.

Watch a sweep live with `tensorboard --logdir runs/` (`pip install tensorboard` for the viewer; the
files are written with tensorboardX, a dependency of brax). A job's event files are rewritten
from its checkpoint when it resumes, so an interrupted run shows each iteration once.
`read_scalars` reads them back without TensorBoard.
"""

from __future__ import annotations

import glob
import math
import os
import re
import shutil
import struct
from typing import Any, Sequence

import numpy as np

SUBDIR = "tensorboard"


def missing() -> str | None:
    """None when event files can be written, else what is wrong and what to do."""
    try:
        import tensorboardX  # noqa: F401
    except ImportError as e:
        return f"tensorboard=on needs tensorboardX ({e}); pip install tensorboardX, or tensorboard=off"
    return None


def slug(label: str) -> str:
    """A label as one directory name: runs of other characters than letters, digits, = . + - -> _."""
    return re.sub(r"[^A-Za-z0-9=.+\-]+", "_", label).strip("_") or "run"


def run_dirs(out: str, task: str, labels: Sequence[str], config_of: Sequence[int], seeds: Sequence[int]) -> list[str]:
    """The event directory of each run (configuration config_of[i], seed seeds[i]); labels whose
    slugs collide get the configuration's index appended."""
    names = [slug(lab) for lab in labels]
    names = [f"{n}_{c}" if names.count(n) > 1 else n for c, n in enumerate(names)]
    return [os.path.join(out, SUBDIR, task, names[c], f"seed{s}") for c, s in zip(config_of, seeds)]


def _config_text(task: str, algo: str, label: str, seed: int, point: dict[str, Any], keys: Sequence[str]) -> str:
    hp = ", ".join(f"{k}={'none' if isinstance(point.get(k), float) and math.isinf(point[k]) else point.get(k)}"
                   for k in keys if k in point)
    return f"task {task}, {algo}: **{label}**, seed {seed}  \n{hp}"


class JobWriter:
    """The event files of one sweep job's runs (one task x group, this host's runs of it).

    Construction removes the runs' earlier event files (a job starts fresh or from a checkpoint,
    and `write` then gets everything from there), `write` appends iterations, `close` flushes."""

    def __init__(self, dirs: list[str], texts: list[str]):
        from tensorboardX import SummaryWriter

        for d in dirs:
            if os.path.isdir(d):
                shutil.rmtree(d)
        self._writers = [SummaryWriter(logdir=d, max_queue=1000, flush_secs=3600) for d in dirs]
        for w, t in zip(self._writers, texts):
            w.add_text("config", t, 0)

    def write(self, metrics: dict[str, np.ndarray]) -> None:
        """metrics [runs, n] of n consecutive iterations; the x value is metrics["env_steps"]."""
        steps = np.asarray(metrics["env_steps"])
        names = sorted(k for k in metrics if k != "env_steps")
        for i, w in enumerate(self._writers):
            for k in names:
                v = np.asarray(metrics[k][i], np.float64)
                for j in np.nonzero(np.isfinite(v))[0]:
                    w.add_scalar(f"train/{k}", float(v[j]), int(steps[i, j]))
            w.flush()

    def close(self) -> None:
        for w in self._writers:
            w.close()
        self._writers = []


def job_writer(out: str, task: str, group, config_of: Sequence[int], seeds: Sequence[int],
               own_hparams: Sequence[str]) -> JobWriter:
    """A `JobWriter` for the runs (config_of[i], seeds[i]) of `group` (an experiments.spec.GroupSpec)."""
    dirs = run_dirs(out, task, group.labels, config_of, seeds)
    texts = [_config_text(task, group.algo, group.labels[c], s, group.points[c], own_hparams)
             for c, s in zip(config_of, seeds)]
    return JobWriter(dirs, texts)


# ------------------------------------------------------------------------------------------ reading

def _records(path: str):
    """The payloads of a TFRecord file: [length u64][crc u32][data][crc u32] repeated."""
    with open(path, "rb") as f:
        data = f.read()
    pos = 0
    while pos + 12 <= len(data):
        (n,) = struct.unpack("<Q", data[pos:pos + 8])
        start = pos + 12
        if start + n + 4 > len(data):
            break  # a record still being written
        yield data[start:start + n]
        pos = start + n + 4


def read_scalars(logdir: str) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Every scalar under `logdir`: {run directory relative to logdir: {tag: (steps, values)}}."""
    from tensorboardX.proto import event_pb2

    out: dict[str, dict[str, tuple[list, list]]] = {}
    for path in sorted(glob.glob(os.path.join(logdir, "**", "events.out.tfevents.*"), recursive=True)):
        run = os.path.relpath(os.path.dirname(path), logdir)
        tags = out.setdefault(run, {})
        for rec in _records(path):
            ev = event_pb2.Event.FromString(rec)
            for v in ev.summary.value:
                if v.HasField("simple_value"):
                    steps, vals = tags.setdefault(v.tag, ([], []))
                    steps.append(ev.step)
                    vals.append(v.simple_value)
    return {run: {t: (np.array(s), np.array(v)) for t, (s, v) in tags.items()} for run, tags in out.items()}
