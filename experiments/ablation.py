"""The defaults ablation: which level of each open choice the library's MMPO and f-PPO use, decided
from run directories by a fixed rule.

    python -m experiments.ablation RUN_DIR [RUN_DIR ...] --out results/ablation
    python -m experiments.ablation RUN_DIR [RUN_DIR ...] --factor integrator --out DIR

The first decides every factor in turn; `--factor F` compares F's two levels alone, every other factor
at the library's current default (arms added to a decided grid). `--factor num_envs` compares
the library's envs per run with the one other width among the runs. An earlier ablation.json may stand
among the run directories: its arms (per-seed scores, KL statistics) pool with the new directories'
arms, so more seeds can join an analysis whose run directories are gone. Directories committed without their
curves (metrics.npz) give scores without KL statistics; an arm split over several directories (seed
sets) is pooled.

Each run directory is a sweep of one task (`results/ablation/run.sh` makes them). An *arm* is one
setting of the factors `lr_decay` and the 0/1 selectors (`kl_direction`, `ramp_idle`, `env_start`, `timeout`:
grid points of a sweep), `data`, `mean_output`,
`integrator`, `contacts` and `action_space` (static keys of a sweep); a *cell* is one task x base configuration (MMPO eps=0.015, MMPO+Ent
eps=0.02 beta=-0.003, f-PPO alpha=-1). For a factor with the default level a and the alternative b,
each cell compares the sampled-action final returns of all seeds with b against all seeds with a, the
other factors held at the given context, seeds pooled over the `pool` factors.

The rule (`decide`): d = mean(b) - mean(a), divided by the task's span (the best arm's mean on that
task minus the uniform-random return). b replaces a when the 90% bootstrap interval of the mean of d
over all cells lies above 0 and no cell is "worse" (its own 90% interval entirely below -0.1);
otherwise a stays. Bootstrap: each side's seeds resampled with replacement, 4000 times.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any

import numpy as np

from experiments import curve_tables, files, presets, report
from mmpo_jax import config, envs

# The factors that are grid points of a sweep (traced hyperparameters at 0 or 1): the learning-rate
# schedule and every 0/1 selector of mmpo_jax.config, named as the CLI names their levels.
TRACED = ("lr_decay", *config.SELECTORS)
FACTORS = (*TRACED, "data", "mean_output", "integrator", "contacts", "action_space", "matmul_precision")
LEVEL_NAMES = {"lr_decay": {0.0: "constant", 1.0: "linear"},
               **{f: {0.0: zero, 1.0: one} for f, (zero, one) in config.SELECTORS.items()}}
MARGIN, LEVEL, RESAMPLES = 0.1, 0.9, 4000
ALTERNATIVES = {**{f: (0.0, 1.0) for f in TRACED}, "data": ("vecnormalize", "ppo1"),
                "mean_output": ("linear", "tanh"), "integrator": ("euler", "rk4"),
                "contacts": ("brax", "gym"), "action_space": ("unit", "gym"),
                "matmul_precision": ("default", "highest"), "num_envs": ()}
# num_envs (`--factor num_envs` only): the library's width against the one other width among the arms;
# the other comparisons pool over widths, as the runs of one analysis share one.
RULE = ("Per task x configuration (a cell): d = mean(b) - mean(a) over all seeds of each level, divided by the "
        "task's span (best arm's mean - uniform-random return); the other factors held as stated, "
        "seeds pooled over the factors not held. The alternative b replaces the default a when the 90% "
        "bootstrap interval of the mean of d over all cells lies above 0 and no cell is \"worse\" (its "
        f"interval entirely below -{MARGIN:g}); otherwise a stays.")


def base_label(algo: str, hp: dict[str, Any]) -> str:
    """The configuration a cell is about, without the ablated factors: 'MMPO (eps=0.015)'."""
    keys = {"mmpo": ("eps", "beta"), "fppo": ("alpha",)}.get(algo, ())
    return presets.point_label(algo, {k: hp[k] for k in keys})


def arms(data: dict[str, Any]) -> list[dict[str, Any]]:
    """Every (task, configuration, factor levels) of loaded runs with its finite seeds' scores and KL
    statistics: one dict per grid point of every group."""
    out = []
    for g in data["groups"]:
        static = report.effective_static(g)
        for c, hp in enumerate(g["points"]):
            hp = {k: (math.inf if v is None else v) for k, v in hp.items()}
            ok = ~np.asarray(g["nan"][c], bool)
            arm = {"task": g["task"], "algo": g["algo"], "base": base_label(g["algo"], hp),
                   **{f: float(hp.get(f, 0.0)) for f in TRACED},
                   "data": static.get("data", "vecnormalize"), "mean_output": static.get("mean_output", "linear"),
                   "integrator": static.get("integrator", "euler"), "contacts": static.get("contacts", "brax"),
                   "action_space": static.get("action_space", "unit"),
                   "matmul_precision": static.get("matmul_precision", "default"),
                   "num_envs": static.get("num_envs"),
                   "scores": report._finite_seeds(g["sampled"][c], ok), "eps": hp.get("eps"),
                   "seeds": int(ok.sum())}
            arm.update(curve_tables.kl_stats(g["metrics"], c, hp) if g["algo"] == "mmpo" and g["metrics"] else {})
            out.append(arm)
    return out


# a held level that is each task's own default (the integrator, `envs.DEFAULT_INTEGRATOR`)
TASK_DEFAULT = "each task's default"


def _level(factor: str, value: Any, task: str) -> Any:
    """A held level for one task: TASK_DEFAULT resolved to that task's default integrator."""
    return envs.resolve_integrator(task) if value == TASK_DEFAULT and factor == "integrator" else value


def _select(all_arms, task, base, fixed):
    fixed = {k: _level(k, v, task) for k, v in fixed.items()}
    return [a for a in all_arms if a["task"] == task and a["base"] == base
            and all(a[k] == v for k, v in fixed.items())]


def compare(all_arms, random: dict[str, float], factor: str, a: Any, b: Any, context: dict[str, Any],
            seed: int = 0) -> dict[str, Any]:
    """Cells of b vs a for `factor` (other factors fixed at `context`, the rest pooled) and the verdict."""
    rng = np.random.default_rng(seed)
    cells, boots = [], []
    for task in dict.fromkeys(x["task"] for x in all_arms):
        best = max(float(x["scores"].mean()) for x in all_arms if x["task"] == task and x["scores"].size)
        span = best - random[task]
        for base in dict.fromkeys(x["base"] for x in all_arms if x["task"] == task):
            xa = _select(all_arms, task, base, {**context, factor: a})
            xb = _select(all_arms, task, base, {**context, factor: b})
            sa = np.concatenate([x["scores"] for x in xa]) if xa else np.zeros(0)
            sb = np.concatenate([x["scores"] for x in xb]) if xb else np.zeros(0)
            if sa.size < 2 or sb.size < 2 or not span > 0:
                continue
            boot = (sb[rng.integers(0, sb.size, (RESAMPLES, sb.size))].mean(1)
                    - sa[rng.integers(0, sa.size, (RESAMPLES, sa.size))].mean(1)) / span
            q = (1 - LEVEL) / 2
            lo, hi = float(np.quantile(boot, q)), float(np.quantile(boot, 1 - q))
            cells.append({"task": task, "base": base, "n_a": int(sa.size), "n_b": int(sb.size),
                          "mean_a": float(sa.mean()), "std_a": float(sa.std()), "mean_b": float(sb.mean()),
                          "std_b": float(sb.std()), "d": float((sb.mean() - sa.mean()) / span), "lo": lo, "hi": hi,
                          "verdict": "better" if lo > 0 else "worse" if hi < -MARGIN else "not shown"})
            boots.append(boot)
    if not cells:
        return {"factor": factor, "a": a, "b": b, "context": context, "cells": [], "choice": a}
    avg = np.mean(np.stack(boots), axis=0)
    q = (1 - LEVEL) / 2
    avg_lo, avg_hi = float(np.quantile(avg, q)), float(np.quantile(avg, 1 - q))
    adopt = avg_lo > 0 and not any(c["verdict"] == "worse" for c in cells)
    return {"factor": factor, "a": a, "b": b, "context": context, "cells": cells,
            "mean_d": float(np.mean([c["d"] for c in cells])), "mean_lo": avg_lo, "mean_hi": avg_hi,
            "choice": b if adopt else a}


def name(factor: str, level: Any) -> str:
    return LEVEL_NAMES.get(factor, {}).get(level, str(level))


def comparison_markdown(r: dict[str, Any]) -> list[str]:
    f, a, b = r["factor"], r["a"], r["b"]
    ctx = ", ".join(f"{k}={name(k, v)}" for k, v in r["context"].items()) or "none"
    lines = [f"### `{f}`: {name(f, b)} vs {name(f, a)} (held: {ctx})", ""]
    if not r["cells"]:
        return lines + ["No cell has both levels.", ""]
    lines += [f"Mean normalised difference over {len(r['cells'])} cells: {r['mean_d']:+.3f} "
              f"(90% interval {r['mean_lo']:+.3f} to {r['mean_hi']:+.3f}). **Choice: {name(f, r['choice'])}.**", "",
              f"| task | configuration | {name(f, a)} (n) | {name(f, b)} (n) | d / span | 90% interval | verdict |",
              "|---|---|---:|---:|---:|---|---|"]
    for c in r["cells"]:
        lines.append(f"| {report.task_name(c['task'])} | {c['base']} | {c['mean_a']:.2f} ± {c['std_a']:.2f} ({c['n_a']}) "
                     f"| {c['mean_b']:.2f} ± {c['std_b']:.2f} ({c['n_b']}) | {c['d']:+.3f} | {c['lo']:+.3f} to {c['hi']:+.3f} "
                     f"| {c['verdict']} |")
    return lines + [""]


KL_STATS = ("kl_within_1.5eps", "kl_last10", "ramp_active_last10")


def _pooled(all_arms: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Arms of the same task, configuration, factor levels and width (from several run directories) as one:
    scores concatenated, seeds summed, KL statistics seed-weighted where every part has them."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for x in all_arms:
        key = (x["task"], x["algo"], x["base"], *(x[f] for f in FACTORS), x.get("num_envs"))
        groups.setdefault(key, []).append(x)
    out = []
    for parts in groups.values():
        x = {**parts[0], "scores": np.concatenate([p["scores"] for p in parts]),
             "seeds": sum(p["seeds"] for p in parts)}
        for k in KL_STATS:
            x.pop(k, None)
            if all(k in p for p in parts) and x["seeds"]:
                x[k] = sum(p[k] * p["seeds"] for p in parts) / x["seeds"]
        out.append(x)
    return out


def _stat(arm: dict[str, Any], key: str, fmt: str) -> str:
    """An arm's KL statistic formatted, or "–" for an arm loaded without curves."""
    return format(arm[key], fmt) if key in arm else "–"


def thesis_markdown(all_arms, defaults: dict[str, Any], random: dict[str, float]) -> list[str]:
    """MMPO and MMPO+Ent at the chosen defaults against Table 3.4, with the KL statistics. The gap is
    (ours - thesis) / (thesis - random): the share of the thesis' improvement over random missing."""
    ref = presets.PRESETS["table3.4"].reference["final"]
    lines = ["| task | configuration | this library (n) | thesis | gap | KL <= 1.5 eps | KL, last 10% | ramp active, last 10% |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for x in _pooled(all_arms):
        if x["algo"] != "mmpo" or any(x[k] != _level(k, v, x["task"]) for k, v in defaults.items()) \
                or not x["scores"].size:
            continue
        th = ref.get(x["task"], {}).get(x["base"])  # None: a task or configuration the thesis has no number for
        m, s = float(x["scores"].mean()), float(x["scores"].std())
        thesis = "–" if th is None else f"{th[0]:.2f} ± {th[1]:.2f}"
        gap = "–" if th is None else f"{(m - th[0]) / (th[0] - random[x['task']]):+.1%}"
        lines.append(f"| {report.task_name(x['task'])} | {x['base']} | {m:.2f} ± {s:.2f} ({x['seeds']}) "
                     f"| {thesis} | {gap} "
                     f"| {_stat(x, 'kl_within_1.5eps', '.1%')} | {_stat(x, 'kl_last10', '.4f')} "
                     f"| {_stat(x, 'ramp_active_last10', '.1%')} |")
    return lines + [""]


def _earlier(path: str) -> dict[str, Any]:
    """An earlier `ablation.json` given among the run directories: its arms (per run directory, as
    loaded then), random baselines, device, directories and their commands."""
    with open(path) as f:
        prior = json.load(f)
    if "arms" not in prior:
        raise ValueError(f"{path} is not an ablation.json of experiments.ablation (no 'arms')")
    # arms written before a factor existed ran at its first level (Euler before `integrator`)
    first = {f: levels[0] for f, levels in ALTERNATIVES.items() if levels}
    return {"arms": [{**first, "num_envs": None, **x, "scores": np.asarray(x["scores"], float)}
                     for x in prior["arms"]],
            "random": prior["random"], "device": prior["device"], "dirs": list(prior.get("dirs", [path])),
            "commands": list(prior.get("commands", []))}


def _dir_arms(run_dir: str) -> tuple[list[dict[str, Any]], dict[str, float], str]:
    """One run directory's arms, random baselines and device. One by one: arms of a task live in
    several directories; a directory committed without its curves (metrics.npz) gives scores, no KL
    statistics."""
    r = report.load([run_dir], curves=os.path.exists(os.path.join(run_dir, "metrics.npz")))
    return arms(r), {t: r["random"][t]["mean"] for t in r["tasks"]}, r["device"]


def _load(run_dirs: list[str]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """All arms of the run directories (or earlier ablation.json files, whose arms pool with the new
    ones), and their random baselines, devices, directories and commands."""
    all_arms, random, devices, dirs, commands = [], {}, [], [], []
    for d in run_dirs:
        if d.endswith(".json"):
            prior = _earlier(d)
            all_arms += prior["arms"]
            random.update(prior["random"])
            devices.append(prior["device"])
            dirs += prior["dirs"]
            commands += prior["commands"]
            continue
        d_arms, d_random, device = _dir_arms(d)
        all_arms += d_arms
        random.update(d_random)
        devices.append(device)
        dirs.append(d)
        with open(os.path.join(d, "config.json")) as cfg:
            commands.append(json.load(cfg).get("command", ""))
    return all_arms, {"random": random, "device": ", ".join(dict.fromkeys(devices)), "dirs": dirs,
                      "commands": commands}


def library_defaults() -> dict[str, Any]:
    """MMPO's current level of each factor (mmpo_jax.config's defaults). The integrator: the one of
    every task not in envs.DEFAULT_INTEGRATOR (its per-task RK4 choices came from this comparison)."""
    hp, st = config.default_hparams("mmpo"), config.default_static("mmpo")
    return {**{f: float(getattr(hp, f)) for f in TRACED}, "data": st.data,
            "mean_output": st.mean_output, "integrator": envs.BASE_INTEGRATOR, "contacts": st.contacts,
            "action_space": st.action_space, "matmul_precision": st.matmul_precision}


def analyse_factor(run_dirs: list[str], factor: str) -> dict[str, Any]:
    """One factor against its other level, every other factor held at the library's current default
    (`--factor`: arms that add one choice to runs decided before)."""
    if factor not in ALTERNATIVES:
        raise ValueError(f"--factor {factor!r}: valid choices: {', '.join(ALTERNATIVES)}")
    all_arms, data = _load(run_dirs)
    d = library_defaults()
    if factor == "num_envs":
        a = config.default_static("mmpo").num_envs
        others = sorted({x["num_envs"] for x in all_arms if x.get("num_envs") not in (None, a)})
        if len(others) != 1:
            raise ValueError(f"--factor num_envs compares the default {a} with one other width; the run "
                             f"directories hold {others or 'none'} besides it")
        b = others[0]
    else:
        a = d[factor]
        b = next(level for level in ALTERNATIVES[factor] if level != a)
    if factor != "integrator":  # held where each task's default is, RK4 on some tasks since that comparison
        d["integrator"] = TASK_DEFAULT
    r = compare([x for x in all_arms if x["algo"] == "mmpo"], data["random"], factor, a, b,
                {k: v for k, v in d.items() if k != factor})
    return {"device": data["device"], "dirs": data["dirs"], "commands": data["commands"], "factor": factor,
            "comparisons": [r],
            "defaults": {**d, factor: r["choice"]}, "library_defaults": {**d, factor: a}, "random": data["random"],
            "arms": [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in x.items()} for x in all_arms]}


def factor_readme(result: dict[str, Any]) -> str:
    """README of `analyse_factor`: the rule, the decision, the cells, both levels against the thesis."""
    all_arms = [{**x, "scores": np.asarray(x["scores"])} for x in result["arms"]]
    r, f, d = result["comparisons"][0], result["factor"], result["library_defaults"]
    envs = sorted({x["num_envs"] for x in all_arms if x.get("num_envs")})
    held = ", ".join(f"{k}={name(k, v)}" for k, v in d.items() if k != f)
    lines = [f"# `{f}`: {name(f, r['b'])} against {name(f, r['a'])}", "",
             (f"Device: {result['device']}. Environments per run: {', '.join(map(str, envs))}. Every other "
              f"factor at the library's default ({held}). Sampled-action score of the final policy over 20 "
              "episodes, seeds pooled over the run directories (`python -m experiments.ablation DIRS --factor "
              f"{f} --out DIR`)."), "",
             "The runs (each directory's command):", "",
             *[f"- `{c}`" for c in result.get("commands", []) if c], "",
             "## The rule", "", RULE, "",
             "## Decision", "", f"`{f}`: **{name(f, r['choice'])}**" + (
                 "" if r["cells"] else " (no cell has both levels)"), "",
             "## Against the thesis (Table 3.4)", ""]
    compared = [x for x in all_arms if (x["task"], x["base"]) in {(c["task"], c["base"]) for c in r["cells"]}]
    for level in (r["a"], r["b"]):
        lines += [f"{f}={name(f, level)}:", ""] + thesis_markdown(compared, {**d, f: level}, result["random"])
    return "\n".join(lines + ["## Comparison", ""] + comparison_markdown(r))


def analyse(run_dirs: list[str]) -> dict[str, Any]:
    all_arms, data = _load(run_dirs)
    base_ctx = {"data": "vecnormalize", "mean_output": "linear", "integrator": "euler", "contacts": "brax",
                "action_space": "unit"}
    out = {"device": data["device"], "dirs": data["dirs"], "comparisons": []}
    mmpo_arms = [x for x in all_arms if x["algo"] == "mmpo"]
    fppo_arms = [x for x in all_arms if x["algo"] == "fppo"]
    sched = compare(mmpo_arms, data["random"], "lr_decay", 0.0, 1.0, base_ctx)
    sched_f = compare(fppo_arms, data["random"], "lr_decay", 0.0, 1.0, base_ctx)
    kl_held = compare(mmpo_arms, data["random"], "kl_direction", 0.0, 1.0, {**base_ctx, "lr_decay": sched["choice"]})
    # the decision: pooled over the data and mean_output arms too (more seeds where they ran)
    kl = compare(mmpo_arms, data["random"], "kl_direction", 0.0, 1.0, {"lr_decay": sched["choice"], "contacts": "brax",
                                                                              "action_space": "unit"})
    chosen = {"lr_decay": sched["choice"], "fppo_lr_decay": sched_f["choice"], "kl_direction": kl["choice"]}
    extra = []
    for f, a, b in (("data", "vecnormalize", "ppo1"), ("mean_output", "linear", "tanh"), ("integrator", "euler", "rk4")):
        held = {k: v for k, v in base_ctx.items() if k != f}
        r = compare(mmpo_arms, data["random"], f, a, b, {**held, "lr_decay": sched["choice"]})
        if r["cells"] or f != "integrator":  # the integrator arms are optional (`run.sh ... integrator`)
            extra.append(r)
    out["comparisons"] = [sched, sched_f, kl_held, kl] + extra
    out["random"] = data["random"]
    out["defaults"] = {"integrator": "euler", **chosen, **{r["factor"]: r["choice"] for r in extra}}
    out["arms"] = [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in x.items()} for x in all_arms]
    return out


def readme(result: dict[str, Any]) -> str:
    all_arms = [{**x, "scores": np.asarray(x["scores"])} for x in result["arms"]]
    d = result["defaults"]
    lines = [
        "# Which defaults MMPO and f-PPO use, and why", "",
        f"Card: {result['device']}. Every run: 1e6 environment steps, 64 environments per run, 12 seeds per "
        "arm, sampled-action score of the final policy over 20 episodes (the thesis' protocol).", "",
        "Made by `bash results/ablation/run.sh RUNS` (the schedule x KL-direction grid of Table 3.4's two "
        "configurations on all seven tasks, and f-PPO's schedule on three) and `bash results/ablation/run.sh "
        "RUNS 3600 inverted_pendulum,inverted_double_pendulum,reacher,hopper,swimmer variants` (`data=ppo1` "
        "and `mean_output=tanh`); the tables by `python -m experiments.ablation RUNS/*/ --out results/ablation`. "
        "`ablation.json` holds every arm's per-seed scores and KL statistics (the run directories themselves are not committed).", "",
        "## The rule", "",
        RULE + " Order: the schedule first, then the KL "
        "direction at the chosen schedule (decided on the comparison that pools the `data` and `mean_output` "
        "arms as well, which gives more seeds where those ran; the one with them held is shown beside it), "
        "then `data` and `mean_output` at the chosen schedule.", "",
        "## Decisions", "",
        f"- `lr_decay`: **{name('lr_decay', d['lr_decay'])}** for MMPO, "
        f"**{name('lr_decay', d['fppo_lr_decay'])}** for f-PPO",
        f"- `kl_direction`: **{name('kl_direction', d['kl_direction'])}**",
        f"- `data`: **{d['data']}**; `mean_output`: **{d['mean_output']}**"
        + (f"; `integrator`: **{d['integrator']}**" if any(r["factor"] == "integrator" for r in result["comparisons"])
           else ""), "",
        "## MMPO at these defaults against the thesis (Table 3.4)", "",
        "Gap: (ours - thesis) / (thesis - random), 0 or more where this library reaches the thesis' mean. "
        "KL columns: the ramp's divergence per update, over all seeds and iterations. What was varied to "
        "close the gaps is the comparisons below: the schedule, the KL direction, the data handling and "
        "the policy mean's output; all runs use 64 environments per run, where the thesis' code stepped one.", "",
    ]
    defaults_arm = {"lr_decay": d["lr_decay"], "kl_direction": d["kl_direction"], "data": d["data"],
                    "mean_output": d["mean_output"], "integrator": d["integrator"],
                    "contacts": d.get("contacts", "brax"), "action_space": d.get("action_space", "unit"),
                    "matmul_precision": d.get("matmul_precision", "default")}
    lines += thesis_markdown(all_arms, defaults_arm, result["random"])
    lines += ["## Comparisons", ""]
    for r in result["comparisons"]:
        lines += comparison_markdown(r)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.ablation", description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+")
    ap.add_argument("--out", required=True, help="folder for README.md and ablation.json")
    ap.add_argument("--factor", choices=list(ALTERNATIVES), help="only this factor, every other one at the "
                    "library's default (README of that comparison alone)")
    args = ap.parse_args(argv)
    try:
        result = analyse_factor(args.run_dirs, args.factor) if args.factor else analyse(args.run_dirs)
    except (FileNotFoundError, KeyError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    files.atomic_write_text(os.path.join(args.out, "ablation.json"), json.dumps(result, indent=1, default=str))
    files.atomic_write_text(os.path.join(args.out, "README.md"),
                            factor_readme(result) if args.factor else readme(result))
    print(f"wrote {args.out}/README.md, ablation.json; defaults: {result['defaults']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
