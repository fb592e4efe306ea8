"""Tables and plots of one or several run directories.

    python -m experiments.report RUN_DIR                 # regenerate RUN_DIR's summary and plots
    python -m experiments.report RUN_A RUN_B --out DIR   # merge runs of one preset (split by task)
                                                         # or pool their seeds (same experiment, disjoint seeds)
    python -m experiments.report NEW --baseline BASE     # is NEW no worse than BASE? (comparison.md; either side
                                                         # may list several run directories, pooled the same way)

Reads `config.json`, `results.json` and `metrics.npz` (experiments/runner.py writes them) and writes
`summary.md`, `summary.csv`, `normalized.csv` (grids: Table 3.3-style score) and `plots/returns.png`,
`plots/entropy.png`, `plots/kl.png` (one panel per task, mean over seeds with the std shaded; KL on a
log axis), and for an f-PPO alpha grid with 0.5 and mirrored pairs (fig4.2) also
`plots/returns_alpha_pairs.png` and `plots/entropy_alpha_pairs.png` in the thesis' Fig. 4.2 layout
(drawn by experiments.plots).

Conventions: scores are means over the seeds whose run stayed finite (a NaN run is reported, not
averaged); std is the population std over those seeds (ddof=0). Normalised score per task:
(score - random) / (best - random), best = the best configuration of the merged runs on that task,
random = uniform random actions under the same protocol; averaged over tasks. Its uncertainty: a
bootstrap over seeds (`bootstrap_normalized`: a 90% interval and the share of resamples in which a
configuration is best), in summary.md and normalized.csv. The tables read from the training curves
(MMPO's KL per update, the policy entropy at the end, the training return averaged over all
iterations) are experiments.curve_tables'.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import warnings
from typing import Any

import numpy as np

from experiments import files, rundir
from experiments.curve_tables import curves_markdown, kl_markdown
from experiments.curve_tables import num as _num
from experiments.curve_tables import pm as _pm
from experiments.plots import (  # noqa: F401
    PLOTS,
    _log_kl_axis,
    _steps_axis,
    alpha_pairs,
    curve,
    fmt_steps,
    labels_in_order,
    plot_alpha_pairs,
    plot_metric,
    task_name,
)
from experiments.rundir import effective_static, load, load_run, merge, pool_seeds  # noqa: F401
from mmpo_jax import config

# ------------------------------------------------------------------------------------------ tables

def _finite_seeds(x, ok) -> np.ndarray:
    """The scores of the seeds whose run stayed finite (`ok`) and whose score is finite."""
    x = np.asarray(x, float)
    return x[np.asarray(ok, bool) & np.isfinite(x)]


def _stats(x: np.ndarray, ok: np.ndarray) -> tuple[float, float, int]:
    v = _finite_seeds(x, ok)
    if v.size == 0:
        return math.nan, math.nan, 0
    return float(np.mean(v)), float(np.std(v)), int(v.size)


def label_seeds(data, task: str) -> dict[str, np.ndarray]:
    """{configuration label: sampled-action scores of its finite seeds} on one task."""
    return {label: _finite_seeds(g["sampled"][c], ~np.asarray(g["nan"][c], bool))
            for g in data["groups"] if g["task"] == task for c, label in enumerate(g["labels"])}


def final_rows(data) -> list[dict[str, Any]]:
    """One row per task x configuration: Table 3.4-style scores, NaN seeds, normalised score."""
    rows = []
    ref = data["reference"].get("final", {})
    for task in data["tasks"]:
        rnd = data["random"][task]["mean"]
        task_rows = []
        for g in (g for g in data["groups"] if g["task"] == task):
            for c, label in enumerate(g["labels"]):
                ok = ~g["nan"][c]
                sm, ss, n = _stats(g["sampled"][c], ok)
                mm, ms, _ = _stats(g["mean_action"][c], ok)
                bad = [f"{g['seeds'][s]}@{g['nan_iteration'][c][s]}" if g["nan_iteration"][c][s] > 0 else str(g["seeds"][s])
                       for s in np.nonzero(g["nan"][c])[0]]
                th = ref.get(task, {}).get(label)
                task_rows.append({
                    "task": task, "thesis_id": task_name(task), "group": g["group"], "algo": g["algo"],
                    "label": label, "seeds": len(g["seeds"]), "valid_seeds": n,
                    "sampled_mean": sm, "sampled_std": ss, "mean_action_mean": mm, "mean_action_std": ms,
                    "random": rnd, "nan_seeds": " ".join(bad),
                    "thesis_mean": th[0] if th else math.nan, "thesis_std": th[1] if th else math.nan,
                    "hparams": g["points"][c]})
        for key in ("sampled", "mean_action"):
            best = max((r[f"{key}_mean"] for r in task_rows if math.isfinite(r[f"{key}_mean"])), default=math.nan)
            for r in task_rows:
                d = best - rnd
                r[f"normalized_{key}"] = (r[f"{key}_mean"] - rnd) / d if d > 0 else math.nan
        rows += task_rows
    return rows


def normalized_rows(data, rows=None) -> list[dict[str, Any]]:
    """Table 3.3-style: per configuration the per-task normalised scores and their average."""
    rows = rows if rows is not None else final_rows(data)
    ref = data["reference"].get("normalized", {})
    out = []
    for label in labels_in_order(data):
        mine = [r for r in rows if r["label"] == label]
        per_task = {r["task"]: r["normalized_sampled"] for r in mine}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            avg = float(np.nanmean([r["normalized_sampled"] for r in mine])) if mine else math.nan
            avg_m = float(np.nanmean([r["normalized_mean_action"] for r in mine])) if mine else math.nan
        missing = [task_name(r["task"]) for r in mine if not math.isfinite(r["normalized_sampled"])]
        out.append({"label": label, "group": mine[0]["group"] if mine else "", "per_task": per_task,
                    "average_sampled": avg, "average_mean_action": avg_m,
                    "tasks_missing": ", ".join(missing), "thesis": ref.get(label, math.nan)})
    return out


def thesis_agreement(norm: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The normalised averages of `normalized_rows` against the thesis' (Table 3.3): Spearman's rank
    correlation over the configurations both have, the two ranges, and how many of ours lie inside
    the thesis' range. None with fewer than 3 such configurations."""
    from scipy.stats import spearmanr

    pairs = [(n["average_sampled"], n["thesis"]) for n in norm
             if math.isfinite(n["average_sampled"]) and math.isfinite(n["thesis"])]
    if len(pairs) < 3:
        return None
    ours, thesis = np.array(pairs).T
    rho = spearmanr(ours, thesis).statistic
    inside = int(np.sum((ours >= thesis.min()) & (ours <= thesis.max())))
    return {"n": len(pairs), "spearman": float(rho), "ours": (float(ours.min()), float(ours.max())),
            "thesis": (float(thesis.min()), float(thesis.max())), "inside": inside}


def bootstrap_normalized(data, resamples: int = 2000, seed: int = 0, level: float = 0.9) -> dict[str, dict]:
    """How certain the Table 3.3-style averages are: resample each configuration's finite seeds on each
    task with replacement, recompute every task's best and the averages, `resamples` times.

    Returns per label {"lo", "hi"} (the central `level` interval of the average over tasks) and
    "p_best" (the share of resamples in which this configuration has the highest average). The
    normalisation is the one of `final_rows`: (mean - random) / (best mean - random), per task.
    """
    labels = labels_in_order(data)
    rng = np.random.default_rng(seed)
    totals, counts = np.zeros((resamples, len(labels))), np.zeros(len(labels))
    for task in data["tasks"]:
        rnd = data["random"][task]["mean"]
        seeds = {labels.index(label): x for label, x in label_seeds(data, task).items() if x.size}
        if not seeds:
            continue
        means = np.full((resamples, len(labels)), np.nan)
        for i, x in seeds.items():
            means[:, i] = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)
        span = np.nanmax(means, axis=1, keepdims=True) - rnd
        with np.errstate(invalid="ignore", divide="ignore"):
            norm = np.where(span > 0, (means - rnd) / span, np.nan)
        ok = np.isfinite(norm)
        totals += np.where(ok, norm, 0.0)
        counts += ok.all(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        avg = totals / np.where(counts > 0, counts, np.nan)
    q = (1.0 - level) / 2.0
    best = np.bincount(np.nanargmax(np.where(np.isfinite(avg), avg, -np.inf), axis=1), minlength=len(labels))
    return {lab: {"lo": float(np.nanquantile(avg[:, i], q)) if counts[i] else math.nan,
                  "hi": float(np.nanquantile(avg[:, i], 1.0 - q)) if counts[i] else math.nan,
                  "p_best": float(best[i] / resamples)} for i, lab in enumerate(labels)}


def noninferiority_rows(base, new, margin: float = 0.1, level: float = 0.95, resamples: int = 10000,
                        seed: int = 0) -> list[dict[str, Any]]:
    """Is `new` no worse than `base`? Per task x configuration label found in both (e.g. the same preset
    with 8 vs 16 environments per run).

    d = mean(new) - mean(base) over each side's finite seeds (sampled-action final return). Its
    one-sided lower bound `lo` is the (1 - level) quantile of d over `resamples` bootstraps that
    resample both sides' seeds independently. Both are also given normalised by the task's span
    (best configuration mean of `base` - random, as in `final_rows`). Verdict "no worse" when
    lo / span >= -margin (a non-inferiority margin of `margin` of the random-to-best range), "worse"
    when even the upper bound (the `level` quantile) is below -margin * span, else "not shown".
    """
    rng = np.random.default_rng(seed)
    base_rows = {(r["task"], r["label"]): r for r in final_rows(base)}
    best = {}
    for r in base_rows.values():
        if math.isfinite(r["sampled_mean"]):
            best[r["task"]] = max(best.get(r["task"], -math.inf), r["sampled_mean"])

    out = []
    for task in base["tasks"]:
        if task not in new["tasks"]:
            continue
        seeds_b, seeds_n = label_seeds(base, task), label_seeds(new, task)
        for label in labels_in_order(base):
            if label not in seeds_b or label not in seeds_n:
                continue
            xb, xn = seeds_b[label], seeds_n[label]
            span = best.get(task, math.nan) - base["random"][task]["mean"]
            row = {"task": task, "label": label, "base_n": int(xb.size), "new_n": int(xn.size),
                   "base_mean": float(xb.mean()) if xb.size else math.nan,
                   "base_std": float(xb.std()) if xb.size else math.nan,
                   "new_mean": float(xn.mean()) if xn.size else math.nan,
                   "new_std": float(xn.std()) if xn.size else math.nan, "span": span, "margin": margin,
                   "level": level}
            if xb.size < 2 or xn.size < 2 or not span > 0:
                row.update(diff=row["new_mean"] - row["base_mean"], lo=math.nan, hi=math.nan,
                           diff_norm=math.nan, lo_norm=math.nan, verdict="not shown (too few seeds)")
                out.append(row)
                continue
            boot = (xn[rng.integers(0, xn.size, (resamples, xn.size))].mean(1)
                    - xb[rng.integers(0, xb.size, (resamples, xb.size))].mean(1))
            lo, hi = float(np.quantile(boot, 1 - level)), float(np.quantile(boot, level))
            diff = row["new_mean"] - row["base_mean"]
            verdict = ("no worse" if lo / span >= -margin else "worse" if hi / span < -margin else "not shown")
            row.update(diff=diff, lo=lo, hi=hi, diff_norm=diff / span, lo_norm=lo / span, verdict=verdict)
            out.append(row)
    return out


def noninferiority_markdown(base, new, rows) -> str:
    """comparison.md: the rows of `noninferiority_rows` with both sides' commands."""
    if not rows:
        return "# No worse?\n\nNo task x configuration is in both runs.\n"
    r0 = rows[0]
    lines = ["# Is the new run no worse than the base run?", "",
             f"- base: `{base['command']}` ({', '.join(base['dirs'])})",
             f"- new: `{new['command']}` ({', '.join(new['dirs'])})", "",
             f"Sampled-action final return, mean ± std (ddof 0) over finite seeds. d = new - base; lo = its "
             f"one-sided {r0['level']:.0%} bootstrap lower bound. Normalised by the task's span (best base "
             f"configuration - random). \"no worse\": lo / span >= -{r0['margin']:g}; \"worse\": even the "
             f"{r0['level']:.0%} upper bound is below -{r0['margin']:g} x span; otherwise \"not shown\".", "",
             "| task | configuration | base (n) | new (n) | d | lo | d / span | lo / span | verdict |",
             "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {task_name(r['task'])} | {r['label']} | {_pm(r['base_mean'], r['base_std'])} ({r['base_n']}) "
                     f"| {_pm(r['new_mean'], r['new_std'])} ({r['new_n']}) | {_num(r['diff'])} | {_num(r['lo'])} "
                     f"| {_num(r['diff_norm'])} | {_num(r['lo_norm'])} | {r['verdict']} |")
    return "\n".join(lines) + "\n"


def summary_markdown(data, rows=None, boot=None) -> str:
    """summary.md; `rows` / `boot` (final_rows, bootstrap_normalized), when already computed."""
    rows = rows if rows is not None else final_rows(data)
    labels = labels_in_order(data)
    seeds = sorted({len(g["seeds"]) for g in data["groups"]})
    eps = sorted({int(data["random"][t].get("episodes", 0)) for t in data["tasks"]})
    lines = [f"# Sweep {data['preset'] or ''}".rstrip(),
             "",
             f"Run directories: {', '.join(data['dirs'])}  ",
             f"Device: {data['device']}  ",
             f"Command: `{data['command']}`  ",
             f"Tasks: {', '.join(task_name(t) for t in data['tasks'])}; seeds per configuration: "
             f"{'/'.join(map(str, seeds))}; evaluation episodes per seed: {'/'.join(map(str, eps))}.  ",
             "Scores: mean ± std (ddof=0) over the seeds whose run stayed finite; bold: best per task."
             + (f"  \nThesis numbers beside them: {data['reference']['title']}." if data["reference"].get("title") else "")
             + (f"  \nUnfinished pieces, not in these tables: {', '.join(data['unfinished'])}."
                if data.get("unfinished") else ""),
             ""]
    for key, title in (("sampled", "sampled actions (thesis protocol)"), ("mean_action", "mean action")):
        lines += [f"## Final return, {title}: mean ± std over seeds", "",
                  "| Task | " + " | ".join(labels) + " | random |",
                  "|---" * (len(labels) + 2) + "|"]
        for task in data["tasks"]:
            tr = {r["label"]: r for r in rows if r["task"] == task}
            best = max((r[f"{key}_mean"] for r in tr.values() if math.isfinite(r[f"{key}_mean"])), default=math.nan)
            cells = []
            for lab in labels:
                r = tr.get(lab)
                if r is None:
                    cells.append("")
                    continue
                c = _pm(r[f"{key}_mean"], r[f"{key}_std"], len(labels) > 1 and r[f"{key}_mean"] == best)
                if r["nan_seeds"]:
                    c += f" (NaN: seed {r['nan_seeds']})"
                if key == "sampled" and math.isfinite(r["thesis_mean"]):
                    c += f"<br>thesis {_pm(r['thesis_mean'], r['thesis_std'])}"
                cells.append(c)
            lines.append(f"| {task_name(task)} | " + " | ".join(cells) + f" | {_num(data['random'][task]['mean'], 2)} |")
        lines.append("")
    if len(labels) > 1:
        norm = normalized_rows(data, rows)
        boot = boot if boot is not None else bootstrap_normalized(data)
        has_ref = any(math.isfinite(n["thesis"]) for n in norm)
        lines += ["## Normalised score (Table 3.3 style)", "",
                  "Per task (score − random) / (best − random), best = best configuration here; sampled-action "
                  "scores, averaged over tasks (the mean-action average beside it). 90% interval and P(best): "
                  "bootstrap over seeds (each configuration's seeds resampled per task, 2000 times; "
                  "`bootstrap_normalized`).", "",
                  "| Configuration | " + " | ".join(task_name(t) for t in data["tasks"])
                  + " | average | 90% interval | P(best) | average (mean action) |" + (" thesis |" if has_ref else ""),
                  "|---" * (len(data["tasks"]) + 5 + has_ref) + "|"]
        best = max((n["average_sampled"] for n in norm if math.isfinite(n["average_sampled"])), default=math.nan)
        for n in norm:
            avg = _num(n["average_sampled"])
            if n["average_sampled"] == best:
                avg = f"**{avg}**"
            if n["tasks_missing"]:
                avg += f" (no score: {n['tasks_missing']})"
            lines.append(f"| {n['label']} | " + " | ".join(_num(n["per_task"].get(t, math.nan)) for t in data["tasks"])
                         + f" | {avg} | [{_num(boot[n['label']]['lo'])}, {_num(boot[n['label']]['hi'])}] | "
                         f"{_num(boot[n['label']]['p_best'], 2)} | {_num(n['average_mean_action'])} |"
                         + (f" {_num(n['thesis'])} |" if has_ref else ""))
        lines.append("")
        agree = thesis_agreement(norm)
        if agree:
            lines += [f"Against the thesis ({agree['n']} configurations): Spearman rank correlation "
                      f"{agree['spearman']:+.2f}; averages here {_num(agree['ours'][0])} to {_num(agree['ours'][1])}, "
                      f"the thesis' {_num(agree['thesis'][0])} to {_num(agree['thesis'][1])}; "
                      f"{agree['inside']} of {agree['n']} inside the thesis' range.", ""]
    lines += kl_markdown(data)
    lines += curves_markdown(data)
    bad = [r for r in rows if r["nan_seeds"]]
    lines += ["## Non-finite runs", ""]
    if bad:
        lines += [f"- {task_name(r['task'])} / {r['label']}: NaN in seed(s) {r['nan_seeds']} (seed@iteration); "
                  f"scores above use the other {r['valid_seeds']} seed(s)" for r in bad]
    else:
        lines.append("None: every run stayed finite.")
    lines += ["", "## Timing", "", "| Task | group | configs x seeds | compile (s) | training (s) | env steps/s (all runs) |",
              "|---|---|---|---|---|---|"]
    for g in data["groups"]:
        t = g["timing"]
        sps = t["env_steps"] / t["run_s"] if t.get("run_s") else math.nan
        lines.append(f"| {task_name(g['task'])} | {g['group']} | {len(g['labels'])} x {len(g['seeds'])} | "
                     f"{t['compile_s']:.1f} | {t['run_s']:.1f} | {sps:,.0f} |")
    lines += ["", "Plots: `plots/returns.png`, `plots/entropy.png`, `plots/kl.png`. "
              "Tables as CSV: `summary.csv`, `normalized.csv`.", ""]
    return "\n".join(lines)


def _csv(rows: list[list[Any]]) -> str:
    def cell(x):
        if isinstance(x, float):
            return "" if not math.isfinite(x) else repr(x)
        s = str(x)
        return f'"{s}"' if any(ch in s for ch in ',"\n') else s
    return "\n".join(",".join(cell(x) for x in r) for r in rows) + "\n"


def _own_hparams(algo: str, point: dict[str, Any]) -> list[str]:
    """The hyperparameters `algo` reads (config.ALGO_HPARAMS), those the point records; all the
    point's keys for an algorithm this version does not know."""
    own = config.ALGO_HPARAMS.get(algo)
    return [k for k in own if k in point] if own is not None else list(point)


def _hp_cell(point: dict[str, Any], k: str) -> Any:
    v = point.get(k)
    if k == "beta" and (v is None or v == math.inf):  # MMPO without the entropy term
        return "none"
    return files.jsonable_back(v)


def summary_csv(data, rows=None) -> str:
    """summary.csv: one row per task x configuration, then a column per hyperparameter of the
    algorithms present; a row fills only its own algorithm's (another's are left empty)."""
    rows = rows if rows is not None else final_rows(data)
    cols = ["task", "thesis_id", "group", "algo", "label", "seeds", "valid_seeds", "sampled_mean", "sampled_std",
            "mean_action_mean", "mean_action_std", "random", "normalized_sampled", "normalized_mean_action",
            "nan_seeds", "thesis_mean", "thesis_std"]
    own = [_own_hparams(r["algo"], r["hparams"]) for r in rows]
    hp_keys = list(dict.fromkeys(k for keys in own for k in keys))
    out = [cols + hp_keys]
    for r, keys in zip(rows, own):
        out.append([r[c] for c in cols] + [_hp_cell(r["hparams"], k) if k in keys else "" for k in hp_keys])
    return _csv(out)


def normalized_csv(data, rows=None, boot=None) -> str:
    norm = normalized_rows(data, rows)
    boot = boot if boot is not None else bootstrap_normalized(data)
    out = [["label", "group"] + list(data["tasks"]) + ["average_sampled", "average_sampled_lo90", "average_sampled_hi90",
                                                        "p_best", "average_mean_action", "thesis"]]
    for n in norm:
        b = boot[n["label"]]
        out.append([n["label"], n["group"]] + [n["per_task"].get(t, math.nan) for t in data["tasks"]]
                   + [n["average_sampled"], b["lo"], b["hi"], b["p_best"], n["average_mean_action"], n["thesis"]])
    return _csv(out)


# ------------------------------------------------------------------------------------------- write

def write_report(run_dir: str | list[str], out: str | None = None, partial: bool = False) -> list[str]:
    """Write summary.md/.csv, normalized.csv and plots for one run (in place) or a merge (into `out`);
    partial: the finished pieces (task x group) of unfinished run directories too (`load_run`)."""
    dirs = [run_dir] if isinstance(run_dir, str) else list(run_dir)
    data = load(dirs, partial=partial)
    out = out or dirs[0]
    rows = final_rows(data)
    paths = []
    boot = bootstrap_normalized(data)  # 2000 resamples: computed once for both files
    for name, text in (("summary.md", summary_markdown(data, rows, boot)), ("summary.csv", summary_csv(data, rows)),
                       ("normalized.csv", normalized_csv(data, rows, boot))):
        p = os.path.join(out, name)
        files.atomic_write_text(p, text)
        paths.append(p)
    for metric, fname, ylabel, title in PLOTS:
        p = plot_metric(data, metric, os.path.join(out, "plots", fname), ylabel, title)
        if p:
            paths.append(p)
        if metric != "kl":  # f-PPO alpha grids: also Fig. 4.2's pairs layout
            p = plot_alpha_pairs(data, metric, os.path.join(out, "plots", fname.replace(".png", "_alpha_pairs.png")),
                                 ylabel, title)
            if p:
                paths.append(p)
    if len(dirs) > 1 or os.path.abspath(out) != os.path.abspath(dirs[0]):
        paths += copy_configs(dirs, out)
    return paths


def copy_configs(dirs: list[str], out: str) -> list[str]:
    """Each run directory's config.json (its command, static configuration and grid points) as
    <out>/configs/<run dir name>.json, so a report written elsewhere names how every number was made."""
    paths = []
    for d in dirs:
        with open(os.path.join(d, "config.json")) as f:
            text = f.read()
        p = os.path.join(out, "configs", os.path.basename(os.path.normpath(d)) + ".json")
        files.atomic_write_text(p, text)
        paths.append(p)
    return paths


def console_summary(run_dir: str | list[str], partial: bool = False) -> str:
    dirs = [run_dir] if isinstance(run_dir, str) else list(run_dir)
    data = load(dirs, partial=partial)
    rows = final_rows(data)
    w = max(len(r["label"]) for r in rows)
    lines = [f"{'task':26s} {'configuration':{w}s} {'sampled':>22s} {'mean action':>22s}  notes"]
    for r in rows:
        note = f"NaN in seed(s) {r['nan_seeds']}" if r["nan_seeds"] else ""
        if math.isfinite(r["thesis_mean"]):
            note += f" thesis {_pm(r['thesis_mean'], r['thesis_std'])}"
        lines.append(f"{task_name(r['task']):26s} {r['label']:{w}s} {_pm(r['sampled_mean'], r['sampled_std']):>22s} "
                     f"{_pm(r['mean_action_mean'], r['mean_action_std']):>22s}  {note}")
    if len(labels_in_order(data)) > 1:
        lines.append("normalised score (average over tasks): " + "; ".join(
            f"{n['label']}: {_num(n['average_sampled'])}" for n in normalized_rows(data, rows)))
    return "\n".join(lines)


def compare_main(run_dirs: list[str], baseline: list[str], out: str | None, margin: float) -> int:
    """`--baseline`: comparison.md of `noninferiority_rows(load(baseline), load(run_dirs))`."""
    if not (0.0 <= margin < 1.0):
        print(f"error: --margin {margin} is out of range: a share of the task's span in [0, 1)", file=sys.stderr)
        return 2
    try:
        base, new = load(baseline, curves=False), load(run_dirs, curves=False)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = noninferiority_rows(base, new, margin=margin)
    if not rows:
        print(f"error: no task x configuration is in both {baseline} and {run_dirs}", file=sys.stderr)
        return 2
    text = noninferiority_markdown(base, new, rows)
    path = os.path.join(out or run_dirs[0], "comparison.md")
    files.atomic_write_text(path, text)
    print(text + f"wrote: {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+", help="run directories (several: merged, e.g. one preset split by task)")
    ap.add_argument("--out", help="where to write (default: the run directory; for several, "
                                  "<parent of the first>/merged-<preset>)")
    ap.add_argument("--baseline", nargs="+", metavar="RUN_DIR",
                    help="compare instead: is the run no worse than these (`noninferiority_rows`)? writes "
                         "comparison.md (into --out, default the first run directory) and prints it")
    ap.add_argument("--partial", action="store_true",
                    help="report the finished pieces (task x group) of run directories whose sweep has not finished (the "
                         "unfinished pieces are named in summary.md); needs --out, which (for one run "
                         "directory) also becomes a run directory of the finished pieces; the run "
                         "directories are left as they are")
    ap.add_argument("--margin", type=float, default=0.1,
                    help="non-inferiority margin, a share of each task's random-to-best span (default 0.1)")
    a = ap.parse_args(argv)
    if a.baseline is not None:
        return compare_main(a.run_dirs, a.baseline, a.out, a.margin)
    if a.partial and a.out is None:
        print("error: --partial needs --out DIR (the unfinished run directory is left as it is)", file=sys.stderr)
        return 2
    try:
        out = a.out
        if out is None and len(a.run_dirs) > 1:
            preset = load_run(a.run_dirs[0])["preset"] or "runs"
            out = os.path.join(os.path.dirname(os.path.abspath(a.run_dirs[0])), f"merged-{preset}")
        dirs, paths = a.run_dirs, []
        if a.partial and len(dirs) == 1 and not os.path.exists(os.path.join(dirs[0], "results.json")):
            paths, dirs = rundir.write_finished(dirs[0], out), [out]  # out: a run directory of the finished pieces
        paths += write_report(dirs, out, partial=a.partial)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(console_summary(dirs, partial=a.partial))
    print("wrote: " + ", ".join(paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
