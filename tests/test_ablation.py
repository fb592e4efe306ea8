"""experiments.ablation's decision rule on synthetic arms (no training)."""

import numpy as np
import pytest

from experiments import ablation


def arm(task, factor_levels, scores, base="MMPO (eps=0.015)"):
    levels = {"lr_decay": 0.0, "kl_direction": 0.0, "ramp_idle": 0.0, "env_start": 0.0, "timeout": 0.0, "data": "vecnormalize", "mean_output": "linear", "integrator": "euler",
              "contacts": "brax", "action_space": "unit", "matmul_precision": "default",
              **factor_levels}
    return {"task": task, "algo": "mmpo", "base": base, "scores": np.asarray(scores, float), **levels}


RANDOM = {"a": 0.0, "b": 0.0}


def test_a_clear_improvement_on_every_cell_is_adopted():
    rng = np.random.default_rng(0)
    arms = [arm(t, {"lr_decay": d}, rng.normal(100.0 + 50.0 * d, 5.0, 12)) for t in "ab" for d in (0.0, 1.0)]
    r = ablation.compare(arms, RANDOM, "lr_decay", 0.0, 1.0, {})
    assert r["choice"] == 1.0 and r["mean_lo"] > 0
    assert [c["verdict"] for c in r["cells"]] == ["better", "better"]
    assert all(c["n_a"] == 12 and c["n_b"] == 12 for c in r["cells"])


def test_noise_keeps_the_default_and_one_worse_cell_vetoes():
    rng = np.random.default_rng(1)
    noise = [arm(t, {"kl_direction": k}, rng.normal(100.0, 30.0, 12)) for t in "ab" for k in (0.0, 1.0)]
    assert ablation.compare(noise, RANDOM, "kl_direction", 0.0, 1.0, {})["choice"] == 0.0
    # b much better on task a, clearly worse on task b: the average is positive, the veto holds a
    mixed = [arm("a", {"kl_direction": 0.0}, rng.normal(50, 1, 12)), arm("a", {"kl_direction": 1.0}, rng.normal(100, 1, 12)),
             arm("b", {"kl_direction": 0.0}, rng.normal(100, 1, 12)), arm("b", {"kl_direction": 1.0}, rng.normal(80, 1, 12))]
    r = ablation.compare(mixed, RANDOM, "kl_direction", 0.0, 1.0, {})
    assert r["mean_lo"] > 0 and "worse" in [c["verdict"] for c in r["cells"]] and r["choice"] == 0.0


def test_context_holds_other_factors_and_pools_the_rest():
    rng = np.random.default_rng(2)
    arms = [arm("a", {"lr_decay": d, "kl_direction": k, "data": data}, rng.normal(100, 5, 12))
            for d in (0.0, 1.0) for k in (0.0, 1.0) for data in ("vecnormalize", "ppo1")]
    held = ablation.compare(arms, {"a": 0.0}, "lr_decay", 0.0, 1.0, {"data": "vecnormalize"})
    pooled = ablation.compare(arms, {"a": 0.0}, "lr_decay", 0.0, 1.0, {})
    assert held["cells"][0]["n_a"] == 24 and pooled["cells"][0]["n_a"] == 48  # pooled over kl_direction (and data)


def test_integrator_is_a_factor_of_its_own():
    """RK4 arms compare against Euler arms of the same task and base; the other comparisons hold Euler."""
    rng = np.random.default_rng(3)
    arms = [arm("a", {"lr_decay": 1.0, "integrator": i}, rng.normal(m, 2, 12)) for i, m in (("euler", 100), ("rk4", 150))]
    r = ablation.compare(arms, {"a": 0.0}, "integrator", "euler", "rk4", {"lr_decay": 1.0})
    assert r["choice"] == "rk4" and r["cells"][0]["n_a"] == 12 and r["cells"][0]["n_b"] == 12
    held = ablation.compare(arms, {"a": 0.0}, "lr_decay", 0.0, 1.0, {"integrator": "euler"})
    assert held["cells"] == []  # no constant-rate arm: nothing to compare, the RK4 arm is not pooled in


def test_contacts_is_a_factor_of_its_own_and_held_at_brax_elsewhere():
    """gym-contact arms compare against brax-contact arms of the same task and base; the library's
    level is brax's."""
    rng = np.random.default_rng(4)
    arms = [arm("a", {"lr_decay": 1.0, "contacts": c}, rng.normal(m, 2, 12)) for c, m in (("brax", 100), ("gym", 90))]
    r = ablation.compare(arms, {"a": 0.0}, "contacts", "brax", "gym", {"lr_decay": 1.0})
    assert r["choice"] == "brax" and r["cells"][0]["n_a"] == 12 and r["cells"][0]["n_b"] == 12
    assert ablation.library_defaults()["contacts"] == "brax"
    assert ablation.ALTERNATIVES["contacts"] == ("brax", "gym")


@pytest.mark.parametrize("factor,default,other,seed", [("action_space", "unit", "gym", 5),
                                                       ("matmul_precision", "default", "highest", 6)])
def test_a_factor_of_its_own_keeps_the_library_default_on_noise(factor, default, other, seed):
    rng = np.random.default_rng(seed)
    arms = [arm("a", {"lr_decay": 1.0, factor: level}, rng.normal(100, 2, 24)) for level in (default, other)]
    r = ablation.compare(arms, {"a": 0.0}, factor, default, other, {"lr_decay": 1.0})
    assert r["choice"] == default and r["cells"][0]["n_a"] == 24 and r["cells"][0]["n_b"] == 24
    assert ablation.library_defaults()[factor] == default
    assert ablation.ALTERNATIVES[factor] == (default, other) and factor in ablation.FACTORS


def test_thesis_table_marks_tasks_without_a_thesis_number():
    x = {**arm("point_mass", {"lr_decay": 1.0}, [1.0, 3.0]), "seeds": 2, "kl_within_1.5eps": 1.0, "kl_last10": 0.01,
         "ramp_active_last10": 0.02}
    y = {**arm("hopper", {"lr_decay": 1.0}, [3143.46, 3143.46]), "seeds": 2, "kl_within_1.5eps": 0.5,
         "kl_last10": 0.02, "ramp_active_last10": 0.1}
    defaults = {"lr_decay": 1.0, "kl_direction": 0.0, "data": "vecnormalize", "mean_output": "linear", "integrator": "euler"}
    lines = ablation.thesis_markdown([x, y], defaults, {"point_mass": 0.0, "hopper": 18.62})
    assert "| point_mass | MMPO (eps=0.015) | 2.00 ± 1.00 (2) | – | – | 100.0% |" in lines[2]
    assert "| 3143.46 ± 710.90 | +0.0% | 50.0% |" in lines[3]


def test_thesis_table_of_an_arm_without_curves_has_no_kl_columns():
    """An arm of a directory committed without metrics.npz has scores only: its KL cells read "–"."""
    x = {**arm("hopper", {"lr_decay": 1.0}, [3000.0, 3286.92]), "seeds": 2}
    defaults = {"lr_decay": 1.0, "kl_direction": 0.0, "data": "vecnormalize", "mean_output": "linear", "integrator": "euler"}
    line = ablation.thesis_markdown([x], defaults, {"hopper": 18.62})[2]
    assert line.endswith("| 3143.46 ± 710.90 | +0.0% | – | – | – |"), line


def test_thesis_table_pools_an_arm_split_over_directories():
    """Seeds 0-1 in one directory and 2-3 in another: one row of 4 seeds, KL weighted by seeds."""
    parts = [{**arm("hopper", {"lr_decay": 1.0}, s), "seeds": 2, "kl_within_1.5eps": w, "kl_last10": 0.01,
              "ramp_active_last10": 0.0} for s, w in (([3000.0, 3100.0], 1.0), ([3200.0, 3300.0], 0.5))]
    defaults = {"lr_decay": 1.0, "kl_direction": 0.0, "data": "vecnormalize", "mean_output": "linear", "integrator": "euler"}
    lines = ablation.thesis_markdown(parts, defaults, {"hopper": 18.62})
    assert len(lines) == 4 and "| 3150.00 ± 111.80 (4) |" in lines[2] and "| 75.0% |" in lines[2], lines


def test_one_factor_at_the_library_defaults_names_its_runs_and_decides(tmp_path, monkeypatch):
    """`--factor integrator`: RK4 arms against Euler arms with every other factor at the library's
    default; the README lists each directory's command, the decision and the cells."""
    import json

    rng = np.random.default_rng(4)
    arms = [{**arm(t, {"lr_decay": 1.0, "integrator": i}, rng.normal(m, 2, 12)), "seeds": 12, "num_envs": 16}
            for t in "ab" for i, m in (("euler", 100), ("rk4", 150))]
    arms.append({**arm("a", {"lr_decay": 0.0, "integrator": "rk4"}, [0.0] * 12), "seeds": 12})  # not at the defaults
    dirs = []
    for k in range(2):
        (tmp_path / f"r{k}").mkdir()
        (tmp_path / f"r{k}" / "config.json").write_text(json.dumps({"command": f"python -m experiments.sweep run{k}"}))
        dirs.append(str(tmp_path / f"r{k}"))
    monkeypatch.setattr(ablation, "_dir_arms", lambda d: (arms if d == dirs[0] else [], RANDOM, "cpu"))
    result = ablation.analyse_factor(dirs, "integrator")
    r = result["comparisons"][0]
    assert (r["a"], r["b"], r["choice"]) == ("euler", "rk4", "rk4") and len(r["cells"]) == 2
    assert r["context"] == {k: v for k, v in ablation.library_defaults().items() if k != "integrator"}
    assert result["defaults"]["integrator"] == "rk4" and result["library_defaults"]["integrator"] == "euler"
    text = ablation.factor_readme(result)
    assert "- `python -m experiments.sweep run0`" in text and "- `python -m experiments.sweep run1`" in text
    assert "`integrator`: **rk4**" in text and "Environments per run: 16." in text
    with pytest.raises(ValueError, match="--factor 'hidden': valid choices: lr_decay, kl_direction"):
        ablation.analyse_factor(dirs, "hidden")


def test_an_earlier_ablation_json_pools_with_new_run_directories(tmp_path, monkeypatch):
    """An ablation.json among the inputs: its arms join the new directory's (seeds summed, scores
    concatenated), its commands and directories are listed first; arms written before a factor
    existed count at the factor's first level."""
    import json

    rng = np.random.default_rng(5)
    old = [{**arm("a", {"lr_decay": 1.0, "integrator": i}, rng.normal(m, 2, 12)), "seeds": 12, "num_envs": 16}
           for i, m in (("euler", 100), ("rk4", 101))]
    legacy = {k: v for k, v in arm("a", {"lr_decay": 1.0}, [100.0] * 6).items() if k != "integrator"}
    prior = {"device": "cpu", "dirs": ["gone/euler", "gone/rk4"], "commands": ["cmd euler", "cmd rk4"],
             "random": RANDOM, "arms": [{**x, "scores": x["scores"].tolist()} for x in old]
             + [{**legacy, "scores": legacy["scores"].tolist(), "seeds": 6}]}
    (tmp_path / "ablation.json").write_text(json.dumps(prior))
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "config.json").write_text(json.dumps({"command": "cmd new rk4"}))
    new = [{**arm("a", {"lr_decay": 1.0, "integrator": "rk4"}, rng.normal(101, 2, 12)), "seeds": 12, "num_envs": 16}]
    monkeypatch.setattr(ablation, "_dir_arms", lambda d: (new, RANDOM, "cpu"))
    result = ablation.analyse_factor([str(tmp_path / "ablation.json"), str(tmp_path / "new")], "integrator")
    cell = result["comparisons"][0]["cells"][0]
    assert (cell["n_a"], cell["n_b"]) == (18, 24)  # Euler: 12 + the 6 legacy seeds; RK4: 12 + 12
    assert result["commands"] == ["cmd euler", "cmd rk4", "cmd new rk4"]
    assert result["dirs"] == ["gone/euler", "gone/rk4", str(tmp_path / "new")]
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not an ablation.json"):
        ablation.analyse_factor([str(tmp_path / "bad.json")], "integrator")


def test_num_envs_against_the_one_other_width(tmp_path, monkeypatch):
    """`--factor num_envs`: the library's 16 envs against the one other width in the runs, every other
    factor at its default; the thesis tables keep the widths apart; two other widths are refused."""
    import json

    from mmpo_jax import config

    assert config.default_static("mmpo").num_envs == 16
    rng = np.random.default_rng(6)
    arms = [{**arm(t, {"lr_decay": 1.0}, rng.normal(m, 2, 12)), "seeds": 12, "num_envs": n}
            for t in "ab" for n, m in ((16, 150), (64, 100))]
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "config.json").write_text(json.dumps({"command": "cmd"}))
    monkeypatch.setattr(ablation, "_dir_arms", lambda d: (arms, RANDOM, "cpu"))
    result = ablation.analyse_factor([str(tmp_path / "r")], "num_envs")
    r = result["comparisons"][0]
    assert (r["a"], r["b"], r["choice"]) == (16, 64, 16) and len(r["cells"]) == 2
    assert all(c["verdict"] == "worse" for c in r["cells"])  # 64 envs score 50 below on a span of 150
    text = ablation.factor_readme(result)
    assert "# `num_envs`: 64 against 16" in text and "Environments per run: 16, 64." in text
    rows16 = text.split("num_envs=16:")[1].split("num_envs=64:")[0]
    assert "(12) |" in rows16 and "(24)" not in rows16  # not pooled with the 64-env arms
    arms.append({**arm("a", {"lr_decay": 1.0}, [0.0] * 3), "seeds": 3, "num_envs": 4})
    with pytest.raises(ValueError, match=r"one other width; the run directories hold \[4, 64\]"):
        ablation.analyse_factor([str(tmp_path / "r")], "num_envs")


def test_other_factors_hold_each_tasks_default_integrator(tmp_path, monkeypatch):
    """`--factor num_envs` on InvertedPendulum (RK4 by default) and Hopper (Euler): each task's arms at its
    own default integrator compare, the other integrator's arms stay out of the cell and the tables."""
    import json

    rng = np.random.default_rng(7)
    arms = [{**arm(t, {"lr_decay": 1.0, "integrator": i}, rng.normal(m, 2, 12)), "seeds": 12, "num_envs": n}
            for t, i in (("inverted_pendulum", "rk4"), ("inverted_pendulum", "euler"), ("hopper", "euler"),
                         ("hopper", "rk4"))
            for n, m in ((16, 100), (1, 100 if i == "euler" and t == "inverted_pendulum" else 150))]
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "config.json").write_text(json.dumps({"command": "cmd"}))
    monkeypatch.setattr(ablation, "_dir_arms", lambda d: (arms, {"inverted_pendulum": 0.0, "hopper": 0.0}, "cpu"))
    result = ablation.analyse_factor([str(tmp_path / "r")], "num_envs")
    cells = {c["task"]: c for c in result["comparisons"][0]["cells"]}
    assert set(cells) == {"inverted_pendulum", "hopper"}
    assert all(c["n_a"] == c["n_b"] == 12 for c in cells.values())  # one integrator's arm per level
    assert cells["inverted_pendulum"]["mean_b"] > 140  # the RK4 arm, not the Euler one (100)
    text = ablation.factor_readme(result)
    assert "integrator=each task's default" in text
    rows1 = text.split("num_envs=1:")[1].split("## Comparison")[0]
    assert rows1.count("(12) |") == 2  # one row per task, the other integrator left out
