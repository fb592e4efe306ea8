"""The validated description of a sweep: `SweepSpec` (tasks, seeds, groups, run directory) and
`GroupSpec` (one algorithm x one static configuration with its grid points).

`experiments.sweep` builds them from the command line; `experiments.runner` executes them. Both
import this module, and neither imports the other at module level.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from mmpo_jax import config
from mmpo_jax.config import ConfigError

# keys that do not change results: allowed to differ when a run directory is resumed
NON_IDENTITY = ("out", "name", "checkpoint_every", "progress", "devices", "distributed", "tensorboard",
                "workers", "compile_cache")


class UsageError(ConfigError):
    """A command-line word is invalid (exit status 2)."""


@dataclasses.dataclass
class GroupSpec:
    """One algorithm x one static configuration: its points run as one vmapped program per task."""
    name: str
    algo: str
    static: dict[str, Any]          # StaticConfig fields except algo/task
    points: list[dict[str, Any]]    # full Hyperparams dict per point (beta may be inf)
    labels: list[str]


@dataclasses.dataclass
class SweepSpec:
    preset: str | None
    tasks: list[str]
    seeds: list[int]
    groups: list[GroupSpec]
    out: str
    checkpoint_every: int | None
    progress: str
    reference: dict[str, Any]
    argv: list[str]
    devices: str | int = "all"      # placement only: results do not depend on it
    distributed: str = "auto"
    tensorboard: bool = True        # event files under <out>/tensorboard/ as each chunk finishes
    workers: str | int = 1          # "auto" or a count: pieces run side by side (experiments.workers)
    compile_cache: str = "auto"     # "auto", "off" or a folder (experiments.compile_cache)

    def identity(self) -> dict[str, Any]:
        """What determines the results (compared with config.json when a run directory is reused)."""
        return {"preset": self.preset, "tasks": self.tasks, "seeds": self.seeds,
                "groups": [{"name": g.name, "algo": g.algo, "static": g.static,
                            "points": [hp_to_json(p) for p in g.points], "labels": g.labels}
                           for g in self.groups]}

    def to_json(self) -> dict[str, Any]:
        return {"version": 1, "command": "python -m experiments.sweep " + " ".join(self.argv),
                **self.identity(), "checkpoint_every": self.checkpoint_every,
                "reference": self.reference}

    def static_config(self, group: GroupSpec, task: str) -> config.StaticConfig:
        return config.default_static(group.algo, task, **group.static)


def hp_to_json(p: dict[str, Any]) -> dict[str, Any]:
    """A grid point for JSON: beta=+inf (no entropy term) as null; hyperparameters added later are
    left out at the value earlier runs had (`config.point_identity`)."""
    return {k: (None if (isinstance(v, float) and math.isinf(v)) else v) for k, v in config.point_identity(p).items()}


def hp_from_json(p: dict[str, Any]) -> dict[str, Any]:
    """The inverse of `hp_to_json`."""
    return {k: (math.inf if v is None else float(v)) for k, v in p.items()}


# ------------------------------------------------------------------------- comparing two sweeps

def _show(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_show(x) for x in v) + "]"
    if v is None:
        return "none"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def settings(identity: dict[str, Any]) -> dict[str, Any]:
    """A sweep's identity (`SweepSpec.identity()` as JSON) as flat, readable settings: preset, tasks,
    seeds, and per group its algorithm, each static key given and each hyperparameter's values
    over the grid points."""
    out: dict[str, Any] = {k: identity.get(k) for k in ("preset", "tasks", "seeds")}
    for g in identity.get("groups") or []:
        head = f"group {g.get('name')}"
        out[f"{head}: algo"] = g.get("algo")
        for k, v in sorted((g.get("static") or {}).items()):
            out[f"{head}: {k}"] = v
        points = g.get("points") or []
        for k in dict.fromkeys(k for p in points for k in p):
            out[f"{head}: {k}"] = [p.get(k) for p in points]
    return out


def differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """The settings in which two identities differ, one line each:
    `key: value (run dir) vs value (command)`; a static key set on one side only shows `default`
    on the other, a group on one side only `absent`."""
    a, b = settings(old), settings(new)
    groups_a = {g.get("name") for g in old.get("groups") or []}
    groups_b = {g.get("name") for g in new.get("groups") or []}
    lines = []
    for name in sorted(groups_a ^ groups_b, key=str):
        where = "run dir" if name in groups_a else "command"
        lines.append(f"group {name}: only in the {where}")
    for k in dict.fromkeys(list(a) + list(b)):
        group = k.split(":")[0][len("group "):] if k.startswith("group ") else None
        if group is not None and (group not in groups_a or group not in groups_b):
            continue
        if a.get(k, "default") != b.get(k, "default"):
            lines.append(f"{k}: {_show(a.get(k, 'default'))} (run dir) vs {_show(b.get(k, 'default'))} (command)")
    if not lines and old != new:  # e.g. the labels of the same points
        lines.append("the configurations' labels differ (the run dir was written by another version)")
    return lines
