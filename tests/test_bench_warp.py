"""experiments.bench's warp mode through its pure parts, without warp installed and without compiling
MJX: the flags and their defaults, the missing-package refusal (exit 2, nothing written), the
options carried to the Warp model, the agreement columns and verdict, the tables and the results
files from fixed rows."""

import enum
import json
import os
import sys
import tomllib
import types

import numpy as np
import pytest

from experiments.bench import cli, warp_mode, warp_sim
from experiments.bench.flags import DEFAULTS, PRESET_BATCHES, parse_flags
from experiments.bench.results import Recorder
from experiments.cli import run
from mmpo_jax import envs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _flags(*words):
    return parse_flags(["warp", *words])[1]


def _no_warp(monkeypatch):
    """Both of the mode's modules unfindable, installed or not (find_spec answers None)."""
    for module in warp_mode.REQUIRED:
        monkeypatch.setitem(sys.modules, module, None)


# --------------------------------------------------------------------------- flags

def test_defaults_are_the_seven_tasks_at_the_presets_batches():
    from experiments.presets import PRESETS
    from mmpo_jax.config import StaticConfig

    flags = _flags()
    assert flags["tasks"] == "all" and flags["batches"] == PRESET_BATCHES
    plan = warp_mode.warp_plan(flags)
    assert plan["cells"][:2] == [(envs.NAMES[0], 96), (envs.NAMES[0], 192)] and len(plan["cells"]) == 14
    per_program = {len(g.points) * p.seeds * StaticConfig().num_envs for p in PRESETS.values() for g in p.groups}
    assert {96, 192} <= per_program  # fig3.6's one-point groups and table3.4's two points
    assert parse_flags(["raw"])[1]["batches"] == DEFAULTS["batches"]  # the other modes keep theirs
    plan = warp_mode.warp_plan(_flags("tasks=hopper,reacher", "batches=16,4", "steps=7", "repeats=1"))
    assert plan["cells"] == [("hopper", 16), ("hopper", 4), ("reacher", 16), ("reacher", 4)]
    assert (plan["steps"], plan["repeats"], plan["ls_iterations"], plan["solver_iterations"]) == (7, 1, 8, "default")


@pytest.mark.parametrize("word, message", [
    ("tasks=point_mass", "compares MJX tasks.*point_mass"),
    ("tasks=hoper", "compares MJX tasks.*hoper"),
    ("batches=0", "bad batches='0'"),
    ("batches=16,x", "bad batches='16,x'"),
    ("steps=0", "bad steps='0'"),
    ("repeats=", "bad repeats=''"),
    ("ls_iterations=4,8", "one ls_iterations value"),
    ("perturb=tiny", "bad perturb='tiny'"),
    ("seed=-1", "bad seed='-1'"),
])
def test_bad_flags_are_refused_naming_the_choice(word, message):
    with pytest.raises(SystemExit, match=message):
        warp_mode.warp_plan(_flags(word))


# --------------------------------------------------------------------------- missing packages

def test_missing_packages_are_named_with_the_install_command(monkeypatch):
    assert warp_mode.missing_packages(lambda m: None) == ["warp-lang==1.20.1", "mujoco-warp==4.2.0"]
    assert warp_mode.missing_packages(lambda m: None if m == "mujoco_warp" else object()) == ["mujoco-warp==4.2.0"]
    warp_mode.require_warp(lambda m: object())  # all there: no refusal
    _no_warp(monkeypatch)
    with pytest.raises(SystemExit, match="needs warp-lang==1.20.1, mujoco-warp==4.2.0, not installed; install "
                                         "with: pip install warp-lang==1.20.1 mujoco-warp==4.2.0"):
        warp_mode.require_warp()


def test_the_extra_in_pyproject_is_what_the_mode_asks_for():
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)["project"]
    assert project["optional-dependencies"]["warp"] == list(warp_mode.REQUIRED.values())
    assert not any(d.split("=")[0] in ("warp-lang", "mujoco-warp") for d in project["dependencies"])


@pytest.mark.parametrize("word", ["tasks=hopper", "tasks=point_mass"])
def test_cli_exits_2_and_writes_nothing_without_warp_or_with_a_bad_flag(monkeypatch, tmp_path, capsys, word):
    _no_warp(monkeypatch)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as stop:
        run(lambda: cli.main(["warp", word, "batches=4", "steps=2", f"out={out}", "command_buffers=0"]))
    assert stop.value.code == 2 and not out.exists()
    err = capsys.readouterr().err
    assert ("pip install warp-lang==1.20.1 mujoco-warp==4.2.0" in err) == (word == "tasks=hopper")


# --------------------------------------------------------------------------- the Warp model's options

def test_options_carry_where_they_differ_beyond_float32_rounding():
    target = types.SimpleNamespace(iterations=100, ls_iterations=50, integrator=0, timestep=0.02,
                                   gravity=np.array([0.0, 0.0, -9.81]), wind=np.zeros(3))
    source = types.SimpleNamespace(iterations=np.int32(1), ls_iterations=8, integrator=enum.IntEnum("I", "RK4"),
                                   timestep=np.float32(0.02), gravity=np.float32([0.0, 0.0, -9.81]),
                                   wind=np.zeros(2), magnetic=np.zeros(3))
    source.integrator = source.integrator.RK4
    changed, skipped = warp_sim.carry_options(target, source, ["iterations", "ls_iterations", "integrator",
                                                               "timestep", "gravity", "wind", "magnetic"])
    assert changed == {"iterations": [100, 1], "ls_iterations": [50, 8], "integrator": [0, 1]}
    assert skipped == ["wind", "magnetic"]
    assert (target.iterations, target.ls_iterations, target.integrator) == (1, 8, 1)
    assert type(target.iterations) is int and target.timestep == 0.02  # the double is kept


def test_overflow_names_are_the_single_bits_set():
    class Overflow(enum.IntFlag):
        NONE = 0
        NEFC = 1
        BROADPHASE = 4
        ITERATIONS = 512
        ALL = 517

    assert warp_sim.overflow_names(512 | 1, Overflow) == ["NEFC", "ITERATIONS"]
    assert warp_sim.overflow_names(0, Overflow) == []


# --------------------------------------------------------------------------- agreement

def test_compare_takes_qpos_and_qvel_apart_and_the_verdict_uses_the_tolerance():
    qpos, qvel = np.zeros((5, 2, 3)), np.ones((5, 2, 4))
    same = warp_mode.compare((qpos.copy(), qvel.copy()), (qpos, qvel))
    assert same == {"max_abs_dqpos": 0.0, "max_abs_dqvel": 0.0, "bit_identical": True, "first_step_diverging": None}
    moved_pos, moved_vel = qpos.copy(), qvel.copy()
    moved_pos[3, 1, 0] += 5e-5
    moved_vel[2:, 0, 1] += 2e-6
    d = warp_mode.compare((moved_pos, moved_vel), (qpos, qvel))
    assert d["max_abs_dqpos"] == pytest.approx(5e-5) and d["max_abs_dqvel"] == pytest.approx(2e-6)
    assert d["first_step_diverging"] == 2 and not d["bit_identical"]
    assert warp_mode.verdict(d) == "agrees" and warp_mode.AGREE_ATOL == 1e-4
    past = dict(d, max_abs_dqvel=1.5e-4)
    assert warp_mode.verdict(past) == "differs"
    assert warp_mode.verdict(past, yard=(1e-4, 2e-4)) == warp_mode.SPREAD  # no farther than +perturb
    assert warp_mode.verdict(past, yard=(1e-5, 2e-4)) == "differs"  # qpos past its own yardstick
    assert warp_mode.verdict(d, atol=1e-5) == "differs"
    assert warp_mode.verdict({"error": "x"}) is None
    assert warp_mode.yardstick({"yard_dqpos": 1.0, "yard_dqvel": 2.0}) == (1.0, 2.0)
    assert warp_mode.yardstick({"error": "x"}) is None and warp_mode.yardstick(None) is None


# --------------------------------------------------------------------------- tables and files

def _rows():
    timing = {"steps": 50, "repeats": 2, "compile_s": 20.0, "first_call_s": 0.5}
    cell = {"task": "hopper", "batch": 16}
    return [
        dict(cell, impl="jax", loop="env", best_s=0.05, step_latency_ms=1.0, steps_per_s=16000.0, **timing),
        dict(cell, impl="jax", loop="physics", best_s=0.04, step_latency_ms=0.8, steps_per_s=20000.0,
             yard_dqpos=2e-6, yard_dqvel=3e-5, perturb=1e-6, **timing),
        dict(cell, impl="warp", loop="physics", best_s=0.2, step_latency_ms=4.0, steps_per_s=4000.0,
             max_abs_dqpos=3e-7, max_abs_dqvel=4e-6, first_step_diverging=0, overflow=["ITERATIONS"], **timing),
        {"task": "reacher", "batch": 16, "impl": "jax", "loop": "env", "error": "RuntimeError: boom", **timing},
        {"task": "reacher", "batch": 16, "impl": "warp", "loop": "physics", "error": "ValueError: no data", **timing},
    ]


def test_speed_is_against_the_jax_env_step_of_the_same_cell():
    fast = warp_mode.speedups(_rows())
    assert fast == {("hopper", 16, "jax", "env"): 1.0, ("hopper", 16, "jax", "physics"): pytest.approx(1.25),
                    ("hopper", 16, "warp", "physics"): pytest.approx(0.25)}


def test_table_lists_latency_agreement_and_errors():
    text = warp_mode.warp_table(_rows())
    assert "| hopper | 16 | warp | physics | 4.000 | 4,000 | 0.250 | 20.0 | 0.5 |" in text
    assert "| hopper | 16 | jax | physics | 0.800 | 20,000 | 1.250 |" in text
    assert "| hopper | 16 | 50 | 3e-07 | 4e-06 | 0 | 2e-06 / 3e-05 (+1e-06) | agrees | ITERATIONS |" in text
    assert "| reacher | 16 | jax | env | error: RuntimeError: boom |  |  |  |  |" in text
    assert "| reacher | 16 | 50 |  |  |  |  | no comparison |  |" in text
    assert "verdict (atol 0.0001)" in text
    rows = _rows()
    rows[2].update(max_abs_dqpos=1e-6, max_abs_dqvel=2e-4)  # past atol and past the yardstick (3e-5)
    assert "| 1e-06 | 0.0002 | 0 | 2e-06 / 3e-05 (+1e-06) | differs |" in warp_mode.warp_table(rows)
    rows[1]["yard_dqvel"] = 5e-4
    assert f"| 2e-06 / 0.0005 (+1e-06) | {warp_mode.SPREAD} |" in warp_mode.warp_table(rows)


def test_recorder_writes_the_warp_files_with_the_device(tmp_path):
    rec = Recorder(str(tmp_path), "warp", _flags("tasks=hopper", "batches=16"), "cpu", warp_mode.warp_table)
    for row in _rows():
        rec.add(row)
    assert os.path.basename(rec.json_path).startswith("cpu-") and rec.json_path.endswith("-warp.json")
    with open(rec.json_path) as f:
        doc = json.load(f)
    assert doc["mode"] == "warp" and doc["env"]["device_kind"] and len(doc["results"]) == 5
    with open(rec.md_path) as f:
        md = f.read()
    assert md.startswith(f"# warp benchmark on {doc['env']['device_kind']}") and "## Trajectory agreement" in md
    assert not (tmp_path / "latest.json").exists()  # only the raw mode feeds latest.json


def test_package_versions_name_every_distribution():
    versions = warp_mode.package_versions()
    assert set(versions) == {"mujoco", "mujoco-mjx", "warp-lang", "mujoco-warp"}
    assert versions["mujoco-mjx"]  # a dependency of the library
