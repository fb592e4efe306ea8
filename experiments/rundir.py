"""Reading run directories: their finished pieces, and what `experiments.report` tabulates.

`assemble(out)` (the sweep's last step): every parts/<task>__<group>.npz and parts/random__<task>.json
-> metrics.npz and results.json. `collect(out, finished_only=True)` (`report --partial`): the same
in memory for the finished pieces (task x group), with the unfinished ones named, so that an
interrupted or still running sweep can be looked at without touching its run directory.
`load_run` / `load` / `merge`: one or several run directories -> one dict of groups (seeds pooled
where the runs are the same experiment with disjoint seeds).
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Any

import numpy as np

from experiments import files
from experiments.presets import THESIS_TASKS
from mmpo_jax import config

UNRECORDED = "not recorded in the parts"


def part_path(out: str, task: str, group: str) -> str:
    return os.path.join(out, "parts", f"{task}__{group}.npz")


def random_path(out: str, task: str) -> str:
    return os.path.join(out, "parts", f"random__{task}.json")


def unfinished(out: str, cfg: dict) -> list[str]:
    """The pieces ("task/group") of the sweep in `out` without their part, in the sweep's order."""
    return [f"{t}/{g['name']}" for t in cfg["tasks"] for g in cfg["groups"]
            if not os.path.exists(part_path(out, t, g["name"]))]


def _group_result(task: str, g: dict, seeds: list, part: dict) -> dict[str, Any]:
    nan = part["m/nan"][:, :, -1] > 0
    ev_bad = ~np.isfinite(part["eval/sampled_return"]) | ~np.isfinite(part["eval/mean_action_return"])
    first = np.where(nan, np.argmax(part["m/nan"] > 0, axis=2) + 1, -1)
    compile_s, run_s, steps, eval_s = part["timing"].tolist()
    devices, hosts = part["devices"].tolist() if "devices" in part else (1, 1)
    resolved = {"static_resolved": json.loads(str(part["static"]))} if "static" in part else {}
    return {**resolved, "task": task, "group": g["name"], "algo": g["algo"], "labels": g["labels"],
            "points": g["points"], "seeds": seeds,
            "sampled": part["eval/sampled_return"], "mean_action": part["eval/mean_action_return"],
            "nan": nan | ev_bad, "nan_iteration": first,
            "timing": {"compile_s": compile_s, "run_s": run_s, "env_steps": steps,
                       "eval_s": eval_s, "devices": devices, "hosts": hosts}}


def collect(out: str, finished_only: bool = False, fallback_device: str | None = None
            ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(metrics, results) of the run directory `out`, as metrics.npz / results.json hold them.

    finished_only: keep the finished pieces (task x group) of the tasks whose random baseline exists,
    and list the other pieces under results["unfinished"]; otherwise a missing part raises
    FileNotFoundError.
    results["device"]: the device kinds the parts recorded, `fallback_device` (else UNRECORDED) for a
    part written without one."""
    with open(os.path.join(out, "config.json")) as f:
        cfg = json.load(f)
    missing = unfinished(out, cfg)
    tasks = [t for t in cfg["tasks"]
             if not finished_only or (os.path.exists(random_path(out, t))
                                      and any(f"{t}/{g['name']}" not in missing for g in cfg["groups"]))]
    metrics: dict[str, np.ndarray] = {}
    groups, random, kinds = [], {}, []
    for task in tasks:
        with open(random_path(out, task)) as f:
            random[task] = json.load(f)
        for g in cfg["groups"]:
            if finished_only and f"{task}/{g['name']}" in missing:
                continue
            part = files.load_npz(part_path(out, task, g["name"]))
            metrics.update({f"{task}/{g['name']}/{k[2:]}": v for k, v in part.items() if k.startswith("m/")})
            kinds.append(str(part["device_kind"]) if "device_kind" in part else fallback_device or UNRECORDED)
            groups.append(_group_result(task, g, cfg["seeds"], part))
    results = {"preset": cfg.get("preset"), "tasks": tasks, "seeds": cfg["seeds"], "random": random,
               "groups": groups, "device": ", ".join(dict.fromkeys(kinds)) or fallback_device or UNRECORDED,
               "reference": cfg.get("reference", {})}
    if finished_only:
        results["unfinished"] = missing
    return metrics, results


def collect_finished(run_dir: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """`collect(run_dir, finished_only=True)`; FileNotFoundError naming the unfinished pieces where
    no piece has finished yet."""
    metrics, results = collect(run_dir, finished_only=True)
    if not results["tasks"]:
        raise FileNotFoundError(f"{run_dir} has no finished piece yet (unfinished: {', '.join(results['unfinished'])})")
    return metrics, results


def write_finished(run_dir: str, out: str) -> list[str]:
    """The finished pieces of the unfinished sweep in `run_dir` as a run directory of their own in `out`
    (config.json, results.json naming the unfinished pieces, metrics.npz); `run_dir` is left as it is."""
    metrics, results = collect_finished(run_dir)
    with open(os.path.join(run_dir, "config.json")) as f:
        cfg_text = f.read()
    paths = [os.path.join(out, n) for n in ("config.json", "results.json", "metrics.npz")]
    files.atomic_write_text(paths[0], cfg_text)
    files.atomic_write_json(paths[1], dict(results, unfinished=[f"{run_dir}: {p}" for p in results["unfinished"]]))
    files.atomic_savez(paths[2], metrics)
    return paths


def assemble(out: str, fallback_device: str | None = None, wall: dict | None = None) -> None:
    """parts/* -> metrics.npz and results.json (what report.py reads); every piece must be finished.
    wall: the finishing invocation's {"wall_s", "one_invocation"} (`runner.finish`), kept as "wall"."""
    metrics, results = collect(out, fallback_device=fallback_device)
    if wall is not None:
        results["wall"] = wall
    files.atomic_savez(os.path.join(out, "metrics.npz"), metrics)
    files.atomic_write_json(os.path.join(out, "results.json"), results)


# ----------------------------------------------------------------------------------------- loading

def load_run(run_dir: str, curves: bool = True, partial: bool = False) -> dict[str, Any]:
    """config.json + results.json + metrics.npz of a finished run directory. curves=False (what a
    `--baseline` comparison needs: final returns only) skips metrics.npz, so a directory committed
    without its curves loads too and pools with one that has them; the groups' "metrics" are empty.
    partial: a directory without results.json gives its finished pieces (`collect_finished`), the other
    pieces under "unfinished"."""
    if partial and os.path.exists(os.path.join(run_dir, "config.json")) \
            and not os.path.exists(os.path.join(run_dir, "results.json")):
        metrics, res = collect_finished(run_dir)
    else:
        for f in ("config.json", "results.json") + (("metrics.npz",) if curves else ()):
            if not os.path.exists(os.path.join(run_dir, f)):
                raise FileNotFoundError(f"{run_dir} has no {f}: not a finished run directory "
                                        f"(rerun its sweep command to finish it, or report its finished "
                                        f"tasks with --partial)")
        with open(os.path.join(run_dir, "results.json")) as f:
            res = json.load(f)
        metrics = files.load_npz(os.path.join(run_dir, "metrics.npz")) if curves else {}
    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = json.load(f)
    groups = []
    for g in res["groups"]:
        g = dict(g)
        for k in ("sampled", "mean_action"):
            g[k] = files.floats(g[k])
        g["nan"] = np.asarray(g["nan"], bool)
        g["nan_iteration"] = np.asarray(g["nan_iteration"], int)
        g["metrics"] = {k.split("/", 2)[2]: v for k, v in metrics.items()
                        if k.startswith(f"{g['task']}/{g['group']}/")}
        g["run_dir"] = run_dir
        g["static"] = next((c.get("static", {}) for c in cfg.get("groups", []) if c.get("name") == g["group"]), {})
        groups.append(g)
    return {"dirs": [run_dir], "preset": cfg.get("preset"), "reference": cfg.get("reference", {}),
            "tasks": list(res["tasks"]), "random": res["random"], "groups": groups,
            "device": res.get("device", "?"), "command": cfg.get("command", ""),
            "unfinished": [p if ": " in p else f"{run_dir}: {p}" for p in res.get("unfinished", [])]}


_SEED_AXIS_FIELDS = ("sampled", "mean_action", "nan", "nan_iteration")  # [C, S] arrays


ABSENT_MEANT = {"integrator": "euler"}
"""What a static key left out of a run directory's config meant in directories whose results do not
record the resolved configuration (`static_resolved`, written since per-task defaults exist): every
task integrated with Euler then."""


def effective_static(g: dict[str, Any]) -> dict[str, Any]:
    """The group's whole static configuration on its task: the resolved one its part recorded, else
    the recorded keys with the defaults filled in (ABSENT_MEANT first), so that `num_envs=16` written
    out and left at its default compare equal; the recorded dict itself where it does not validate (a
    run directory from another version of the library)."""
    if g.get("static_resolved"):
        return dict(g["static_resolved"])
    try:
        return config.default_static(g["algo"], g["task"], **{**ABSENT_MEANT, **g.get("static", {})}).to_dict()
    except (config.ConfigError, TypeError):
        return dict(g.get("static", {}))


def pool_seeds(kept: dict[str, Any], g: dict[str, Any]) -> dict[str, Any] | None:
    """One task/group run twice with disjoint seeds -> one group over both seed sets, or None when the
    two are not the same experiment (other configurations, static settings such as num_envs or
    total_steps with defaults filled in, or metric lengths) or share a seed.

    Every [C, S, ...] array is joined along the seed axis (1), seeds in order kept + g; the timing
    adds both runs' compile, training and env steps; `run_dir` names both."""
    same = (kept["labels"] == g["labels"] and kept["points"] == g["points"] and kept["algo"] == g["algo"]
            and effective_static(kept) == effective_static(g) and set(kept["metrics"]) == set(g["metrics"])
            and all(np.shape(kept["metrics"][k])[2:] == np.shape(g["metrics"][k])[2:] for k in kept["metrics"]))
    if not same or set(kept["seeds"]) & set(g["seeds"]):
        return None
    out = dict(kept, seeds=list(kept["seeds"]) + list(g["seeds"]), run_dir=f"{kept['run_dir']} + {g['run_dir']}")
    for k in _SEED_AXIS_FIELDS:
        out[k] = np.concatenate([kept[k], g[k]], axis=1)
    out["metrics"] = {k: np.concatenate([kept["metrics"][k], g["metrics"][k]], axis=1) for k in kept["metrics"]}
    out["timing"] = {k: kept["timing"].get(k, 0) + g["timing"].get(k, 0)
                     for k in ("compile_s", "run_s", "env_steps", "eval_s") if k in kept["timing"]}
    return out


def merge(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Several runs of one preset (split by task, or more seeds of the same tasks) -> one.

    A task/group seen in several runs is pooled over its seeds when the runs are the same experiment
    with disjoint seeds (`pool_seeds`); otherwise the first run's group is kept, with a warning."""
    presets = {r["preset"] for r in runs}
    if len(presets) > 1:
        warnings.warn(f"merging runs of different presets {sorted(map(str, presets))}")
    out = {"dirs": [], "preset": runs[0]["preset"], "reference": runs[0]["reference"], "tasks": [],
           "random": {}, "groups": [], "device": ", ".join(dict.fromkeys(r["device"] for r in runs)),
           "command": "; ".join(r["command"] for r in runs),
           "unfinished": [p for r in runs for p in r.get("unfinished", [])]}
    kept: dict[tuple[str, str], int] = {}  # (task, group) -> its index in out["groups"]
    for r in runs:
        out["dirs"] += r["dirs"]
        for g in r["groups"]:
            key = (g["task"], g["group"])
            if key not in kept:
                kept[key] = len(out["groups"])
                out["groups"].append(g)
                continue
            first = out["groups"][kept[key]]
            pooled = pool_seeds(first, g)
            if pooled is None:
                warnings.warn(f"{g['task']}/{g['group']} appears in several runs that are not the same "
                              f"experiment with disjoint seeds; keeping {first['run_dir']}'s, not {g['run_dir']}'s")
            else:
                out["groups"][kept[key]] = pooled
        for t in r["tasks"]:
            if t not in out["tasks"]:
                out["tasks"].append(t)
                out["random"][t] = r["random"][t]
    order = {t: i for i, t in enumerate(THESIS_TASKS)}
    out["tasks"].sort(key=lambda t: order.get(t, len(order)))
    return out


def load(run_dirs: list[str], curves: bool = True, partial: bool = False) -> dict[str, Any]:
    runs = [load_run(d, curves, partial) for d in run_dirs]
    return runs[0] if len(runs) == 1 else merge(runs)
