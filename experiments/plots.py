"""Plots of run directories' curves (`experiments.report` writes them, `plots/*.png`).

One panel per task, mean over seeds with the std shaded; KL on a log axis with each configuration's
bound dashed; for an f-PPO alpha grid with 0.5 and mirrored pairs also the thesis' Fig. 4.2 layout.
The x axis is environment steps per run, labelled 200k, 1M, ... (`fmt_steps`). `data` is what
`experiments.report.load` returns.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import Any

import numpy as np

from experiments.presets import THESIS_IDS

PLOTS = (  # metric, file, y label, title
    ("episode_return", "returns.png", "episode return (raw reward sum)", "Average return during training"),
    ("entropy", "entropy.png", "policy entropy (nats)", "Policy entropy"),
    ("kl", "kl.png", "mean KL(new || old) per iteration (nats, log)", "KL divergence of each update"),
)


def task_name(task: str) -> str:
    """The thesis' (gym -v2) name of a task, e.g. Hopper-v2; the task itself for others."""
    return THESIS_IDS.get(task, task)


def labels_in_order(data) -> list[str]:
    """Every configuration label of `data`, first appearance first."""
    return list(dict.fromkeys(lab for g in data["groups"] for lab in g["labels"]))



def curve(g: dict, c: int, metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """x (env steps), mean and std over seeds of `metric` for point c; a seed stops counting once NaN.

    Episode returns are carried forward over iterations in which no episode finished (NaN)."""
    y = np.array(g["metrics"][metric][c], dtype=float)  # [S, I]
    x = g["metrics"]["env_steps"][c, 0]
    if metric == "episode_return":
        for s in range(y.shape[0]):
            last = np.nan
            for i in range(y.shape[1]):
                if np.isfinite(y[s, i]):
                    last = y[s, i]
                else:
                    y[s, i] = last
    if "nan" in g["metrics"]:
        y[g["metrics"]["nan"][c] > 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return x, np.nanmean(y, 0), np.nanstd(y, 0), y.shape[0]


def _kl_bound(g: dict, c: int) -> float | None:
    """The point's own KL bound: MMPO's eps, TRPO's delta (with the KL constraint)."""
    p = g["points"][c]
    if g["algo"] == "mmpo":
        return p.get("eps")
    if g["algo"] == "trpo":
        return p.get("delta")
    return None


def _log_kl_axis(ax, floor: float = 1e-4) -> None:
    """Log y-axis for a KL panel, bottom at the smallest positive value drawn but not below `floor`
    (a curve that falls further, e.g. PPO's with its annealed lr, leaves the panel at the bottom)."""
    ys = [y for line in ax.get_lines() for y in np.asarray(line.get_ydata(), float) if np.isfinite(y) and y > 0]
    ax.set_yscale("log")
    if ys:
        ax.set_ylim(bottom=max(min(ys) / 2, floor))


def fmt_steps(x: float, pos: Any = None) -> str:
    """An environment-step count as a tick label: 0, 512, 20k, 200k, 1M, 1.5M, 2.5G."""
    for div, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= div:
            return f"{x / div:.3g}{unit}"
    return f"{x:.0f}"


def _steps_axis(ax) -> None:
    """Readable step counts on the x axis (200k, 1M), no offset or 1e6 multiplier."""
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]))
    ax.xaxis.set_major_formatter(FuncFormatter(fmt_steps))


def _save_figure(fig, path: str, dpi: int) -> str:
    """Write `fig` as PNG atomically (tmp file + rename), return `path`."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=dpi)
    os.replace(tmp, path)
    return path


def alpha_pairs(alphas) -> list[tuple[float, float]]:
    """The pairs (a, 1 - a) of alpha-divergences mirrored about 0.5 (Fig. 4.2's columns), the most
    extreme first; empty unless 0.5, the centre every panel is drawn against, is among `alphas`."""
    alphas = {float(a) for a in alphas}
    if 0.5 not in alphas:
        return []
    pairs = [(a, 1.0 - a) for a in alphas if a < 0.5 and (1.0 - a) in alphas]
    return sorted(pairs, key=lambda p: p[0])


def plot_alpha_pairs(data, metric: str, path: str, ylabel: str, title: str) -> str | None:
    """Fig. 4.2's layout for an f-PPO alpha grid: a row per task, a column per mirrored pair
    (a, 1 - a), each panel the pair and alpha = 0.5, mean over seeds with the std shaded.
    None when no f-PPO group has 0.5 and a mirrored pair among its points."""
    import matplotlib
    from matplotlib.figure import Figure  # no pyplot: the caller's backend (e.g. a notebook's) stays

    groups = [g for g in data["groups"] if g["algo"] == "fppo" and metric in g["metrics"]
              and all("alpha" in p for p in g["points"])]
    pairs = alpha_pairs(p["alpha"] for g in groups for p in g["points"])
    tasks = [t for t in data["tasks"] if any(g["task"] == t for g in groups)]
    if not pairs or not tasks:
        return None
    shown = sorted({a for pair in pairs for a in pair} | {0.5})
    cmap = matplotlib.colormaps["tab10"]
    colors = {a: cmap(i % cmap.N) for i, a in enumerate(shown)}
    fig = Figure(figsize=(4.4 * len(pairs), 2.7 * len(tasks) + 1.0))
    axes = fig.subplots(len(tasks), len(pairs), squeeze=False)
    for r, task in enumerate(tasks):
        for col, pair in enumerate(pairs):
            ax = axes[r, col]
            for g in (g for g in groups if g["task"] == task):
                for c, p in enumerate(g["points"]):
                    a = float(p["alpha"])
                    if a not in (*pair, 0.5):
                        continue
                    x, m, sd, _ = curve(g, c, metric)
                    ax.plot(x, m, color=colors[a], lw=1.3, label=f"alpha={a:g}")
                    ax.fill_between(x, m - sd, m + sd, color=colors[a], alpha=0.18, lw=0)
            ax.set_xlim(left=0)
            _steps_axis(ax)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="best", frameon=False)
            if r == 0:
                ax.set_title(f"alpha = {pair[0]:g} vs {pair[1]:g} (and 0.5)")
            if col == 0:
                ax.set_ylabel(f"{task_name(task)}\n{ylabel}", fontsize=9)
            if r == len(tasks) - 1:
                ax.set_xlabel("environment steps")
    fig.suptitle(f"{title}{' (' + data['preset'] + ')' if data['preset'] else ''}: mirrored alpha pairs "
                 "against alpha = 0.5 (the thesis' Fig. 4.2 layout); mean over seeds, shaded ± 1 std", fontsize=12)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return _save_figure(fig, path, dpi=100)


def plot_metric(data, metric: str, path: str, ylabel: str, title: str) -> str | None:
    import matplotlib
    from matplotlib.figure import Figure  # no pyplot: the caller's backend (e.g. a notebook's) stays

    tasks = [t for t in data["tasks"] if any(metric in g["metrics"] for g in data["groups"] if g["task"] == t)]
    if not tasks:
        return None
    labels = labels_in_order(data)
    cmap = matplotlib.colormaps["tab10" if len(labels) <= 10 else "tab20"]
    colors = {lab: cmap(i % cmap.N) for i, lab in enumerate(labels)}
    ncols = min(len(tasks), 4 if len(tasks) != 6 else 3)
    nrows = math.ceil(len(tasks) / ncols)
    width = max(4.6 * ncols, 9.0)
    legend_cols = max(1, min(3, int(width // 3.2)))
    legend_h = 0.25 * math.ceil(len(labels) / legend_cols) + 0.2
    fig = Figure(figsize=(width, 3.5 * nrows + 0.6 + legend_h))
    axes = fig.subplots(nrows, ncols, squeeze=False)
    n_seeds = set()
    for i, (ax, task) in enumerate(zip(axes.flat, tasks)):
        for g in (g for g in data["groups"] if g["task"] == task):
            if metric not in g["metrics"]:
                continue
            for c, lab in enumerate(g["labels"]):
                x, m, s, n = curve(g, c, metric)
                n_seeds.add(n)
                bad = int(g["nan"][c].sum())
                note = "" if not bad else (" (NaN: not drawn)" if bad == n else f" ({bad}/{n} seeds NaN)")
                ax.plot(x, m, color=colors[lab], label=lab + note, lw=1.5,
                        marker="o" if len(x) <= 30 else None, ms=3)  # short runs: show the points
                lo = np.maximum(m - s, m / 10) if metric == "kl" else m - s  # log axis: no band below 0
                ax.fill_between(x, lo, m + s, color=colors[lab], alpha=0.2, lw=0)
                bound = _kl_bound(g, c) if metric == "kl" else None
                if bound is not None:
                    ax.axhline(bound, color=colors[lab], ls="--", lw=0.9)
        ax.set_xlim(left=0)
        if metric == "kl":  # a KL is >= 0 and spans decades (PPO's anneals towards 0): log axis
            _log_kl_axis(ax)
        ax.set_title(task_name(task))
        ax.set_xlabel("environment steps")
        if i % ncols == 0:  # same quantity in every panel: label the first column only
            ax.set_ylabel(ylabel)
        _steps_axis(ax)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(tasks):]:
        ax.set_visible(False)
    handles, labs = [], []
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labs:
                handles.append(h)
                labs.append(lab)
    seeds_txt = "/".join(map(str, sorted(n_seeds)))
    bounds = metric == "kl" and any(g["algo"] in ("mmpo", "trpo") for g in data["groups"])
    fig.suptitle(f"{title}{' (' + data['preset'] + ')' if data['preset'] else ''}: mean over {seeds_txt} seeds, "
                 f"shaded ± 1 std" + ("\ndashed: the configuration's KL bound (MMPO eps, TRPO delta)" if bounds else ""),
                 fontsize=13)
    fig.legend(handles, labs, loc="lower center", ncol=min(legend_cols, len(labs)), frameon=False, fontsize=10)
    fig.tight_layout(rect=(0, legend_h / fig.get_figheight(), 1, 0.95))
    return _save_figure(fig, path, dpi=110)
