"""summary.md's tables read from the training curves (metrics.npz): MMPO's KL per update against its
bound, the policy entropy at the end of training and the training return averaged over all
iterations; and the number formats every summary table uses. Runs loaded without curves
(`load(..., curves=False)`, a committed results folder) get none of these tables."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from experiments.plots import labels_in_order, task_name


def kl_stats(metrics: dict[str, np.ndarray], c: int, hp: dict[str, Any]) -> dict[str, float]:
    """KL per update in the direction the ramp bounds: the share of iterations (all seeds) with
    KL <= 1.5 eps, its mean over the last 10% of iterations, and the share of minibatches with the ramp
    active over the last 10%. metrics: [C, S, I] arrays."""
    kl = metrics["kl_old_new" if hp.get("kl_direction", 0.0) > 0.5 else "kl"][c]  # [S, I]
    tail = max(1, kl.shape[-1] // 10)
    with np.errstate(invalid="ignore"):
        return {"kl_within_1.5eps": float(np.mean(kl <= 1.5 * hp["eps"])),
                "kl_last10": float(np.nanmean(kl[:, -tail:])),
                "ramp_active_last10": float(np.nanmean(metrics["kl_ramp_active"][c][:, -tail:]))}


def kl_markdown(data) -> list[str]:
    """MMPO's KL per update against its bound (`kl_stats`), one row per configuration of the groups
    loaded with curves; nothing for other algorithms or runs without metrics."""
    rows = []
    for g in data["groups"]:
        if g["algo"] != "mmpo" or "kl" not in g["metrics"] or "kl_ramp_active" not in g["metrics"]:
            continue
        for c, (label, hp) in enumerate(zip(g["labels"], g["points"])):
            st = kl_stats(g["metrics"], c, hp)
            rows.append(f"| {task_name(g['task'])} | {label} | {st['kl_within_1.5eps']:.1%} | "
                        f"{st['kl_last10']:.4f} | {st['ramp_active_last10']:.1%} |")
    if not rows:
        return []
    return ["## MMPO's KL per update", "",
            "KL in the direction the ramp bounds, all seeds: the share of iterations with KL <= 1.5 eps, its "
            "mean over the last 10% of iterations, and the share of minibatches with the ramp active there.", "",
            "| Task | configuration | KL <= 1.5 eps | KL, last 10% | ramp active, last 10% |",
            "|---|---|---:|---:|---:|", *rows, ""]


def curve_stats(metrics: dict[str, np.ndarray], c: int, ok: np.ndarray) -> dict[str, tuple[float, float]]:
    """Training-curve figures of configuration c, each (mean, std) over the seeds `ok` [S] whose run
    stayed finite: the policy entropy at the first iteration and over the last 10% of iterations
    (Figs. 3.7, 4.3), and the training return averaged over all iterations, which is the area under the
    learning curve divided by its length: of two curves that end alike, the one that rose sooner has
    the larger (an iteration with no finished episode is left out). metrics: [C, S, I] arrays."""
    ok = np.asarray(ok, bool)
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if "entropy" in metrics:
            ent = np.asarray(metrics["entropy"][c], float)[ok]  # [S', I]
            tail = max(1, ent.shape[-1] // 10)
            for key, v in (("entropy_first", ent[:, 0]), ("entropy_last10", np.mean(ent[:, -tail:], -1))):
                out[key] = (float(np.mean(v)), float(np.std(v))) if v.size else (math.nan, math.nan)
        if "episode_return" in metrics:
            v = np.nanmean(np.asarray(metrics["episode_return"][c], float)[ok], -1)
            v = v[np.isfinite(v)]
            out["return_mean_over_training"] = (float(np.mean(v)), float(np.std(v))) if v.size else (math.nan, math.nan)
    return out


def curves_markdown(data) -> list[str]:
    """Per task and configuration the policy entropy over the last 10% of iterations (the first
    iteration's beside the task) and the training return averaged over all iterations (`curve_stats`);
    nothing for runs loaded without curves."""
    labels = labels_in_order(data)
    stats: dict[tuple[str, str], dict] = {}
    for g in data["groups"]:
        if "entropy" not in g["metrics"] and "episode_return" not in g["metrics"]:
            continue
        for c, label in enumerate(g["labels"]):
            stats[g["task"], label] = curve_stats(g["metrics"], c, ~np.asarray(g["nan"][c], bool))
    if not stats:
        return []
    lines = []
    for key, title, text in (
            ("entropy_last10", "Policy entropy at the end of training",
             "Mean over the last 10% of iterations, mean ± std over seeds; `start`: the first iteration's "
             "entropy, mean over every configuration's seeds."),
            ("return_mean_over_training", "Training return averaged over all iterations",
             "The learning curve's area divided by its length (the mean return of the episodes finished in "
             "each iteration, averaged over the iterations): of two curves that end alike, the one that rose "
             "sooner has the larger. Mean ± std over seeds; bold: best per task.")):
        start = key == "entropy_last10"
        rows = []
        for task in data["tasks"]:
            cells = {lab: stats.get((task, lab), {}).get(key) for lab in labels}
            if not any(cells.values()):
                continue
            vals = [m for m, _ in filter(None, cells.values()) if math.isfinite(m)]
            best = max(vals, default=math.nan)
            row = f"| {task_name(task)} |"
            if start:
                firsts = [stats[task, lab]["entropy_first"][0] for lab in labels if (task, lab) in stats
                          and "entropy_first" in stats[task, lab]]
                row += f" {num(float(np.nanmean(firsts)), 2)} |"
            row += "".join(f" {pm(*cells[lab], bold=not start and len(vals) > 1 and cells[lab][0] == best)} |"
                           if cells[lab] else " |" for lab in labels)
            rows.append(row)
        if rows:
            lines += [f"## {title}", "", text, "",
                      "| Task |" + (" start |" if start else "") + "".join(f" {lab} |" for lab in labels),
                      "|---" * (len(labels) + 1 + start) + "|", *rows, ""]
    return lines


def pm(m: float, s: float, bold: bool = False, digits: int = 2) -> str:
    """'mean ± std' at `digits` decimals, bold if asked; 'NaN' for a non-finite mean."""
    if not math.isfinite(m):
        return "NaN"
    t = f"{m:.{digits}f} ± {s:.{digits}f}"
    return f"**{t}**" if bold else t


def num(x: float, digits: int = 3) -> str:
    """x at `digits` decimals; '–' for a non-finite value."""
    return f"{x:.{digits}f}" if math.isfinite(x) else "–"
