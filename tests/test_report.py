"""experiments.report on synthetic run directories: Table 3.4/3.3-style numbers by hand, NaN seeds
kept apart, merging runs split by task, plots written."""

import json
import math
import os
import re

import numpy as np
import pytest

from experiments import curve_tables, presets, report
from experiments.files import atomic_savez, atomic_write_json

MMPO = "MMPO (eps=0.015)"
ENT = "MMPO+Ent (eps=0.02, beta=-0.003)"


def fake_run(path, tasks, sampled, random, nan=None, iters=5, seeds=(0, 1, 2), static=None):
    """A run directory of preset table3.4 with given final scores sampled[task] = [C=2, S=3]."""
    seeds, static = list(seeds), dict(static or {})
    os.makedirs(path, exist_ok=True)
    points = [{"eps": 0.015, "beta": None}, {"eps": 0.02, "beta": -0.003}]
    cfg = {"version": 1, "command": f"python -m experiments.sweep preset=table3.4 env={','.join(tasks)}",
           "preset": "table3.4", "tasks": tasks, "seeds": seeds,
           "groups": [{"name": "mmpo", "algo": "mmpo", "static": static, "points": points, "labels": [MMPO, ENT]}],
           "reference": presets.PRESETS["table3.4"].reference}
    atomic_write_json(os.path.join(path, "config.json"), cfg)
    groups, metrics = [], {}
    rng = np.random.default_rng(0)
    for t in tasks:
        s = np.asarray(sampled[t], float)
        bad = np.zeros((2, 3), bool) if nan is None or t not in nan else np.asarray(nan[t])
        groups.append({"task": t, "group": "mmpo", "algo": "mmpo", "labels": [MMPO, ENT], "points": points,
                       "seeds": seeds, "sampled": s.tolist(), "mean_action": (s + 1).tolist(),
                       "nan": bad.tolist(), "nan_iteration": np.where(bad, 3, -1).tolist(),
                       "timing": {"compile_s": 1.0, "run_s": 2.0, "env_steps": 6000.0, "eval_s": 0.1}})
        steps = np.broadcast_to(np.arange(1, iters + 1) * 1000.0, (2, 3, iters))
        ret = rng.normal(size=(2, 3, iters)).cumsum(-1)
        ret[:, :, 1] = np.nan  # an iteration with no finished episode
        nanm = np.zeros((2, 3, iters))
        nanm[bad, 3:] = 1.0
        for k, v in {"env_steps": steps, "episode_return": ret, "entropy": -np.arange(iters) * np.ones((2, 3, 1)),
                     "kl": np.full((2, 3, iters), 0.01), "nan": nanm}.items():
            metrics[f"{t}/mmpo/{k}"] = np.asarray(v, np.float32)
    atomic_savez(os.path.join(path, "metrics.npz"), metrics)
    atomic_write_json(os.path.join(path, "results.json"), {
        "preset": "table3.4", "tasks": tasks, "seeds": seeds, "groups": groups, "device": "cpu",
        "random": {t: {"mean": random[t], "per_seed": [random[t]] * 3, "episodes": 20} for t in tasks}})
    return path


SAMPLED = {"hopper": [[10, 20, 30], [40, 50, 60]], "reacher": [[-10, -8, -6], [-4, 1e9, -5]]}
RANDOM = {"hopper": 0.0, "reacher": -20.0}


def test_tables_by_hand(tmp_path):
    d = fake_run(str(tmp_path / "r"), ["hopper", "reacher"], SAMPLED, RANDOM,
                 nan={"reacher": [[False] * 3, [False, True, False]]})
    data = report.load([d])
    rows = {(r["task"], r["label"]): r for r in report.final_rows(data)}
    r = rows["hopper", MMPO]
    assert r["sampled_mean"] == pytest.approx(20) and r["sampled_std"] == pytest.approx(np.std([10, 20, 30]))
    assert r["mean_action_mean"] == pytest.approx(21)
    assert r["thesis_mean"] == 3143.46 and r["thesis_std"] == 710.90
    # the NaN seed of reacher/ENT is excluded (its absurd score too) and reported
    r = rows["reacher", ENT]
    assert r["valid_seeds"] == 2 and r["sampled_mean"] == pytest.approx(-4.5) and r["nan_seeds"] == "1@3"
    # normalised: hopper best 50 -> MMPO 20/50; reacher best -4.5 -> MMPO (-8+20)/(-4.5+20)
    assert rows["hopper", MMPO]["normalized_sampled"] == pytest.approx(0.4)
    assert rows["reacher", MMPO]["normalized_sampled"] == pytest.approx(12 / 15.5)
    norm = {n["label"]: n for n in report.normalized_rows(data)}
    assert norm[MMPO]["average_sampled"] == pytest.approx((0.4 + 12 / 15.5) / 2)
    assert norm[ENT]["average_sampled"] == pytest.approx(1.0)
    md = report.summary_markdown(data)
    assert "Hopper-v2" in md and "thesis 3143.46 ± 710.90" in md and "NaN: seed 1@3" in md
    assert "Normalised score" in md and "seed(s) 1@3" in md


def test_bootstrap_normalized_intervals_and_best_share(tmp_path):
    """Resampling seeds: a configuration ahead on every seed is best in every resample; seeds that all
    agree give an interval of width 0 at the point estimate; a NaN seed never enters."""
    d = fake_run(str(tmp_path / "r"), ["hopper", "reacher"], SAMPLED, RANDOM,
                 nan={"reacher": [[False] * 3, [False, True, False]]})
    data = report.load([d])
    boot = report.bootstrap_normalized(data, resamples=500)
    norm = {n["label"]: n for n in report.normalized_rows(data)}
    assert boot[ENT]["p_best"] == 1.0 and boot[MMPO]["p_best"] == 0.0
    # ENT is best on both tasks in every resample (hopper 40-60 > 10-30; reacher -5/-4 > -10..-6): exactly 1
    assert boot[ENT]["lo"] == pytest.approx(1.0) and boot[ENT]["hi"] == pytest.approx(1.0)
    lo, hi = boot[MMPO]["lo"], boot[MMPO]["hi"]
    assert 0.0 < lo < norm[MMPO]["average_sampled"] < hi < 1.0
    # the 1e9 of reacher/ENT's NaN seed would push MMPO's reacher score to ~0 in resamples that draw it
    assert lo > 0.3
    same = fake_run(str(tmp_path / "s"), ["hopper"], {"hopper": [[10, 10, 10], [40, 40, 40]]}, {"hopper": 0.0})
    b = report.bootstrap_normalized(report.load([same]), resamples=50)
    assert b[MMPO]["lo"] == pytest.approx(0.25) and b[MMPO]["hi"] == pytest.approx(0.25)


def test_write_report_and_merge(tmp_path):
    a = fake_run(str(tmp_path / "a"), ["hopper"], SAMPLED, RANDOM)
    b = fake_run(str(tmp_path / "b"), ["reacher"], SAMPLED, RANDOM)
    paths = report.write_report(a)
    for f in ("summary.md", "summary.csv", "normalized.csv", "plots/returns.png", "plots/entropy.png", "plots/kl.png"):
        assert os.path.join(a, f) in paths and os.path.getsize(os.path.join(a, f)) > 0
    csv = open(os.path.join(a, "summary.csv")).read().splitlines()
    assert csv[0].startswith("task,thesis_id,group,algo,label") and len(csv) == 3
    assert report.main([a, b]) == 0
    merged = str(tmp_path / "merged-table3.4")
    md = open(os.path.join(merged, "summary.md")).read()
    assert "Hopper-v2" in md and "Reacher-v2" in md
    norm = open(os.path.join(merged, "normalized.csv")).read().splitlines()
    assert norm[0] == ("label,group,reacher,hopper,average_sampled,average_sampled_lo90,average_sampled_hi90,"
                       "p_best,average_mean_action,thesis")
    assert os.path.exists(os.path.join(merged, "plots", "returns.png"))
    for name, run in (("a", a), ("b", b)):  # the merge names how every number was made
        with open(os.path.join(merged, "configs", f"{name}.json")) as f, open(os.path.join(run, "config.json")) as g:
            assert json.load(f) == json.load(g)


def test_merge_keeps_the_first_run_of_a_task_and_names_it(tmp_path):
    a = fake_run(str(tmp_path / "a"), ["reacher"], SAMPLED, RANDOM)
    b = fake_run(str(tmp_path / "b"), ["hopper"], SAMPLED, RANDOM)
    c = fake_run(str(tmp_path / "c"), ["hopper"], {"hopper": [[1, 2, 3], [4, 5, 6]]}, RANDOM)
    with pytest.warns(UserWarning, match=r"hopper/.* not the same experiment .* keeping .*/b's, not .*/c's"):
        merged = report.merge([report.load_run(d) for d in (a, b, c)])
    hopper = [g for g in merged["groups"] if g["task"] == "hopper"]
    assert len(hopper) == 1 and hopper[0]["run_dir"] == b
    assert list(hopper[0]["sampled"][0]) == list(SAMPLED["hopper"][0])


def test_merge_pools_more_seeds_of_the_same_experiment(tmp_path):
    a = fake_run(str(tmp_path / "a"), ["hopper"], SAMPLED, RANDOM, static={"num_envs": 16})
    more = {"hopper": [[11, 21, 31], [41, 51, 61]]}
    b = fake_run(str(tmp_path / "b"), ["hopper"], more, RANDOM, seeds=(3, 4, 5), static={"num_envs": 16})
    g = report.load([a, b])["groups"]
    assert len(g) == 1 and g[0]["seeds"] == [0, 1, 2, 3, 4, 5]
    assert g[0]["sampled"].tolist() == [SAMPLED["hopper"][0] + more["hopper"][0], SAMPLED["hopper"][1] + more["hopper"][1]]
    assert g[0]["nan"].shape == (2, 6) and g[0]["metrics"]["episode_return"].shape == (2, 6, 5)
    assert g[0]["timing"]["run_s"] == pytest.approx(4.0) and " + " in g[0]["run_dir"]
    assert report.label_seeds(report.load([a, b]), "hopper")[MMPO].tolist() == [10, 20, 30, 11, 21, 31]
    # a comparison pools each side: 6 seeds against 3
    rows = report.noninferiority_rows(report.load([a]), report.load([a, b]))
    assert {r["new_n"] for r in rows} == {6} and {r["base_n"] for r in rows} == {3}
    # other envs per run is another experiment: kept apart, with a warning, not pooled
    c = fake_run(str(tmp_path / "c"), ["hopper"], more, RANDOM, seeds=(3, 4, 5), static={"num_envs": 64})
    with pytest.warns(UserWarning, match="not the same experiment"):
        g = report.load([a, c])["groups"]
    assert g[0]["seeds"] == [0, 1, 2] and g[0]["sampled"].tolist() == SAMPLED["hopper"]
    # a default written out (num_envs=16) and left implicit are the same experiment
    d = fake_run(str(tmp_path / "d"), ["hopper"], more, RANDOM, seeds=(3, 4, 5), static={})
    assert report.load([a, d])["groups"][0]["seeds"] == [0, 1, 2, 3, 4, 5]
    # a static key this library does not know (another version's run): the recorded dicts decide
    e, f = (fake_run(str(tmp_path / n), ["hopper"], v, RANDOM, seeds=sd, static={"old_key": 1})
            for n, v, sd in (("e", SAMPLED, (0, 1, 2)), ("f", more, (3, 4, 5))))
    assert report.effective_static(report.load([e])["groups"][0]) == {"old_key": 1}
    assert report.load([e, f])["groups"][0]["seeds"] == [0, 1, 2, 3, 4, 5]
    with pytest.warns(UserWarning, match="not the same experiment"):
        assert report.load([a, f])["groups"][0]["seeds"] == [0, 1, 2]
    os.remove(os.path.join(a, "metrics.npz"))  # committed without its curves: still pools for a comparison
    assert report.load([a, b], curves=False)["groups"][0]["seeds"] == [0, 1, 2, 3, 4, 5]


def test_curve_carries_returns_forward_and_drops_nan_seeds(tmp_path):
    d = fake_run(str(tmp_path / "r"), ["hopper"], SAMPLED, RANDOM, nan={"hopper": [[True, False, False], [False] * 3]})
    g = report.load([d])["groups"][0]
    x, m, s, n = report.curve(g, 0, "episode_return")
    y = g["metrics"]["episode_return"][0]
    assert list(x) == [1000, 2000, 3000, 4000, 5000] and n == 3
    assert m[1] == pytest.approx(np.mean(y[:, 0]))             # carried forward over the NaN iteration
    assert m[4] == pytest.approx(np.mean(y[1:, 4]))            # seed 0 is NaN from iteration 4 on


def fake_parts(path, tasks, finished, sampled, random, device_kind="NVIDIA H100 80GB HBM3", iters=4):
    """A table3.4 run directory of `tasks` as an unfinished sweep leaves it: parts/ for `finished`
    only (sampled[task] = [C=2, S=3]), no results.json."""
    fake_run(str(path / "template"), tasks, {t: sampled.get(t, [[0.0] * 3] * 2) for t in tasks}, random)
    cfg = json.loads((path / "template" / "config.json").read_text())
    d = path / "run"
    os.makedirs(d / "parts")
    atomic_write_json(str(d / "config.json"), cfg)
    for t in finished:
        s = np.asarray(sampled[t], np.float32)
        part = {"m/nan": np.zeros((2, 3, iters), np.float32), "m/kl": np.full((2, 3, iters), 0.01, np.float32),
                "m/env_steps": np.broadcast_to(np.arange(1, iters + 1) * 1e3, (2, 3, iters)).astype(np.float32),
                "m/episode_return": np.ones((2, 3, iters), np.float32),
                "eval/sampled_return": s, "eval/mean_action_return": s + 1,
                "timing": np.array([1.0, 2.0, 6000.0, 0.1]), "devices": np.array([1, 1]),
                "device_kind": np.array(device_kind)}
        atomic_savez(str(d / "parts" / f"{t}__mmpo.npz"), part)
        atomic_write_json(str(d / "parts" / f"random__{t}.json"),
                          {"mean": random[t], "per_seed": [random[t]] * 3, "episodes": 20})
    return d


def test_partial_report_of_an_unfinished_sweep(tmp_path, capsys):
    """--partial: the finished tasks' tables, the unfinished pieces named, the device the parts
    recorded; the run directory is left without results.json, so its sweep still resumes."""
    d = fake_parts(tmp_path, ["hopper", "reacher"], ["hopper"], SAMPLED, RANDOM)
    assert report.main([str(d), "--out", str(tmp_path / "x")]) == 2  # not finished: says so ...
    assert "--partial" in capsys.readouterr().err
    assert report.main([str(d), "--partial"]) == 2  # ... and --partial writes elsewhere only
    assert "--partial needs --out" in capsys.readouterr().err
    assert report.main([str(d), "--partial", "--out", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "summary.md").read_text()
    assert "Device: NVIDIA H100 80GB HBM3" in md
    assert f"Unfinished pieces, not in these tables: {d}: reacher/mmpo." in md
    assert "Hopper-v2" in md and "Reacher-v2" not in md
    rows = {r["label"]: r for r in report.final_rows(report.load([str(d)], partial=True)) if r["task"] == "hopper"}
    assert rows[MMPO]["sampled_mean"] == pytest.approx(20.0) and rows[ENT]["sampled_mean"] == pytest.approx(50.0)
    assert sorted(os.listdir(d)) == ["config.json", "parts"]
    rep = report.load([str(tmp_path / "rep")])  # --out: a run directory of the finished tasks
    assert rep["tasks"] == ["hopper"] and rep["unfinished"] == [f"{d}: reacher/mmpo"]
    none = fake_parts(tmp_path / "none", ["hopper"], [], SAMPLED, RANDOM)
    assert report.main([str(none), "--partial", "--out", str(tmp_path / "rep2")]) == 2
    assert "has no finished piece yet (unfinished: hopper/mmpo)" in capsys.readouterr().err


def test_partial_report_keeps_the_finished_group_of_a_task(tmp_path):
    """--partial works per piece: a task whose one group finished and the other did not is reported
    with the finished group, the other named unfinished."""
    d = fake_parts(tmp_path, ["hopper"], ["hopper"], SAMPLED, RANDOM)
    cfg = json.loads((d / "config.json").read_text())
    cfg["groups"].append(dict(cfg["groups"][0], name="rk4"))
    atomic_write_json(str(d / "config.json"), cfg)
    run = report.load([str(d)], partial=True)
    assert run["tasks"] == ["hopper"] and [g["group"] for g in run["groups"]] == ["mmpo"]
    assert run["unfinished"] == [f"{d}: hopper/rk4"]


def test_assemble_records_the_parts_device(tmp_path):
    """rundir.assemble: results.json of a finished sweep names the device its parts ran on; parts
    without one take the fallback."""
    from experiments import rundir

    d = fake_parts(tmp_path, ["hopper"], ["hopper"], SAMPLED, RANDOM)
    rundir.assemble(str(d), fallback_device="cpu")
    res = json.loads((d / "results.json").read_text())
    assert res["device"] == "NVIDIA H100 80GB HBM3" and "unfinished" not in res
    assert res["groups"][0]["sampled"] == SAMPLED["hopper"]
    old = fake_parts(tmp_path / "old", ["hopper"], ["hopper"], SAMPLED, RANDOM)
    p = old / "parts" / "hopper__mmpo.npz"
    part = dict(np.load(p))
    del part["device_kind"]
    atomic_savez(str(p), part)
    assert rundir.collect(str(old), fallback_device="cpu")[1]["device"] == "cpu"
    assert rundir.collect(str(old))[1]["device"] == rundir.UNRECORDED


def test_kl_section_shares_of_iterations_within_the_bound(tmp_path):
    """summary.md's KL table: per configuration the share of (seed, iteration) with KL <= 1.5 eps, the
    last-10% mean, the ramp's last-10% activity; absent without the ramp metric."""
    d = fake_run(str(tmp_path / "r"), ["hopper"], {"hopper": SAMPLED["hopper"]}, RANDOM, iters=10)
    data = report.load([d])
    assert curve_tables.kl_markdown(data) == []  # fake_run records no kl_ramp_active
    g = data["groups"][0]
    kl = np.full((2, 3, 10), 0.01)
    kl[0, 0, :4] = 0.03  # eps 0.015: 4 of 30 iterations above 0.0225; eps 0.02 (bound 0.03): none
    kl[1, :, -1] = 0.02
    g["metrics"] = {"kl": kl, "kl_ramp_active": np.broadcast_to([[[0.0]], [[0.5]]], (2, 3, 10))}
    rows = [r for r in curve_tables.kl_markdown(data) if r.startswith("| Hopper")]
    assert rows == [f"| Hopper-v2 | {MMPO} | 86.7% | 0.0100 | 0.0% |",
                    f"| Hopper-v2 | {ENT} | 100.0% | 0.0200 | 50.0% |"]


def test_curve_tables_entropy_and_return_over_training(tmp_path):
    """summary.md's curve tables: the entropy over the last 10% of iterations and the training return
    averaged over the iterations with a finished episode, over the finite seeds only; the first
    iteration's entropy beside the task; bold marks the best mean return per task."""
    d = fake_run(str(tmp_path / "r"), ["hopper"], {"hopper": SAMPLED["hopper"]}, RANDOM, iters=10,
                 nan={"hopper": [[False] * 3, [False, False, True]]})
    data = report.load([d])
    g = data["groups"][0]
    ent = np.ones((2, 3, 10))
    ent[:, :, 0] = 3.0
    ent[1, :, -1] = [2.0, 4.0, 100.0]  # last 10% = the last iteration; seed 2 of ENT is NaN: left out
    ret = np.full((2, 3, 10), np.nan)
    ret[0, :, 5:] = [[1.0], [2.0], [3.0]]
    ret[1, :, :] = 10.0
    g["metrics"] = {"entropy": ent, "episode_return": ret}
    st = curve_tables.curve_stats(g["metrics"], 1, ~np.asarray(g["nan"][1], bool))
    assert st["entropy_first"] == (3.0, 0.0) and st["entropy_last10"] == (3.0, 1.0)
    assert st["return_mean_over_training"] == (10.0, 0.0)
    st0 = curve_tables.curve_stats(g["metrics"], 0, np.ones(3, bool))
    assert st0["return_mean_over_training"] == pytest.approx((2.0, np.std([1.0, 2.0, 3.0])))
    md = curve_tables.curves_markdown(data)
    rows = [r for r in md if r.startswith("| Hopper")]
    assert rows == ["| Hopper-v2 | 3.00 | 1.00 ± 0.00 | 3.00 ± 1.00 |",
                    "| Hopper-v2 | 2.00 ± 0.82 | **10.00 ± 0.00** |"]
    assert "## Policy entropy at the end of training" in md
    assert "## Policy entropy at the end of training" in report.summary_markdown(data)
    assert curve_tables.curves_markdown(report.load([d], curves=False)) == []


def test_missing_files_exit_2(tmp_path, capsys):
    assert report.main([str(tmp_path)]) == 2
    assert "not a finished run directory" in capsys.readouterr().err


def test_notebook_runs_on_a_run_directory(tmp_path, monkeypatch):
    import matplotlib
    matplotlib.use("Agg")
    nb_path = os.path.join(os.path.dirname(__file__), "..", "notebooks", "explore_run.ipynb")
    nb = json.load(open(nb_path))
    assert nb["nbformat"] == 4 and all(c["cell_type"] in ("markdown", "code") for c in nb["cells"])
    d = fake_run(str(tmp_path / "r"), ["hopper"], SAMPLED, RANDOM)
    report.write_report(d)
    monkeypatch.chdir(os.path.join(os.path.dirname(__file__), ".."))
    g = {}
    for c in nb["cells"]:
        if c["cell_type"] == "code" and "train_grid(" not in "".join(c["source"]):  # not the training example
            src = re.sub(r"RUN_DIRS = \[[^]]*\]", f"RUN_DIRS = [{d!r}]", "".join(c["source"]), count=1)
            src = "\n".join(line for line in src.split("\n") if not line.startswith("%"))  # IPython magics
            exec(compile(src, "explore_run.ipynb", "exec"), g)
    assert g["data"]["tasks"] == ["hopper"]
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {})
               for c in nb["cells"] for o in c.get("outputs", [])), "committed without its figures"


def test_kl_panels_use_a_log_axis_with_a_floor():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1, 2], [0.02, 0.01, 0.0])     # a KL that anneals to 0 (PPO)
    ax.plot([0, 1, 2], [0.015, 0.02, 0.3])     # one that escapes its bound
    report._log_kl_axis(ax)
    assert ax.get_yscale() == "log" and ax.get_ylim()[0] == pytest.approx(0.005)
    fig2, ax2 = plt.subplots()
    ax2.plot([0, 1], [1e-9, 1e-2])
    report._log_kl_axis(ax2)
    assert ax2.get_ylim()[0] == pytest.approx(1e-4)  # not below the floor
    plt.close(fig)
    plt.close(fig2)


def test_alpha_pairs_mirror_about_one_half():
    assert report.alpha_pairs([-4, 5, -1, 2, 0, 1, 0.5]) == [(-4.0, 5.0), (-1.0, 2.0), (0.0, 1.0)]
    assert report.alpha_pairs([-1, 2, 0]) == []          # no centre 0.5: no Fig. 4.2 panels
    assert report.alpha_pairs([0.5, -1, 1]) == []        # -1's mirror (2) is missing


def test_fig4_2_pairs_plot_only_for_an_fppo_alpha_grid(tmp_path):
    d = fake_run(str(tmp_path / "r"), ["hopper"], SAMPLED, RANDOM)
    data = report.load([d])
    out = str(tmp_path / "p.png")
    assert report.plot_alpha_pairs(data, "episode_return", out, "return", "t") is None  # MMPO: no pairs
    (g,) = data["groups"]
    g["algo"], g["points"] = "fppo", [{"alpha": 0.5}, {"alpha": -1.0}, {"alpha": 2.0}]
    g["labels"] = ["f-PPO (alpha=0.5)", "f-PPO (alpha=-1)", "f-PPO (alpha=2)"]
    g["metrics"] = {k: np.concatenate([v, v[:1]]) for k, v in g["metrics"].items()}
    g["nan"] = np.concatenate([np.asarray(g["nan"]), np.asarray(g["nan"])[:1]])
    assert report.plot_alpha_pairs(data, "episode_return", out, "return", "t") == out and os.path.getsize(out) > 0


def test_noninferiority_verdicts_and_cli(tmp_path, capsys):
    """d and the span by hand; a clearly better run is "no worse", a clearly worse one "worse", a
    noisy tie "not shown"; the CLI writes comparison.md and rejects a bad margin with status 2."""
    base = fake_run(str(tmp_path / "base"), ["hopper"], {"hopper": [[10, 20, 30], [40, 50, 60]]}, {"hopper": 0.0})
    better = fake_run(str(tmp_path / "better"), ["hopper"], {"hopper": [[60, 61, 62], [55, 56, 57]]}, {"hopper": 0.0})
    worse = fake_run(str(tmp_path / "worse"), ["hopper"], {"hopper": [[15, 16, 17], [5, 6, 7]]}, {"hopper": 0.0})
    rows = {r["label"]: r for r in report.noninferiority_rows(report.load([base]), report.load([better]))}
    r = rows[MMPO]
    assert r["span"] == pytest.approx(50.0)  # best base configuration (ENT, 50) - random (0)
    assert r["diff"] == pytest.approx(41.0) and r["diff_norm"] == pytest.approx(41.0 / 50.0)
    assert r["lo"] <= r["diff"] <= r["hi"] and r["verdict"] == "no worse"
    assert rows[ENT]["diff"] == pytest.approx(6.0) and rows[ENT]["verdict"] == "no worse"  # a little ahead
    rows = {r["label"]: r for r in report.noninferiority_rows(report.load([base]), report.load([worse]))}
    assert rows[MMPO]["verdict"] == "not shown"  # 10-30 vs 15-17: d = -4 within the base seeds' spread
    assert rows[ENT]["verdict"] == "worse" and rows[ENT]["hi"] / 50 < -0.1
    assert report.main([better, "--baseline", base]) == 0
    text = open(os.path.join(better, "comparison.md")).read()
    assert "| Hopper-v2 | MMPO (eps=0.015) |" in text and "no worse" in text
    assert report.main([better, "--baseline", base, "--margin", "1.5"]) == 2
    assert "--margin 1.5 is out of range" in capsys.readouterr().err
    assert report.main([better, "--baseline", str(tmp_path / "nope")]) == 2
    os.remove(os.path.join(base, "metrics.npz"))  # a committed run without its curves still compares
    assert report.main([better, "--baseline", base]) == 0
    with pytest.raises(FileNotFoundError, match="no metrics.npz"):
        report.load([base])  # ... but the tables and plots need them


def test_thesis_agreement_rank_correlation_ranges_and_inside_count():
    def norm(pairs):
        return [{"average_sampled": a, "thesis": t} for a, t in pairs]

    same_order = report.thesis_agreement(norm([(0.5, 0.85), (0.6, 0.88), (0.9, 0.90), (0.95, 0.92)]))
    assert same_order["n"] == 4 and same_order["spearman"] == pytest.approx(1.0)
    assert same_order["ours"] == (0.5, 0.95) and same_order["thesis"] == (0.85, 0.92)
    assert same_order["inside"] == 1  # only 0.9 lies in [0.85, 0.92]
    reversed_ = report.thesis_agreement(norm([(0.9, 0.85), (0.8, 0.88), (0.7, 0.90), (math.nan, 0.7)]))
    assert reversed_["n"] == 3 and reversed_["spearman"] == pytest.approx(-1.0)  # the NaN row is left out
    assert report.thesis_agreement(norm([(0.9, 0.85), (0.8, math.nan)])) is None
